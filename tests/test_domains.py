"""One run partitioned by space over (forced) CPU devices: the trajectory, the springs, the
walls' forces and the derivatives of one device, the halo check's redo; the pieces it adds to
the engine."""

import json
import os
import subprocess
import sys
import textwrap
from dataclasses import replace

import jax.numpy as jnp
import numpy as np
import pytest

from diffdem import domains, engine
from diffdem import neighbors as nb
from diffdem.errors import InputError
from diffdem.integrate import Model, Params, compute_forces, initial_state, make_layout
from diffdem.materials import Material
from diffdem.walls import Plane

SCENES = textwrap.dedent("""
    import numpy as np
    from diffdem import engine
    from diffdem.integrate import Model, Params
    from diffdem.materials import Material
    from diffdem.walls import Moving, Plane, Rotation, SolidCylinder

    R = 3e-3
    MATS = (Material(7.7e8, 0.19, 2656.0), Material(2.1e9, 0.3, 7610.0))

    def box(lx, ly, lz):
        return tuple(Plane.make(o, n) for o, n in (
            ((0, 0, 0), (0, 0, 1)), ((0, 0, lz), (0, 0, -1)), ((0, 0, 0), (1, 0, 0)),
            ((lx, 0, 0), (-1, 0, 0)), ((0, 0, 0), (0, 1, 0)), ((0, ly, 0), (0, -1, 0))))

    def bed():
        # a bed thrown at the floor of a long box, a rod stirring it about the box's middle
        rng = np.random.default_rng(1)
        nx, ny, layers = 14, 5, 4
        g = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(layers),
                                 indexing="ij"), -1).reshape(-1, 3)
        x = (g + 0.5) * 2.3 * R + rng.uniform(-0.05, 0.05, g.shape) * R
        x[:, 2] = 1.06 * R + g[:, 2] * 2.16 * R
        lx, ly, lz = nx * 2.3 * R, ny * 2.3 * R, (layers + 2) * 2.3 * R
        rod_at = (0.5 * lx + 2.5 * R, 0.5 * ly, 0.0)
        x = x[np.hypot(x[:, 0] - rod_at[0], x[:, 1] - rod_at[1]) > 1.8 * R]
        rod = SolidCylinder.make(0.6 * R, 0.0, 0.1, center=rod_at)
        walls = box(lx, ly, lz)[:1] + box(lx, ly, lz)[2:] + (
            Moving(rod, Rotation.make(omega=300.0, center=(0.5 * lx, 0.5 * ly, 0.0))),)
        params = Params.of(rng.uniform(0.95, 1.05, len(x)) * R, MATS,
                           [[0.86, 0.68], [0.68, 0.68]], [[0.34, 0.28], [0.28, 0.28]],
                           walls=walls)
        run = engine.setup(x, params, np.zeros(len(x), int), [1] * len(walls), Model(dt=4e-6),
                           velocity=rng.normal(0, 0.05, x.shape) - [0, 0, 0.5],
                           domain=((0, 0, 0), (lx, ly, lz)), skin=0.3 * R)
        bed.domain = ((0, 0, 0), (lx, ly, lz))
        return run, params

    def gas():
        # spheres flying through a closed box without gravity: they cross the cuts deeply
        rng = np.random.default_rng(3)
        size = np.array([60, 12, 12]) * R
        x = []
        while len(x) < 150:
            p = rng.uniform(1.1 * R, size - 1.1 * R)
            if all(np.linalg.norm(p - q) > 2.3 * R for q in x):
                x.append(p)
        x = np.array(x)
        walls = box(*size)
        params = Params.of(rng.uniform(0.95, 1.05, len(x)) * R, MATS,
                           [[0.9, 0.8], [0.8, 0.8]], [[0.3, 0.3], [0.3, 0.3]],
                           gravity=(0, 0, 0), walls=walls)
        run = engine.setup(x, params, np.zeros(len(x), int), [1] * 6, Model(dt=4e-6),
                           velocity=rng.normal(0, 2.0, x.shape),
                           domain=((0, 0, 0), tuple(size)), skin=0.3 * R)
        return run, params
""")

