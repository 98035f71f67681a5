"""What the Verlet skin costs: the bowl's step against the skin of its lists.

A larger skin lists more pairs (the force law runs on every listed pair, touching or not) and
rebuilds less often; a smaller one lists fewer and rebuilds more. The engine's default is
0.3 r_max (``neighbors.allocate``). This times the dragged bed of the paper's bowl (the same
state as benchmarks/capacity.py: calibration/bowl_sensitivity/runs/mu_cs_0.18.h5, rod turning)
over ``--steps`` steps, long enough to hold several rebuilds at the smallest skin, with the lists
sized at 1.15x their pairs (what ``diffdem bowl`` runs after its refit), each skin timed in turn
in one process (the machine is shared: the ratios, not the absolute times). The physics does not
change with the skin (a list holds every pair within it and an early rebuild changes no contact):
the end states are compared. Writes benchmarks/results/skin_<platform>.{json,md}.

    python benchmarks/skin.py [--skins 0.3 0.2 0.1 0.05] [--steps 3000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace
from pathlib import Path

from harness import heading, in_turn, saved

HERE = Path(__file__).resolve().parent


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skins", type=float, nargs="+", default=[0.3, 0.2, 0.1, 0.05],
                    help="skins as fractions of the largest radius")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)

    import jax
    import numpy as np
    from capacity import STATE, dragged_bed

    from diffdem import compilation, engine
    from diffdem.integrate import Model
    from diffdem.scenes import bowl

    start = os.getloadavg()

    x, v, r, cfg, params, wall_material, dt, t = dragged_bed()
    records = max(1, args.steps // 100)
    steps = args.steps // records * records
    r_max = float(np.max(r))
    variants = {}
    for s in args.skins:
        sim = engine.setup(x, params, np.zeros(len(r), int), list(wall_material), Model(dt=dt),
                           velocity=v, domain=bowl.domain(cfg, r), time=t, skin=s * r_max,
                           capacity_factor=1.15)
        run = jax.jit(lambda st, n, sim=sim: engine.rollout(
            replace(sim, state=st, nbrs=n), params, records, steps // records, False,
            False)[0], compiler_options=compilation.xla_options() or None)
        end = jax.block_until_ready(run(sim.state, sim.nbrs))
        if engine.overflowed(end):
            sys.exit(f"skin {s:g} r_max: the lists overflowed within {steps} steps")
        variants[s] = (run, sim, end)
    times = in_turn({s: (lambda run=run, sim=sim: jax.block_until_ready(
        run(sim.state, sim.nbrs).state.position)) for s, (run, sim, _) in variants.items()},
        args.repeats)
    base_skin = args.skins[0]
    base = float(np.median(times[base_skin]))
    x_ref = np.asarray(variants[base_skin][2].state.position)
    rows = []
    for s, (_, sim, end) in variants.items():
        med = float(np.median(times[s]))
        rows.append({"skin_fraction_of_r_max": s, "skin_m": s * r_max,
                     "pair_capacity": sim.spec.lists.pair_capacity,
                     "pairs": int(sim.nbrs.max_pairs),
                     "wall_capacity": list(sim.spec.lists.facet_capacity),
                     "builds": int(end.nbrs.builds) - 1,
                     "us_per_step": 1e6 * med / steps,
                     "particle_steps_per_s": len(r) * steps / med,
                     "speed_vs_first": base / med,
                     "end_position_difference_m": float(np.max(np.abs(
                         np.asarray(end.state.position) - x_ref))),
                     "all_us_per_step": [1e6 * q / steps for q in times[s]]})
    doc = {"state": str(STATE.relative_to(HERE.parent)), "particles": len(r), "dt_s": dt,
           "steps": steps, "repeats": args.repeats, "capacity_factor": 1.15, "rows": rows}
    saved(doc, f"skin_{jax.default_backend()}", write, start)


def write(doc: dict) -> str:
    steps = doc["steps"]
    lines = heading("Step cost against the Verlet skin", "skin.py", doc) + [
             f"The paper's bowl ({doc['particles']} spheres, dragged bed, {doc['state']}), "
             f"lists at 1.15x their pairs, {steps} steps per timing, median of "
             f"{doc['repeats']}:", "",
             "| skin / r_max | pair slots | pairs | wall-list slots | list builds | us/step | "
             "particle-steps/s | speed vs first | end state vs first [m] |",
             "|---|---|---|---|---|---|---|---|---|"]
    for row in doc["rows"]:
        lines.append(f"| {row['skin_fraction_of_r_max']:g} | {row['pair_capacity']} | "
                     f"{row['pairs']} | {', '.join(map(str, row['wall_capacity']))} | "
                     f"{row['builds']} | {row['us_per_step']:.0f} | "
                     f"{row['particle_steps_per_s']:.3g} | {row['speed_vs_first']:.2f} | "
                     f"{row['end_position_difference_m']:.2g} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
