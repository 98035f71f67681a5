"""What facet walls cost on the dragged bowl, by tessellation, against the analytic walls.

    python benchmarks/facet_walls.py [--steps 1000] [--rounds 3]

A mesh wall's step costs about the same for every (sphere, triangle) entry of its contact list,
and a sphere lists every triangle within its radius plus the skin; so the same surface cut
into smaller triangles costs more for nothing. From one state of the paper's bowl (stiffness
x0.01, settled with analytic walls, 0.05 s into the drag; made once by ``diffdem bowl``'s own
library path and kept in benchmarks/results/facet_walls_state.npz, ignored by git), each
variant's lists are built and refit (1.3x their counts), its ``--steps`` steps compiled once
and then timed in ``--rounds`` interleaved rounds (best kept). Variants:

* ``analytic``: floor plane, concave cylinder, solid rod;
* ``facets``: the shipped facet model (``diffdem.scenes.bowl.facet_walls``: the floor one
  square of two triangles, bowl wall and rod side one ring of full-height flats, the rod with as
  many flats as make them as deep as the bowl's);
* ``facets_every_entry``: the shipped facets with the mesh's contact rules and the contact
  law run on every list entry, as before they ran only on the entries near their triangle
  (``neighbors.MESH_CONTACT_SHARE`` set to 1 while it compiles);
* ``facets_rod96``: the same with the rod cut into as many flats as the bowl (96);
* ``facets_fine``: the tessellation shipped before: the floor a grid of squares one smallest
  radius wide, bowl wall and rod in rings one smallest radius high, 96 flats on both.

``facets_fine`` and ``facets_rod96`` are the same surfaces, so their forces on the rod must agree
to round-off (the script checks it); ``facets`` differs from them only by its rod's flats.
Writes benchmarks/results/facet_walls_<platform>.{json,md} with the machine and the command.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

from harness import heading, saved

RESULTS = Path(__file__).resolve().parent / "results"
STATE = RESULTS / "facet_walls_state.npz"
#: simulated seconds of drag before the saved state
DRAG = 0.05
VARIANTS = ("analytic", "facets", "facets_every_entry", "facets_rod96", "facets_fine")


def scene_key(cfg) -> str:
    """What the saved state was made from: the scene's config and the drag before it (a state
    of another scene or version of the config is made again)."""

    return json.dumps({"config": cfg.values, "drag_s": DRAG}, sort_keys=True, default=str)


def make_state(cfg):
    """Settle the paper's bowl (analytic walls) and drag DRAG seconds; save the state."""
    import numpy as np

    from diffdem import driver
    from diffdem.scenes import bowl

    res = driver.run(bowl.scene(cfg), until=cfg["run"]["settle_time"] + DRAG)
    s = res["state"]
    RESULTS.mkdir(exist_ok=True)
    np.savez(STATE, position=np.asarray(s.position), velocity=np.asarray(s.velocity),
             spin=np.asarray(s.spin), time=float(s.time), dt=res["dt"], scene=scene_key(cfg))