SCRIPT = textwrap.dedent("""
    import json
    from dataclasses import replace
    import jax
    import jax.numpy as jnp
    import numpy as np
    import diffdem  # noqa: F401  (float64)
    from diffdem import domains, engine
    import scenes

    def springs(whole):
        a, b, s = whole.pairs
        return {f"{i} {j}": v.tolist() for i, j, v in zip(a, b, s)}

    def compare(run, params, devices, records, chunk, **kw):
        end, rec = engine.simulate(run, params, records, 100, chunk_records=chunk)
        whole, drec, redone = domains.simulate(run, params, records, 100, chunk_records=chunk,
                                               devices=devices, **kw)
        one = domains.whole_of(end)
        def listed(w):
            return {} if w is None else {f"{p} {t}": v.tolist() for p, t, v in zip(*w)}
        return end, {"devices": len(devices), "redone": redone, "builds": int(end.nbrs.builds),
                "dx": float(np.max(np.abs(drec.position - rec.position))),
                "dv": float(np.max(np.abs(whole.velocity - one.velocity))),
                "dx_end": float(np.max(np.abs(whole.position - one.position))),
                "force": rec.wall_force_mean.tolist(), "force_split": drec.wall_force_mean.tolist(),
                "torque": rec.wall_torque_mean.tolist(),
                "torque_split": drec.wall_torque_mean.tolist(),
                "springs": springs(one), "springs_split": springs(whole),
                "listed": [listed(w) for w in one.listed],
                "listed_split": [listed(w) for w in whole.listed], "radius": 3e-3}

    def derivatives(end, params, devices):
        # d(mean square speed after 40 more steps)/d(friction), one device and split
        dom = domains.split(domains.whole_of(end), end, params, devices)
        active = domains.on_every(jnp.int32(2), devices)
        n = end.state.position.shape[0]

        def one(mu):
            p = replace(params, friction=params.friction.at[0, 0].set(mu))
            r, _ = engine.rollout(end, p, 2, 20, True, False)
            return jnp.mean(jnp.sum(r.state.velocity**2, -1)), r.nbrs.overflow

        def split(mu):
            table = params.friction.at[0, 0].set(mu)
            p = replace(dom.params, friction=jnp.broadcast_to(table, dom.params.friction.shape))
            r, _ = domains.rollout(dom.run, p, dom.tables, active, 2, 20, False, devices,
                                   dom.axis, checkpoint=True)
            v2 = jnp.where(dom.tables.own[..., None], r.state.velocity**2, 0.0)
            return jnp.sum(v2) / n, jnp.any(r.nbrs.overflow)

        mu, out = jnp.asarray(0.34), {}
        for name, f in (("one", one), ("split", split)):
            value, jvp, over = jax.jit(lambda m, f=f: jax.jvp(f, (m,), (1.0,), has_aux=True))(mu)
            out[name] = {"value": float(value), "jvp": float(jvp), "overflow": bool(over)}
        grad, over = jax.jit(jax.grad(split, has_aux=True))(mu)
        out["split"].update(grad=float(grad), grad_overflow=bool(over))
        return out

    def driven(run, params, devices, tmp):
        # the same bed as a Scene run by the driver over slabs: the records domains.simulate
        # gives, its health checked after every chunk, and a run killed after its first
        # chunk resumed from its file to the same records
        from diffdem import driver
        from diffdem.scene import Scene, Schedule

        dt, every, records = 4e-6, 100, 8
        scene = Scene(name="bed", source="bed", position=np.asarray(run.state.position),
                      radius=np.asarray(params.radius), params=params,
                      wall_material=(1,) * len(params.walls), model=run.spec.model,
                      domain=scenes.bed.domain,
                      schedule=Schedule(dt=dt, t_end=records * every * dt, record_every=every,
                                        chunk_records=4, settle_time=0.0,
                                        window=(0.0, records * every * dt)),
                      steps_per_contact=30.0, wall_speed=3.0, identity="bed", parameters={},
                      series=lambda scene, rec: {"time_s": rec.time})
        part = driver.Partition(devices)
        res = driver.run(scene, particles=True, partition=part)
        start = driver.start(scene)[0]
        _, want, _ = domains.simulate(start, params, records, every, chunk_records=4,
                                      devices=devices)
        resume = tmp + "/bed.resume"
        try:
            driver.run(scene, particles=True, partition=part, resume_file=resume,
                       stop_after=1)
        except KeyboardInterrupt:
            pass
        again = driver.run(scene, particles=True, partition=part, resume_file=resume)
        return {"dx": float(np.max(np.abs(res["records"].position - want.position))),
                "resumed_dx": float(np.max(np.abs(again["records"].position
                                                  - res["records"].position))),
                "invocations": again["invocations"], "records": len(res["records"].time),
                "moved": float(np.max(np.abs(res["records"].position[-1]
                                             - scene.position))),
                "max_overlap": res["max_overlap"]}

    import sys
    run, params = scenes.bed()
    end, out = compare(run, params, tuple(jax.devices()), 8, 4)
    out = {"bed": out, "derivatives": derivatives(end, params, tuple(jax.devices())),
           "driver": driven(run, params, tuple(jax.devices()), sys.argv[1])}
    domains.GROW = 1.0  # halos exactly as wide as the cut needs: the flying spheres outrun them
    out["gas"] = compare(*scenes.gas(), tuple(jax.devices())[:2], 10, 5, margin=0.0)[1]
    print(json.dumps(out))
""")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("domains")
    (tmp / "scenes.py").write_text(SCENES)
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=3",
           "JAX_PLATFORMS": "cpu", "PYTHONPATH": os.pathsep.join(
               [str(tmp), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp)], env=env,
                         capture_output=True, text=True, timeout=900, cwd=tmp)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def _same_springs(one: dict, split: dict):
    assert set(one) == set(split)  # every pair holding a spring, on one device and split
    a = np.array([one[k] for k in sorted(one)])
    b = np.array([split[k] for k in sorted(one)])
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-9 * np.max(np.abs(a)))


