"""``diffdem fit-restitution``: fit e_n (with a 1-sigma) to drop-test force records.

Exit codes: 0 every fit converged; 2 bad input (nothing written); 3 a simulation failed;
4 some fit did not converge (its report says so, gives no e_n, and is still written).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from diffdem.errors import InputError

HELP = ("fit the normal restitution e_n (with a 1-sigma) to drop-test force records; with no "
        "CONFIG, the sample record shipped with diffdem")
EXIT_NOT_CONVERGED = 4


def add_arguments(p):
    p.add_argument("configs", nargs="*", metavar="CONFIG.toml",
                   help="experiment TOMLs (every key, [fit] too: docs/drop.md); several are "
                        "fitted with one compiled program (one vmapped call on a GPU, one "
                        "after another on a CPU, where that is faster). None: the packaged "
                        "sample record")
    p.add_argument("--data", metavar="FILE",
                   help="record to fit (CSV, .csv.gz or HDF5; overrides data.file; one CONFIG)")
    p.add_argument("--no-tension", action="store_true",
                   help="fit the no-tension variant (normal force clamped at zero, Yade-like)")
    p.add_argument("--start", type=float, metavar="E",
                   help="initial e_n of the optimizer (overrides fit.start; default 0.6)")
    p.add_argument("--out", metavar="DIR",
                   help="write fit.json, fitted_force.csv and fit.png (one subfolder per CONFIG "
                        "when several)")
    p.add_argument("--json", action="store_true", help="print one JSON object to stdout")
    p.add_argument("--compare-sequential", action="store_true",
                   help="with several CONFIGs, time them one after another and as one "
                        "vmapped batch and report the batch speed-up")


def _pm(entry: dict, scale: float = 1.0) -> str:
    """'+/- std' of a fitted value, or what a refused fit says instead."""
    if entry["std"] is None:
        return "(last iterate of a refused fit, no error)"
    return f"+/- {entry['std'] * scale:.2g}"


def _print_report(r: dict) -> None:
    print(f"fit-restitution: {r['data']} (config {r['config']})")
    print(f"  variant: {r['tension_variant']}")
    print(f"  record: {r['sample_rate_Hz']:.4g} Hz, noise sigma {r['noise_sigma_N']:.3g} N, "
          f"baseline {r['baseline_N']:.4g} N, impacts found {r['impacts_found']} "
          f"(fitted {r['impacts_requested']})")
    if r["converged"]:
        print(f"  e_n = {r['e_n']:.6f} +/- {r['e_n_std']:.2g} (1 sigma; noise "
              f"{r['e_n_std_statistical']:.2g}, numerical {r['e_n_std_numerical']:.2g})")
    else:
        print(f"  e_n: not converged (last iterate {r['e_n_last_iterate']:.6f} +/- "
              f"{r['e_n_last_iterate_std']:.2g}, covering the impacts' spread; not a result)")
    n = r["nuisance"]
    print(f"  release height {n['drop_height']['value'] * 1e3:.4f} mm "
          f"(config {n['drop_height']['config'] * 1e3:g} +/- "
          f"{n['drop_height']['tolerance'] * 1e3:g} mm), offset {n['offset']['value']:.4g} N, "
          f"modulus factor {n['modulus_factor']['value']:.4f} "
          f"({n['modulus_factor']['why']})")
    law = r["restitution_law"]
    if law["law"] == "linear" and r["converged"]:
        print(f"  restitution law e(v) = e_0 + e_1 v: e_0 = {law['e_0']:.6f} +/- "
              f"{law['e_0_std']:.2g}, e_1 = {law['e_1_s_per_m']:.5f} +/- "
              f"{law['e_1_std_s_per_m']:.2g} s/m")
    sensor = r["sensor"]
    print(f"  sensor: {sensor['model']} ({sensor['why']})")
    if sensor["model"] == "mass-spring":
        m, k, z = (sensor[n] for n in ("plate_mass", "sensor_stiffness", "sensor_damping_ratio"))
        print(f"    plate mass {m['value'] * 1e3:.4g} {_pm(m, 1e3)} g, stiffness "
              f"{k['value']:.4g} {_pm(k)} N/m, damping ratio {z['value']:.4g} {_pm(z)}: "
              f"resonance {sensor['resonance_Hz'] / 1e3:.4g} kHz")
    bm = r["baseline_model"]
    if bm and bm["removed"]:
        hum = (f", hum {bm['hum_frequency_Hz']:.4g} Hz "
               f"({' '.join(f'{a:.3g}' for a in bm['hum_amplitudes_N'])} N)"
               if bm["hum_frequency_Hz"] else "")
        print(f"  baseline removed: drift {bm['drift_N_per_s']:.4g} N/s{hum}")
    print(f"  reduced chi^2 {r['chi2_red']:.3f} (limit {r['max_chi2_red']:g}), iterations "
          f"{r['iterations']} of {r['iteration_budget']}, best of {r['starts']} starts "
          f"(chi^2_red {' '.join(f'{c:.3g}' for c in r['start_chi2_red'])}), converged: "
          f"{'yes' if r['converged'] else 'NO'}")
    print(f"  {'impact':>6} {'t - t1 meas [ms]':>16} {'t - t1 sim [ms]':>15} "
          f"{'peak sample meas [N]':>20} {'sim [N]':>8} {'peak sim [N]':>12} "
          f"{'v_in [m/s]':>10} {'e (own rebound)':>22}")
    for imp in r["impacts"]:
        own = (f"{imp['restitution']:.5f} +/- {imp['restitution_std']:.1g}"
               + ("" if imp["source"] == "flight times" else " (law)"))
        print(f"  {imp['impact']:>6} {imp['measured_time_since_first_s'] * 1e3:>16.5f} "
              f"{imp['simulated_time_since_first_s'] * 1e3:>15.5f} "
              f"{imp['measured_peak_sample_N']:>20.3f} {imp['simulated_peak_sample_N']:>8.3f} "
              f"{imp['simulated_peak_N']:>12.3f} {imp['v_in_m_s']:>10.4f} {own:>22}")
    for w in r["warnings"]:
        print(f"  warning: {w}")


def run(args) -> int:
    from dataclasses import replace

    from diffdem.calibrate.drop.files import write_outputs
    from diffdem.calibrate.drop.plan import SAMPLE_CONFIG, batch_pays, plan, run_plans, summary
    from diffdem.compilation import enable_persistent_cache
    from diffdem.config import load_drop_config

    configs = list(args.configs) or [None]
    if args.data and len(configs) > 1:
        raise InputError("--data names one record; it cannot go with several CONFIGs")
    tension = "clamp" if args.no_tension else None
    plans = []
    for c in configs:
        cfg = load_drop_config(c if c is not None else SAMPLE_CONFIG)
        if c is None:
            cfg = replace(cfg, source=f"<sample> {SAMPLE_CONFIG.name}")
        plans.append(plan(cfg, args.data, tension, args.start))
    out_dir = Path(args.out) if args.out else None
    if out_dir is not None and out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"--out {out_dir}: exists and is not a folder")

    enable_persistent_cache()
    outs, wall = run_plans(plans)
    timing = {"fit_wall_s": wall, "records": len(plans), "batched": batch_pays()}
    if args.compare_sequential and len(plans) > 1:
        for batch in (False, True):  # compile both outside the timing
            run_plans(plans, batch=batch)
        _, wall_seq = run_plans(plans, batch=False)
        _, wall = run_plans(plans, batch=True)
        timing.update(fit_wall_s=wall, sequential_wall_s=wall_seq, speedup=wall_seq / wall)
    reports = [summary(p, o) for p, o in zip(plans, outs, strict=True)]

    if out_dir is not None:
        try:
            for i, (p, o, r) in enumerate(zip(plans, outs, reports, strict=True)):
                folder = out_dir
                if len(plans) > 1:
                    stem = Path(configs[i]).stem if configs[i] else "sample"
                    folder = out_dir / f"{i + 1:02d}_{stem}"
                write_outputs(folder, p, o, r)
                r["outputs"] = str(folder)
        except OSError as err:
            raise InputError(f"--out {out_dir}: cannot write ({err})") from None

    all_ok = all(r["converged"] for r in reports)
    if args.json:
        doc = reports[0] if len(reports) == 1 else {"fits": reports, "timing": timing,
                                                     "converged": all_ok}
        if len(reports) == 1:
            doc = {**doc, "timing": timing}
        json.dump(doc, sys.stdout, indent=2)
        print()
    else:
        for r in reports:
            _print_report(r)
        if len(reports) > 1:
            how = "as one vmapped batch" if timing["batched"] else "one after another"
            line = f"{len(reports)} records fitted {how} in {timing['fit_wall_s']:.2f} s"
            if "speedup" in timing:
                line = (f"{len(reports)} records fitted as one vmapped batch in "
                        f"{timing['fit_wall_s']:.2f} s, one after another in "
                        f"{timing['sequential_wall_s']:.2f} s: speed-up {timing['speedup']:.2f}x")
            print(line)
        if out_dir is not None:
            print(f"outputs written to {out_dir}")
    return 0 if all_ok else EXIT_NOT_CONVERGED
