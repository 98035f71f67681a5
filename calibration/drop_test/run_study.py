"""The drop-test calibration study: recovered vs true e_n on independent synthetic records.

Regenerate everything with one command (from the repository root):

    python calibration/drop_test/run_study.py            # full grid + coverage trials
    python calibration/drop_test/run_study.py --quick    # a smaller run (smoke test), to quick/

Records come from diffdem.calibrate.drop.synthetic (scipy solve_ivp of the Hertz-Tsuji contact, not
diffdem's integrator), with a random sampling phase, 5 ms before the release, a sensor offset and
white noise. Two sensor settings (the issue's floors): 1 MHz with 0.1 N noise (|error| <= 0.005)
and 250 kHz with 0.3 N noise (|error| <= 0.01). Fits go through diffdem's own path
(prepare -> one vmapped, jitted fit per group), starting from e = 0.6 for the grid, from a
random start in [0.2, 0.95] for the coverage trials, and from six starts across [0.2, 0.95] for
three records (e = 0.3, 0.68, 0.95) to show that the start does not change the answer; ten
records of the no-tension (clamped) variant check that its fit returns its own e_n.

Writes, beside this script: results.csv (one row per fit), coverage.csv, summary.json (floors,
coverage, machine, command) and recovered_vs_true.png; records/ keeps a few of the records used
(all are regenerated bit for bit from records/specs.csv: generator parameters and seeds).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
OUT = HERE  # where results go; --quick writes to quick/ (git-ignored) so it never replaces them
SENSORS = {"1MHz": (1e6, 0.1, 0.005), "250kHz": (250e3, 0.3, 0.01)}


def machine() -> dict:
    from diffdem.provenance import provenance

    info = provenance()
    return {**info["machine"], **info["versions"]}


def impacts_for(e: float, sensor: str) -> int:
    # at e = 0.3 the third rebound (~6 % of the first peak) drowns in 0.3 N of noise at 250 kHz
    return 2 if e < 0.4 and sensor == "250kHz" else 3


def build(specs, sensor: str):
    """Plans for the specs (list of dicts with e, radius, height, seed, start, tension)."""
    from diffdem.calibrate.drop.plan import plan_record
    from diffdem.calibrate.drop.synthetic import SyntheticDrop, make_record
    from diffdem.config import parse_drop_config
    from diffdem.io.records import Record
    from diffdem.scenes.drop import DropSetup

    rate, noise, _ = SENSORS[sensor]
    plans, syns = [], []
    for sp in specs:
        rng = np.random.default_rng(sp["seed"] + 7919)
        syn = SyntheticDrop(restitution=sp["e"], radius=sp["radius"], drop_height=sp["height"],
                            tension=sp["tension"], impacts=impacts_for(sp["e"], sensor) + 1,
                            sample_rate=rate, noise=noise, offset=float(rng.uniform(-0.5, 0.5)))
        t, f, _truth = make_record(syn, seed=sp["seed"])
        cfg = parse_drop_config({"ball": {"radius": sp["radius"]},
                                 "test": {"drop_height": sp["height"],
                                          "impacts": impacts_for(sp["e"], sensor)},
                                 "contact": {"tension": sp["tension"]}}, f"<synthetic {sp}>")
        setup = DropSetup(impacts=impacts_for(sp["e"], sensor), tension=sp["tension"])
        # the release height is "known" to 10 % and off by a random few percent
        tol = 0.1 * sp["height"]
        cfg = type(cfg)(cfg.params.replace(drop_height=sp["height"] * sp["height_bias"]),
                        cfg.setup, cfg.data, cfg.fit, cfg.source)
        plans.append(plan_record(cfg, Record(t, f, f"synthetic seed {sp['seed']}"), setup,
                                 sp["start"], tol))
        syns.append((syn, t, f))
    return plans, syns


def fit_group(specs, sensor):
    from diffdem.calibrate.drop.plan import run_plans, summary

    plans, syns = build(specs, sensor)
    outs, wall = run_plans(plans, batch=True)
    rows = []
    for sp, p, o in zip(specs, plans, outs, strict=True):
        r = summary(p, o)
        e_fit = r["e_n_last_iterate"]
        rows.append({**sp, "sensor": sensor, "e_fit": e_fit, "error": e_fit - sp["e"],
                     "std": r["e_n_std_statistical"] if r["e_n_std"] is None else r["e_n_std"],
                     "std_stat": r["e_n_std_statistical"], "std_num": r["e_n_std_numerical"],
                     "converged": r["converged"], "chi2_red": r["chi2_red"],
                     "modulus_fitted": r["nuisance"]["modulus_factor"]["fitted"],
                     "iterations": r["iterations"]})
    return rows, syns, wall


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small grid and few trials")
    ap.add_argument("--trials", type=int, default=24, help="coverage trials per e and sensor")
    ap.add_argument("--redraw", action="store_true",
                    help="only redraw the figure and results.md from the last run's files")
    args = ap.parse_args(argv)
    global OUT
    if args.quick:
        OUT = HERE / "quick"
        OUT.mkdir(exist_ok=True)
    if args.redraw:
        return from_files()
    t_start = time.time()
    rng = np.random.default_rng(2015)

    es = [0.3, 0.5, 0.68, 0.85, 0.95] if not args.quick else [0.3, 0.68, 0.95]
    radii = [2.5e-3, 3.0e-3, 4.0e-3] if not args.quick else [3.0e-3]
    heights = [0.010, 0.020] if not args.quick else [0.010]
    grid = [{"kind": "grid", "e": e, "radius": r, "height": h, "seed": 100 + i,
             "start": 0.6, "tension": "allow", "height_bias": 1.0 + rng.uniform(-0.03, 0.03)}
            for i, (e, r, h) in enumerate((e, r, h) for e in es for r in radii for h in heights)]
    trials = 6 if args.quick else args.trials
    cov_es = [0.4, 0.68, 0.9] if not args.quick else [0.68]
    cover = [{"kind": "coverage", "e": e, "radius": 3.0e-3, "height": 0.010,
              "seed": 1000 + 100 * j + k, "start": float(rng.uniform(0.2, 0.95)),
              "tension": "allow", "height_bias": 1.0 + rng.uniform(-0.03, 0.03)}
             for j, e in enumerate(cov_es) for k in range(trials)]

    # the same record fitted from starts across [0.2, 0.95]: one optimum, whatever the start
    start_es = [0.3, 0.68, 0.95] if not args.quick else [0.68]
    start_grid = [0.2, 0.35, 0.5, 0.65, 0.8, 0.95] if not args.quick else [0.2, 0.95]
    starts = [{"kind": "starts", "e": e, "radius": 3.0e-3, "height": 0.010, "seed": 2000 + j,
               "start": s0, "tension": "allow", "height_bias": hb}
              for j, (e, hb) in enumerate((e, 1.0 + rng.uniform(-0.03, 0.03)) for e in start_es)
              for s0 in start_grid]

    # the no-tension variant (normal force clamped at zero, as in Yade): its own e_n
    clamp_es = [0.3, 0.5, 0.68, 0.85, 0.95] if not args.quick else [0.68]
    clamp = [{"kind": "clamp", "e": e, "radius": 3.0e-3, "height": h, "seed": 3000 + i,
              "start": 0.6, "tension": "clamp", "height_bias": 1.0 + rng.uniform(-0.03, 0.03)}
             for i, (e, h) in enumerate((e, h) for e in clamp_es for h in (0.010, 0.020))]

    rows, walls = [], {}
    kept = []
    for sensor in SENSORS:
        for kind, specs in (("grid", grid), ("coverage", cover), ("starts", starts),
                            ("clamp", clamp)):
            for n_imp in sorted({impacts_for(s["e"], sensor) for s in specs}):
                group = [s for s in specs if impacts_for(s["e"], sensor) == n_imp]
                out, syns, wall = fit_group(group, sensor)
                rows += out
                walls[f"{kind} {sensor} impacts={n_imp} ({len(group)} records)"] = wall
                if kind == "grid" and sensor == "250kHz":
                    kept += [(s, syn) for s, syn in zip(group, syns, strict=True)
                             if s["radius"] == 3.0e-3 and s["height"] == 0.010]
                print(f"{kind} {sensor} impacts={n_imp}: {len(group)} fits in {wall:.1f} s",
                      flush=True)

    # the records: a few kept as files, all reproducible from their specs
    rec_dir = OUT / "records"
    rec_dir.mkdir(exist_ok=True)
    from diffdem.calibrate.drop.synthetic import write_csv

    for sp, (_syn, t, f) in kept:
        write_csv(rec_dir / f"grid_e{sp['e']:.2f}_250kHz_seed{sp['seed']}.csv.gz", t, f,
                  digits=5)
    with (rec_dir / "specs.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["kind", "sensor", "seed", "e", "radius", "height_true", "height_config",
                    "start", "tension", "generator"])
        for r in rows:
            w.writerow([r["kind"], r["sensor"], r["seed"], r["e"], r["radius"], r["height"],
                        r["height"] * r["height_bias"], r["start"], r["tension"],
                        "diffdem.calibrate.drop.synthetic.SyntheticDrop(sample_rate, noise per "
                        "sensor; offset uniform(-0.5,0.5) from seed+7919)"])

    keys = ["kind", "sensor", "e", "radius", "height", "height_bias", "seed", "start", "e_fit",
            "error", "std", "std_stat", "std_num", "converged", "chi2_red", "modulus_fitted",
            "iterations"]
    with (OUT / "results.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)

    summary = {"command": "python " + " ".join([str(Path(sys.argv[0]))] + sys.argv[1:]),
               "machine": machine(), "wall_s": time.time() - t_start, "fit_wall_s": walls,
               "synthetic_defaults": asdict(__import__("diffdem.calibrate.drop.synthetic",
                                                       fromlist=["SyntheticDrop"]).SyntheticDrop()),
               "sensors": {}}
    for sensor, (_rate, _noise, floor) in SENSORS.items():
        g = [r for r in rows if r["sensor"] == sensor and r["kind"] == "grid"]
        c = [r for r in rows if r["sensor"] == sensor and r["kind"] == "coverage"]
        err = np.array([abs(r["error"]) for r in g])
        z = np.array([abs(r["error"]) / r["std"] for r in c])
        summary["sensors"][sensor] = {
            "floor": floor, "grid_fits": len(g), "grid_converged": sum(r["converged"] for r in g),
            "grid_max_abs_error": float(err.max()), "grid_within_floor": int((err <= floor).sum()),
            "coverage_trials": len(c), "coverage_converged": sum(r["converged"] for r in c),
            "coverage_2sigma": float(np.mean(z <= 2.0)), "coverage_1sigma": float(np.mean(z <= 1)),
            "coverage_max_abs_error": float(max(abs(r["error"]) for r in c)),
            "median_std": float(np.median([r["std"] for r in c])),
        }
        st = [r for r in rows if r["sensor"] == sensor and r["kind"] == "starts"]
        spread, ratio = 0.0, 0.0
        for seed in sorted({r["seed"] for r in st}):
            es_ = [r["e_fit"] for r in st if r["seed"] == seed and r["converged"]]
            sd_ = [r["std"] for r in st if r["seed"] == seed and r["converged"]]
            if len(es_) > 1:
                spread = max(spread, max(es_) - min(es_))
                ratio = max(ratio, (max(es_) - min(es_)) / min(sd_))
        cl = [r for r in rows if r["sensor"] == sensor and r["kind"] == "clamp"]
        summary["sensors"][sensor].update({
            "clamp_fits": len(cl), "clamp_converged": sum(r["converged"] for r in cl),
            "clamp_max_abs_error": max((abs(r["error"]) for r in cl), default=float("nan")),
            "clamp_within_2sigma": sum(abs(r["error"]) <= 2 * r["std"] for r in cl),
            "start_fits": len(st), "start_converged": sum(r["converged"] for r in st),
            "start_max_spread_e": spread, "start_max_spread_over_sigma": ratio})
    (OUT / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    plot(rows)
    table(rows, summary)
    print(json.dumps(summary["sensors"], indent=2))
    print(f"study done in {time.time() - t_start:.0f} s")


def table(rows, summary):
    """results.md: per-sensor floors and coverage, then the grid row by row."""
    lines = ["# Drop-test calibration study (written by run_study.py)", "",
             f"Command: `{summary['command']}`  ", f"Machine: {summary['machine']['platform']}, "
             f"{summary['machine']['cpu']}  ", "",
             "Non-converged fits report no e_n (the CLI exits 4); their last iterates are in "
             "results.csv and in the all-fits columns.", "",
             "| sensor | floor | grid fits | converged | max abs error, converged | "
             "max abs error, all | coverage trials | converged | within 2 sigma, converged | "
             "within 2 sigma, all | within 1 sigma, all | median sigma |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for sensor, s in summary["sensors"].items():
        g = [r for r in rows if r["sensor"] == sensor and r["kind"] == "grid" and r["converged"]]
        c = [r for r in rows if r["sensor"] == sensor and r["kind"] == "coverage"
             and r["converged"]]
        g_err = max(abs(r["error"]) for r in g) if g else float("nan")
        c_cov = np.mean([abs(r["error"]) <= 2 * r["std"] for r in c]) if c else float("nan")
        lines.append(f"| {sensor} | {s['floor']} | {s['grid_fits']} | {s['grid_converged']} | "
                     f"{g_err:.2e} | {s['grid_max_abs_error']:.2e} | {s['coverage_trials']} | "
                     f"{s['coverage_converged']} | {c_cov:.1%} | {s['coverage_2sigma']:.1%} | "
                     f"{s['coverage_1sigma']:.1%} | {s['median_std']:.2e} |")
    lines += ["", "Same record from starts 0.2 ... 0.95 (kind 'starts' in results.csv):", "",
              "| sensor | fits | converged | largest spread of e over starts | "
              "... in units of sigma |", "|---|---|---|---|---|"]
    for sensor, s in summary["sensors"].items():
        if "start_fits" in s:
            lines.append(f"| {sensor} | {s['start_fits']} | {s['start_converged']} | "
                         f"{s['start_max_spread_e']:.2e} | "
                         f"{s['start_max_spread_over_sigma']:.3f} |")
    lines += ["", "No-tension variant (clamped normal force, kind 'clamp'; e = 0.3 ... 0.95, "
              "h = 10 and 20 mm):", "",
              "| sensor | fits | converged | max abs error | within 2 sigma |",
              "|---|---|---|---|---|"]
    for sensor, s in summary["sensors"].items():
        if "clamp_fits" in s:
            lines.append(f"| {sensor} | {s['clamp_fits']} | {s['clamp_converged']} | "
                         f"{s['clamp_max_abs_error']:.2e} | {s['clamp_within_2sigma']} |")
    lines += ["", "| sensor | e true | radius [mm] | height [mm] | e fitted | error | sigma | "
              "converged | chi2_red |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["kind"] != "grid":
            continue
        lines.append(f"| {r['sensor']} | {r['e']} | {r['radius'] * 1e3:g} | "
                     f"{r['height'] * 1e3:g} | {r['e_fit']:.6f} | {r['error']:+.2e} | "
                     f"{r['std']:.2e} | {r['converged']} | {r['chi2_red']:.2f} |")
    (OUT / "results.md").write_text("\n".join(lines) + "\n")


def from_files():
    """Redraw the figure and results.md from results.csv and summary.json (no fitting)."""
    def parse(v):
        for f in (int, float):
            try:
                return f(v)
            except ValueError:
                pass
        return {"True": True, "False": False}.get(v, v)

    with (OUT / "results.csv").open() as fh:
        rows = [{k: parse(v) for k, v in r.items()} for r in csv.DictReader(fh)]
    summary = json.loads((OUT / "summary.json").read_text())
    plot(rows)
    table(rows, summary)


def plot(rows):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    for sensor, mk in zip(SENSORS, ("o", "s"), strict=True):
        g = [r for r in rows if r["sensor"] == sensor and r["kind"] == "grid"]
        ok = [r for r in g if r["converged"]]
        bad = [r for r in g if not r["converged"]]
        axes[0].plot([r["e"] for r in ok], [r["e_fit"] for r in ok], mk, mfc="none",
                     label=f"{sensor} converged")
        axes[0].plot([r["e"] for r in bad], [r["e_fit"] for r in bad], "x", ms=7,
                     label=f"{sensor} NOT converged (no e_n reported)")
        shift = 0.004 if sensor == "250kHz" else -0.004
        axes[1].errorbar([r["e"] + shift for r in ok], [r["e_fit"] - r["e"] for r in ok],
                         yerr=[r["std"] for r in ok], fmt=mk, mfc="none", label=sensor, ms=4)
        c = [r for r in rows if r["sensor"] == sensor and r["kind"] == "coverage"
             and r["converged"]]
        z = np.array([r["error"] / r["std"] for r in c])
        axes[2].hist(z, bins=np.linspace(-4, 4, 33), histtype="step", label=sensor)
    axes[0].plot([0.25, 1.0], [0.25, 1.0], "k-", lw=0.6)
    axes[0].set(xlabel="true e_n", ylabel="fitted e_n", title="recovered vs true (grid)")
    axes[1].axhline(0, color="k", lw=0.6)
    axes[1].set(xlabel="true e_n", ylabel="fitted - true (with 1σ)",
                title="error over radii and heights (converged)")
    axes[1].set_yscale("symlog", linthresh=1e-5)
    axes[2].set(xlabel="(fitted - true) / σ", ylabel="trials", title="coverage trials (converged)")
    for ax in axes:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(OUT / "recovered_vs_true.png", dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
