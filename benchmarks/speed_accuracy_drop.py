"""Speed against accuracy on the paper's drop: which method, at what cost, to what error.

    python benchmarks/speed_accuracy_drop.py [--repeats N] [--quick]

Every method simulates the same 3-impact drop (the paper's: r = 3 mm ceramic on steel from
10 mm, e_n = 0.68, tension allowed) and is compared with the exact solution, the independent
scipy solve of calibrate.drop.synthetic (DOP853, rtol 1e-12, event-located separations):

- ``drop scene, float64`` / ``float32``: diffdem's drop scene (closed-form flight, each contact
  on its own graded grid) at several steps per contact; float32 in a child process with
  DIFFDEM_PRECISION=float32;
- ``general engine``: the many-particle engine (time-stepped flight, fixed dt, the wall force
  sampled every step) on one sphere above a plane, at several time steps dt = t_c / n.

Errors: restitution of the first impact, first peak force, onset of the third impact (since
release). Time: wall time of one jitted run after compilation, median of repeats (this
machine). Writes benchmarks/results/speed_accuracy_drop.{json,md,png}.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from harness import child_json, float32_env, median_time

RESULTS = Path(__file__).resolve().parent / "results"
STEPS = (50, 100, 200, 500, 1000, 2000, 4000, 8000)
ERRORS = ("restitution_1", "peak_force_1_N", "impact_time_3_s")


def exact() -> dict:
    """The independent scipy solution: e_1, first peak, third onset since release."""
    import numpy as np
    from scipy.optimize import minimize_scalar

    from diffdem.calibrate.drop.synthetic import SyntheticDrop, simulate_contacts

    c = simulate_contacts(SyntheticDrop(impacts=3))
    t_on, dur, v_in, v_out, sol, force = c[0][:6]

    def neg(tau):
        d, dd = sol(tau)
        return -float(force(np.array([d]), np.array([dd]))[0])

    peak = -minimize_scalar(neg, bounds=(0.2 * dur, 0.8 * dur), method="bounded",
                            options={"xatol": 1e-14 * dur}).fun
    return {"restitution_1": v_out / v_in, "peak_force_1_N": peak,
            "impact_time_3_s": float(c[2][0])}


def drop_scene(steps: int, repeats: int) -> dict:
    import jax

    from diffdem.scenes.drop import DropParams, DropSetup, simulate_drop

    setup = DropSetup(impacts=3, steps_per_contact=steps)
    run = jax.jit(lambda p: simulate_drop(p, setup))
    p = DropParams()
    r = run(p)
    t, _ = median_time(lambda: jax.block_until_ready(run(p)), repeats)
    return {"steps_per_contact": steps, "wall_s": t,
            "values": {"restitution_1": float(r.restitution[0]),
                       "peak_force_1_N": float(r.peak_force[0]),
                       "impact_time_3_s": float(r.impact_time[2])}}


def child(steps, repeats) -> None:
    print(json.dumps([drop_scene(s, repeats) for s in steps]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--quick", action="store_true", help="fewer variants (a smoke test)")
    ap.add_argument("--child-float32", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    steps = STEPS[2:5] if args.quick else STEPS
    if args.child_float32:
        child(steps, args.repeats)
        return
    import diffdem  # noqa: F401  (float64)
    from diffdem.provenance import provenance

    ref = exact()
    methods = {"drop scene, float64": [drop_scene(s, args.repeats) for s in steps]}
    cmd = [sys.executable, __file__, "--child-float32", "--repeats", str(args.repeats)]
    if args.quick:
        cmd.append("--quick")
    methods["drop scene, float32"] = child_json(cmd, env=float32_env())
    methods.update(engine_rows(args.quick, args.repeats))
    for rows in methods.values():
        for row in rows:
            row["relative_error"] = {k: abs(row["values"][k] / ref[k] - 1) for k in ERRORS}
            row["max_relative_error"] = max(row["relative_error"].values())
    result = {"provenance": provenance(), "command": " ".join([Path(sys.executable).name,
                                                                *sys.argv]),
              "scene": "paper's drop: r = 3 mm, h = 10 mm, e_n = 0.68, 3 impacts",
              "reference": "calibrate.drop.synthetic (scipy DOP853, rtol 1e-12)",
              "exact": ref, "methods": methods}
    write(result)


#: time steps of the general engine, as contact steps per Hertz contact time t_c
CONTACT_STEPS = (10, 20, 50, 100)


def engine_drop(contact_steps: int, repeats: int) -> dict:
    """One sphere above a plane in the general engine, dt = t_c / contact_steps, every step
    recorded; e_1 from the speeds at the contact level before and after the first contact (free
    flight is exact in velocity Verlet), the first peak the largest sampled wall force, the
    third onset where the flight before it crosses the contact level."""
    import numpy as np

    from diffdem import engine
    from diffdem.integrate import Model, Params
    from diffdem.materials import CERAMIC, STEEL
    from diffdem.scenes.drop import DropParams, DropSetup, simulate_drop
    from diffdem.walls import Plane

    d = DropParams()
    t_c = float(simulate_drop(d, DropSetup(impacts=1)).contact_duration[0])
    dt = t_c / contact_steps
    g = d.gravity
    params = Params.of([d.radius], (CERAMIC, STEEL), [[0.68, 0.68], [0.68, 0.68]],
                       [[0.28, 0.28], [0.28, 0.28]], gravity=(0.0, 0.0, -g),
                       walls=(Plane.make(),))
    x0 = np.array([[0.0, 0.0, d.radius + d.drop_height]])
    run = engine.setup(x0, params, [0], [1], Model(dt=dt))
    t_end = 0.16  # s: past the third onset (0.1475 s after release, later if e reads high)
    n = int(t_end / dt)

    def go():
        return engine.simulate(run, params, n, 1, chunk_records=n)

    t, _ = median_time(go, repeats)
    _, rec = go()
    time_, z = rec.time, rec.position[:, 0, 2]
    vz, fz = rec.velocity[:, 0, 2], -rec.wall_force[:, 0, 2]
    touching = z < d.radius  # the overlap, not the force (tensile at the end of a contact)
    starts = np.flatnonzero(touching[1:] & ~touching[:-1]) + 1
    ends = np.flatnonzero(~touching[1:] & touching[:-1]) + 1

    def level_speed(k):  # |v| where the free flight through record k crosses z = r
        return float(np.sqrt(vz[k] ** 2 + 2 * g * (z[k] - d.radius)))

    def onset(k):  # the crossing of z = r of the flight before record k (the first contact)
        j = k - 1
        v_level = -level_speed(j)
        return float(time_[j] + (v_level - vz[j]) / (-g))

    e1 = level_speed(ends[0]) / level_speed(starts[0] - 1)
    peak = float(np.max(fz[starts[0]:ends[0] + 1]))
    return {"contact_steps": contact_steps, "dt_s": dt, "steps": n, "wall_s": t,
            "values": {"restitution_1": e1, "peak_force_1_N": peak,
                       "impact_time_3_s": onset(starts[2])}}


def engine_rows(quick: bool, repeats: int) -> dict:
    """The general engine on the same drop."""
    steps = CONTACT_STEPS[:2] if quick else CONTACT_STEPS
    return {"general engine, float64": [engine_drop(n, max(1, repeats // 5)) for n in steps]}


def write(result: dict) -> None:
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "speed_accuracy_drop.json").write_text(json.dumps(result, indent=2) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for name, rows in result["methods"].items():
        x = [r["wall_s"] * 1e3 for r in rows]
        y = [max(r["max_relative_error"], 1e-17) for r in rows]
        ax.loglog(x, y, "o-", label=name)
        for r, xi, yi in zip(rows, x, y, strict=True):
            label = r.get("steps_per_contact", r.get("contact_steps"))
            ax.annotate(str(label), (xi, yi), fontsize=6)
    ax.text(0.02, 0.02, "engine: labels are steps per contact time (dt = t_c / n)",
            transform=ax.transAxes, fontsize=6)
    ax.set_xlabel("wall time of one 3-impact drop [ms] (this machine)")
    ax.set_ylabel("largest relative error (e_1, peak_1, t_3) vs exact")
    ax.set_title("drop: speed vs accuracy (labels: steps per contact)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(RESULTS / "speed_accuracy_drop.png", dpi=120)
    plt.close(fig)
    md = ["# Speed against accuracy: the paper's drop", "",
          f"Written by `{result['command']}`. Reference: {result['reference']}.", "",
          "| method | steps per contact | wall [ms] | err e_1 | err peak_1 | err t_3 |",
          "|---|---|---|---|---|---|"]
    for name, rows in result["methods"].items():
        for r in rows:
            e = r["relative_error"]
            md.append(f"| {name} | {r.get('steps_per_contact', r.get('contact_steps'))} | "
                      f"{r['wall_s'] * 1e3:.3g} | {e['restitution_1']:.2e} | "
                      f"{e['peak_force_1_N']:.2e} | {e['impact_time_3_s']:.2e} |")
    md += ["", f"Machine: {result['provenance']['machine']}", "",
           f"Versions: {result['provenance']['versions']}", ""]
    (RESULTS / "speed_accuracy_drop.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
