"""Fits of drop records from real set-ups: a plate ringing on its sensor, a drifting and humming
baseline, and e that depends on the impact speed (issue 12's study).

Regenerate everything with one command (from the repository root):

    python calibration/drop_test/real_setups.py              # every group, to real_setups/
    python calibration/drop_test/real_setups.py --quick      # smoke test, to quick/real_setups/
    python calibration/drop_test/real_setups.py --groups drift_hum,speed   # some groups only
    python calibration/drop_test/real_setups.py --redraw     # tables and plot from partial.json
    python calibration/drop_test/real_setups.py --src-commit HEAD   # src/ as committed, not the
                                                                    # working tree's

Records come from diffdem.calibrate.drop.synthetic (scipy solve_ivp of the ball on a sprung plate,
not diffdem's integrator): 4 impacts generated, 3 fitted; 1 MHz and 0.1 N of white noise unless a
group says otherwise; a random sampling phase and a random sensor offset in [-0.5, 0.5] N. The drop
height is "known" to 10 %, as in run_study.py: the config's drop_height is the true one times a
random factor in [0.97, 1.03] and fit.height_tolerance is 10 % of it. Every record has its own seed
(results.csv lists it with every generator parameter, so any row can be regenerated with
``make_record(SyntheticDrop(...), seed)``). Fits go in-process through diffdem's own path
(plan_record -> run_plans -> summary) at the DEFAULT fit options (FitOptions are not changed); the
records of one group and one model are fitted by one run_plans call (one vmapped, jitted function
per set of equal static options).

Groups (``--groups`` takes the names before the colon; each group:model is one unit of work):

- sensor_grid:{mass-spring,auto,ideal} - resonance 20/40/60 kHz x damping ratio 0.01/0.03/0.1 x
  plate mass 10/20/50 g, e = 0.68, each record fitted with the sensor given in full, with no
  [sensor] table (auto) and with sensor.model = "ideal" (a rigid-sensor code's answer);
- coverage:mass-spring - 24 records of the reference set-up (40 kHz, zeta 0.03, 20 g), e uniform in
  [0.5, 0.9], sensor given: the fraction inside 2 sigma;
- drift_hum:auto - 250 kHz, drift 1-5 N/s and 0.1 N of 50 Hz hum (two 60 Hz records, one with 2nd
  and 3rd harmonics): e and the recovered drift and hum;
- speed:{constant,linear} - e(v) = e_0 + e_1 v, e_1 in {0.1, 0.2, -0.1} s/m, fitted with one e_n
  (it must be refused) and with the linear law (each impact's restitution against the truth).

Writes to real_setups/ beside this script: partial.json (each unit's rows as soon as it is fitted,
with the commit and the src/ changes it ran with; a run skips the units an unfinished run left
there, so a long run never loses work; once every unit is in, it is marked complete and the next
run refits; --fresh refits the selected units anyway), results.csv (one row per fit),
summary.json (per group and model: fits, converged, max |error|, 2-sigma coverage, refusals, floor
failures; machine, versions, commands), summary.md (tables written here) and real_setups.png.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
OUT = HERE / "real_setups"  # --quick: HERE / "quick" / "real_setups" (git-ignored)

E_GRID = 0.68
FREQS = (20e3, 40e3, 60e3)
ZETAS = (0.01, 0.03, 0.1)
MASSES = (0.010, 0.020, 0.050)
REFERENCE = dict(plate_mass=0.020, sensor_frequency=40e3, sensor_damping_ratio=0.03)
HEIGHT = 0.010
IMPACTS_FITTED = 3
IMPACTS_GENERATED = 4
HEIGHT_KNOWN = 0.10  # fit.height_tolerance as a fraction of the drop height
HEIGHT_BIAS = 0.03  # the config's height is off by a factor uniform in 1 +/- this

# the floors (tests/test_fit_real.py's, which are a drop-rig user's)
FLOOR_GIVEN = 0.005  # sensor given: |error| and inside 2 sigma
FLOOR_AUTO = 0.01  # sensor not described: within this or refused, never a confident wrong e_n
FLOOR_BASELINE = 0.01  # drift + hum at 250 kHz
FLOOR_PER_IMPACT = 0.005  # linear law: each impact's own restitution
COVERAGE_FLOOR = 0.90  # 2-sigma coverage below this fails (0.954 expected)

GROUPS = {
    "sensor_grid": ("mass-spring", "auto", "ideal"),
    "coverage": ("mass-spring",),
    "drift_hum": ("auto",),
    "speed": ("constant", "linear"),
}
GROUP_TEXT = {
    "sensor_grid": "sensor grid (1 MHz, 0.1 N, e = 0.68): 20/40/60 kHz x zeta 0.01/0.03/0.1 x "
                   "10/20/50 g",
    "coverage": "coverage: reference set-up (40 kHz, zeta 0.03, 20 g), sensor given, e uniform "
                "in [0.5, 0.9]",
    "drift_hum": "drift + mains hum (250 kHz, 0.1 N, ideal sensor, e = 0.68)",
    "speed": "speed-dependent e(v) = e_0 + e_1 v (1 MHz, 0.1 N, ideal sensor)",
}
MODEL_TEXT = {
    "mass-spring": 'sensor.model = "mass-spring" with plate_mass, stiffness and damping_ratio',
    "auto": "no [sensor] table (auto)",
    "ideal": 'sensor.model = "ideal"',
    "constant": 'contact.restitution_law = "constant" (no [sensor] table)',
    "linear": 'contact.restitution_law = "linear" (no [sensor] table)',
}


def offset_of(seed: int) -> float:
    return float(np.random.default_rng(seed + 7919).uniform(-0.5, 0.5))


def bias_of(seed: int) -> float:
    return 1.0 + float(np.random.default_rng(seed + 104729).uniform(-HEIGHT_BIAS, HEIGHT_BIAS))


def specs(group: str, quick: bool) -> list[dict]:
    """The records of a group: SyntheticDrop fields (besides the defaults) and a seed."""
    if group == "sensor_grid":
        grid = [(f, z, m) for f in FREQS for z in ZETAS for m in MASSES]
        if quick:
            grid = [(40e3, 0.03, 0.020), (20e3, 0.01, 0.050)]
        return [{"case": f"{f / 1e3:g}kHz_z{z:g}_{m * 1e3:g}g", "seed": 5000 + i,
                 "syn": dict(restitution=E_GRID, plate_mass=m, sensor_frequency=f,
                             sensor_damping_ratio=z)}
                for i, (f, z, m) in enumerate(grid)]
    if group == "coverage":
        n = 3 if quick else 24
        rng = np.random.default_rng(2026)
        es = rng.uniform(0.5, 0.9, size=n)
        return [{"case": f"reference_e{e:.3f}", "seed": 6000 + k,
                 "syn": dict(restitution=float(e), **REFERENCE)} for k, e in enumerate(es)]
    if group == "drift_hum":
        cases = [(1.0, 50.0, ()), (2.0, 50.0, ()), (3.0, 50.0, ()), (4.0, 50.0, ()),
                 (5.0, 50.0, ()), (2.0, 60.0, ()), (4.0, 60.0, ()), (3.0, 50.0, (0.05, 0.03))]
        if quick:
            cases = [cases[2], cases[-1]]
        return [{"case": f"drift{d:g}_hum{fh:g}Hz" + ("_harmonics" if h else ""),
                 "seed": 7000 + k,
                 "syn": dict(restitution=E_GRID, sample_rate=250e3, noise=0.1, drift=d,
                             hum_amplitude=0.1, hum_frequency=fh, hum_harmonics=h)}
                for k, (d, fh, h) in enumerate(cases)]
    if group == "speed":
        cases = [(0.60, 0.1), (0.65, 0.1), (0.55, 0.2), (0.60, 0.2), (0.72, -0.1), (0.78, -0.1)]
        if quick:
            cases = [(0.60, 0.2)]
        return [{"case": f"e0_{e0:g}_e1_{e1:+g}", "seed": 8000 + k,
                 "syn": dict(restitution=e0, restitution_slope=e1)}
                for k, (e0, e1) in enumerate(cases)]
    raise KeyError(group)


def sensor_table(model: str, syn: dict) -> dict | None:
    if model == "mass-spring":
        m, f = syn["plate_mass"], syn["sensor_frequency"]
        return {"model": "mass-spring", "plate_mass": m, "stiffness": m * (2 * math.pi * f) ** 2,
                "damping_ratio": syn["sensor_damping_ratio"]}
    if model == "ideal":
        return {"model": "ideal"}
    return None  # auto, and the law models: no [sensor] table


_RECORDS: dict = {}  # (SyntheticDrop, seed) -> record: the sensor grid fits each record 3 ways


def record_of(syn, seed: int):
    from diffdem.calibrate.drop.synthetic import make_record

    if (syn, seed) not in _RECORDS:
        _RECORDS[syn, seed] = make_record(syn, seed=seed)
    return _RECORDS[syn, seed]


def build(group: str, model: str, quick: bool):
    """(specs, plans, truths) of one unit."""
    from diffdem.calibrate.drop.plan import plan_record
    from diffdem.calibrate.drop.synthetic import SyntheticDrop
    from diffdem.config import parse_drop_config
    from diffdem.io.records import Record

    sps, plans, truths = [], [], []
    for sp in specs(group, quick):
        syn = SyntheticDrop(impacts=IMPACTS_GENERATED, offset=offset_of(sp["seed"]),
                            drop_height=HEIGHT, **sp["syn"])
        t, f, truth = record_of(syn, sp["seed"])
        bias = bias_of(sp["seed"])
        law = model if model in ("constant", "linear") else "constant"
        doc = {"test": {"impacts": IMPACTS_FITTED, "drop_height": HEIGHT * bias},
               "contact": {"restitution_law": law}}
        table = sensor_table(model, sp["syn"])
        if table is not None:
            doc["sensor"] = table
        cfg = parse_drop_config(doc, f"<real_setups {group} {sp['case']} seed {sp['seed']}>")
        plans.append(plan_record(cfg, Record(t, f, f"synthetic seed {sp['seed']}"), cfg.setup,
                                 0.6, HEIGHT_KNOWN * HEIGHT * bias))
        sps.append({**sp, "synthetic": syn, "height_bias": bias})
        truths.append({k: truth[k] for k in ("restitution_material", "restitution_ball", "v_in",
                                             "drift", "hum_frequency", "hum_amplitudes")})
    return sps, plans, truths


def row_of(group, model, sp, report, truth, wall, n_batch) -> dict:
    """One results row: the generator's parameters, the fit, its errors."""
    syn = asdict(sp["synthetic"])
    r = report
    e_true = float(syn["restitution"])
    e_fit = float(r["e_n_last_iterate"])
    e_std = float(r["e_n_std"] if r["e_n_std"] is not None else r["e_n_std_statistical"])
    err = e_fit - e_true
    row = {"group": group, "model_requested": model, "case": sp["case"], "seed": sp["seed"],
           **{f"gen_{k}": (list(v) if isinstance(v, tuple) else v) for k, v in syn.items()},
           "height_config": HEIGHT * sp["height_bias"], "height_tolerance": HEIGHT_KNOWN * HEIGHT
           * sp["height_bias"],
           "model_used": r["sensor"]["model"], "law": r["restitution_law"]["law"],
           "e_true": e_true, "e_fit": e_fit, "e_std": e_std, "converged": bool(r["converged"]),
           "chi2_red": float(r["chi2_red"]), "error": err, "abs_error": abs(err),
           "within_2sigma": bool(abs(err) <= 2 * e_std), "z": err / e_std if e_std > 0 else None,
           "wall_batch_s": wall, "fits_in_batch": n_batch, "wall_per_fit_s": wall / n_batch,
           "iterations": r["iterations"],
           "refusal": "; ".join(w[len("NOT CONVERGED: "):] for w in r["warnings"]
                                if w.startswith("NOT CONVERGED: ")),
           "ringing_found": bool(r["sensor"]["ringing"] and r["sensor"]["ringing"]["found"]),
           "ringing_frequency_Hz": (r["sensor"]["ringing"] or {}).get("frequency_Hz")}
    for k, imp in enumerate(r["impacts"]):
        row[f"impact{k + 1}_e"] = imp["restitution"]
        row[f"impact{k + 1}_e_std"] = imp["restitution_std"]
        row[f"impact{k + 1}_e_true"] = truth["restitution_material"][k]
        row[f"impact{k + 1}_error"] = imp["restitution"] - truth["restitution_material"][k]
        row[f"impact{k + 1}_source"] = imp["source"]
        row[f"impact{k + 1}_ball_ratio"] = imp["ball_rebound_ratio"]
        row[f"impact{k + 1}_ball_ratio_true"] = truth["restitution_ball"][k]
    if r["sensor"]["model"] == "mass-spring":
        s = r["sensor"]
        row.update(plate_mass_fit=s["plate_mass"]["value"], plate_mass_std=s["plate_mass"]["std"],
                   resonance_fit_Hz=s["resonance_Hz"],
                   damping_ratio_fit=s["sensor_damping_ratio"]["value"])
    bm = r["baseline_model"]
    if bm is not None:
        row.update(drift_fit=bm["drift_N_per_s"], drift_std=bm["drift_std_N_per_s"],
                   hum_frequency_fit=bm["hum_frequency_Hz"],
                   hum_amplitudes_fit=list(bm["hum_amplitudes_N"]),
                   hum_amplitudes_true=list(truth["hum_amplitudes"]))
    if r["restitution_law"]["law"] == "linear":
        nu = r["nuisance"]["restitution_slope"]
        row.update(e1_true=float(syn["restitution_slope"]), e1_fit=nu["value"], e1_std=nu["std"],
                   e1_error=nu["value"] - float(syn["restitution_slope"]))
    elif group == "speed":
        row["e1_true"] = float(syn["restitution_slope"])
    row["floor_ok"], row["floor"] = floor_of(group, model, row)
    return row


