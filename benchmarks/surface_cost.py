"""What the rod's surface map costs: the bowl's step with the contact tally off and on.

The tally (``surface.map = "on"``, diffdem.surface) adds every step's rod contacts to the
patches: a few scatters over the rod's contact list and a per-sphere contact state. This times
the dragged bed of the paper's bowl (the state of benchmarks/capacity.py, rod turning) over
``--steps`` steps with the lists at 1.15x their pairs (what ``diffdem bowl`` runs after its
refit): no tally, the default patches with nearest assignment, and with smooth assignment, in
turn in one process (the machine is shared: the ratios, not the absolute times), median of
``--repeats``. The end states must be identical (the tally only reads). Writes
benchmarks/results/surface_cost_<platform>.{json,md}.

    python benchmarks/surface_cost.py [--steps 2000] [--repeats 15]
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace
from pathlib import Path

from harness import heading, in_turn, saved

HERE = Path(__file__).resolve().parent
#: the issue's bound: the tally costs at most this share of the step
BOUND = 0.10


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args(argv)

    import jax
    import numpy as np
    from capacity import STATE, dragged_bed

    from diffdem import compilation, engine
    from diffdem.config import load_bowl_config
    from diffdem.integrate import Model
    from diffdem.scenes import bowl

    start = os.getloadavg()
    x, v, r, cfg, params, wall_material, dt, t = dragged_bed()
    records = max(1, args.steps // 100)
    steps = args.steps // records * records
    record_every = max(1, round(cfg["run"]["record_interval"] / dt))
    variants = {}
    for name, assignment in (("off", None), ("nearest", "nearest"), ("smooth", "smooth")):
        sim = engine.setup(x, params, np.zeros(len(r), int), list(wall_material), Model(dt=dt),
                           velocity=v, domain=bowl.domain(cfg, r), time=t, capacity_factor=1.15)
        if assignment is not None:
            on = load_bowl_config(None, {("surface", "map"): "on",
                                         ("surface", "assignment"): assignment})
            patches = bowl.surface_patches(on, r, dt * record_every, 2)
            sim = engine.tallying(sim, patches, (0.0, 1e9))
        run = jax.jit(lambda st, n, tl, sim=sim: engine.rollout(
            replace(sim, state=st, nbrs=n, tally=tl), params, records, steps // records,
            False, False)[0], compiler_options=compilation.xla_options() or None)
        end = jax.block_until_ready(run(sim.state, sim.nbrs, sim.tally))
        if engine.overflowed(end):
            sys.exit(f"{name}: the lists overflowed within {steps} steps")
        variants[name] = (run, sim, end)
    times = in_turn({name: (lambda run=run, sim=sim: jax.block_until_ready(
        run(sim.state, sim.nbrs, sim.tally).state.position))
        for name, (run, sim, _) in variants.items()}, args.repeats)
    base = float(np.median(times["off"]))
    x_ref = np.asarray(variants["off"][2].state.position)
    rows = []
    for name, (_, _, end) in variants.items():
        med = float(np.median(times[name]))
        row = {"tally": name, "us_per_step": 1e6 * med / steps,
               "particle_steps_per_s": len(r) * steps / med, "cost_vs_off": med / base - 1.0,
               "end_state_identical": bool(np.array_equal(np.asarray(end.state.position),
                                                          x_ref)),
               "all_us_per_step": [1e6 * q / steps for q in times[name]]}
        if end.tally is not None:
            sums = np.asarray(end.tally.sums[0])
            row["patches"] = int(sums.shape[0])
            row["impacts"] = float(sums[:, 12].sum())
        rows.append(row)
    doc = {"state": str(STATE.relative_to(HERE.parent)), "particles": len(r), "dt_s": dt,
           "steps": steps, "repeats": args.repeats, "bound": BOUND, "rows": rows,
           "within_bound": all(row["cost_vs_off"] <= BOUND for row in rows)}
    saved(doc, f"surface_cost_{jax.default_backend()}", write, start)


def write(doc: dict) -> str:
    lines = heading("The cost of the rod's surface map", "surface_cost.py", doc) + [
        f"The paper's bowl ({doc['particles']} spheres, dragged bed, {doc['state']}), lists at "
        f"1.15x their pairs, {doc['steps']} steps per timing, median of {doc['repeats']}, "
        "the variants in turn in one process:", "",
        "| tally | us/step | particle-steps/s | cost vs off | end state identical |",
        "|---|---|---|---|---|"]
    for row in doc["rows"]:
        lines.append(f"| {row['tally']} | {row['us_per_step']:.0f} | "
                     f"{row['particle_steps_per_s']:.3g} | {100 * row['cost_vs_off']:+.1f} % | "
                     f"{'yes' if row['end_state_identical'] else 'NO'} |")
    lines += ["", f"Bound: at most {100 * doc['bound']:.0f} % of the step: "
              + ("held." if doc["within_bound"] else "**not held**.")]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