def test_domains_follow_the_one_device_trajectory(runs):
    r = runs["bed"]
    assert r["devices"] == 3 and r["builds"] >= 3
    # the forces are summed in another order: rounding after 800 steps; a halo row missing
    # or a contact counted twice moves spheres by a good part of a radius (the gas below
    # ended 1.7 cm off with the halo check turned off)
    assert r["dx"] < 1e-9 * r["radius"] and r["dx_end"] < 1e-9 * r["radius"]
    assert r["dv"] < 1e-9
    f, fs = np.array(r["force"]), np.array(r["force_split"])
    np.testing.assert_allclose(fs, f, rtol=0, atol=1e-9 * np.max(np.abs(f)))
    t, ts = np.array(r["torque"]), np.array(r["torque_split"])
    np.testing.assert_allclose(ts, t, rtol=0, atol=1e-9 * np.max(np.abs(t)))
    assert np.max(np.abs(f[:, -1])) > 1.0  # the rod stirred the bed (N)
    _same_springs(r["springs"], r["springs_split"])
    assert len(r["springs"]) >= 10
    for one, split in zip(r["listed"], r["listed_split"], strict=True):  # the listed walls'
        if one or split:
            _same_springs(one, split)
    assert sum(map(len, r["listed"])) >= 10


def test_a_halo_outrun_within_a_chunk_is_redone_wider(runs):
    r = runs["gas"]
    assert r["redone"] >= 1
    assert r["dx"] < 1e-9 * r["radius"] and r["dx_end"] < 1e-9 * r["radius"]
    _same_springs(r["springs"], r["springs_split"])


def test_domains_have_the_derivatives_of_one_device(runs):
    one, split = runs["derivatives"]["one"], runs["derivatives"]["split"]
    assert not (one["overflow"] or split["overflow"] or split["grad_overflow"])
    assert split["value"] == pytest.approx(one["value"], rel=1e-12)
    # forward and reverse mode through the halo exchange and the walls' sum (transposed)
    assert one["jvp"] != 0.0
    assert split["jvp"] == pytest.approx(one["jvp"], rel=1e-9)
    assert split["grad"] == pytest.approx(one["jvp"], rel=1e-9)


