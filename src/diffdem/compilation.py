"""XLA compiler options for the jitted functions whose speed was measured to depend on them.

On CPU, recent XLA hands element-wise and reduction fusions to YNNPACK. For the many-particle
engine's step (gathers, (P, 3) arrays reduced over their 3-wide minor axis, scatters) those
fusions ran ~1.8x slower than XLA's own loop emitter (measured on the 1422-sphere bowl: the
variant "XLA default CPU fusions" of benchmarks/results/bowl_speed_cpu.md); for the drop
scene's fit they are faster. So the option is set per jitted function, not globally:
:func:`jit` is ``jax.jit`` with :data:`ENGINE_OPTIONS` added when the default backend is a CPU
and this jaxlib accepts them (an older one that does not compiles without them; on a GPU none
are added). The drop fit's program takes :data:`FIT_OPTIONS` instead (it compiles faster
with XLA's older loop emitters).

XLA:CPU compiles a while loop whose iteration touches fewer than 1 KiB of buffers into one
kernel; a larger one runs each of its fusions through the thunk runtime, one dispatch per
fusion per step. The drop scene's forward contact loops (scalar state, per-step records of 1000
samples) fit under that line; their derivatives (primal and tangents, and the records of both)
do not, which made the drop's Jacobians cost tens of forward runs
(benchmarks/results/drop_speed.json records the ratios with and without).
:func:`configure_small_loops`, called when diffdem is imported, raises the line to
:data:`SMALL_LOOP_BYTES` through ``XLA_FLAGS`` (XLA reads it when the backend starts; the
option cannot be set per function). The engine's step loops contain scatters, which XLA never
compiles that way, so they are unchanged.

Derivatives on CPU: XLA:CPU fuses a long element-wise chain into every consumer and, where the
consumer reads each element more than once (a cross product reads each component twice, a norm
all three), recomputes the chain per read; the tangent of the contact law is such a chain, and
its recomputation made one force evaluation's tangent cost ~9x the evaluation itself.
``jax.lax.optimization_barrier`` does not stop it (XLA:CPU removes barriers before fusing).
:func:`tangent_barrier` does: an identity whose tangents (and, transposed, cotangents) pass
through a ``lax.cond`` and so are computed into memory once; the primal is untouched.
The forward pass has the same chains (the pair geometry read by the contact law, the law's
result read by the force and torque rows): :func:`computed_apart` computes a function's
results inside such a cond. On the dragged bowl the whole step ran ~20 % faster with the
pair geometry and the law computed apart that way than with their values passed through an
identity cond after them (which copied every value; that had been ~7-10 % faster than no
cond at all), and its forward-mode derivative ~15 % faster (timed ad hoc, alternating). The
engine leaves it out of a vmapped batch, where a cond is a select.

``DIFFDEM_XLA_DEFAULTS=1`` in the environment turns the options off (to measure their effect),
the tangent barrier included.

A run that grows or cuts a list compiles its step again (~10-20 s for the bowl on one CPU core):
:func:`compile_clock` measures what a run spent compiling, and :func:`enable_persistent_cache`
keeps the compiled programs so that the same run a second time compiles (almost) nothing.
"""

from __future__ import annotations

import contextlib
import functools
import os
import re

import jax
from jax.custom_batching import custom_vmap

#: a while loop whose iteration touches fewer bytes than this is compiled into one kernel
SMALL_LOOP_BYTES = 16 << 20
#: the flag :func:`configure_small_loops` adds to ``XLA_FLAGS``
SMALL_LOOP_FLAG = ("--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold="
                   f"{SMALL_LOOP_BYTES}")


