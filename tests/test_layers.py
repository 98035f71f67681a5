"""The house imports downward only: each module of diffdem imports modules of its own layer or
of lower ones, never of a higher one (so a lower piece can be read, tested and reused alone)."""

import ast
from pathlib import Path

ROOT = Path(__file__).parents[1]
SRC = ROOT / "src"
#: folders whose code uses the library as a user's would: through its API, never a command
USERS = ("tests", "benchmarks", "calibration", "docs")

#: layers from the bottom; a module belongs to the first prefix that matches its name
LAYERS = [
    ("diffdem.errors", "diffdem.provenance", "diffdem.compilation", "diffdem.schema",
     "diffdem.frozen", "diffdem.sweep", "diffdem.calibrate.lm"),
    ("diffdem.materials", "diffdem.restitution", "diffdem.scales", "diffdem.contact",
     "diffdem.statistics",
     "diffdem.io", "diffdem.calibrate.least_squares",
     "diffdem.calibrate.experiment"),
    ("diffdem.walls",),
    ("diffdem.mesh",),
    ("diffdem.forces",),
    ("diffdem.neighbors", "diffdem.integrate"),
    ("diffdem.engine", "diffdem.health", "diffdem.snapshot", "diffdem.verification",
     "diffdem.scene", "diffdem.observables", "diffdem.scenes", "diffdem.config",
     "diffdem.surface"),
    ("diffdem.domains",),
    ("diffdem.driver", "diffdem.outputs", "diffdem.study", "diffdem.surface_maps"),
    ("diffdem.calibrate", "diffdem.sensitivity"),
    ("diffdem.commands", "diffdem.cli", "diffdem.__main__"),
]


def _layer(module: str) -> int:
    best = None
    for k, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and (best is None
                                                               or len(p) > best[1]):
                best = (k, len(p))
    return -1 if best is None else best[0]  # the package itself: below everything


def _imports(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("diffdem"):
            for a in node.names:  # ``from diffdem.calibrate import lm`` imports the submodule
                sub = SRC.joinpath(*f"{node.module}.{a.name}".split("."))
                is_module = sub.with_suffix(".py").is_file() or sub.is_dir()
                yield (f"{node.module}.{a.name}" if is_module else node.module), node.lineno
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("diffdem"):
                    yield a.name, node.lineno


def test_every_module_imports_downward_only():
    upward = []
    for path in sorted(SRC.rglob("*.py")):
        module = ".".join(path.relative_to(SRC).with_suffix("").parts).removesuffix(".__init__")
        if module == "diffdem":
            continue
        assert _layer(module) >= 0, f"{module} is in no layer of tests/test_layers.py"
        for target, line in _imports(path):
            if target == "diffdem":
                continue
            if _layer(target) > _layer(module):
                upward.append(f"{module}:{line} imports {target}")
    assert not upward, upward


def test_only_the_command_line_imports_the_commands():
    """A command is a thin shell over the library (arguments, one call, an exit code): the
    studies, benchmarks and tests use the library itself, so nothing they need lives in a
    command."""
    found = []
    for folder in USERS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            for target, line in _imports(path):
                if target.startswith("diffdem.commands"):
                    found.append(f"{path.relative_to(ROOT)}:{line} imports {target}")
    for path in sorted(SRC.rglob("*.py")):
        module = ".".join(path.relative_to(SRC).with_suffix("").parts)
        if module.startswith(("diffdem.commands", "diffdem.cli")):
            continue
        for target, line in _imports(path):
            if target.startswith("diffdem.commands"):
                found.append(f"{module}:{line} imports {target}")
    assert not found, found