def test_the_driver_runs_a_scene_over_slabs_and_resumes_it(runs):
    """driver.run(scene, partition=...) is the slabs' run (the same chunk loop, the same
    records as domains.simulate), with its health checked after every chunk; killed after its
    first chunk and run again, it resumes from its file to the same records."""
    r = runs["driver"]
    assert r["records"] == 8 and r["dx"] == 0.0
    assert r["resumed_dx"] == 0.0 and r["invocations"] == 2
    assert r["moved"] > 1e-4 and 0.0 < r["max_overlap"] < 0.05  # the bed fell and touched


def _two_spheres_on_a_floor(pressed=True):
    """Two spheres side by side and one apart, on a floor (``pressed``: overlapping it and
    each other, else just clear of both)."""
    mats = (Material(7.7e8, 0.19, 2656.0), Material(2.1e9, 0.3, 7610.0))
    walls = (Plane.make(),)
    x = np.array([[0.0, 0.0, 0.99e-3], [0.0, 1.98e-3, 0.99e-3], [0.01, 0.0, 0.995e-3]])
    if not pressed:
        x[:, 2], x[1, 1] = 1.001e-3, 2.01e-3
    params = Params.of(np.full(3, 1e-3), mats, [[0.8, 0.7], [0.7, 0.7]],
                       [[0.3, 0.3], [0.3, 0.3]], walls=walls)
    return x, params


def test_wall_weights_split_the_walls_force_between_their_rows():
    x, params = _two_spheres_on_a_floor()
    state = initial_state(x, n_pairs=3, n_walls=1)
    layout = make_layout(np.zeros(3, int), [1])
    model = Model(dt=1e-7)
    whole = compute_forces(state, params, layout, model)
    mask = jnp.asarray([1.0, 0.0, 1.0])
    part = [compute_forces(state, params, replace(layout, wall_weight=w), model)
            for w in (mask, 1.0 - mask)]
    np.testing.assert_allclose(np.asarray(part[0].wall_force + part[1].wall_force),
                               np.asarray(whole.wall_force), rtol=1e-14)
    assert float(part[1].wall_force[0, 2]) < 0.0 < -float(part[0].wall_force[0, 2])
    # the spheres feel the same forces
    np.testing.assert_array_equal(np.asarray(part[0].force), np.asarray(whole.force))


def test_rows_not_live_are_in_no_pair():
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 0.01, (200, 3))
    r = np.full(200, 6e-4)
    live = rng.uniform(size=200) < 0.7
    spec, _ = nb.allocate(x, r, skin=2e-4, domain=((0, 0, 0), (0.01, 0.01, 0.01)))
    spec = replace(spec, pair_capacity=4000)
    got = nb.pair_set(nb.build(spec, jnp.asarray(x), jnp.asarray(r), live=jnp.asarray(live)))
    want = {(i, j) for i, j in nb.brute_force_pairs(x, r, 2e-4) if live[i] and live[j]}
    assert got == want and len(want) > 50


def test_bad_cuts_are_refused():
    x, params = _two_spheres_on_a_floor(pressed=False)
    run = engine.setup(x, params, np.zeros(3, int), [1], Model(dt=1e-7),
                       domain=((-0.01, -0.01, -0.01), (0.02, 0.01, 0.01)))
    whole = domains.whole_of(run)
    with pytest.raises(InputError, match="two or more devices"):
        domains.split(whole, run, params, ["only one"])
    with pytest.raises(InputError, match="margin must be a length of at least 0 m, got -1"):
        domains.split(whole, run, params, [0, 1], margin=-1.0)
    with pytest.raises(InputError, match="3 particles cannot be cut into 4 slabs"):
        domains.split(whole, run, params, [0, 1, 2, 3])
    with pytest.raises(InputError, match="thinner than the contact reach"):
        domains.split(whole, run, params, [0, 1, 2])  # the two touching spheres apart