def configure_small_loops(environ=os.environ) -> bool:
    """Add :data:`SMALL_LOOP_FLAG` to ``XLA_FLAGS`` in ``environ``; True if added.

    Left alone where the user already passes backend extra options (XLA takes one such flag).
    Under ``DIFFDEM_XLA_DEFAULTS=1`` not added, and taken out where a parent diffdem process
    left it in the environment it handed down (so a child asked for XLA's defaults gets
    them). Takes effect only if no JAX backend has started yet (diffdem calls it on import)."""
    flags = environ.get("XLA_FLAGS", "")
    if environ.get("DIFFDEM_XLA_DEFAULTS") == "1":
        if SMALL_LOOP_FLAG in flags:
            environ["XLA_FLAGS"] = " ".join(flags.replace(SMALL_LOOP_FLAG, "").split())
        return False
    if "xla_backend_extra_options" in flags:
        return False
    environ["XLA_FLAGS"] = f"{flags} {SMALL_LOOP_FLAG}".strip()
    return True


#: XLA debug options for the particle engine on CPU: no YNNPACK fusions
ENGINE_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}
#: for the drop fit's program on CPU: XLA's older loop emitters instead of its fusion
#: emitters. The fit compiles a Levenberg-Marquardt loop around the drop's contact loops and
#: their Jacobians; with the older emitters it compiles faster and runs as fast (measured
#: on one core: ``diffdem fit-restitution`` without a compile cache 29.1 / 24.9 s -> 19.6 /
#: 17.7 s, the same e_n; benchmarks/fit_speed.py --records 4: first call 19.6 -> 15.9 s, one
#: fit 0.40 -> 0.37 s, four in a batch 1.43 -> 1.57 s). The engine's forward step ran 1.4x
#: slower with them, so it keeps its own.
FIT_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


def small_loop_bytes(environ=os.environ) -> int:
    """The byte line under which XLA:CPU compiles a while loop into one kernel, as ``XLA_FLAGS``
    sets it (0: unknown or not raised, where each iteration is a dispatch per fusion)."""
    m = re.search(r"xla_cpu_small_while_loop_byte_threshold=(\d+)", environ.get("XLA_FLAGS", ""))
    return int(m.group(1)) if m else 0


def _sequential_compaction(size: int, capacity: int) -> bool:
    """Whether :func:`first_true` may run as one compiled loop here (see there)."""
    return (jax.default_backend() == "cpu" and os.environ.get("DIFFDEM_XLA_DEFAULTS") != "1"
            and 4 * (size + capacity) + 1024 < small_loop_bytes())


def _first_true_array(mask, capacity: int):
    return jax.numpy.nonzero(mask, size=capacity, fill_value=mask.shape[0])[0].astype("int32")


def _first_true_loop(mask, capacity: int):
    """One pass over ``mask``: entry k is written at the count of true entries before it, so
    the last write to each slot is a true entry's (slots past the count are filled after;
    entries past ``capacity`` true ones go to a spare slot, dropped)."""
    jnp = jax.numpy
    flags = mask.astype(jnp.int32)

    def body(k, carry):
        out, n = carry
        out = jax.lax.dynamic_update_index_in_dim(out, k.astype(jnp.int32),
                                                  jnp.minimum(n, capacity), 0)
        return out, n + flags[k]

    # the carry starts from the mask, so that it varies as the mask does (inside a shard_map)
    zero = jnp.sum(flags[:1], dtype=jnp.int32) * 0
    out, n = jax.lax.fori_loop(0, mask.shape[0], body,
                               (jnp.zeros((capacity + 1,), jnp.int32) + zero, zero), unroll=8)
    return jnp.where(jnp.arange(capacity) < n, out[:capacity], mask.shape[0])


@custom_vmap
def _first_true_custom(mask, capacity):  # capacity: its last dimension (an empty array)
    return _first_true_loop(mask, int(capacity.shape[-1]))


@_first_true_custom.def_vmap
def _first_true_batched(axis_size, in_batched, mask, capacity):
    # batched, the loop's update becomes a scatter, which XLA never compiles into one kernel
    f = functools.partial(_first_true_array, capacity=int(capacity.shape[-1]))
    return (jax.vmap(f)(mask) if in_batched[0] else f(mask)), in_batched[0]


