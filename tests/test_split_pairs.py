"""One run with its pair list split over two (forced) CPU devices: the trajectory, the lists'
growth and the derivatives of one device."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

SCRIPT = textwrap.dedent("""
    import json
    from dataclasses import replace
    import jax
    import jax.numpy as jnp
    import numpy as np
    import diffdem  # noqa: F401  (float64)
    from diffdem import engine
    from diffdem.integrate import Model
    from diffdem.materials import Material
    from diffdem.integrate import Params
    from diffdem.walls import Plane

    R = 3e-3
    rng = np.random.default_rng(1)
    side, layers = 6, 9  # 324 spheres in layers 0.1 R apart, the lowest on the floor
    g = np.stack(np.meshgrid(np.arange(side), np.arange(side), np.arange(layers),
                             indexing="ij"), -1).reshape(-1, 3)
    x = (g + 0.5) * 2.3 * R + rng.uniform(-0.05, 0.05, g.shape) * R
    x[:, 2] = 1.06 * R + g[:, 2] * 2.16 * R
    w = side * 2.3 * R
    walls = (Plane.make(), Plane.make((0, 0, 0), (1, 0, 0)), Plane.make((w, 0, 0), (-1, 0, 0)),
             Plane.make((0, 0, 0), (0, 1, 0)), Plane.make((0, w, 0), (0, -1, 0)))
    mats = (Material(7.7e8, 0.19, 2656.0), Material(2.1e9, 0.3, 7610.0))
    params = Params.of(rng.uniform(0.95, 1.05, len(x)) * R, mats, [[0.86, 0.68], [0.68, 0.68]],
                       [[0.34, 0.28], [0.28, 0.28]], walls=walls)
    domain = ((0.0, 0.0, 0.0), (w, w, (layers + 2) * 2.3 * R))
    # thrown at the floor: the bed packs
    sim = engine.setup(x, params, np.zeros(len(x), int), [1] * 5, Model(dt=4e-6),
                       velocity=rng.normal(0, 0.05, x.shape) - [0, 0, 0.5], domain=domain,
                       skin=0.3 * R,
                       capacity_factor=1.0)
    sim = engine.split_ready(sim, 2)  # both runs start from the same (even) pair capacity
    # room for 20 touching pairs: the first chunk overflows it and is redone with more
    sim = replace(sim, spec=replace(sim.spec, lists=replace(sim.spec.lists, contact_capacity=20)))
    devices = jax.devices()
    out = {"devices": len(devices)}
    for name, devs in (("one", None), ("split", devices)):
        end, rec = engine.simulate(sim, params, 12, 100, chunk_records=4, devices=devs,
                                   particles=False, settling=12)
        out[name] = {"position": np.asarray(end.state.position).tolist(),
                     "floor": rec.wall_force_mean[:, 0, 2].tolist(),
                     "builds": int(end.nbrs.builds),
                     "pair_capacity": end.spec.lists.pair_capacity,
                     "contact_capacity": end.spec.lists.contact_capacity}
    # derivatives of the spheres' mean square speed after 40 more steps, by their friction
    start = engine.split_ready(end, len(devices))

    def floor(mu, split):
        p = replace(params, friction=params.friction.at[0, 0].set(mu))
        if split:
            r, rec = engine.rollout_split(start, p, 2, 20, True, False, devices=tuple(devices))
        else:
            r, rec = engine.rollout(start, p, 2, 20, True, False)
        return jnp.mean(jnp.sum(r.state.velocity**2, -1)), r.nbrs.overflow

    mu = jnp.asarray(0.34)
    for split in (False, True):
        fwd = jax.jit(lambda m, s=split: jax.jvp(lambda a: floor(a, s), (m,), (1.0,),
                                                 has_aux=True))
        rev = jax.jit(jax.grad(lambda m, s=split: floor(m, s), has_aux=True))
        value, jvp, over = fwd(mu)
        out["grad_" + ("split" if split else "one")] = {
            "value": float(value), "overflow": bool(over), "jvp": float(jvp),
            "grad": float(rev(mu)[0])}
    print(json.dumps(out))
""")


@pytest.fixture(scope="module")
def split_run():
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
           "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_split_run_follows_the_one_device_trajectory(split_run):
    r = split_run
    assert r["devices"] == 2
    one, split = r["one"], r["split"]
    # the bed rebuilt its lists, and both runs outgrew the 20 touching-pair slots: the split
    # one counts its largest share twice, so it may grow them more
    assert one["builds"] >= 3 and split["builds"] == one["builds"]
    assert split["pair_capacity"] % 2 == 0
    assert abs(split["pair_capacity"] - one["pair_capacity"]) <= 1
    assert split["contact_capacity"] >= one["contact_capacity"] > 100 or (
        split["contact_capacity"] == one["contact_capacity"] == 0)  # 0: the law on every pair
    x1, x2 = np.array(one["position"]), np.array(split["position"])
    assert x1.shape == (324, 3)
    # the forces are summed in another order: rounding (1e-16 relative) after 1200 steps; a
    # share lost or counted twice moves spheres by a good part of a radius
    np.testing.assert_allclose(x2, x1, rtol=0, atol=1e-12)
    np.testing.assert_allclose(split["floor"], one["floor"], rtol=1e-9)
    weight = 324 * 4 / 3 * np.pi * 3e-3**3 * 2656.0 * 9.81  # N
    assert -min(one["floor"]) > 0.5 * weight  # the bed pressed on the floor (force on it < 0)


def test_split_run_has_the_derivatives_of_one_device(split_run):
    one, split = split_run["grad_one"], split_run["grad_split"]
    assert not one["overflow"] and not split["overflow"]
    assert split["value"] == pytest.approx(one["value"], rel=1e-12)
    assert one["jvp"] != 0.0 and one["jvp"] == pytest.approx(one["grad"], rel=1e-9)
    # forward and reverse mode through the devices' sum (its transpose included)
    assert split["jvp"] == pytest.approx(one["jvp"], rel=1e-9)
    assert split["grad"] == pytest.approx(one["grad"], rel=1e-9)