def floor_of(group: str, model: str, row: dict) -> tuple[bool, str]:
    """(passed?, the floor) of one fit."""
    err, conv = row["abs_error"], row["converged"]
    in3 = err <= 3 * row["e_std"]
    if group in ("sensor_grid", "coverage") and model == "mass-spring":
        # 2 sigma is judged over a unit (COVERAGE_FLOOR): one fit in 20 is outside by chance
        return (conv and err <= FLOOR_GIVEN and in3,
                f"converged, |error| <= {FLOOR_GIVEN} and inside 3 sigma; 2-sigma coverage >= "
                f"{COVERAGE_FLOOR:.0%}")
    if group == "sensor_grid":
        return (not conv or (err <= FLOOR_AUTO and in3),
                f"refused, or |error| <= {FLOOR_AUTO} and inside 3 sigma (never a confident "
                "wrong e_n)")
    if group == "drift_hum":
        d_ok = ("drift_fit" in row
                and abs(row["drift_fit"] - row["gen_drift"]) <= 5 * row["drift_std"] + 0.05)
        h_ok = (row.get("hum_frequency_fit") is not None and row["hum_amplitudes_fit"]
                and abs(row["hum_frequency_fit"] - row["gen_hum_frequency"]) <= 0.1
                and abs(row["hum_amplitudes_fit"][0] - row["gen_hum_amplitude"])
                <= 0.1 * row["gen_hum_amplitude"])
        return (conv and err <= FLOOR_BASELINE and d_ok and h_ok,
                f"converged, |error| <= {FLOOR_BASELINE}, drift within 5 sigma + 0.05 N/s, hum "
                "within 0.1 Hz and 10 % of its amplitude")
    if model == "constant":
        return (not conv, "refused (one e_n cannot describe e(v))")
    per = [abs(row[f"impact{k}_error"]) <= FLOOR_PER_IMPACT for k in range(1, IMPACTS_FITTED + 1)]
    e1 = abs(row["e1_error"]) <= 3 * row["e1_std"] + 0.02
    e0 = err <= 3 * row["e_std"] + 0.005
    return (conv and all(per) and e0 and e1,
            f"converged, each impact's restitution within {FLOOR_PER_IMPACT}, e_0 within "
            "3 sigma + 0.005, e_1 within 3 sigma + 0.02 s/m")


