"""The engine's XLA options: applied on CPU, and a jaxlib that does not know one still runs."""

import jax
import jax.numpy as jnp

from diffdem import compilation


def test_engine_jit_compiles_without_ynnpack_fusions_on_cpu():
    f = compilation.jit(lambda x: jnp.sum(x * x, axis=1) + jnp.cross(x, 2 * x)[:, 0])
    x = jnp.ones((64, 3))
    assert float(f(x)[0]) == 3.0
    text = f.lower(x).compile().as_text()
    if jax.default_backend() == "cpu" and compilation.xla_options():
        assert "__ynn_fusion" not in text


def test_the_drop_fit_compiles_with_its_own_options_and_not_the_engines():
    from diffdem.calibrate.drop.fit import fit_many, fit_one

    assert fit_one._options is fit_many._options is compilation.FIT_OPTIONS
    f = compilation.jit(lambda x: jnp.sum(x * x, axis=1), compilation.FIT_OPTIONS)
    x = jnp.ones((64, 3))
    assert float(f(x)[0]) == 3.0  # compiles and runs with them (or without, where unknown)


def test_an_option_this_xla_does_not_know_is_left_out():
    assert not compilation._accepted((("xla_cpu_no_such_option_exists", ""),))


def test_compile_clock_counts_a_compile_and_not_a_cached_call():
    clock = compilation.compile_clock()
    f = jax.jit(lambda x: jnp.cumsum(jnp.sin(x) ** 3))  # a program no other test compiles
    x = jnp.linspace(0.0, 1.0, 17)
    f(x).block_until_ready()
    compiled = clock()
    assert compiled > 0.0
    f(x).block_until_ready()  # the same shapes: no new program
    assert clock() == compiled


def test_small_loop_option_is_added_once_and_never_over_the_users_own():
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    assert compilation.configure_small_loops(env)
    assert env["XLA_FLAGS"].startswith("--xla_force_host_platform_device_count=2 ")
    assert env["XLA_FLAGS"].endswith(compilation.SMALL_LOOP_FLAG)
    assert not compilation.configure_small_loops(env)  # already there: not added twice
    own = {"XLA_FLAGS": "--xla_backend_extra_options=xla_cpu_disable_loop_unrolling"}
    assert not compilation.configure_small_loops(own)
    assert own["XLA_FLAGS"] == "--xla_backend_extra_options=xla_cpu_disable_loop_unrolling"
    off = {"DIFFDEM_XLA_DEFAULTS": "1"}
    assert not compilation.configure_small_loops(off) and "XLA_FLAGS" not in off
    # a child of a diffdem process inherits the flag; asked for XLA's defaults, it drops it
    child = {"DIFFDEM_XLA_DEFAULTS": "1", "XLA_FLAGS": env["XLA_FLAGS"]}
    assert not compilation.configure_small_loops(child)
    assert child["XLA_FLAGS"] == "--xla_force_host_platform_device_count=2"


def _entry(text: str) -> str:
    return text[text.index("\nENTRY"):].split("\n}\n")[0]


def test_the_drop_jacobians_contact_loops_run_as_single_kernels():
    """The cost of the drop's derivatives: each contact loop one kernel, not a fusion per op.

    With XLA's default line (1 KiB per iteration) the Jacobian's loops stay in the thunk
    runtime and the entry computation holds a ``while``; with diffdem's option each is hoisted
    into a call compiled as one kernel (benchmarks/drop_speed.py measures what that saves)."""
    import os

    import pytest

    from diffdem.scenes.drop import DropParams, DropSetup, simulate_drop

    if jax.default_backend() != "cpu" or os.environ.get("DIFFDEM_XLA_DEFAULTS") == "1":
        pytest.skip("the option applies to XLA:CPU only, and DIFFDEM_XLA_DEFAULTS=1 drops it")
    setup = DropSetup(impacts=2, steps_per_contact=200)

    def peaks(e):
        return simulate_drop(DropParams().replace(restitution=e[0], youngs_modulus=e[1]),
                             setup).peak_force

    for f in (jax.jacfwd(peaks), jax.jacrev(peaks)):
        entry = _entry(jax.jit(f).lower(jnp.array([0.68, 77e9])).compile().as_text())
        assert " while(" not in entry and 'xla_cpu_small_call="true"' in entry


