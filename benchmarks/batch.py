"""Throughput against vmap batch size: drop fits, and small many-particle runs.

    python benchmarks/batch.py [--sizes 1,2,4,8,16] [--quick]

- **drop fits**: B independent synthetic records (calibrate.drop.synthetic, 250 kHz, 0.3 N, the
  paper's ball, a seed each) fitted by one vmapped, jitted ``fit_many`` call of batch B, the
  default fit options but 1000 steps per contact; fits per second of the warm call, compile time
  apart.
- **small bowls**: B copies of the bowl scene with its lowest 300 spheres (settling), each
  with its own ceramic-steel friction, advanced 2000 steps by one vmapped rollout
  (``engine.advance(..., batched=True)``), beside the same scene run alone; particle-steps per
  second of the warm call.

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


def small_bowls(sizes, save, drop_rows, n=300, steps=2000):
    """B copies of the bowl scene with its lowest ``n`` spheres (settling from the packing, the
    rod still), each with its own ceramic-steel friction, advanced ``steps`` steps by one
    vmapped rollout (engine.advance(..., batched=True)); and the same scene alone, unbatched,
    as the baseline of the same invocation."""
    from diffdem import engine
    from diffdem.config import load_bowl_config
    from diffdem.integrate import Model
    from diffdem.scenes import bowl

    cfg = load_bowl_config(None, {("media", "count"): n})
    x, r = bowl.read_packing(bowl.packaged_packing(), n)
    dt, _ = bowl.time_step(cfg, r)
    params, wm, _, _ = bowl.build(cfg, x, r)
    run = engine.setup(x, params, np.zeros(n, int), list(wm), Model(dt=dt),
                       domain=bowl.domain(cfg, r))
    every = 100

    def timed(runs, batch, batched):
        t0 = time.perf_counter()
        engine.advance(runs, batch, steps // every, every, batched=batched, particles=False)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = engine.advance(runs, batch, steps // every, every, batched=batched,
                             particles=False)
        np.asarray(out[0].state.position)
        return first, time.perf_counter() - t0

    first, warm = timed(run, params, False)
    rows = [{"batch": 0, "particles": n, "steps": steps, "warm_s": warm,
             "compile_and_run_s": first, "particle_steps_per_s": n * steps / warm,
             "note": "one run, not vmapped"}]
    print(f"small bowls: alone: {n * steps / warm:.3g} particle-steps/s")
    for b in sizes:
        mus = np.linspace(0.2, 0.4, b)
        batch = engine.stack([replace(params, friction=params.friction.at[0, 1].set(m)
                                      .at[1, 0].set(m)) for m in mus])
        first, warm = timed(engine.broadcast(run, b), batch, True)
        rows.append({"batch": b, "particles": n, "steps": steps, "warm_s": warm,
                     "compile_and_run_s": first, "particle_steps_per_s": b * n * steps / warm})
        print(f"small bowls: batch {b:3d}: {warm:.3g} s warm, "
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
        result["small_bowls"] = run_rows
        tmp = out.with_suffix(".json.partial")
        tmp.write_text(json.dumps(result, indent=2) + "\n")
        tmp.replace(out.with_suffix(".json"))

    drop_rows = drop_fits(sizes, save)
    run_rows = small_bowls(sizes, save, drop_rows)
    result["complete"] = True
    result["load_average_at_end"] = os.getloadavg()
    save(drop_rows, run_rows)
    write_chart(result, out)


def write_chart(result: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    d, s = result["drop_fits"], result["small_bowls"]
    alone = [r for r in s if r["batch"] == 0]
    s = [r for r in s if r["batch"] > 0]
    axes[0].plot([r["batch"] for r in d], [r["fits_per_s"] for r in d], "o-")
    axes[0].set(xscale="log", xlabel="batch size (records in one vmapped fit)",
                ylabel="fits per second", title="drop fits (250 kHz, 1000 steps)")
    axes[1].plot([r["batch"] for r in s], [r["particle_steps_per_s"] for r in s], "o-")
    if alone:
        axes[1].axhline(alone[0]["particle_steps_per_s"], color="0.5", ls="--",
                        label="one run, not vmapped")
        axes[1].legend(fontsize=8)
    axes[1].set(xscale="log", xlabel="batch size (bowls in one vmapped rollout)",
                ylabel="particle-steps per second", title="300-sphere bowls, 2000 steps")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=120)
    plt.close(fig)
    md = [f"# Throughput against vmap batch size ({result['provenance']['machine']['cpu']})", "",
          f"Written by `{result['command']}`; load average at start "
          f"{result['load_average_at_start']}, at the end {result.get('load_average_at_end')} "
          "(2 CPUs: other work on the machine slows every row).", "",
          "| batch | drop fits/s | compile+run [s] | 300-sphere bowls: particle-steps/s | "
          "compile+run [s] |", "|---|---|---|---|---|"]
    if alone:
        md.insert(-2, f"One 300-sphere bowl alone (not vmapped): "
                  f"{alone[0]['particle_steps_per_s']:.3g} particle-steps/s.\n")
    for a, b in zip(d, s, strict=True):
        md.append(f"| {a['batch']} | {a['fits_per_s']:.3g} | {a['compile_and_run_s']:.3g} | "
                  f"{b['particle_steps_per_s']:.3g} | {b['compile_and_run_s']:.3g} |")
    md += ["", f"Versions: {result['provenance']['versions']}", ""]
    out.with_suffix(".md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
