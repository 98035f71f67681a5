"""Calibrating the ceramic-steel friction from the bowl's mean force, jointly with e_n from the
drop record: first on synthetic measurements made by diffdem, then on the paper's -2.59 N.

    python calibration/bowl_friction/run.py [--summary-only]

1. **The paper's measurement**: ``diffdem calibrate friction.toml`` (the packaged drop record
   and the bowl's line in mu_cs through the runs in long/, the scene of scene.toml: 9.25
   revolutions, so that each run's standard error resolves the slope; a run whose file exists
   is read, not rerun) -> results/paper.json.
2. **Synthetic recovery**: each interior run (in order of mu_cs) is in turn the "measurement"
   (its mean F_n, its standard error as the measurement's sigma) and the line goes through its
   two neighbours; the fit should give back that run's mu_cs within its error bar, or say why
   it cannot (a slope not resolved, an extrapolation). The cases' TOMLs are written into
   cases/ from the run files -> results/synthetic_<value>.json.

The runs themselves take 15 to 25 minutes each on one core; to use both cores, run them first
as separate processes (the file names are calibrate's, ``long/contact.friction_cs_<v>.h5``)::

    python calibration/bowl_friction/run.py --make-run 0.1 &
    python calibration/bowl_friction/run.py --make-run 0.4 &

summary.md (written here, never by hand) holds both with the command, machine and versions.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
PARAMETER = "contact.friction_cs"
#: the bowl scene of every run (friction.toml and the synthetic cases name it)
SCENE = HERE / "scene.toml"


def _calibrate(toml: Path, out: Path) -> dict:
    from diffdem.calibrate.joint import calibrate, load
    from diffdem.provenance import provenance

    rep = calibrate(load(str(toml)))
    rep["provenance"] = provenance(sys.argv)
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(rep, indent=2, default=str) + "\n")
    return rep


def scene_text() -> str:
    from diffdem.config import load_bowl_config

    cfg = load_bowl_config(SCENE)
    run = cfg["run"]
    return (f"the paper's scene, stiffness x{run['stiffness_scale']:g}, rod at "
            f"{cfg['rod']['speed']:g} m/s, mean F_n over {run['window_start']:g}-"
            f"{run['window_end']:g} rev")


def run_files(paper: dict) -> list[dict]:
    return paper["bowl"]["runs"]


def synthetic_cases(paper: dict) -> list[tuple[dict, Path]]:
    """One TOML per interior run (in order of the parameter): its F_n +/- SE is the
    measurement, and the line goes through its two neighbours, so the check interpolates, as
    the fit on a measurement inside the runs would. (The response saturates in mu_cs; a line
    through all the others would test the line, not the fit.)"""
    runs = sorted(run_files(paper), key=lambda r: r["value"])
    cases = []
    (HERE / "cases").mkdir(exist_ok=True)
    for k in range(1, len(runs) - 1):
        r = runs[k]
        others = [os.path.relpath(Path(o["file"]).resolve(), HERE / "cases")
                  for o in (runs[k - 1], runs[k + 1])]
        toml = HERE / "cases" / f"synthetic_{r['value']:g}.toml"
        toml.write_text(
            "# written by calibration/bowl_friction/run.py from the run files: the run at "
            f"{PARAMETER} = {r['value']:g} is the measurement, its neighbours the line\n"
            f"[bowl]\nconfig = \"../{SCENE.name}\"\nparameter = \"{PARAMETER}\"\n"
            f"measured_F_n_N = {r['F_n_mean_N']!r}\nmeasured_sigma_N = {r['F_n_sem_N']!r}\n"
            "values = []\n"
            f"extra_runs = [{', '.join(json.dumps(str(o)) for o in others)}]\n")
        cases.append((r, toml))
    return cases


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--summary-only", action="store_true",
                    help="rewrite summary.md from results/")
    ap.add_argument("--make-run", type=float, metavar="MU_CS",
                    help="make (or resume) the bowl run at this mu_cs only, then stop")
    args = ap.parse_args(argv)
    results = HERE / "results"
    if args.make_run is not None:
        from diffdem.calibrate.joint import make_run

        make_run(SCENE, PARAMETER, args.make_run, HERE / "long")
        return
    if not args.summary_only:
        paper = _calibrate(HERE / "friction.toml", results / "paper.json")
        paper["reach"] = reach(paper["bowl"])  # what the runs say of the measurement
        (results / "paper.json").write_text(json.dumps(paper, indent=2, default=str) + "\n")
        for stale in [*results.glob("synthetic_*.json"), *(HERE / "cases").glob("*.toml")]:
            stale.unlink()  # cases of an earlier set of runs
        for r, toml in synthetic_cases(paper):
            _calibrate(toml, results / f"synthetic_{r['value']:g}.json")
    write_summary(results)


def _value(rep: dict) -> str:
    p = rep["parameters"][PARAMETER]
    if p["value"] is not None:
        return f"{p['value']:.6g} ± {p['std']:.2g}"
    return f"no value (last iterate {p['last_iterate']:.3g})"


def reach(b: dict) -> str:
    """Where the measured mean lies against the runs: their range of F_n, where it levels off,
    and the runs within one combined sigma of it (how far beyond the runs it lies, when it
    does, is the fit's own reason: calibrate.bowl.levelled_off)."""
    runs = sorted(b["runs"], key=lambda r: r["F_n_mean_N"])
    m, s = b["measured_F_n_N"], b["measured_sigma_N"]
    lo, hi = runs[0], runs[-1]  # most negative, least negative
    parts = [f"The runs' mean forces span {lo['F_n_mean_N']:.3f} N (mu_cs = {lo['value']:g}) "
             f"to {hi['F_n_mean_N']:.3f} N (mu_cs = {hi['value']:g})."]
    from diffdem.calibrate.bowl import RESOLVED_SIGMAS

    by_value = sorted(b["runs"], key=lambda r: r["value"])
    resolved = [abs(c["F_n_mean_N"] - a["F_n_mean_N"])
                > RESOLVED_SIGMAS * math.hypot(a["F_n_sem_N"], c["F_n_sem_N"])
                for a, c in zip(by_value[:-1], by_value[1:], strict=False)]
    flat = len(resolved)  # from by_value[flat] on, no neighbouring pair resolves a slope
    while flat > 0 and not resolved[flat - 1]:
        flat -= 1
    if flat < len(resolved):
        parts.append(f"From mu_cs = {by_value[flat]['value']:g} on, no two neighbouring runs "
                     f"differ by more than {RESOLVED_SIGMAS:g} combined standard errors: there "
                     "the mean force "
                     "no longer depends on mu_cs within the runs' errors.")
    within = [r for r in runs if abs(m - r["F_n_mean_N"]) < math.hypot(s, r["F_n_sem_N"])]
    if within:
        values = ", ".join(f"{v:g}" for v in sorted(r["value"] for r in within))
        parts.append(f"Runs within one combined sigma of the measurement: mu_cs = {values} "
                     "(the measurement does not choose between them).")
    return " ".join(parts)


def write_summary(results: Path):
    paper = json.loads((results / "paper.json").read_text())
    prov = paper["provenance"]
    b = paper["bowl"]
    lines = ["# Friction from the bowl force (written by calibration/bowl_friction/run.py; do "
             "not edit)", "",
             f"`{prov['command']}`, {prov['utc']}, {prov['machine']['cpu']}, "
             f"{prov['machine']['cpu_count']} CPUs, jax {prov['versions']['jax']}", "",
             f"The bowl runs ({scene_text()}; each run settles its own bed), {PARAMETER} "
             "against F_n:", "",
             "| mu_cs | F_n [N] | SE [N] | SE levelled off | file |", "|---|---|---|---|---|"]
    for r in b["runs"]:
        lines.append(f"| {r['value']:g} | {r['F_n_mean_N']:.3f} | {r['F_n_sem_N']:.3f} | "
                     f"{'yes' if r['sem_levelled_off'] else 'no'} | "
                     f"{os.path.relpath(Path(r['file']).resolve(), HERE.parent)} |")
    s = b["response"]
    lin = ("" if s["linearity_p"] is None else
           f"; the runs' scatter about it: chi^2 {s['chi2']:.2f} for {s['dof']} dof "
           f"(p = {s['linearity_p']:.2g})")
    lines += ["", f"Line through them: F_n = {s['F_n_at_configured_N']:.3f} ± "
              f"{s['F_n_at_configured_std_N']:.3f} N at mu_cs = {b['configured_value']:g}, "
              f"slope {s['slope_N_per_unit']:.3f} ± {s['slope_std_N_per_unit']:.3f} N per unit "
              f"of mu_cs{lin}.", "",
              "## Synthetic recovery: each interior run the measurement, its two neighbours "
              "the line", "",
              "| true mu_cs | measured F_n [N] | fitted mu_cs | within 1 / 2 sigma | why no "
              "value |", "|---|---|---|---|---|"]
    for path in sorted(results.glob("synthetic_*.json")):
        rep = json.loads(path.read_text())
        true = float(path.stem.split("_")[1])
        p = rep["parameters"][PARAMETER]
        within = "–"
        if p["value"] is not None:
            d = abs(p["value"] - true) / p["std"]
            within = f"{'yes' if d < 1 else 'no'} / {'yes' if d < 2 else 'no'}"
        lines.append(f"| {true:g} | {rep['bowl']['measured_F_n_N']:.3f} ± "
                     f"{rep['bowl']['measured_sigma_N']:.3f} | {_value(rep)} | {within} | "
                     f"{'; '.join(p['reasons']) or '–'} |")
    drop = paper.get("drop", [])
    e = "; ".join(f"{d['e_n']:.6f} ± {d['e_n_std']:.2g}" if d["converged"] else "no value"
                  for d in drop)
    lines += ["", "## The paper's measurement (-2.59 N), jointly with the drop record", "",
              f"Measured F_n {b['measured_F_n_N']:g} ± {b['measured_sigma_N']:g} N; the drop "
              f"record alone gives e_n = {e}.", "",
              "| parameter | value |", "|---|---|"]
    for k in paper["parameters"]:
        sub = {**paper, "parameters": {PARAMETER: paper["parameters"][k]}}
        lines.append(f"| {k} | {_value(sub)} |")
    if "predicted_F_n_N" in b:
        lines += ["", f"The line at the fit: F_n = {b['predicted_F_n_N']:.3f} ± "
                  f"{b['predicted_F_n_std_N']:.3f} N."]
    if paper["reasons"]:
        lines += ["", "No value is reported because:", ""]
        lines += [f"- {why}" for why in paper["reasons"]]
    lines += ["", paper.get("reach") or reach(b)]
    (HERE / "summary.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