def first_true(mask, capacity: int):
    """The indices of the first ``capacity`` true entries of the 1-d boolean ``mask``, in
    order, then ``len(mask)`` in the slots left (int32): ``jnp.nonzero(mask, size=capacity,
    fill_value=len(mask))``, which XLA:CPU runs as a cumulative sum and two scatters (~43 us
    for the settled bowl's 5587 listed pairs, one core). On a CPU whose small loops compile
    into one kernel (:func:`configure_small_loops`) and for masks that fit under that line, it
    runs as one sequential pass instead (~10 us there); vmapped, or on another backend, as
    ``nonzero``. Not differentiable (integer indices of a boolean mask)."""
    if not _sequential_compaction(mask.shape[0], capacity):
        return _first_true_array(mask, capacity)
    return _first_true_custom(mask, jax.numpy.zeros((0, capacity), "int8"))


@functools.cache
def _accepted(options: tuple) -> bool:
    """Whether this backend is a CPU and this jaxlib compiles with ``options`` (probed once)."""
    if os.environ.get("DIFFDEM_XLA_DEFAULTS") == "1" or jax.default_backend() != "cpu":
        return False
    try:
        jax.jit(lambda x: x + 1, compiler_options=dict(options)).lower(1.0).compile()
    except Exception:  # an option this XLA does not know: compile without it
        return False
    return True


def xla_options(options: dict | None = None) -> dict:
    """The options :func:`jit` adds here (empty where they do not apply): ``options``, by
    default :data:`ENGINE_OPTIONS`."""
    key = tuple(sorted((ENGINE_OPTIONS if options is None else options).items()))
    return dict(key) if _accepted(key) else {}


def jit(fun, options: dict | None = None, **jit_kwargs):
    """``jax.jit(fun, **jit_kwargs)`` with :func:`xla_options` (of ``options``, by default
    the engine's), decided at the first use (so importing diffdem does not initialise a JAX
    backend)."""
    return _LazyJit(fun, jit_kwargs, options)


class _LazyJit:
    """A jitted function made at its first use; ``lower`` and the cache size as jax.jit's."""

    def __init__(self, fun, jit_kwargs, options=None):
        functools.update_wrapper(self, fun)
        self._fun, self._kwargs, self._jitted = fun, jit_kwargs, None
        self._options = options

    @property
    def jitted(self):
        if self._jitted is None:
            self._jitted = jax.jit(self._fun,
                                   compiler_options=xla_options(self._options) or None,
                                   **self._kwargs)
        return self._jitted

    def __call__(self, *args, **kwargs):
        return self.jitted(*args, **kwargs)

    def lower(self, *args, **kwargs):
        return self.jitted.lower(*args, **kwargs)

    def _cache_size(self) -> int:
        return self.jitted._cache_size()


#: whether :func:`tangent_barrier` acts (read when a function is traced; see
#: :func:`tangent_barriers`)
_BARRIERS = [True]


@contextlib.contextmanager
def tangent_barriers(enabled: bool):
    """Within the block, functions traced get :func:`tangent_barrier` (``enabled``) or not (to
    measure what it gains: ``jax.jit`` a function that enters this block inside)."""
    old, _BARRIERS[0] = _BARRIERS[0], bool(enabled)
    try:
        yield
    finally:
        _BARRIERS[0] = old


def _tangent_barrier_wanted() -> bool:
    """On a CPU only: on a GPU a cond's predicate is read by the host (a sync per call), and
    XLA:GPU's fusion does not recompute that way."""
    return (_BARRIERS[0] and os.environ.get("DIFFDEM_XLA_DEFAULTS") != "1"
            and jax.default_backend() == "cpu")


