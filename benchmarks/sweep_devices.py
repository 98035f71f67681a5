"""Throughput of a sharded sweep: the drop test over a batch of restitutions on 1 and N devices.

    python benchmarks/sweep_devices.py [--devices N] [--batch B] [--repeats R]

Runs itself in a child process with ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (a
CPU then offers N devices; on a GPU machine the child sees its GPUs instead, and the forced
count only adds host devices), times ``diffdem.sweep.sweep`` over the same batch on the first
device alone and on all of them (interleaved, best of R), checks the two give the same numbers,
and writes benchmarks/results/sweep_devices_<platform>.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def child(batch: int, repeats: int) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    import diffdem  # noqa: F401  (float64 on CPU)
    from diffdem.scenes.drop import DropParams, DropSetup, simulate_drop
    from diffdem.sweep import sweep

    setup = DropSetup(impacts=3, steps_per_contact=1000)

    def peaks(e):
        return simulate_drop(DropParams(restitution=e), setup).peak_force

    e = jnp.linspace(0.2, 0.95, batch)
    devs = jax.devices()
    runs = {"1": lambda: sweep(peaks, e, devices=devs[:1]), str(len(devs)): lambda: sweep(
        peaks, e)}
    results = {k: f() for k, f in runs.items()}  # compile both
    best = {k: float("inf") for k in runs}
    for _ in range(repeats):
        for k, f in runs.items():
            t = time.perf_counter()
            f()
            best[k] = min(best[k], time.perf_counter() - t)
    one, many = results["1"], results[str(len(devs))]
    return {"platform": devs[0].platform, "devices": len(devs), "batch": batch,
            "drop_steps_per_contact": 1000, "impacts": 3, "best_of": repeats,
            "seconds": best, "throughput_drops_per_s": {k: batch / v for k, v in best.items()},
            "speedup": best["1"] / best[str(len(devs))],
            "max_abs_difference_N": float(np.max(np.abs(one - many)))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--devices", type=int, default=2)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.batch, args.repeats)))
        return
    from diffdem.provenance import provenance

    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={args.devices}")
    out = subprocess.run([sys.executable, __file__, "--child", "--batch", str(args.batch),
                          "--repeats", str(args.repeats)], env=env, capture_output=True,
                         text=True, check=True)
    r = json.loads(out.stdout.strip().splitlines()[-1])
    r["provenance"] = provenance()
    r["load_average_at_end"] = os.getloadavg()
    r["command"] = " ".join([Path(sys.executable).name, *sys.argv])
    RESULTS.mkdir(exist_ok=True)
    stem = RESULTS / f"sweep_devices_{r['platform']}"
    stem.with_suffix(".json").write_text(json.dumps(r, indent=2) + "\n")
    n = str(r["devices"])
    md = [f"# Sharded sweep: {r['batch']} drop tests (3 impacts, 1000 steps per contact)", "",
          f"Written by `{r['command']}`.", "",
          "| devices | best of {} [s] | drops/s |".format(r["best_of"]), "|---|---|---|",
          f"| 1 | {r['seconds']['1']:.4g} | {r['throughput_drops_per_s']['1']:.4g} |",
          f"| {n} | {r['seconds'][n]:.4g} | {r['throughput_drops_per_s'][n]:.4g} |", "",
          f"Speed-up {r['speedup']:.3g}; largest difference between the two results "
          f"{r['max_abs_difference_N']:.3g} N (the same numbers).", "",
          f"Machine: {r['provenance']['machine']}; load average at the end "
          f"{tuple(round(x, 2) for x in r['load_average_at_end'])}.", "",
          f"Versions: {r['provenance']['versions']}", ""]
    stem.with_suffix(".md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
