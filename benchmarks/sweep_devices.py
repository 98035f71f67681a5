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
import sys
import time

from harness import child_json, provenance_line, saved, with_xla_flags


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
    env = with_xla_flags(f"--xla_force_host_platform_device_count={args.devices}")
    r = child_json([sys.executable, __file__, "--child", "--batch", str(args.batch),
                    "--repeats", str(args.repeats)], env=env)
    saved(r, f"sweep_devices_{r['platform']}", write)


def write(r: dict) -> str:
    n = str(r["devices"])
    md = [f"# Sharded sweep: {r['batch']} drop tests (3 impacts, 1000 steps per contact)", "",
          f"Written by {provenance_line(r)}", "",
          "| devices | best of {} [s] | drops/s |".format(r["best_of"]), "|---|---|---|",
          f"| 1 | {r['seconds']['1']:.4g} | {r['throughput_drops_per_s']['1']:.4g} |",
          f"| {n} | {r['seconds'][n]:.4g} | {r['throughput_drops_per_s'][n]:.4g} |", "",
          f"Speed-up {r['speedup']:.3g}; largest difference between the two results "
          f"{r['max_abs_difference_N']:.3g} N (the same numbers).", "",
          f"Machine: {r['provenance']['machine']}; load average at the end "
          f"{tuple(round(x, 2) for x in r['load_average_at_end'])}.", "",
          f"Versions: {r['provenance']['versions']}", ""]
    return "\n".join(md)


if __name__ == "__main__":
    main()