def walls(cfg, variant: str, r_min: float):
    from diffdem.mesh import cylinder_mesh, rectangle
    from diffdem.scenes import bowl
    from diffdem.walls import Moving

    model = "analytic" if variant == "analytic" else "facets"
    variant = "facets" if variant == "facets_every_entry" else variant
    v = {**cfg.values, "walls": {**cfg["walls"], "model": model}}
    if variant == "facets_rod96":
        v["walls"]["rod_segments"] = cfg["walls"]["segments"]
    shipped, rod = bowl.walls_of(replace(cfg, values=v))
    if variant != "facets_fine":
        return shipped, rod
    b, r, n = cfg["bowl"], cfg["rod"], cfg["walls"]["segments"]
    R = b["radius"]
    cells = max(1, round(2 * R / r_min))
    return (rectangle((-R, -R), (R, R), cells, cells),
            cylinder_mesh(R, 0.0, b["height"], n, max(1, round(b["height"] / r_min)),
                          inside=True),
            Moving(cylinder_mesh(r["radius"], r["bottom"], r["top"], n,
                                 max(1, round((r["top"] - r["bottom"]) / r_min)), inside=False,
                                 cap_lower=True, center=(r["axis_distance"], 0.0, 0.0)),
                   shipped[rod].motion)), rod


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)

    import jax
    import numpy as np

    from diffdem import compilation, engine
    from diffdem import neighbors as nb
    from diffdem.config import load_bowl_config
    from diffdem.integrate import Model
    from diffdem.scenes import bowl

    start = os.getloadavg()
    cfg = load_bowl_config(None)
    if not STATE.is_file() or str(np.load(STATE).get("scene", "")) != scene_key(cfg):
        print(f"making {STATE} (the paper's bowl settled and dragged {DRAG} s)", flush=True)
        make_state(cfg)
    d = np.load(STATE)
    _, r = bowl.read_packing(bowl.packaged_packing())
    x = d["position"]
    records = 10
    per = args.steps // records
    steps = records * per
    runs = {}
    for name in VARIANTS:
        params = bowl.build(cfg, x, r)[0]
        w, rod = walls(cfg, name, float(np.min(r)))
        params = replace(params, walls=w)
        sim = engine.setup(x, params, np.zeros(len(r), int), [1] * len(w),
                           Model(dt=float(d["dt"])), velocity=d["velocity"], spin=d["spin"],
                           domain=bowl.domain(cfg, r), time=float(d["time"]),
                           overlap_tolerance=0.5)
        sim = engine.refit(sim, params, 1.3)
        fn = compilation.jit(lambda s, n, sim=sim, params=params: engine.rollout(
            replace(sim, state=s, nbrs=n), params, records, per, False, False))
        share = nb.MESH_CONTACT_SHARE
        nb.MESH_CONTACT_SHARE = 1.0 if name == "facets_every_entry" else share
        t0 = time.perf_counter()
        end, rec = fn(sim.state, sim.nbrs)  # compiles, with the share as set now
        jax.block_until_ready(end.state.position)
        first = time.perf_counter() - t0
        nb.MESH_CONTACT_SHARE = share
        if engine.overflowed(end):
            sys.exit(f"{name}: the lists overflowed in {steps} steps; raise the refit factor")
        runs[name] = {"fn": fn, "sim": sim, "rod": rod, "first_s": first, "best_s": np.inf,
                      "entries": [int(np.asarray(m)) for m in end.nbrs.max_facets],
                      "triangles": [0 if g.mesh is None else g.mesh.topology.n_triangles
                                    for g in w],
                      "rod_force": np.asarray(rec.wall_force_mean)[:, rod]}
        print(f"{name}: compiled and ran in {first:.1f} s", flush=True)
    for _ in range(args.rounds):
        for v in runs.values():
            t0 = time.perf_counter()
            end, _ = v["fn"](v["sim"].state, v["sim"].nbrs)
            jax.block_until_ready(end.state.position)
            v["best_s"] = min(v["best_s"], time.perf_counter() - t0)
    n = len(r)
    ref = runs["analytic"]["best_s"]
    rows = []
    for name, v in runs.items():
        rows.append({"variant": name, "triangles": v["triangles"], "list_entries": v["entries"],
                     "us_per_step": v["best_s"] / steps * 1e6,
                     "particle_steps_per_s": n * steps / v["best_s"],
                     "relative_to_analytic": v["best_s"] / ref,
                     "rod_force_mean_N": v["rod_force"].mean(0).tolist(),
                     "first_call_s": v["first_s"]})
    same = float(np.max(np.abs(runs["facets_fine"]["rod_force"]
                               - runs["facets_rod96"]["rod_force"])))
    scale = float(np.max(np.abs(runs["facets_fine"]["rod_force"])))
    every = float(np.max(np.abs(runs["facets"]["rod_force"]
                                - runs["facets_every_entry"]["rod_force"])))
    doc = {"particles": n, "steps": steps, "state_time_s": float(d["time"]),
           "rounds": args.rounds, "variants": rows,
           "fine_vs_rod96_max_abs_diff_N": same, "rod_force_scale_N": scale,
           "near_vs_every_entry_max_abs_diff_N": every}
    saved(doc, f"facet_walls_{jax.default_backend()}", write, start)
    if not same <= 1e-6 * max(scale, 1e-12):
        sys.exit("the same surfaces cut differently gave different forces")
    if not every <= 1e-6 * max(scale, 1e-12):
        sys.exit("the contact rules on the near entries gave other forces than on all")


def write(doc: dict) -> str:
    n, steps = doc["particles"], doc["steps"]
    same, scale = doc["fine_vs_rod96_max_abs_diff_N"], doc["rod_force_scale_N"]
    every = doc["near_vs_every_entry_max_abs_diff_N"]
    lines = heading("Facet walls on the dragged bowl", "facet_walls.py", doc) + [
             f"{n} spheres, stiffness x0.01, from t = {doc['state_time_s']:.4f} s ({DRAG} s into "
             f"the drag), {steps} steps per run, best of {doc['rounds']} interleaved rounds.", "",
             "| variant | triangles (floor, wall, rod) | list entries | us/step | "
             "particle-steps/s | time / analytic | mean rod force [N] |",
             "|---|---|---|---|---|---|---|"]
    for row in doc["variants"]:
        f = ", ".join(f"{c:.4f}" for c in row["rod_force_mean_N"])
        lines.append(f"| {row['variant']} | {row['triangles']} | {row['list_entries']} | "
                     f"{row['us_per_step']:.0f} | {row['particle_steps_per_s']:.3g} | "
                     f"{row['relative_to_analytic']:.2f} | ({f}) |")
    lines += ["", f"facets_fine and facets_rod96 (the same surfaces, cut differently): largest "
              f"difference of the rod force records {same:.3g} N (of {scale:.3g} N); "
              f"facets and facets_every_entry (the same walls, the contact rules run on the "
              f"near entries or on all): {every:.3g} N."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
