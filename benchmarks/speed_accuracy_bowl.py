"""Speed against accuracy on the paper's bowl: which model, at what cost, to what mean force.

    python benchmarks/speed_accuracy_bowl.py [--cases NAME ...] [--rod-speed V]
                                             [--revolutions N] [--report-only]

Each case is the paper's bowl (the packaged 1422-sphere packing, ``diffdem bowl``'s own
library path: ``driver.run`` / ``observables.summarise``) with one model choice changed:

* ``s1``, ``s0.1``, ``s0.01``, ``s0.001``: Young's moduli scaled by S (``run.stiffness_scale``),
  each at its default time step (``run.dt_fraction`` 0.25 of r_min sqrt(rho / (S E)), so dt
  grows as S^-1/2 and the steps per contact stay about the same); ``s1`` is the reference;
* ``s0.01_dt2``: S = 0.01 with twice the time step (``run.dt_fraction`` 0.5);
* ``s0.01_float32``: S = 0.01 in float32 (a child process with DIFFDEM_PRECISION=float32);
* ``s0.01_facets``: S = 0.01 with bowl and rod as triangle facets (``walls.model``).

Every case runs as a child process of this script with a resume file in
benchmarks/results/speed_accuracy_bowl_runs/ (ignored by git), so a killed study continues where
it stopped; its wall time is the sum over its invocations. The mean F_n over the window
0.25 rev (or a fifth of a shorter run) to the end, with its block-averaged standard error, is
set against the wall time.
"Within 5 %" of the reference is claimed only when the difference and twice the combined
standard error together stay below 5 % ("resolved"); a difference below 5 % with a larger error
is "not resolved" (more revolutions, or a GPU ensemble). The cheapest resolved case is named.
Beside them (a second panel and section) the stiffness question over long windows:
calibration/bowl/run.py's scenes, each pooled over its independent replicas, against physical
stiffness, and whether `diffdem bowl --preset fast` is the cheapest stiffness resolved there.

Writes benchmarks/results/speed_accuracy_bowl.{json,md,png}, the JSON after every case, with the
machine, versions and command of each case.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
RUNS = RESULTS / "speed_accuracy_bowl_runs"
OUT = RESULTS / "speed_accuracy_bowl.json"
CALIBRATION = Path(__file__).resolve().parent.parent / "calibration" / "bowl" / "results.json"
#: case -> (config overrides, environment); every case also sets the rod speed and revolutions
CASES = {
    "s1": ({("run", "stiffness_scale"): 1.0}, {}),
    "s0.1": ({("run", "stiffness_scale"): 0.1}, {}),
    "s0.01": ({("run", "stiffness_scale"): 0.01}, {}),
    "s0.001": ({("run", "stiffness_scale"): 0.001}, {}),
    "s0.01_dt2": ({("run", "stiffness_scale"): 0.01, ("run", "dt_fraction"): 0.5}, {}),
    "s0.01_float32": ({("run", "stiffness_scale"): 0.01}, {"DIFFDEM_PRECISION": "float32"}),
    "s0.01_facets": ({("run", "stiffness_scale"): 0.01, ("walls", "model"): "facets"}, {}),
}
REFERENCE = "s1"
TOLERANCE = 0.05


def config(name: str, speed: float, revolutions: float, settle: float | None):
    from diffdem.config import load_bowl_config

    overrides = dict(CASES[name][0])
    overrides.update({("rod", "speed"): speed, ("run", "revolutions"): revolutions,
                      ("run", "window_start"): min(0.25, revolutions / 5),
                      ("run", "window_end"): revolutions})
    if settle is not None:
        overrides[("run", "settle_time")] = settle
    return load_bowl_config(None, overrides)


def child(name: str, speed: float, revolutions: float, settle: float | None, tag: str) -> None:
    """Run one case (resumable) and merge its summary into OUT."""
    import numpy as np

    import diffdem
    from diffdem import driver
    from diffdem.observables import summarise
    from diffdem.provenance import provenance
    from diffdem.scenes import bowl

    cfg = config(name, speed, revolutions, settle)
    RUNS.mkdir(parents=True, exist_ok=True)
    resume = RUNS / f"{tag}.resume"
    scene = bowl.scene(cfg)
    res = driver.run(scene, resume_file=resume)
    wall = res["wall_s"]  # over all the invocations that ran the case (killed and resumed)
    summary = summarise(scene, res)
    summary.pop("series")
    n = len(res["r"])
    row = {key: summary[key] for key in ("F_n_mean_N", "F_n_sem_N", "F_n_std_N",
                                         "F_n_sem_converged", "F_t_mean_N", "bed_height_m",
                                         "out_of_bowl", "through_wall", "under_floor")
           if key in summary}
    row.update({"case": name, "precision": diffdem.PRECISION, "particles": n,
                "steps": int(res["steps"]), "dt_s": float(res["dt"]),
                "stiffness_scale": cfg["run"]["stiffness_scale"], "walls": cfg["walls"]["model"],
                "rod_speed_m_s": speed, "revolutions": revolutions, "wall_time_s": wall,
                "particle_steps_per_s": n * int(res["steps"]) / wall,
                "provenance": provenance(sys.argv)})
    row = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in row.items()}
    results = json.loads(OUT.read_text()) if OUT.is_file() else {"cases": {}}
    results["cases"][tag] = row
    OUT.write_text(json.dumps(results, indent=2) + "\n")
    resume.unlink(missing_ok=True)
    print(f"{tag}: F_n = {row['F_n_mean_N']:.3f} +/- {row['F_n_sem_N']:.3f} N, "
          f"{wall:.0f} s", flush=True)


def compare(results: dict, speed: float, revolutions: float) -> list[dict]:
    """Each case of this speed and length against the reference: relative difference, its
    combined standard error and the verdict."""
    from diffdem.statistics import compare_means

    tag = _tag_suffix(speed, revolutions)
    ref = results["cases"].get(REFERENCE + tag)
    rows = []
    for name in CASES:
        c = results["cases"].get(name + tag)
        if c is None:
            continue
        row = {"case": name, **{k: c[k] for k in ("F_n_mean_N", "F_n_sem_N", "wall_time_s",
                                                  "particle_steps_per_s", "steps", "dt_s")}}
        if ref is not None and name != REFERENCE:
            cmp = compare_means(c["F_n_mean_N"], c["F_n_sem_N"], ref["F_n_mean_N"],
                                ref["F_n_sem_N"], TOLERANCE)
            cmp["verdict"] = cmp.pop("verdict_text")  # this study's JSON keeps the words
            row.update(cmp)
        row["utc"] = c.get("provenance", {}).get("utc", "")
        rows.append(row)
    return rows


def _tag_suffix(speed: float, revolutions: float) -> str:
    return f"_v{speed:g}_rev{revolutions:g}"


def write(results: dict, speed: float, revolutions: float) -> None:
    rows = compare(results, speed, revolutions)
    resolved = [r for r in rows if r.get("verdict") == "within 5 %, resolved"]
    cheapest = min(resolved, key=lambda r: r["wall_time_s"])["case"] if resolved else None
    results["comparison" + _tag_suffix(speed, revolutions)] = {"rows": rows,
                                                               "cheapest_resolved": cheapest}
    OUT.write_text(json.dumps(results, indent=2) + "\n")
    md = ["# Speed against accuracy: the paper's bowl", "",
          "Written by `python benchmarks/speed_accuracy_bowl.py` (each case's command, machine "
          "and versions in speed_accuracy_bowl.json). Mean F_n over 0.25 rev to the end at "
          f"{speed:g} m/s, {revolutions:g} revolutions; the reference is `{REFERENCE}` "
          "(physical stiffness). Each case ran in its own invocation (its date below) on a "
          "machine that may have been shared: its wall time is that run's cost, not a ratio "
          "measured in one run.", "",
          "| case | F_n [N] | SE [N] | dt [s] | steps | wall [s] | particle-steps/s | "
          "vs reference | verdict | ran |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        vs = ("-" if "relative_difference" not in r else
              f"{100 * r['relative_difference']:+.1f} % ± {100 * r['relative_se']:.1f} %")
        verdict = r.get("verdict", "reference" if r["case"] == REFERENCE else
                        "no reference run yet")
        if "window_factor" in r:
            k = r["window_factor"]
            verdict += f" (needs ~{k:.{0 if k >= 10 else 1}f}x the window)"
        md.append(f"| {r['case']} | {r['F_n_mean_N']:.3f} | {r['F_n_sem_N']:.3f} | "
                  f"{r['dt_s']:.3g} | {r['steps']} | {r['wall_time_s']:.0f} | "
                  f"{r['particle_steps_per_s']:.3g} | {vs} | {verdict} | "
                  f"{r['utc'][:10]} |")
    missing = [n for n in CASES if n not in {r["case"] for r in rows}]
    md += ["", ("Cheapest case within 5 % of the reference, resolved (difference plus two "
                f"combined standard errors below 5 %): `{cheapest}`." if cheapest else
                "No case is resolved within 5 % of the reference yet"
                + (" (the reference has not run)" if REFERENCE not in
                   {r["case"] for r in rows} else
                   ": the errors are too large to tell; run more revolutions (the "
                   "factor beside a case assumes its difference stays as it is)") + ".")]
    if missing:
        md += ["", "Not run yet: " + ", ".join(f"`{n}`" for n in missing) + "."]
    md += long_windows()
    (RESULTS / "speed_accuracy_bowl.md").write_text("\n".join(md) + "\n")
    plot(rows, speed, revolutions, RESULTS / "speed_accuracy_bowl.png")
    print("\n".join(md))


def long_windows() -> list[str]:
    """The stiffness question over long windows: calibration/bowl/run.py's scenes (each pooled
    over its replicas) against physical stiffness, and what that makes the `fast` preset."""
    from diffdem.scenes.bowl import PRESETS

    scenes, comparison = _long_window_data()
    if not comparison:
        return []
    md = ["", "## Stiffness over long windows (calibration/bowl/run.py, replicas pooled)", "",
          "The same scene run for many revolutions, as independent replicas where one run "
          "could not be long enough (calibration/bowl/summary.md has every run):", "",
          "| scene | runs | window [s] | F_n [N] | wall [s] | vs physical | verdict |",
          "|---|---|---|---|---|---|---|"]
    resolved = []
    for name, c in comparison.items():
        sc, ref = scenes[name], scenes[c["reference"]]
        verdict = c["verdict_text"]
        if "window_factor" in c:
            verdict += f" (needs ~{c['window_factor']:.1f}x both windows)"
        if c["verdict"] == "within":
            resolved.append(sc)
        md.append(f"| {name} | {len(sc['cases'])} | {sc['window_s']:.2f} | "
                  f"{sc['F_n_mean_N']:.3f} ± {sc['F_n_sem_N']:.3f} | {sc['wall_time_s']:.0f} | "
                  f"{100 * c['relative_difference']:+.1f} % ± {100 * c['relative_se']:.1f} % "
                  f"of {c['reference']} ({ref['F_n_mean_N']:.3f} ± {ref['F_n_sem_N']:.3f}, "
                  f"{len(ref['cases'])} runs) | {verdict} |")
    fast = PRESETS["fast"][("run", "stiffness_scale")]
    if resolved:
        # the softest is the cheapest: its default time step grows as stiffness^-1/2
        cheapest = min(resolved, key=lambda sc: sc["stiffness_scale"])
        md += ["", "Cheapest stiffness resolved within 5 % of physical: "
               f"x{cheapest['stiffness_scale']:g} (at {cheapest['rod_speed_m_s']:g} m/s). "
               f"`diffdem bowl --preset fast` is stiffness x{fast:g}"
               + ("." if fast == cheapest["stiffness_scale"] else
                  ": it does not match; the preset must follow the evidence.")]
    else:
        md += ["", f"No softened stiffness is resolved within 5 % of physical yet: "
               f"`--preset fast` (x{fast:g}) is not shown to be as good as `--preset physical`."]
    return md


def _long_window_data() -> tuple[dict, dict]:
    """calibration/bowl/results.json's pooled scenes and stiffness comparison (empty without)."""
    if not CALIBRATION.is_file():
        return {}, {}
    cal = json.loads(CALIBRATION.read_text())
    return cal.get("pooled", {}), cal.get("stiffness_comparison", {})


