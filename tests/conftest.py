"""Test-suite set-up: float64, and host values at the boundary of every assertion.

pytest's ``approx`` and NumPy's ``assert_allclose``/``assert_array_equal`` each have their own
idea of a foreign array type, and those ideas change between releases (pytest 9.2's ``approx``
reads ``expected.flat``, which JAX arrays do not implement). The suite therefore hands them
Python floats or NumPy arrays only, and the guard below makes a JAX array passed to any of them
a test failure on every version, instead of a failure on some versions only.
"""

import atexit
import os
import shutil
import tempfile

os.environ.setdefault("DIFFDEM_PRECISION", "float64")
# `fit-restitution` keeps compiled fits in $XDG_CACHE_HOME/diffdem/jax; once a test has run it,
# every later compile in the process reads and writes that cache. In fresh-clone runs of the
# suite JAX 0.10.2 then crashed (SIGSEGV) in the cache's read and, with a private cache, in its
# write, while compiling test_walls' mesh forces: the suite runs without the persistent cache
# (and, should anything still enable it, with a cache of its own)
os.environ["DIFFDEM_COMPILE_CACHE"] = "0"
os.environ["XDG_CACHE_HOME"] = tempfile.mkdtemp(prefix="diffdem-test-cache-")
atexit.register(shutil.rmtree, os.environ["XDG_CACHE_HOME"], ignore_errors=True)  # each worker's

import jax  # noqa: E402
import numpy.testing  # noqa: E402
import pytest  # noqa: E402

import diffdem  # noqa: E402,F401  (enables float64 before any test builds arrays)


def _refuse_jax(value, where: str):
    leaves = value if isinstance(value, list | tuple) else [value]
    if any(isinstance(leaf, jax.Array) for leaf in leaves):
        raise TypeError(f"{where} was given a JAX array: convert it with float() or "
                        "np.asarray() first (the suite compares host values only)")


def _guarded_approx(approx):
    def guarded(expected, *args, **kwargs):
        _refuse_jax(expected, "pytest.approx(expected)")
        inner = approx(expected, *args, **kwargs)

        class Guarded(type(inner)):  # keeps pytest's own failure explanation for approx
            def __eq__(self, actual):
                _refuse_jax(actual, "a comparison with pytest.approx")
                return super().__eq__(actual)

            __hash__ = None

        inner.__class__ = Guarded
        return inner

    return guarded


def _guarded_assert(fn, name):
    def guarded(actual, desired, *args, **kwargs):
        _refuse_jax(actual, f"numpy.testing.{name}(actual)")
        _refuse_jax(desired, f"numpy.testing.{name}(desired)")
        return fn(actual, desired, *args, **kwargs)

    return guarded


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after each test module (its own tests still share them).

    Every program XLA compiles for the CPU keeps a few hundred memory mappings while JAX caches
    it (~500 for an engine rollout), and the kernel allows a process 65530
    (``vm.max_map_count``): the whole suite in one process reached 64661 and crashed in XLA
    with SIGSEGV, inside whichever compile came next (measured from /proc/PID/maps).
    """
    yield
    jax.clear_caches()


pytest.approx = _guarded_approx(pytest.approx)
for _name in ("assert_allclose", "assert_array_equal", "assert_array_less", "assert_equal"):
    setattr(numpy.testing, _name, _guarded_assert(getattr(numpy.testing, _name), _name))


def _declared_requirements():
    """Names of the packages pyproject.toml declares (runtime and the test extra)."""
    import tomllib
    from pathlib import Path

    from packaging.requirements import Requirement

    project = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"]
    reqs = [*project["dependencies"], *project["optional-dependencies"]["test"]]
    return [Requirement(r) for r in reqs]


def _constraints():
    from pathlib import Path

    path = Path(__file__).parents[1] / "constraints.txt"
    pins = {}
    for line in path.read_text().splitlines() if path.is_file() else []:
        line = line.split("#", 1)[0].strip()
        if line:
            name, _, version = line.partition("==")
            pins[name.strip().lower().replace("_", "-")] = version.strip()
    return pins


def pytest_report_header(config):
    """The versions pip chose for what pyproject declares, beside those of constraints.txt, so
    a CI log shows which new release a failure came with."""
    from importlib.metadata import PackageNotFoundError, version

    pins = _constraints()
    parts = []
    for req in _declared_requirements():
        name = req.name.lower().replace("_", "-")
        try:
            have = version(req.name)
        except PackageNotFoundError:
            have = "MISSING"
        pinned = pins.get(name)
        note = "" if pinned in (None, have) else f" (constraints.txt: {pinned})"
        parts.append(f"{name} {have}{note}")
    return "dependencies: " + ", ".join(parts)


@pytest.fixture
def declared_requirements():
    return _declared_requirements()


@pytest.fixture
def constraint_pins():
    return _constraints()


def forbid_config_readers(mp, module):
    """Make every function of a scene module that takes the config raise: after the scene is
    built, nothing may derive anything from the TOML again."""
    import inspect

    for name, fn in vars(module).items():
        if (inspect.isfunction(fn) and fn.__module__ == module.__name__
                and next(iter(inspect.signature(fn).parameters), None) == "cfg"):
            def refuse(*args, _name=name, **kwargs):
                raise AssertionError(f"{module.__name__}.{_name} called after the build")
            mp.setattr(module, name, refuse)
