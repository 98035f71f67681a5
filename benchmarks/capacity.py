"""What padding in the neighbour lists costs: the bowl's step against the lists' capacity.

The step evaluates the force law on every slot of the pair and wall lists, padding included, so
a list with room for 1.5x its pairs costs about as much as 1.5x the pairs. A bowl run's lists
grow while the bed settles (each overflow redoes a chunk with capacities ``grow_factor`` = 1.5
times the counts); ``engine.refit`` cuts them back to 1.15x (``diffdem bowl`` does so at the
end of ``run.settle_time`` and where the averaging window starts). This measures the step on a
dragged bed (the final state of a paper's-scene run,
calibration/bowl_sensitivity/runs/mu_cs_0.18.h5, spins zero) with lists sized at several
factors of the pairs they hold, the variants timed in turn in one process (the machine is
shared: ratios, not absolute times), and beside them other ways of evaluating the pair forces
that were tried (:func:`pair_variants`), and the room a settle runs on (:func:`room_variants`:
wall lists with a layer's room, more touching-pair slots, the law on every listed pair) at the
refit lists' counts. Writes benchmarks/results/capacity_<platform>.{json,md}.

    python benchmarks/capacity.py [--steps 400] [--factors 1.5 1.15 1.05] [--repeats 5]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from harness import heading, in_turn, saved

HERE = Path(__file__).resolve().parent
STATE = HERE.parent / "calibration" / "bowl_sensitivity" / "runs" / "mu_cs_0.18.h5"


def pair_variants():
    """Other ways to evaluate the pair forces, tried against the shipped one (same physics,
    except "none", which drops the pair law to show what the rest of the step costs)."""
    import jax
    import jax.numpy as jnp

    from diffdem import forces
    from diffdem.contact import PairProps, contact_force, positive_pow, safe_norm
    from diffdem.materials import harmonic

    barrier = jax.lax.optimization_barrier

    def geometry(b, tab, i, j, g):
        (xi, vi, wi, vdi, wdi, ri, mi), (xj, vj, wj, vdj, wdj, rj, mj) = g
        d = xi - xj
        dist = safe_norm(d)
        n = d / jnp.where(dist > 0, dist, 1.0)[:, None]
        delta = jnp.where(i != j, ri + rj - dist, -1.0)
        li, lj = (ri - 0.5 * delta)[:, None], (rj - 0.5 * delta)[:, None]
        v_rel = (vi - vj) + jnp.cross(n, li * wi + lj * wj)
        v_damp = (vdi - vdj) + jnp.cross(n, li * wdi + lj * wdj)
        twist = 0.5 * jnp.sum((wi + wj) * n, axis=-1)
        a, c = b.material[i], b.material[j]
        props = PairProps(tab.modulus[a, c], harmonic(ri, rj), harmonic(mi, mj),
                          tab.tangential[a, c], tab.alpha[a, c], tab.friction[a, c])
        return delta, n, v_rel, v_damp, twist, props, li, lj

    def finish(i, j, spring, model, geo, cut):
        delta, n, v_rel, v_damp, twist, props, li, lj = cut(geo)
        res = cut(contact_force(delta, n, v_rel, twist, spring, props, model.dt, model.tension,
                                v_damp))
        arm = jnp.cross(res.tangential, n)
        rows = [(i, jnp.concatenate([res.force, li * arm], 1)),
                (j, jnp.concatenate([-res.force, lj * arm], 1))]
        return forces.PairForces(rows, res.spring, res.normal)

    def ends(b, k):
        return (b.position[k], b.velocity[k], b.spin[k], b.damp_velocity[k], b.damp_spin[k],
                b.radius[k], b.mass[k])

    def with_barriers(b, tab, i, j, spring, model, capacity=0):  # every listed pair
        geo = geometry(b, tab, i, j, (ends(b, i), ends(b, j)))
        return finish(i, j, spring, model, geo, barrier)

    def packed(b, tab, i, j, spring, model, capacity=0):  # every listed pair
        table = jnp.concatenate([b.position, b.velocity, b.spin, b.damp_velocity, b.damp_spin,
                                 b.radius[:, None], b.mass[:, None]], 1)

        def split(g):
            return (*(g[:, 3 * k:3 * k + 3] for k in range(5)), g[:, 15], g[:, 16])

        geo = geometry(b, tab, i, j, (split(table[i]), split(table[j])))
        return finish(i, j, spring, model, geo, lambda t: t)

    def cross0(a, c):  # a x c of (3, P) component rows
        return jnp.stack([a[1] * c[2] - a[2] * c[1], a[2] * c[0] - a[0] * c[2],
                          a[0] * c[1] - a[1] * c[0]])

    def norm0(v):
        sq = jnp.sum(v * v, 0)
        return jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)

    def components_law(b, tab, i, j, spring, model, barriers=True, walls=()):
        """forces._listed_forces with every vector as (3, P) component rows (structure of
        arrays) instead of (P, 3): each operation a plain loop over the pairs (no walls:
        :func:`walls_apart` runs them)."""
        x, v, w, vd, wd = (a.T for a in (b.position, b.velocity, b.spin, b.damp_velocity,
                                         b.damp_spin))
        r = b.radius
        d = x[:, i] - x[:, j]
        dist = norm0(d)
        delta = jnp.where(i != j, r[i] + r[j] - dist, -1.0)
        n = d / jnp.where(dist > 0, dist, 1.0)
        li, lj = r[i] - 0.5 * delta, r[j] - 0.5 * delta
        v_rel = (v[:, i] - v[:, j]) + cross0(n, li * w[:, i] + lj * w[:, j])
        v_damp = (vd[:, i] - vd[:, j]) + cross0(n, li * wd[:, i] + lj * wd[:, j])
        twist = 0.5 * jnp.sum((w[:, i] + w[:, j]) * n, 0)
        a, c = b.material[i], b.material[j]
        contact = delta > 0
        vn = jnp.sum(v_damp * n, 0)
        v_t = v_rel - jnp.sum(v_rel * n, 0) * n
        v_t_damp = v_damp - vn * n
        kn = (4.0 / 3.0) * tab.modulus[a, c] * jnp.sqrt(harmonic(r[i], r[j]))
        cn = (tab.alpha[a, c] * jnp.sqrt(harmonic(b.mass[i], b.mass[j]) * kn)
              * positive_pow(delta, 0.25))
        fn = kn * positive_pow(delta, 1.5) - cn * vn
        if model.tension == "clamp":
            fn = jnp.maximum(fn, 0.0)
        fn = jnp.where(contact, fn, 0.0)
        kt = tab.tangential[a, c] * positive_pow(harmonic(r[i], r[j]) * delta, 0.5)
        ft = spring.T
        plane = ft - jnp.sum(ft * n, 0) * n
        mp = norm0(plane)
        plane = plane * jnp.where(mp > 0, norm0(ft) / jnp.where(mp > 0, mp, 1.0), 0.0)
        sp = plane + model.dt * twist * cross0(n, plane) - (kt * model.dt) * v_t
        total = sp - cn * v_t_damp
        cap = tab.friction[a, c] * jnp.maximum(fn, 0.0)

        def shrink(m):
            return jnp.where(m > cap, cap / jnp.where(m > cap, m, 1.0), 1.0)

        mt = norm0(total)
        total = jnp.where(contact, total * jnp.where(mt > cap, shrink(mt), 1.0), 0.0)
        sp = jnp.where(contact, sp * shrink(norm0(sp)), 0.0)
        force = fn * n + total
        arm = cross0(total, n)
        rows = [(i, jnp.concatenate([force, li * arm], 0).T),
                (j, jnp.concatenate([-force, lj * arm], 0).T)]
        return forces.PairForces(rows, sp.T, fn, jnp.sum(contact, dtype=jnp.int32))

    shipped_pairs, shipped_law = forces.pair_forces, forces._listed_forces

    def components(b, tab, i, j, spring, model, capacity=0):  # the touching pairs, as shipped
        forces._listed_forces = components_law  # the compaction calls it while tracing
        try:
            return shipped_pairs(b, tab, i, j, spring, model, capacity)
        finally:
            forces._listed_forces = shipped_law

    def none(b, tab, i, j, spring, model, capacity=0):  # every listed pair
        return forces.PairForces([], spring, jnp.zeros(i.shape))

    def walls_apart(fn):
        """``fn`` as ``integrate.compute_forces`` calls ``forces.pair_forces`` (its
        ``barriers`` and ``walls`` too): the walls it is handed run apart, each through its
        own law, as the engine ran them before they joined the pairs' arrays."""
        def pair_forces(b, tab, i, j, spring, model, capacity=0, barriers=True, walls=()):
            res = fn(b, tab, i, j, spring, model, capacity)
            return res._replace(walls=tuple(forces._all_wall_forces(b, tab, *w, model)
                                            for w in walls))
        return pair_forces

    return {name: walls_apart(fn) for name, fn in {
        "optimization barriers between the pair geometry, the law and the rows": with_barriers,
        "one gather of a packed (N, 17) table per pair end": packed,
        "vectors as (3, P) component rows, the touching pairs as shipped": components,
        "no pair forces (what the rest of the step costs)": none}.items()}


