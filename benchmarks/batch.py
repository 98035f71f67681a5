"""Throughput against vmap batch size: drop fits, and small many-particle runs.

    python benchmarks/batch.py [--sizes 1,2,4,8,16] [--quick]

- **drop fits**: B independent synthetic records (calibrate.drop.synthetic, 250 kHz, 0.3 N, the
  paper's ball, a seed each) fitted by one vmapped, jitted ``fit_many`` call of batch B, the
  default fit options but 1000 steps per contact; fits per second of the warm call, compile time
  apart.
- **small runs**: B copies of a 20-sphere cluster in a cylinder (the engine's test scene),
  each with its own restitution, advanced 1000 steps by one vmapped rollout
  (``engine.advance(..., batched=True)``); particle-steps per second of the warm call.

Writes benchmarks/results/batch_<platform>.{json,md,png} with the machine, versions and
command; the results file is rewritten after every batch size (marked "complete": false until
the end). Ratios hold within one run; absolute numbers are this machine's.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"


def drop_fits(sizes, save):
    import jax

    from diffdem.calibrate.drop.fit import fit_many, stack
    from diffdem.calibrate.drop.plan import plan_record
    from diffdem.calibrate.drop.synthetic import SyntheticDrop, make_record
    from diffdem.config import parse_drop_config
    from diffdem.io.records import Record

    cfg = parse_drop_config({"test": {"impacts": 3}}, "<batch>")
    plans = []
    for seed in range(max(sizes)):
        t, f, _ = make_record(SyntheticDrop(sample_rate=250e3, noise=0.3), seed=1000 + seed)
        p = plan_record(cfg, Record(t, f, f"seed {seed}"), cfg.setup, 0.6, 1e-3)
        plans.append(replace(p, opts=replace(p.opts, steps=1000)))
    opts = plans[0].opts
    length = max(p.prep.times.shape[1] for p in plans)
    rows = []
    for b in sizes:
        data = stack([p.data(length) for p in plans[:b]])
        t0 = time.perf_counter()
        jax.block_until_ready(fit_many(data, opts))
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = jax.block_until_ready(fit_many(data, opts))
        warm = time.perf_counter() - t0
        rows.append({"batch": b, "warm_s": warm, "compile_and_run_s": first,
                     "fits_per_s": b / warm, "converged": int(np.sum(out.converged))})
        print(f"drop fits: batch {b:3d}: {warm:.3g} s warm, {b / warm:.3g} fits/s")
        save(rows, None)
    return rows


def small_runs(sizes, save, drop_rows, steps=1000):
    import jax.numpy as jnp

    from diffdem import engine
    from diffdem.integrate import Model, Params
    from diffdem.materials import Material
    from diffdem.walls import Cylinder, Plane

    n = 20
    rng = np.random.default_rng(0)
    r = 1e-3
    soft = (Material(1e7, 0.25, 2500.0, name="soft"), Material(2e8, 0.3, 7800.0, name="wall"))
    g = np.stack(np.meshgrid(np.arange(3), np.arange(3), np.arange(3), indexing="ij"),
                 -1).reshape(-1, 3)[:n]
    x = (g - [1, 1, 0]) * 2.2 * r + [0, 0, 1.5 * r] + rng.uniform(-1e-5, 1e-5, (n, 3))
    walls = (Plane.make(), Cylinder.make(0.006, inside=True))
    base = Params.of(np.full(n, r), soft, [[0.7, 0.7], [0.7, 0.7]], [[0.3, 0.3], [0.3, 0.3]],
                     walls=walls)
    run = engine.setup(x, base, np.zeros(n, int), [1, 1], Model(dt=5e-6),
                       domain=((-0.007, -0.007, -0.001), (0.007, 0.007, 0.01)))
    rows = []
    for b in sizes:
        es = np.linspace(0.3, 0.95, b)
        batch = engine.stack([replace(base, restitution=jnp.full((2, 2), e)) for e in es])
        runs = engine.broadcast(run, b)
        t0 = time.perf_counter()
        engine.advance(runs, batch, steps // 100, 100, batched=True)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        engine.advance(runs, batch, steps // 100, 100, batched=True)
        warm = time.perf_counter() - t0
        rows.append({"batch": b, "particles": n, "steps": steps, "warm_s": warm,
                     "compile_and_run_s": first, "particle_steps_per_s": b * n * steps / warm})
        print(f"small runs: batch {b:3d}: {warm:.3g} s warm, "
              f"{b * n * steps / warm:.3g} particle-steps/s")
        save(drop_rows, rows)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1,2,4,8,16")
    ap.add_argument("--quick", action="store_true", help="batch sizes 1, 2 only")
    args = ap.parse_args()
    sizes = [1, 2] if args.quick else [int(s) for s in args.sizes.split(",")]
    import jax

    import diffdem  # noqa: F401  (float64 on CPU)
    from diffdem.provenance import provenance

    platform = jax.devices()[0].platform
    out = RESULTS / ("quick" if args.quick else "") / f"batch_{platform}"
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {"provenance": provenance(), "load_average_at_start": os.getloadavg(),
              "command": " ".join([Path(sys.executable).name, *sys.argv]), "complete": False}

    def save(drop_rows, run_rows):
        result["drop_fits"] = drop_rows
        result["small_runs"] = run_rows
        tmp = out.with_suffix(".json.partial")
        tmp.write_text(json.dumps(result, indent=2) + "\n")
        tmp.replace(out.with_suffix(".json"))

    drop_rows = drop_fits(sizes, save)
    run_rows = small_runs(sizes, save, drop_rows)
    result["complete"] = True
    save(drop_rows, run_rows)
    write_chart(result, out)


def write_chart(result: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    d, s = result["drop_fits"], result["small_runs"]
    axes[0].plot([r["batch"] for r in d], [r["fits_per_s"] for r in d], "o-")
    axes[0].set(xscale="log", xlabel="batch size (records in one vmapped fit)",
                ylabel="fits per second", title="drop fits (250 kHz, 1000 steps)")
    axes[1].plot([r["batch"] for r in s], [r["particle_steps_per_s"] for r in s], "o-")
    axes[1].set(xscale="log", xlabel="batch size (runs in one vmapped rollout)",
                ylabel="particle-steps per second", title="20-sphere runs, 1000 steps")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=120)
    plt.close(fig)
    md = [f"# Throughput against vmap batch size ({result['provenance']['machine']['cpu']})", "",
          f"Written by `{result['command']}`; load average at start "
          f"{result['load_average_at_start']}.", "",
          "| batch | drop fits/s | compile+run [s] | 20-sphere particle-steps/s | "
          "compile+run [s] |", "|---|---|---|---|---|"]
    for a, b in zip(d, s, strict=True):
        md.append(f"| {a['batch']} | {a['fits_per_s']:.3g} | {a['compile_and_run_s']:.3g} | "
                  f"{b['particle_steps_per_s']:.3g} | {b['compile_and_run_s']:.3g} |")
    md += ["", f"Versions: {result['provenance']['versions']}", ""]
    out.with_suffix(".md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