def _materialize(tree, keep):
    """``tree`` through a ``lax.cond`` on ``keep``, a predicate that holds but that XLA cannot
    fold (from a primal: the predicate of a transposed program must not be linear): each leaf
    is computed into memory once instead of being fused into (and recomputed by) each
    consumer. The other branch gives zeros (XLA removes a cond whose branches are both the
    identity). Under vmap (a batch of primals) the predicate is batched and the cond becomes
    a select, which XLA fuses like any other operation: nothing is gained there."""
    return _in_cond(lambda t: t, (tree,), keep)


def _in_cond(fn, args, keep):
    """``fn(*args)`` as the branch of a ``lax.cond`` on ``keep`` whose other branch gives zeros
    like its results (varying as they do inside a shard_map; XLA drops the unused ``fn``
    from that branch)."""

    def zeros(*a):
        return jax.tree.map(jax.numpy.zeros_like, fn(*a))

    return jax.lax.cond(keep, fn, zeros, *args)


def computed_apart(fn, args, index):
    """``fn(*args)``, its results computed into memory inside a ``lax.cond`` on ``index >= 0``
    rather than fused into (and recomputed by) each consumer (see the module's docstring).
    ``index`` is an integer that is never negative (a list's first particle index), which XLA
    cannot fold and which, unlike a float, cannot be NaN (a NaN predicate would take the
    other branch, which gives zeros; XLA removes a cond whose branches are both the same).
    The cond's branch computes the results into its outputs (an identity cond after them
    would copy each), and the derivatives (tangents, residuals, cotangents) pass through
    the cond as well. Under vmap the cond becomes a select, which costs a little (the engine
    leaves it out of a vmapped batch). A plain call off CPU and under
    ``DIFFDEM_XLA_DEFAULTS=1``."""
    if not _tangent_barrier_wanted():
        return fn(*args)
    return _in_cond(fn, args, index >= 0)


@jax.custom_jvp
def _barrier(tree):
    return tree


@_barrier.defjvp
def _barrier_jvp(primals, tangents):
    (tree,), (tangent,) = primals, tangents
    leaves = [x for x in jax.tree.leaves(tree) if x.size]
    if not leaves:
        return tree, tangent
    probe = leaves[0].reshape(-1)[0]
    return tree, _materialize(tangent, probe == probe)


def tangent_barrier(tree):
    """``tree`` unchanged; its tangents (forward mode) and cotangents (reverse mode) are
    computed into memory here rather than fused into each consumer (see the module's
    docstring). A no-op off CPU and under ``DIFFDEM_XLA_DEFAULTS=1``."""
    return _barrier(tree) if _tangent_barrier_wanted() else tree


def enable_persistent_cache(path: str | None = None):
    """Keep compiled functions between runs (XLA's persistent cache under ~/.cache/diffdem/jax,
    or ``path``): the first fit compiles for ~20 s, later ones do not.
    ``DIFFDEM_COMPILE_CACHE=0`` turns the default cache off (the test suite does: see
    tests/conftest.py); an explicit ``path`` (a benchmark's own cache) is always used."""
    if path is None:
        if os.environ.get("DIFFDEM_COMPILE_CACHE", "1") == "0":
            return
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"),
                                                                 ".cache")
        path = os.path.join(base, "diffdem", "jax")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


#: the JAX monitoring events that time tracing, lowering and compiling (jax._src.dispatch); the
#: backend compile's time includes a read of the program from the persistent cache, so the
#: cache's own retrieval event is not counted again
_COMPILE_EVENTS = ("/jax/core/compile/",)
_compiled = {"seconds": 0.0, "listening": False}


def _count(event: str, seconds: float, **_):
    if event.startswith(_COMPILE_EVENTS):
        _compiled["seconds"] += seconds


def compile_clock():
    """A function returning the seconds this process spent tracing, lowering and compiling
    (or reading compiled programs from the persistent cache) since this call."""
    if not _compiled["listening"]:
        jax.monitoring.register_event_duration_secs_listener(_count)
        _compiled["listening"] = True
    start = _compiled["seconds"]
    return lambda: _compiled["seconds"] - start