def git(*args) -> str:
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                              check=False).stdout.strip()
    except OSError:
        return ""


def run_unit(group: str, model: str, quick: bool) -> dict:
    from diffdem.calibrate.drop.plan import run_plans, summary

    t0 = time.time()
    sps, plans, truths = build(group, model, quick)
    prep_s = time.time() - t0
    outs, wall = run_plans(plans, batch=True)
    rows = [row_of(group, model, sp, summary(p, o), tr, wall, len(plans))
            for sp, p, o, tr in zip(sps, plans, outs, truths, strict=True)]
    return {"rows": rows, "fit_wall_s": wall, "prepare_s": prep_s, **code_state(),
            "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "command": command()}


def code_state() -> dict:
    """Which diffdem the fits ran: a commit's src/ (--src-commit), or the working tree's."""
    import diffdem

    src = Path(diffdem.__file__).resolve().parents[1]
    commit = os.environ.get(SRC_ENV)
    if commit:
        if src == ROOT / "src":
            raise RuntimeError(f"{SRC_ENV} is set but diffdem was imported from {src}")
        return {"commit": commit, "commit_subject": git("log", "-1", "--format=%s", commit),
                "src": f"src/ of commit {commit} (git archive)", "src_uncommitted": []}
    return {"commit": git("rev-parse", "HEAD"), "commit_subject": git("log", "-1", "--format=%s"),
            "src": str(src), "src_uncommitted": git("status", "--porcelain", "src").splitlines()}


SRC_ENV = "REAL_SETUPS_SRC_COMMIT"


def with_src_commit(rev: str, argv: list[str]) -> int:
    """Run this script again with src/ of commit ``rev`` first on PYTHONPATH."""
    commit = git("rev-parse", "--verify", f"{rev}^{{commit}}")
    if not commit:
        raise SystemExit(f"real_setups.py: --src-commit {rev}: not a commit")
    tmp = Path(tempfile.mkdtemp(prefix=f"real_setups_{commit[:9]}_"))
    archive = subprocess.run(["git", "archive", commit, "src"], cwd=ROOT, capture_output=True,
                             check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tmp)], input=archive, check=True)
    env = {**os.environ, SRC_ENV: commit,
           "PYTHONPATH": os.pathsep.join([str(tmp / "src")]
                                         + [p for p in [os.environ.get("PYTHONPATH")] if p])}
    print(f"fitting with src/ of {commit[:9]} ({tmp / 'src'})", flush=True)
    return subprocess.run([sys.executable, sys.argv[0], *argv], env=env,
                          check=False).returncode


