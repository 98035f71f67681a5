"""Time to fit e_n: one record, N records one after another, and N in one vmapped jitted call.

    python benchmarks/fit_speed.py [--records 64] [--steps 4000]

Records: independent synthetic drops (diffdem.calibrate.drop.synthetic, e = 0.68, the paper's ball
and height, 250 kHz, 0.3 N noise, a different seed, offset and start in [0.2, 0.95] each),
windows padded to one length so every call uses one compiled shape. Compile times are reported
apart from run times (the single-fit run time is the median of three warm calls). The batched
and the sequential fits are the same computation, so their e_n must agree to rounding; the
script records the largest difference. Writes benchmarks/results/fit_speed.json (with the
machine and the command) after every phase, marked "complete": false until the last one.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import jax
import numpy as np

OUT = Path(__file__).resolve().parent / "results" / "fit_speed.json"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--records", type=int, default=64)
    ap.add_argument("--steps", type=int, default=None, help="contact grid of the fit "
                    "(default: the fit's own default)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    if args.records < 2:
        ap.error("--records must be at least 2")

    from diffdem.calibrate.drop.fit import fit_many, fit_one, stack
    from diffdem.calibrate.drop.plan import plan_record
    from diffdem.calibrate.drop.synthetic import SyntheticDrop, make_record
    from diffdem.config import parse_drop_config
    from diffdem.io.records import Record
    from diffdem.provenance import provenance
    from diffdem.scenes.drop import DropSetup

    info = provenance()
    result = {"command": "python " + " ".join([str(Path(sys.argv[0]))] + sys.argv[1:]),
              "machine": {**info["machine"], **info["versions"],
                          "load_average_at_start": os.getloadavg()},
              "complete": False}

    def save():
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_name(args.out.name + ".partial")
        tmp.write_text(json.dumps(result, indent=2) + "\n")
        tmp.replace(args.out)

    rng = np.random.default_rng(64)
    cfg = parse_drop_config({}, "<paper's drop>")
    plans = []
    t0 = time.perf_counter()
    for i in range(args.records):
        syn = SyntheticDrop(restitution=0.68, sample_rate=250e3, noise=0.3,
                            offset=float(rng.uniform(-0.5, 0.5)), impacts=4)
        t, f, _ = make_record(syn, seed=5000 + i)
        p = plan_record(cfg, Record(t, f, f"seed {5000 + i}"), DropSetup(),
                        float(rng.uniform(0.2, 0.95)), 1e-3)
        if args.steps is not None:
            p = replace(p, opts=replace(p.opts, steps=args.steps))
        plans.append(p)
    opts = plans[0].opts
    length = max(p.prep.times.shape[1] for p in plans)
    datas = [p.data(length) for p in plans]
    result.update({"records": args.records, "window_length": length,
                   "steps_per_contact": opts.steps, "fit_options": repr(opts),
                   "make_records_s": time.perf_counter() - t0})

    def timed(fn, *a):
        t = time.perf_counter()
        out = jax.block_until_ready(fn(*a))
        return out, time.perf_counter() - t

    _, result["one_fit_first_call_s (compile + run)"] = timed(fit_one, datas[0], opts)
    result["one_fit_s"] = float(np.median([timed(fit_one, datas[0], opts)[1] for _ in range(3)]))
    save()
    outs_seq, t_seq = [], 0.0
    for d in datas:
        o, dt = timed(fit_one, d, opts)
        outs_seq.append(o)
        t_seq += dt
    result["sequential_fits_s"] = t_seq
    save()
    batch = stack(datas)
    _, result["batch_first_call_s (compile + run)"] = timed(fit_many, batch, opts)
    out_b, t_batch = timed(fit_many, batch, opts)
    e_seq = np.array([float(o.theta[0]) for o in outs_seq])
    e_bat = np.asarray(out_b.theta[:, 0])
    conv = np.asarray(out_b.converged)
    result.update({
        "batch_fit_s": t_batch,
        "speedup_batch_vs_sequential": t_seq / t_batch,
        "batch_per_record_s": t_batch / args.records,
        "max_abs_e_difference_batch_vs_sequential": float(np.max(np.abs(e_seq - e_bat))),
        "batch_converged": int(conv.sum()),
        "batch_max_abs_error_converged": float(np.max(np.abs(e_bat[conv] - 0.68)))
        if conv.any() else None,
        "complete": True,
    })
    save()
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
