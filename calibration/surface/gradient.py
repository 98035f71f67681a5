"""How far the derivative of a surface-map statistic can be trusted: the frozen-bed response
of the spread of the Preston rate around the rod to the ceramic-steel friction, by forward-mode
differentiation through the scan against central differences.

Usage:
    python calibration/surface/gradient.py [--windows 100 400 1600 6400] [--h 1e-4]

From the dragged bed of the paper's bowl (the state of benchmarks/capacity.py: the rod turning,
mu_cs = 0.18) the rod's contacts are tallied over a window of N steps, with smooth (cloud-in-
cell) and with nearest assignment. The statistic is the coefficient of variation of the
Preston rate's angular profile (the side's patches summed over height): how unevenly the
rod's circumference is worn. Its derivative with respect to mu_cs (all three ceramic-steel
entries) is taken by ``jax.jvp`` through the whole scan (lists, contacts, the tally) with the
start state held fixed, and by central differences of two runs from the same state at
mu_cs +- h. Where they agree, the gradient is the derivative of what the map measures over
that window; they part where the window outgrows the flow's predictability (the trajectory's
sensitivity grows exponentially: benchmarks/results/gradient_horizon_cpu.md) or, with
nearest assignment, as soon as contacts cross patch borders (a jump the derivative cannot
see). Writes gradient.json and gradient.md here.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from report import heading, saved, wrote

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1] / "benchmarks"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", type=int, nargs="+", default=[100, 400, 1600, 6400])
    ap.add_argument("--h", type=float, default=1e-4, help="central-difference step in mu_cs")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np
    from capacity import STATE, dragged_bed

    from diffdem import compilation, engine
    from diffdem.config import load_bowl_config
    from diffdem.integrate import Model
    from diffdem.scenes import bowl
    from diffdem.surface import Q

    x, v, r, cfg, params, wall_material, dt, t = dragged_bed()
    mu0 = float(params.friction[0, 1])
    record_every = max(1, round(cfg["run"]["record_interval"] / dt))
    rows = []
    for assignment in ("smooth", "nearest"):
        on = load_bowl_config(None, {("surface", "map"): "on",
                                     ("surface", "assignment"): assignment})
        patches = bowl.surface_patches(on, r, dt * record_every, 2)
        sim = engine.setup(x, params, np.zeros(len(r), int), list(wall_material), Model(dt=dt),
                           velocity=v, domain=bowl.domain(cfg, r), time=t, capacity_factor=1.6)
        sim = engine.tallying(sim, patches, (0.0, 1e9))
        for steps in args.windows:
            records = max(1, steps // 100)
            every = steps // records

            def spread(mu, sim=sim, records=records, every=every, patches=patches):
                f = params.friction.at[0, 1].set(mu).at[1, 0].set(mu).at[1, 1].set(mu)
                end, _ = engine.rollout(sim, replace(params, friction=f), records, every,
                                        False, False)
                side = end.tally.sums[0, :patches.side_count, Q["preston"]]
                profile = side.reshape(patches.angles, patches.heights).sum(1)
                return jnp.std(profile) / jnp.mean(profile), end.nbrs.overflow

            options = compilation.xla_options() or None
            value_fn = jax.jit(spread, compiler_options=options)
            tangent_fn = jax.jit(lambda mu, f=spread: jax.jvp(lambda m: f(m)[0], (mu,),
                                                              (jnp.ones_like(mu),)),
                                 compiler_options=options)
            mu = jnp.asarray(mu0)
            s0, over = value_fn(mu)
            _, ds = tangent_fn(mu)
            plus, over_p = value_fn(mu + args.h)
            minus, over_m = value_fn(mu - args.h)
            if bool(over) or bool(over_p) or bool(over_m):
                sys.exit(f"{assignment}, {steps} steps: the lists overflowed; raise the "
                         "capacity factor")
            fd = (float(plus) - float(minus)) / (2 * args.h)
            rows.append({"assignment": assignment, "steps": steps, "window_s": steps * dt,
                         "statistic": float(s0), "derivative_jvp": float(ds),
                         "derivative_central": fd,
                         "relative_difference": abs(float(ds) - fd) / max(abs(fd), 1e-300)})
            print(rows[-1], flush=True)
    doc = {"state": str(STATE.relative_to(HERE.parents[1])), "mu_cs": mu0, "h": args.h,
           "dt_s": dt, "rows": rows}
    saved(doc, "gradient", markdown)


def markdown(doc: dict) -> str:
    lines = [*heading("The derivative of a surface-map statistic", "gradient.py"),
             wrote(doc) + f" The paper's dragged bed ({doc['state']}, mu_cs = "
             f"{doc['mu_cs']:g}), statistic: the coefficient of variation of the Preston "
             "rate's angular profile over the window; its frozen-bed derivative with respect "
             f"to mu_cs by forward mode through the scan and by central differences (h = "
             f"{doc['h']:g}) from the same start state.", "",
             "| assignment | window (steps) | window (ms) | statistic | d/d mu_cs (jvp) | "
             "d/d mu_cs (central) | relative difference |", "|---|---|---|---|---|---|---|"]
    for r in doc["rows"]:
        lines.append(f"| {r['assignment']} | {r['steps']} | {1e3 * r['window_s']:.2f} | "
                     f"{r['statistic']:.4f} | {r['derivative_jvp']:.4g} | "
                     f"{r['derivative_central']:.4g} | {r['relative_difference']:.2g} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