def room_variants(sim, params):
    """The refit lists of ``sim`` with the room a settle runs on: its wall lists at a layer's
    room (``engine.setup(settling=True)``, as `diffdem bowl` allocates), its touching-pair
    slots at 0.55 of the pair slots (what a settled bed's ~0.54 touching would need), and the
    law on every listed pair (contact capacity 0: what a settle runs once its pair list grew)."""
    from diffdem import neighbors as nb

    lists = sim.spec.lists
    rmin = float(np.min(np.asarray(params.radius)))
    layer = tuple(cap if cap == 0 or w.mesh is not None else
                  max(cap, min(len(params.radius),
                               nb.monolayer(w, lists.grid, rmin, lists.skin,
                                            float(sim.state.time)) + 8))
                  for w, cap in zip(params.walls, lists.facet_capacity, strict=True))
    specs = {"wall lists with a layer's room (a settle's)": replace(lists, facet_capacity=layer),
             "touching-pair slots 0.55x the pair slots":
                 replace(lists, contact_capacity=int(0.55 * lists.pair_capacity)),
             "the law on every listed pair (a settle's once its pair list grew)":
                 replace(lists, contact_capacity=0)}
    out = {}
    for name, spec in specs.items():
        nbrs, state = nb.resize(spec, sim.nbrs, sim.state)
        out[name] = replace(sim, spec=replace(sim.spec, lists=spec), nbrs=nbrs, state=state)
    return out


