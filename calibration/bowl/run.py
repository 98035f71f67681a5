"""The bowl validation runs: the paper's scene (and other rod speeds) through diffdem's own path.

Usage:
    python calibration/bowl/run.py                 # the paper's scene (stiffness x0.01, 0.5 m/s)
    python calibration/bowl/run.py --speeds 0.25 0.5 1.0 --revolutions 1.25

Each case runs `diffdem bowl`'s library path (diffdem.commands.bowl.run_scene / analyse) with a
resume file in runs/ (one per stiffness and rod speed, kept when a case ends), so a killed
study continues where it stopped and a case with more revolutions continues from the end of
a shorter one (a 4.75-revolution run grows to 13 without running its first 4.75 again);
results.json and
summary.md (written here, never by hand) hold every case with the machine, versions and
command, and F_n_<case>.png its force trace. summary.md compares each case with the
measurement and with the peers' runs of the same scene (benchmarks/peers/run.py writes them to
benchmarks/results/peers_cpu.json): the means within 5 % and within two combined standard
errors, each standard error below 2.5 %.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speeds", type=float, nargs="+", default=[0.5], help="rod speeds (m/s)")
    ap.add_argument("--stiffness-scale", type=float, default=0.01)
    ap.add_argument("--revolutions", type=float, default=1.25)
    ap.add_argument("--summary-only", action="store_true",
                    help="rewrite summary.md from results.json (and the peers' results)")
    args = ap.parse_args(argv)
    if args.summary_only:
        write_summary(json.loads((HERE / "results.json").read_text()))
        return

    from diffdem.commands.bowl import analyse, plot_force, run_scene
    from diffdem.config import load_bowl_config
    from diffdem.provenance import provenance

    runs = HERE / "runs"
    runs.mkdir(exist_ok=True)
    out_path = HERE / "results.json"
    results = json.loads(out_path.read_text()) if out_path.is_file() else {"cases": {}}
    for v in args.speeds:
        name = f"s{args.stiffness_scale:g}_v{v:g}_rev{args.revolutions:g}"
        cfg = load_bowl_config(None, {("run", "stiffness_scale"): args.stiffness_scale,
                                      ("rod", "speed"): v,
                                      ("run", "revolutions"): args.revolutions,
                                      ("run", "window_end"): args.revolutions})
        # one resume file per scene, whatever its length: a case with more revolutions
        # continues from the end of a shorter one (diffdem.commands.bowl.EXTENDABLE)
        resume = runs / f"s{args.stiffness_scale:g}_v{v:g}.resume"
        res = run_scene(cfg, resume_file=resume)  # its wall time: over all its invocations
        wall, invocations = res["wall_s"], res["invocations"]
        summary = analyse(cfg, res)
        series = summary.pop("series")
        n = len(res["r"])
        summary.update({"particles": n, "steps": res["steps"], "dt_s": res["dt"],
                        "rod_speed_m_s": v, "stiffness_scale": args.stiffness_scale,
                        "revolutions": args.revolutions,
                        "wall_time_s": wall, "particle_steps_per_s": n * res["steps"] / wall,
                        "cores_available": len(os.sched_getaffinity(0)),
                        "invocations": invocations,
                        "note": "wall time summed over the invocations that ran the case "
                                "(killed and resumed: each counts until its last saved "
                                "chunk)"})
        plot_force(HERE / f"F_n_{name}.png", series, summary)
        summary["provenance"] = provenance(argv if argv is not None else sys.argv)
        results["cases"][name] = summary
        results["provenance"] = summary["provenance"]  # of the last invocation
        out_path.write_text(json.dumps(results, indent=2))
        print(f"{name}: F_n = {summary['F_n_mean_N']:.3f} +/- {summary['F_n_sem_N']:.3f} N "
              f"({wall:.0f} s)", flush=True)
    write_summary(results)


def write_summary(results: dict):
    from diffdem.scenes.bowl import MEASURED_F_N, PAPER_DEM_F_N

    lines = ["# Bowl validation runs (written by calibration/bowl/run.py; do not edit)", ""]
    for name, c in results["cases"].items():
        prov = c.get("provenance", results["provenance"])
        lines.append(f"- {name}: `{prov['command']}`, {prov['utc']}, "
                     f"{prov['machine']['platform']}, {prov['machine']['cpu']}, "
                     f"{prov['machine']['cpu_count']} CPUs, jax {prov['versions']['jax']}")
    lines += ["",
             f"Measured (Uhlmann et al. 2015): F_n = {MEASURED_F_N[0]} N ± {MEASURED_F_N[1]} N "
             f"(std); the paper's Yade model: {PAPER_DEM_F_N[0]} N ± {PAPER_DEM_F_N[1]} N.", "",
             "| case | F_n mean [N] | SE (block) | SE levelled off | std raw / low-pass [N] | "
             "F_t [N] | F_z [N] | bed [mm] | lost spheres | particle-steps/s |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, c in results["cases"].items():
        lost = c["out_of_bowl"] + c["under_floor"] + c["through_wall"]
        lines.append(
            f"| {name} | {c['F_n_mean_N']:.3f} | {c['F_n_sem_N']:.3f} | "
            f"{'yes' if c['F_n_sem_converged'] else 'no'} | {c['F_n_std_N']:.2f} / "
            f"{c['F_n_std_lowpass_N']:.2f} | {c['F_t_mean_N']:.3f} | {c['F_z_mean_N']:.3f} | "
            f"{1e3 * c['bed_height_m']:.1f} | {lost} | {c['particle_steps_per_s']:.3g} |")
    lines += ["", "The standard error is by block averaging (diffdem.statistics.block_sem); "
              "where it had not levelled off the window is short against the force's "
              "correlation time and the error is a lower bound.", ""]
    for name, c in results["cases"].items():  # what makes a case's mean untrustworthy
        lost = c["out_of_bowl"] + c["under_floor"] + c["through_wall"]
        flags = []
        if lost:
            flags.append(f"{lost} sphere(s) left the bowl ({c['out_of_bowl']} over the rim, "
                         f"{c['under_floor']} under the floor, {c['through_wall']} through the "
                         "wall)")
        if c["F_n_std_N"] > 5 * c["F_n_std_lowpass_N"]:
            flags.append(f"the raw std is {c['F_n_std_N'] / c['F_n_std_lowpass_N']:.0f}x the "
                         "low-pass one: the mean is carried by rare force spikes")
        if flags:
            lines.append(f"- **{name} is not a trustworthy mean**: " + "; ".join(flags) + ".")
    lines += peer_comparison(results)
    (HERE / "summary.md").write_text("\n".join(lines) + "\n")


#: the validation's criteria (the bowl issue): means within 5 % of each peer and within the
#: combined 2 sigma, each standard error below 2.5 % of its mean
CRITERIA = {"relative": 0.05, "sigmas": 2.0, "sem_relative": 0.025}


def peer_comparison(results: dict) -> list[str]:
    """Each case beside the peers' runs of the same scene (rod speed, stiffness and steps, so
    the same revolutions) from benchmarks/results/peers_cpu.json, against CRITERIA."""
    import math

    path = HERE.parent.parent / "benchmarks" / "results" / "peers_cpu.json"
    if not path.is_file():
        return []
    peers = json.loads(path.read_text())["runs"]
    rows, missing = [], []
    codes = sorted({p.get("code", pname.split("_")[0]) for pname, p in peers.items()})
    for name, c in results["cases"].items():
        seen = set()
        for pname, p in peers.items():
            if (p.get("F_n_mean_N") is None or p.get("speed_only")
                    or p.get("rod_speed_m_s") != c.get("rod_speed_m_s")
                    or p.get("stiffness_scale") != c.get("stiffness_scale")
                    or p.get("steps") != c.get("steps")):  # the same revolutions
                continue
            seen.add(p.get("code", pname.split("_")[0]))
            diff = c["F_n_mean_N"] - p["F_n_mean_N"]
            sigma = math.hypot(c["F_n_sem_N"], p["F_n_sem_N"])
            rel = abs(diff) / abs(p["F_n_mean_N"])
            sem_ok = max(c["F_n_sem_N"] / abs(c["F_n_mean_N"]),
                         p["F_n_sem_N"] / abs(p["F_n_mean_N"])) < CRITERIA["sem_relative"]
            rows.append(f"| {name} | {pname} | {c['F_n_mean_N']:.3f} ± {c['F_n_sem_N']:.3f} | "
                        f"{p['F_n_mean_N']:.3f} ± {p['F_n_sem_N']:.3f} | {100 * rel:.1f} % | "
                        f"{abs(diff) / sigma:.2f} | "
                        f"{'yes' if rel < CRITERIA['relative'] else 'no'} / "
                        f"{'yes' if abs(diff) < CRITERIA['sigmas'] * sigma else 'no'} / "
                        f"{'yes' if sem_ok else 'no'} |")
        if set(codes) - seen:
            missing.append(f"- {name}: no run of this scene by "
                           + ", ".join(sorted(set(codes) - seen)) + " yet.")
    if not rows:
        return []
    need = []
    compared = {row.split(" | ")[1] for row in rows}
    for name, c in [*results["cases"].items(),  # SE ~ 1/sqrt(window): how much more to run
                    *((k, p) for k, p in peers.items() if k in compared)]:
        factor = (c["F_n_sem_N"] / (CRITERIA["sem_relative"] * abs(c["F_n_mean_N"]))) ** 2
        if factor > 1:
            how = "revolutions" if name in peers else "revolutions, or replicas: `run.replicas`"
            need.append(f"- {name}: a standard error below {100 * CRITERIA['sem_relative']:g} % "
                        f"needs about {factor:.1f}x the averaging window ({how}).")
    return ["", "## Against the peers (benchmarks/results/peers_cpu.json, the same scene)", "",
            f"Criteria: the means within {100 * CRITERIA['relative']:g} % and within "
            f"{CRITERIA['sigmas']:g} combined standard errors of each other, each standard "
            f"error below {100 * CRITERIA['sem_relative']:g} % of its mean.", "",
            "| case | peer run | diffdem F_n [N] | peer F_n [N] | difference | in combined "
            "SE | within 5 % / 2 SE / both SE < 2.5 % |", "|---|---|---|---|---|---|---|",
            *rows, "", *missing, *need, ""]


if __name__ == "__main__":
    main()