def test_the_docs_name_the_flag_diffdem_adds():
    from pathlib import Path

    docs = (Path(__file__).resolve().parents[1] / "docs" / "cli.md").read_text()
    assert compilation.SMALL_LOOP_FLAG in docs


def test_first_true_is_nonzero_one_pass_batched_and_past_its_capacity():
    """The compaction the touching pairs are gathered by: the indices of the first true
    entries, as jnp.nonzero gives them, with fewer and with more true entries than slots, by
    its sequential pass and vmapped (where it falls back to nonzero)."""
    import numpy as np

    rng = np.random.default_rng(3)
    assert compilation._sequential_compaction(5587, 3100)  # the engine's bowl takes the pass
    for n, capacity, share in [(600, 200, 0.3), (600, 200, 0.5), (50, 80, 1.0), (9, 4, 0.0)]:
        masks = jnp.asarray(rng.random((3, n)) < share)
        want = [np.nonzero(np.asarray(m))[0][:capacity] for m in masks]
        want = np.stack([np.concatenate([w, np.full(capacity - len(w), n)]) for w in want])
        one = jax.jit(compilation.first_true, static_argnums=1)
        loop = jax.jit(compilation._first_true_loop, static_argnums=1)
        for f in (one, loop):
            assert np.array_equal(np.stack([f(m, capacity) for m in masks]), want)
        batched = jax.jit(jax.vmap(compilation.first_true, (0, None)), static_argnums=1)
        assert np.array_equal(batched(masks, capacity), want)


def test_computed_apart_is_the_function_in_a_cond_with_the_same_values_and_derivatives():
    """compilation.computed_apart only changes how XLA computes fn: the pair forces with and
    without it agree in value, forward-mode and reverse-mode derivatives, a NaN still comes
    out as a NaN (the predicate is an integer), and on CPU the program has the cond."""
    import numpy as np

    from diffdem import forces
    from diffdem.integrate import Model

    rng = np.random.default_rng(5)
    p = 40
    x = jnp.asarray(rng.uniform(0.0, 0.01, (p, 3)))
    b = forces.Bodies(x, *(jnp.asarray(rng.normal(size=(p, 3))) for _ in range(4)),
                      jnp.full(p, 0.002), jnp.full(p, 1e-4), jnp.zeros(p, jnp.int32))
    tab = forces.Tables(*(jnp.full((1, 1), v) for v in (1e8, 5e7, 0.3, 0.4)))
    i, j = np.triu_indices(p, 1)
    i, j = jnp.asarray(i, jnp.int32), jnp.asarray(j, jnp.int32)
    spring = jnp.asarray(rng.normal(size=(i.shape[0], 3))) * 1e-3
    assert int(jnp.sum(forces.overlap(b, i, j)[2] > 0)) > 10  # a good share of pairs touch
    model = Model(dt=1e-6)

    def pf(barriers):
        def f(position, velocity, spring):
            out = forces.pair_forces(b._replace(position=position, velocity=velocity), tab, i, j,
                                     spring, model, barriers=barriers)
            return jnp.concatenate([r for _, r in out.rows]), out.spring
        return f

    args = (b.position, b.velocity, spring)
    tans = tuple(jnp.asarray(rng.normal(size=a.shape)) * 1e-4 for a in args)
    runs = {}
    for on in (True, False):
        f = pf(on)
        out, pull = jax.vjp(f, *args)
        runs[on] = (f(*args), jax.jvp(f, args, tans), pull(jax.tree.map(jnp.ones_like, out)))
        has_cond = "cond" in str(jax.make_jaxpr(f)(*args))
        assert has_cond == (on and jax.default_backend() == "cpu")
    for a, c in zip(jax.tree.leaves(runs[True]), jax.tree.leaves(runs[False]), strict=True):
        scale = float(jnp.max(jnp.abs(c))) or 1.0
        assert float(jnp.max(jnp.abs(a - c))) <= 1e-13 * scale
    bad = b.position.at[3, 0].set(jnp.nan)
    rows = pf(True)(bad, b.velocity, spring)[0]
    assert bool(jnp.any(jnp.isnan(rows)))  # not the zeros branch