def dragged_bed():
    """The dragged bed of STATE and its scene: (x, v, r, cfg, params, wall_material, dt, t)."""
    import h5py
    import numpy as np

    from diffdem.config import load_bowl_config
    from diffdem.scenes import bowl

    with h5py.File(STATE) as fh:
        x = np.asarray(fh["final_state/position_m"])
        v = np.asarray(fh["final_state/velocity_m_s"])
        r = np.asarray(fh["final_state/radius_m"])
        stored = dict(fh["parameters"].attrs)
    cfg = load_bowl_config(None, {("contact", "friction_cs"): float(stored["contact.friction_cs"])})
    params, wall_material, omega, _ = bowl.build(cfg, x, r)
    dt, _ = bowl.time_step(cfg, r)
    t = cfg["run"]["settle_time"] + cfg["run"]["revolutions"] * 2 * math.pi / omega
    return x, v, r, cfg, params, wall_material, dt, t


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--factors", type=float, nargs="+", default=[1.5, 1.15, 1.05])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)

    import jax
    import numpy as np

    from diffdem import compilation, engine
    from diffdem.integrate import Model
    from diffdem.scenes import bowl

    start = os.getloadavg()
    x, v, r, cfg, params, wall_material, dt, t = dragged_bed()
    records = max(1, args.steps // 100)
    variants = {}
    for f in args.factors:
        sim = engine.setup(x, params, np.zeros(len(r), int), list(wall_material), Model(dt=dt),
                           velocity=v, domain=bowl.domain(cfg, r), time=t, capacity_factor=f)
        run = jax.jit(lambda s, n, sim=sim: engine.rollout(
            replace(sim, state=s, nbrs=n), params, records, args.steps // records, False,
            False)[0], compiler_options=compilation.xla_options() or None)
        end = jax.block_until_ready(run(sim.state, sim.nbrs))
        if engine.overflowed(end):
            sys.exit(f"capacity factor {f:g}: the lists overflowed within {args.steps} steps")
        variants[f] = (run, sim)
    from diffdem import integrate

    shipped = integrate.pair_forces
    refit = min(args.factors, key=lambda f: abs(f - 1.15))
    _, sim_refit = variants[refit]
    tried = {}
    for name, fn in pair_variants().items():
        integrate.pair_forces = fn
        try:
            run = jax.jit(lambda s, n, sim=sim_refit: engine.rollout(
                replace(sim, state=s, nbrs=n), params, records, args.steps // records, False,
                False)[0], compiler_options=compilation.xla_options() or None)
            jax.block_until_ready(run(sim_refit.state, sim_refit.nbrs))
        finally:
            integrate.pair_forces = shipped
        tried[name] = (run, sim_refit)
    rooms = {}
    for name, sim in room_variants(sim_refit, params).items():
        run = jax.jit(lambda s, n, sim=sim: engine.rollout(
            replace(sim, state=s, nbrs=n), params, records, args.steps // records, False,
            False)[0], compiler_options=compilation.xla_options() or None)
        if engine.overflowed(jax.block_until_ready(run(sim.state, sim.nbrs))):
            sys.exit(f"{name}: the lists overflowed within {args.steps} steps")
        rooms[name] = (run, sim)
    times = in_turn({f: (lambda run=run, sim=sim: jax.block_until_ready(
        run(sim.state, sim.nbrs).state.position))
        for f, (run, sim) in {**variants, **tried, **rooms}.items()}, args.repeats)
    base = float(np.median(times[args.factors[0]]))
    rows = []
    for f, (_, sim) in variants.items():
        med = float(np.median(times[f]))
        lists = sim.spec.lists
        rows.append({"capacity_factor": f, "pair_capacity": lists.pair_capacity,
                     "pairs": int(sim.nbrs.max_pairs), "wall_capacity": list(lists.facet_capacity),
                     "us_per_step": 1e6 * med / args.steps,
                     "particle_steps_per_s": len(r) * args.steps / med,
                     "speed_vs_first": base / med,
                     "all_us_per_step": [1e6 * s / args.steps for s in times[f]]})
    ref = float(np.median(times[refit]))
    others = [{"variant": name, "capacity_factor": refit,
               "us_per_step": 1e6 * float(np.median(times[name])) / args.steps,
               "speed_vs_shipped": ref / float(np.median(times[name]))} for name in tried]
    room = [{"variant": name, "capacity_factor": refit,
             "wall_capacity": list(sim.spec.lists.facet_capacity),
             "contact_capacity": sim.spec.lists.contact_capacity,
             "us_per_step": 1e6 * float(np.median(times[name])) / args.steps,
             "speed_vs_shipped": ref / float(np.median(times[name]))}
            for name, (_, sim) in rooms.items()]
    ref_lists = sim_refit.spec.lists
    doc = {"state": str(STATE.relative_to(HERE.parent)), "particles": len(r), "dt_s": dt,
           "steps": args.steps, "repeats": args.repeats, "rows": rows,
           "pair_force_variants": others, "room_variants": room, "refit_factor": refit,
           "refit_wall_capacity": list(ref_lists.facet_capacity),
           "refit_contact_capacity": ref_lists.contact_capacity}
    saved(doc, f"capacity_{jax.default_backend()}", write, start)


def write(doc: dict) -> str:
    refit = doc["refit_factor"]
    lines = heading("Step cost against list capacity", "capacity.py", doc) + [
             f"The paper's bowl ({doc['particles']} spheres, dragged bed, {doc['state']}), "
             f"{doc['steps']} steps per timing, median of {doc['repeats']}:", "",
             "| capacity / pairs held | pair slots | pairs | wall-list slots | us/step | "
             "particle-steps/s | speed vs first |", "|---|---|---|---|---|---|---|"]
    for row in doc["rows"]:
        lines.append(f"| {row['capacity_factor']:g} | {row['pair_capacity']} | {row['pairs']} | "
                     f"{', '.join(map(str, row['wall_capacity']))} | {row['us_per_step']:.0f} | "
                     f"{row['particle_steps_per_s']:.3g} | {row['speed_vs_first']:.2f} |")
    lines += ["", f"Other ways to evaluate the pair forces, at capacity {refit:g}x (the shipped "
              "one is the row above at that capacity; each variant runs the analytic walls apart, "
              "each through its own law, as the engine did before their contacts joined the "
              "pairs' arrays, so a variant's ratio holds the merge's gain too):", "",
              "| variant | us/step | speed vs shipped |", "|---|---|---|"]
    for o in doc["pair_force_variants"]:
        lines.append(f"| {o['variant']} | {o['us_per_step']:.0f} | "
                     f"{o['speed_vs_shipped']:.2f} |")
    lines += ["", f"The room a settle runs on, from the lists at {refit:g}x (wall-list slots "
              f"{', '.join(map(str, doc['refit_wall_capacity']))}, "
              f"{doc['refit_contact_capacity']} touching-pair slots; 0: the law on every listed "
              "pair):", "",
              "| lists | wall-list slots | touching-pair slots | us/step | speed vs shipped |",
              "|---|---|---|---|---|"]
    for o in doc["room_variants"]:
        lines.append(f"| {o['variant']} | {', '.join(map(str, o['wall_capacity']))} | "
                     f"{o['contact_capacity']} | {o['us_per_step']:.0f} | "
                     f"{o['speed_vs_shipped']:.2f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