def command() -> str:
    return "python " + " ".join([str(Path(sys.argv[0]))] + sys.argv[1:])


def load_partial() -> dict:
    path = OUT / "partial.json"
    return json.loads(path.read_text()) if path.exists() else {"units": {}}


def save_partial(partial: dict):
    tmp = OUT / "partial.json.tmp"
    tmp.write_text(json.dumps(partial, indent=1, default=float) + "\n")
    tmp.replace(OUT / "partial.json")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a few records per group, to quick/")
    ap.add_argument("--groups", default=",".join(GROUPS),
                    help=f"comma-separated groups (of {', '.join(GROUPS)}), or group:model units")
    ap.add_argument("--fresh", action="store_true", help="refit the selected units even if "
                    "partial.json holds them")
    ap.add_argument("--redraw", action="store_true", help="only rewrite results.csv, summary.json, "
                    "summary.md and the plot from partial.json")
    ap.add_argument("--src-commit", metavar="REV",
                    help="fit with src/ as committed at REV (extracted to a temporary folder, "
                         "first on PYTHONPATH) instead of the working tree's src/, which may hold "
                         "someone's unfinished edits; each unit records the code it ran")
    args = ap.parse_args(argv)
    if args.src_commit and not os.environ.get(SRC_ENV):
        return with_src_commit(args.src_commit, sys.argv[1:] if argv is None else argv)
    global OUT
    if args.quick:
        OUT = HERE / "quick" / "real_setups"
    OUT.mkdir(parents=True, exist_ok=True)
    units = []
    for name in args.groups.split(","):
        name = name.strip()
        group, _, model = name.partition(":")
        if group not in GROUPS or (model and model not in GROUPS[group]):
            ap.error(f"unknown group {name!r} (groups: {', '.join(GROUPS)}; models: {GROUPS})")
        units += [(group, m) for m in ([model] if model else GROUPS[group])]
    partial = load_partial()
    if partial.get("complete") and not args.redraw:
        # a finished run's results are refitted, not skipped; kept aside until they are, so an
        # interrupted refit still resumes
        keys = [f"{g}:{m}" for g, m in units]
        print(f"partial.json holds a finished run: refitting {', '.join(keys)}", flush=True)
        partial["previous"] = {k: partial["units"].pop(k) for k in keys if k in partial["units"]}
        partial["complete"] = False
        save_partial(partial)
    if not args.redraw:
        for group, model in units:
            key = f"{group}:{model}"
            if key in partial["units"] and not args.fresh:
                print(f"{key}: in partial.json ({partial['units'][key]['utc']}), skipped",
                      flush=True)
                continue
            print(f"{key}: fitting ...", flush=True)
            partial["units"][key] = run_unit(group, model, args.quick)
            save_partial(partial)
            u = partial["units"][key]
            print(f"{key}: {len(u['rows'])} fits in {u['fit_wall_s']:.1f} s (records "
                  f"{u['prepare_s']:.1f} s), {sum(r['converged'] for r in u['rows'])} converged",
                  flush=True)
    if all(f"{g}:{m}" in partial["units"] for g, ms in GROUPS.items() for m in ms):
        partial["complete"] = True  # the next run refits instead of skipping
        partial.pop("previous", None)
        save_partial(partial)
    write_outputs(partial, args.quick)