def plot(rows: list[dict], speed: float, revolutions: float, path: Path) -> None:
    if not rows:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes, comparison = _long_window_data()
    pairs = [(scenes[n], scenes[c["reference"]]) for n, c in comparison.items()
             if scenes[n]["rod_speed_m_s"] == speed]
    if pairs:
        fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10.5, 4.2),
                                      gridspec_kw={"width_ratios": [3, 2]})
        shown = {}
        for pair in pairs:
            for sc in pair:
                shown[f"x{sc['stiffness_scale']:g}"] = sc
        for label, sc in shown.items():
            ax2.errorbar(sc["wall_time_s"], sc["F_n_mean_N"], yerr=2 * sc["F_n_sem_N"],
                         fmt="s", capsize=3)
            ax2.annotate(f"{label}: {len(sc['cases'])} run(s),\nwindow {sc['window_s']:.1f} s",
                         (sc["wall_time_s"], sc["F_n_mean_N"]), fontsize=7, xytext=(4, 4),
                         textcoords="offset points")
        m = pairs[0][1]["F_n_mean_N"]
        ax2.axhspan(m * (1 - TOLERANCE), m * (1 + TOLERANCE), color="0.9",
                    label="x1 ± 5 %")
        ax2.legend(fontsize=7)
        ax2.set_xscale("log")
        ax2.margins(x=0.4)
        ax2.set_xlabel("wall time [s], all runs of the scene")
        ax2.set_title("long windows, replicas pooled (calibration/bowl)", fontsize=9)
    else:
        fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for r in rows:
        ax.errorbar(r["wall_time_s"], r["F_n_mean_N"], yerr=2 * r["F_n_sem_N"], fmt="o",
                    capsize=3)
        ax.annotate(r["case"], (r["wall_time_s"], r["F_n_mean_N"]), fontsize=7,
                    xytext=(4, 4), textcoords="offset points")
    ref = next((r for r in rows if r["case"] == REFERENCE), None)
    if ref is not None:
        m = ref["F_n_mean_N"]
        ax.axhspan(m * (1 - TOLERANCE), m * (1 + TOLERANCE), color="0.9",
                   label="reference ± 5 %")
        ax.legend(fontsize=7)
    ax.set_xscale("log")
    ax.set_xlabel("wall time [s] (this machine)")
    ax.set_ylabel("mean F_n on the rod [N] (± 2 SE)")
    ax.set_title(f"bowl: speed vs accuracy ({speed:g} m/s, {revolutions:g} rev)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", choices=list(CASES), default=list(CASES))
    ap.add_argument("--rod-speed", type=float, default=0.25,
                    help="m/s (default 0.25: the smallest error per revolution)")
    ap.add_argument("--revolutions", type=float, default=1.25)
    ap.add_argument("--settle-time", type=float, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--report-only", action="store_true",
                    help="rewrite the .md and .png from the JSON")
    ap.add_argument("--out-dir", type=Path, default=None,
                    help="write results here instead of benchmarks/results/ (smoke tests)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.out_dir is not None:
        global RESULTS, RUNS, OUT
        RESULTS = args.out_dir
        RUNS, OUT = RESULTS / "speed_accuracy_bowl_runs", RESULTS / "speed_accuracy_bowl.json"
        RESULTS.mkdir(parents=True, exist_ok=True)
    suffix = _tag_suffix(args.rod_speed, args.revolutions)
    if args.child:
        from diffdem.errors import InputError, SimulationError

        (name,) = args.cases
        try:
            child(name, args.rod_speed, args.revolutions, args.settle_time, name + suffix)
        except (InputError, SimulationError) as err:
            print(f"{name}: {err}", file=sys.stderr)
            sys.exit(2)
        return
    if not args.report_only:
        for name in args.cases:
            cmd = [sys.executable, __file__, "--child", "--cases", name,
                   "--rod-speed", str(args.rod_speed), "--revolutions", str(args.revolutions)]
            if args.settle_time is not None:
                cmd += ["--settle-time", str(args.settle_time)]
            if args.out_dir is not None:
                cmd += ["--out-dir", str(args.out_dir)]
            env = dict(os.environ, **CASES[name][1])
            done = subprocess.run(cmd, env=env)
            if done.returncode:
                print(f"{name}: exit {done.returncode} (its resume file is kept)",
                      file=sys.stderr)
    results = json.loads(OUT.read_text()) if OUT.is_file() else {"cases": {}}
    write(results, args.rod_speed, args.revolutions)


if __name__ == "__main__":
    main()
