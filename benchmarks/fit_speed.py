"""Time to fit e_n: one record, 64 records one after another, and 64 in one vmapped jitted call.

    python benchmarks/bench_fit.py [--records 64] [--steps 4000]

Records: independent synthetic drops (diffdem.calibrate.synthetic, e = 0.68, paper's ball and
height, 250 kHz, 0.3 N noise, a different seed and start in [0.2, 0.95] each), windows padded to
one length so every call uses one compiled shape. Compile times are reported apart from run
times (run times are the median of repeated warm calls for the single fit). Writes
benchmarks/bench_fit.json with the machine and the command.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import jax
import numpy as np

HERE = Path(__file__).resolve().parent


def machine() -> dict:
    import os

    from diffdem.provenance import provenance

    info = provenance()
    return {**info["machine"], **info["versions"], "load_average_at_start": os.getloadavg()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--records", type=int, default=64)
    ap.add_argument("--steps", type=int, default=4000, help="contact grid of the fit")
    args = ap.parse_args(argv)
    info = machine()

    from diffdem.calibrate.drop_fit import plan_record
    from diffdem.calibrate.fit import fit_many, fit_one, stack
    from diffdem.calibrate.synthetic import SyntheticDrop, make_record
    from diffdem.config import parse_drop_config
    from diffdem.records import Record
    from diffdem.scenes.drop import DropSetup

    rng = np.random.default_rng(64)
    cfg = parse_drop_config({}, "<paper's drop>")
    plans = []
    t0 = time.perf_counter()
    for i in range(args.records):
        syn = SyntheticDrop(restitution=0.68, sample_rate=250e3, noise=0.3, offset=0.1,
                            impacts=4)
        t, f, _ = make_record(syn, seed=5000 + i)
        p = plan_record(cfg, Record(t, f, f"seed {5000 + i}"), DropSetup(),
                        float(rng.uniform(0.2, 0.95)), 1e-3)
        plans.append(replace(p, opts=replace(p.opts, steps=args.steps)))
    t_make = time.perf_counter() - t0
    opts = plans[0].opts
    length = max(p.prep.times.shape[1] for p in plans)
    datas = [p.data(length) for p in plans]

    def timed(fn, *a):
        t = time.perf_counter()
        out = jax.block_until_ready(fn(*a))
        return out, time.perf_counter() - t

    _, t_first_one = timed(fit_one, datas[0], opts)  # compile + run
    single = [timed(fit_one, datas[0], opts)[1] for _ in range(3)]
    t_one = float(np.median(single))
    outs_seq, t_seq = [], 0.0
    for d in datas:
        o, dt = timed(fit_one, d, opts)
        outs_seq.append(o)
        t_seq += dt
    batch = stack(datas)
    _, t_first_batch = timed(fit_many, batch, opts)
    out_b, t_batch = timed(fit_many, batch, opts)
    # the batched and sequential fits are the same computation: same answers
    e_seq = np.array([float(o.theta[0]) for o in outs_seq])
    e_bat = np.asarray(out_b.theta[:, 0])
    conv = int(np.asarray(out_b.converged).sum())
    result = {
        "command": "python " + " ".join([str(Path(sys.argv[0]))] + sys.argv[1:]),
        "machine": info,
        "records": args.records, "window_length": length, "steps_per_contact": args.steps,
        "iterations_per_fit": opts.iterations,
        "make_records_s": t_make,
        "one_fit_s": t_one,
        "one_fit_first_call_s (compile + run)": t_first_one,
        "sequential_fits_s": t_seq,
        "batch_fit_s": t_batch,
        "batch_first_call_s (compile + run)": t_first_batch,
        "speedup_batch_vs_sequential": t_seq / t_batch,
        "batch_per_record_s": t_batch / args.records,
        "max_abs_e_difference_batch_vs_sequential": float(np.max(np.abs(e_seq - e_bat))),
        "batch_converged": conv,
        "batch_max_abs_error": float(np.max(np.abs(e_bat - 0.68))),
    }
    (HERE / "bench_fit.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