def stats(rows: list[dict]) -> dict:
    conv = [r for r in rows if r["converged"]]
    return {
        "fits": len(rows), "converged": len(conv), "refused": len(rows) - len(conv),
        "max_abs_error_converged": max((r["abs_error"] for r in conv), default=None),
        "max_abs_error_all": max((r["abs_error"] for r in rows), default=None),
        "coverage_2sigma_converged": (float(np.mean([r["within_2sigma"] for r in conv]))
                                      if conv else None),
        "coverage_1sigma_converged": (float(np.mean([abs(r["z"]) <= 1 for r in conv
                                                     if r["z"] is not None]))
                                      if conv else None),
        "median_std_converged": float(np.median([r["e_std"] for r in conv])) if conv else None,
        "per_impact_max_abs_error_converged": max(
            (abs(r[f"impact{k}_error"]) for r in conv for k in range(1, IMPACTS_FITTED + 1)),
            default=None),
        "floor_failures": [{"case": r["case"], "seed": r["seed"], "e_fit": r["e_fit"],
                            "error": r["error"], "e_std": r["e_std"], "converged": r["converged"],
                            "chi2_red": r["chi2_red"], "refusal": r["refusal"]}
                           for r in rows if not r["floor_ok"]],
        "floor": rows[0]["floor"] if rows else None,
        "coverage_floor_ok": (None if not conv or rows[0]["model_requested"] != "mass-spring"
                              else float(np.mean([r["within_2sigma"] for r in conv]))
                              >= COVERAGE_FLOOR),
        "fit_wall_s": rows[0]["wall_batch_s"] if rows else None,
        "models_used": {m: sum(r["model_used"] == m for r in rows)
                        for m in sorted({r["model_used"] for r in rows})},
    }


def write_outputs(partial: dict, quick: bool):
    from diffdem.calibrate.drop.synthetic import SyntheticDrop
    from diffdem.provenance import provenance

    order = [f"{g}:{m}" for g, ms in GROUPS.items() for m in ms]
    units = dict(sorted(partial["units"].items(),
                        key=lambda kv: order.index(kv[0]) if kv[0] in order else len(order)))
    for key, u in units.items():  # the floors as this script states them (also on --redraw)
        for r in u["rows"]:
            r["floor_ok"], r["floor"] = floor_of(*key.split(":"), r)
    rows = [r for u in units.values() for r in u["rows"]]
    if not rows:
        print("no results yet")
        return
    keys = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with (OUT / "results.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: (json.dumps(v) if isinstance(v, list) else v) for k, v in r.items()})
    info = provenance()
    summary = {
        "command": command(),  # what wrote these files; the fits' commands are below
        "fit_commands": list(dict.fromkeys(_rel(u["command"]) for u in units.values())),
        "quick": quick,
        "machine": {**info["machine"], **info["versions"]}, "utc": info["utc"],
        "fit_options": "defaults (diffdem.calibrate.drop.fit.FitOptions: steps 4000, feature "
                       "steps 1000, 30 + 30 iterations); start 0.6",
        "records": f"{IMPACTS_GENERATED} impacts generated, {IMPACTS_FITTED} fitted; drop "
                   f"height {HEIGHT * 1e3:g} mm known to {HEIGHT_KNOWN:.0%} (config off by a "
                   f"factor uniform in 1 +/- {HEIGHT_BIAS}); offset uniform in [-0.5, 0.5] N",
        "synthetic_defaults": asdict(SyntheticDrop()),
        "units": {}, "groups_missing": [f"{g}:{m}" for g, ms in GROUPS.items() for m in ms
                                        if f"{g}:{m}" not in units],
    }
    for key, u in units.items():
        group, model = key.split(":")
        s = stats(u["rows"])
        s.update(commit=u["commit"], commit_subject=u["commit_subject"], src=u.get("src", ""),
                 src_uncommitted=u["src_uncommitted"], utc=u["utc"], command=_rel(u["command"]),
                 fit_wall_s=u["fit_wall_s"], prepare_s=u["prepare_s"],
                 group_text=GROUP_TEXT[group], model_text=MODEL_TEXT[model])
        if group == "drift_hum":
            s["drift_max_abs_error"] = max(abs(r["drift_fit"] - r["gen_drift"]) for r in u["rows"])
            s["hum_frequency_max_abs_error"] = max(
                abs((r["hum_frequency_fit"] or 0.0) - r["gen_hum_frequency"]) for r in u["rows"])
        if group == "speed":
            s["per_impact_max_abs_error"] = max(abs(r[f"impact{k}_error"]) for r in u["rows"]
                                                for k in range(1, IMPACTS_FITTED + 1))
            if model == "linear":
                s["e1_max_abs_error"] = max(abs(r["e1_error"]) for r in u["rows"])
        if group == "sensor_grid" and model == "ideal":
            s["note"] = ("e_fit is e_n_last_iterate (an ideal-sensor fit of a ringing record "
                         "reports no e_n when refused): the error a rigid-sensor code would make")
        summary["units"][key] = s
    (OUT / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    table(rows, summary)
    plot(rows)
    print(json.dumps({k: {kk: v[kk] for kk in ("fits", "converged", "max_abs_error_converged",
                                                 "coverage_2sigma_converged", "refused")}
                      for k, v in summary["units"].items()}, indent=1))
    print(f"written to {OUT}")


def _rel(cmd: str) -> str:
    return cmd.replace(str(ROOT) + os.sep, "")


def _f(x, fmt=".2e"):
    return "-" if x is None else format(x, fmt)


def table(rows, summary):
    lines = ["# Fits of drop records from real set-ups (written by real_setups.py)", "",
             "Fitted by: " + "; ".join(f"`{c}`" for c in summary["fit_commands"])
             + f"; written by `{summary['command']}`  ",
             f"Machine: {summary['machine']['platform']}, {summary['machine']['cpu']}, "
             f"{summary['machine']['cpu_count']} cores, jax {summary['machine']['jax']}  ",
             f"Fit options: {summary['fit_options']}  ", f"Records: {summary['records']}  ",
             "Wall time of the units (records, preparation and fits): "
             f"{sum(u['fit_wall_s'] + u['prepare_s'] for u in summary['units'].values()):.0f} s",
             ""]
    if summary["groups_missing"]:
        lines += ["**Not run yet:** " + ", ".join(summary["groups_missing"]), ""]
    lines += ["Errors are e_fit - e_true with e_fit the last iterate; a refused fit (converged "
              "False) reports no e_n in the CLI (exit 4). Coverage is over the converged fits; "
              "a floor failure is a fit that misses its group's floor (listed below).", "",
              "| group | model | fits | converged | refused | max abs error, converged | "
              "max abs error, all | within 2 sigma, converged | median sigma | "
              "max abs per-impact error, converged | floor | floor failures | fit wall [s] |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for key, s in summary["units"].items():
        g, m = key.split(":")
        lines.append(f"| {g} | {m} | {s['fits']} | {s['converged']} | {s['refused']} | "
                     f"{_f(s['max_abs_error_converged'])} | {_f(s['max_abs_error_all'])} | "
                     f"{_f(s['coverage_2sigma_converged'], '.1%')} | "
                     f"{_f(s['median_std_converged'])} | "
                     f"{_f(s['per_impact_max_abs_error_converged'])} | {s['floor']} | "
                     f"{len(s['floor_failures'])}"
                     + (" + 2-sigma coverage below the floor" if s["coverage_floor_ok"] is False
                        else "") + f" | {s['fit_wall_s']:.0f} |")
    lines += ["", "What each model is: "
              + "; ".join(f"**{m}**: {t}" for m, t in MODEL_TEXT.items()) + ".", "",
              "Code each unit ran with:", "",
              "| unit | commit | subject | src/ imported | uncommitted src/ files | when |",
              "|---|---|---|---|---|---|"]
    for key, s in summary["units"].items():
        src = "commit's (git archive)" if "archive" in s["src"] else "working tree"
        lines.append(f"| {key} | {s['commit'][:9]} | {s['commit_subject'][:70]} | {src} | "
                     f"{', '.join(s['src_uncommitted']) or 'none'} | {s['utc']} |")

    def by(group, model):
        return {r["case"]: r for r in rows if r["group"] == group and r["model_requested"] == model}

    grid = {m: by("sensor_grid", m) for m in GROUPS["sensor_grid"]}
    ideal = list(grid["ideal"].values())
    if ideal:
        gap = [abs(r["error"] - (r["impact1_ball_ratio_true"] - r["e_true"])) for r in ideal]
        lines += ["", f"The ideal-sensor fits: {sum(not r['converged'] for r in ideal)} of "
                  f"{len(ideal)} refused, {sum('rings at' in r['refusal'] for r in ideal)} of "
                  "them naming the ringing. Their last iterate is close to the ball's rebound "
                  "ratio (the plate keeps part of the energy), not the material's e: "
                  "|last iterate - ball's first rebound ratio| has median "
                  f"{np.median(gap):.1e} and maximum {max(gap):.1e}, against the error it would "
                  f"have made, median {np.median([r['abs_error'] for r in ideal]):.1e} and "
                  f"maximum {max(r['abs_error'] for r in ideal):.1e}."]
    if any(grid.values()):
        cases = list(dict.fromkeys(c for m in grid.values() for c in m))
        lines += ["", "## Sensor grid, set-up by set-up", "",
                  "error = e_fit - 0.68 (sigma); x = refused. ideal: the last iterate and its "
                  "reduced chi^2, what a rigid-sensor code would report.", "",
                  "| f [kHz] | zeta | m_p [g] | given: error (sigma) | auto: model | "
                  "auto: error (sigma) | auto: plate mass [g] | ideal: error | ideal: chi2_red | "
                  "ball's rebound ratio - e (truth, impact 1) | ideal: refusal names the ringing |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for c in cases:
            gv, au, idl = (grid[m].get(c) for m in ("mass-spring", "auto", "ideal"))
            ref = next(r for r in (gv, au, idl) if r is not None)
            mass = au["plate_mass_fit"] * 1e3 if au and "plate_mass_fit" in au else None
            named = ("-" if not idl or idl["converged"] else
                     "yes" if "rings at" in idl["refusal"] else "no: " + idl["refusal"][:80])

            def cell(r):
                if r is None:
                    return "-"
                return (f"{r['error']:+.2e} ({r['e_std']:.1e})" + ("" if r["converged"]
                                                                    else " x"))

            lines.append(
                f"| {ref['gen_sensor_frequency'] / 1e3:g} | {ref['gen_sensor_damping_ratio']:g} | "
                f"{ref['gen_plate_mass'] * 1e3:g} | {cell(gv)} | "
                f"{au['model_used'] if au else '-'} | {cell(au)} | "
                f"{_f(mass, '.3g')} | "
                f"{_f(idl['error'], '+.2e') if idl else '-'}"
                f"{'' if not idl or idl['converged'] else ' x'} | "
                f"{_f(idl['chi2_red'], '.3g') if idl else '-'} | "
                f"{ref['impact1_ball_ratio_true'] - ref['e_true']:+.2e} | "
                f"{named} |")
    cov = by("coverage", "mass-spring")
    if cov:
        s = summary["units"]["coverage:mass-spring"]
        lines += ["", "## Coverage at the reference set-up (sensor given)", "",
                  f"{s['converged']} of {s['fits']} converged; inside 2 sigma: "
                  f"{_f(s['coverage_2sigma_converged'], '.1%')}; inside 1 sigma: "
                  f"{_f(s['coverage_1sigma_converged'], '.1%')}; max |error| "
                  f"{_f(s['max_abs_error_converged'])}.", ""]
    dh = by("drift_hum", "auto")
    if dh:
        lines += ["", "## Drift and hum (250 kHz)", "",
                  "| case | error | sigma | converged | drift true [N/s] | drift fitted (sigma) "
                  "| hum [Hz] true / fitted | hum amplitudes true / fitted [N] |",
                  "|---|---|---|---|---|---|---|---|"]
        for r in dh.values():
            amp_t = ", ".join(f"{a:g}" for a in r["hum_amplitudes_true"])
            amp_f = ", ".join(f"{a:.3f}" for a in r["hum_amplitudes_fit"])
            lines.append(f"| {r['case']} | {r['error']:+.2e} | {r['e_std']:.1e} | "
                         f"{r['converged']} | {r['gen_drift']:g} | {r['drift_fit']:.3f} "
                         f"({r['drift_std']:.2g}) | {r['gen_hum_frequency']:g} / "
                         f"{_f(r['hum_frequency_fit'], '.3f')} | {amp_t} / {amp_f} |")
    sp = {m: by("speed", m) for m in GROUPS["speed"]}
    if any(sp.values()):
        lines += ["", "## Speed-dependent e", "",
                  "Per-impact error: each impact's own restitution (from its flight times) less "
                  "the generator's restitution_material. For the constant law the e_0 column "
                  "compares its one e_n (last iterate) with e_0.", "",
                  "| case | law | converged | e_0 error (sigma) | e_1 true | e_1 fitted (sigma) | "
                  "impact 1 error | impact 2 error | impact 3 error | refused for |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for m, rs in sp.items():
            for r in rs.values():
                e1 = (f"{r['e1_fit']:+.4f} ({r['e1_std']:.1e})" if "e1_fit" in r else "-")
                lines.append(f"| {r['case']} | {m} | {r['converged']} | {r['error']:+.2e} "
                             f"({r['e_std']:.1e}) | {r['e1_true']:+g} | {e1} | "
                             + " | ".join(f"{r[f'impact{k}_error']:+.1e}"
                                          for k in range(1, IMPACTS_FITTED + 1))
                             + f" | {r['refusal'][:80] or '-'} |")
    fails = [(k, f) for k, s in summary["units"].items() for f in s["floor_failures"]]
    lines += ["", "## Floor failures", ""]
    if not fails:
        lines.append("None.")
    else:
        lines += ["Each is regenerated by `make_record(SyntheticDrop(...), seed)` with the "
                  "generator columns of its results.csv row.", "",
                  "| unit | case | seed | error | sigma | converged | chi2_red | refused for |",
                  "|---|---|---|---|---|---|---|---|"]
        for k, f in fails:
            lines.append(f"| {k} | {f['case']} | {f['seed']} | {f['error']:+.2e} | "
                         f"{f['e_std']:.1e} | {f['converged']} | {f['chi2_red']:.3g} | "
                         f"{(f['refusal'] or '-')[:120]} |")
    (OUT / "summary.md").write_text("\n".join(lines) + "\n")


def _limits(values, least=1e-4):
    top = 10 ** math.ceil(math.log10(max([least, *values])) + 0.2)
    return -top, top


def plot(rows):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(15, 9))
    marks = {"mass-spring": ("o", -0.25), "auto": ("s", 0.0), "ideal": ("^", 0.25),
             "constant": ("v", -0.15), "linear": ("D", 0.15)}

    def panel(ax, group, title):
        rs = [r for r in rows if r["group"] == group]
        cases = list(dict.fromkeys(r["case"] for r in rs))
        for m in GROUPS[group]:
            mk, dx = marks[m]
            sel = [r for r in rs if r["model_requested"] == m]
            for conv in (True, False):
                s = [r for r in sel if r["converged"] == conv]
                if not s:
                    continue
                # a refused fit's sigma means nothing: its last iterate is drawn without one
                ax.errorbar([cases.index(r["case"]) + dx for r in s], [r["error"] for r in s],
                            yerr=[r["e_std"] for r in s] if conv else None, fmt=mk, ms=5,
                            mfc=None if conv else "none", alpha=1.0 if conv else 0.6,
                            label=f"{m} {'converged' if conv else 'refused (last iterate)'}")
        ax.axhline(0, color="k", lw=0.6)
        ax.set_yscale("symlog", linthresh=1e-5)
        ax.set_ylim(*_limits([abs(r["error"]) + (r["e_std"] if r["converged"] else 0.0)
                              for r in rs]))
        ax.set_xticks(range(len(cases)))
        ax.set_xticklabels(cases, rotation=70, fontsize=6)
        ax.set(ylabel="e_fit - e_true (1 sigma bars)", title=title)
        if cases:
            ax.legend(fontsize=7)

    panel(axes[0, 0], "sensor_grid", "sensor grid (e = 0.68)")
    panel(axes[0, 1], "coverage", "coverage, reference set-up, sensor given")
    panel(axes[1, 0], "drift_hum", "drift + hum, 250 kHz")
    ax = axes[1, 1]
    rs = [r for r in rows if r["group"] == "speed"]
    cases = list(dict.fromkeys(r["case"] for r in rs))
    for m in GROUPS["speed"]:
        mk, dx = marks[m]
        sel = [r for r in rs if r["model_requested"] == m]
        for k in range(1, IMPACTS_FITTED + 1):
            s = [r for r in sel if r.get(f"impact{k}_error") is not None]
            if s:
                ax.errorbar([cases.index(r["case"]) + dx + 0.08 * (k - 2) for r in s],
                            [r[f"impact{k}_error"] for r in s],
                            yerr=[r[f"impact{k}_e_std"] for r in s], fmt=mk, ms=4,
                            mfc=None if k == 1 else "none",
                            label=f"{m} law, impact {k}" + ("" if m == "linear"
                                                            else " (fit refused)"))
    ax.axhline(0, color="k", lw=0.6)
    for y in (-FLOOR_PER_IMPACT, FLOOR_PER_IMPACT):
        ax.axhline(y, color="r", lw=0.6, ls=":")
    ax.set_yscale("symlog", linthresh=1e-4)
    ax.set_ylim(*_limits([abs(r[f"impact{k}_error"]) + r[f"impact{k}_e_std"] for r in rs
                          for k in range(1, IMPACTS_FITTED + 1)], 1e-3))
    ax.set_xticks(range(len(cases)))
    ax.set_xticklabels(cases, rotation=70, fontsize=6)
    ax.set(ylabel="impact's own e - truth (1 sigma bars)",
           title="e(v) = e_0 + e_1 v: each impact's restitution (dotted: floor)")
    if cases:
        ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(OUT / "real_setups.png", dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
