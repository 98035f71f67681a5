"""The bowl validation runs: the paper's scene (and other rod speeds) through diffdem's own path.

Usage:
    python calibration/bowl/run.py                 # the paper's scene (stiffness x0.01, 0.5 m/s)
    python calibration/bowl/run.py --speeds 0.25 0.5 1.0 --revolutions 1.25
    python calibration/bowl/run.py --stiffness-scale 1 --speeds 0.25 --revolutions 2.25 --replica 1

Each case runs `diffdem bowl`'s library path (diffdem.driver.run / observables.summarise) with a
resume file in runs/ (one per stiffness and rod speed, kept when a case ends), so a killed
study continues where it stopped and a case with more revolutions continues from the end of
a shorter one (a 4.75-revolution run grows to 13 without running its first 4.75 again);
results.json and
summary.md (written here, never by hand) hold every case with the machine, versions and
command, and F_n_<case>.png its force trace. summary.md compares each case with the
measurement and with the peers' runs of the same scene (benchmarks/peers/run.py writes them to
benchmarks/results/peers_cpu.json): the means within 5 % and within two combined standard
errors, each standard error below 2.5 %. It also pools each scene's independent replicas
(``--replica K``: replica K of the scene's ensemble, run.first_replica) and sets each softened
stiffness against physical stiffness at the same rod speed (STIFFNESS_TOLERANCE), the evidence
behind ``diffdem bowl --preset fast``.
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
    ap.add_argument("--replica", type=int, default=0,
                    help="replica K of the scene's ensemble (run.first_replica = K, one "
                    "replica): K > 0 starts from random velocities and settles into a bed of "
                    "its own; the summary pools a scene's replicas")
    ap.add_argument("--summary-only", action="store_true",
                    help="rewrite summary.md from results.json (and the peers' results)")
    args = ap.parse_args(argv)
    if args.summary_only:
        write_summary(json.loads((HERE / "results.json").read_text()))
        return

    from diffdem import driver
    from diffdem.config import load_bowl_config
    from diffdem.observables import summarise
    from diffdem.outputs import plot_series
    from diffdem.provenance import provenance
    from diffdem.scenes import bowl

    runs = HERE / "runs"
    runs.mkdir(exist_ok=True)
    out_path = HERE / "results.json"
    results = json.loads(out_path.read_text()) if out_path.is_file() else {"cases": {}}
    for v in args.speeds:
        rep = f"_r{args.replica}" if args.replica else ""
        name = f"s{args.stiffness_scale:g}_v{v:g}_rev{args.revolutions:g}{rep}"
        cfg = load_bowl_config(None, {("run", "stiffness_scale"): args.stiffness_scale,
                                      ("rod", "speed"): v,
                                      ("run", "revolutions"): args.revolutions,
                                      ("run", "window_end"): args.revolutions,
                                      ("run", "first_replica"): args.replica})
        # one resume file per scene, whatever its length: a case with more revolutions
        # continues from the end of a shorter one (diffdem.scenes.bowl.EXTENDABLE)
        resume = runs / f"s{args.stiffness_scale:g}_v{v:g}{rep}.resume"
        scene = bowl.scene(cfg)
        res = driver.run(scene, resume_file=resume)  # its wall time: over all its invocations
        wall, invocations = res["wall_s"], res["invocations"]
        summary = summarise(scene, res)
        series = summary.pop("series")
        n = len(res["r"])
        summary.update({"particles": n, "steps": res["steps"], "dt_s": res["dt"],
                        "rod_speed_m_s": v, "stiffness_scale": args.stiffness_scale,
                        "revolutions": args.revolutions, "replica": args.replica,
                        "wall_time_s": wall, "particle_steps_per_s": n * res["steps"] / wall,
                        "cores_available": len(os.sched_getaffinity(0)),
                        "invocations": invocations,
                        "note": "wall time summed over the invocations that ran the case "
                                "(killed and resumed: each counts until its last saved "
                                "chunk)"})
        plot_series(HERE / f"F_n_{name}.png", series, summary, "F_n", "N",
                    scene.references["F_n"])
        summary["provenance"] = provenance(argv if argv is not None else sys.argv)
        # read again: another invocation (another replica, on the other core) may have
        # written its case since this one started
        results = json.loads(out_path.read_text()) if out_path.is_file() else {"cases": {}}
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
    for name, why in WITHDRAWN.items():
        lines.append(f"- **{name} is withdrawn**: {why}.")
    for name, c in results["cases"].items():  # what makes a case's mean untrustworthy
        flags = _flags(c)
        if flags:
            lines.append(f"- **{name} is not a trustworthy mean**: " + "; ".join(flags) + ".")
    lines += pooled_section(results)
    lines += peer_comparison(results)
    (HERE / "summary.md").write_text("\n".join(lines) + "\n")
    # the pooled scenes and the stiffness comparison, for benchmarks/speed_accuracy_bowl.py
    scenes = pool_scenes(results)
    results.update(pooled=scenes, stiffness_comparison=stiffness_comparison(scenes))
    (HERE / "results.json").write_text(json.dumps(results, indent=2))


#: a softened model is "as good as physical stiffness" when its pooled mean F_n is within this
#: (relative) of the physical-stiffness one at the same rod speed, resolved: the difference
#: plus twice the combined standard error below it (diffdem.statistics.compare_means)
STIFFNESS_TOLERANCE = 0.05


def pool_scenes(results: dict) -> dict:
    """Each scene (stiffness, rod speed) pooled over its independent replicas: of each
    replica the longest trustworthy case (a shorter case of the same replica is a prefix of
    the longer one, not an independent run), weighted by its averaging window
    (diffdem.statistics.pool)."""
    from diffdem.statistics import pool

    longest: dict = {}
    for name, c in results["cases"].items():
        if _flags(c):
            continue
        key = (c["stiffness_scale"], c["rod_speed_m_s"])
        rep = c.get("replica", 0)
        best = longest.setdefault(key, {}).get(rep)
        if best is None or _window(c) > _window(results["cases"][best]):
            longest[key][rep] = name
    scenes = {}
    for (stiffness, speed), reps in sorted(longest.items()):
        names = [reps[k] for k in sorted(reps)]
        cs = [results["cases"][n] for n in names]
        p = pool([c["F_n_mean_N"] for c in cs], [c["F_n_sem_N"] for c in cs],
                 [_window(c) for c in cs])
        scenes[f"s{stiffness:g}_v{speed:g}"] = {
            "stiffness_scale": stiffness, "rod_speed_m_s": speed, "cases": names,
            "window_s": sum(_window(c) for c in cs), "F_n_mean_N": p.mean,
            "F_n_sem_N": p.sem, "F_n_sem_block_N": p.sem_block,
            "F_n_sem_scatter_N": _number(p.sem_scatter), "chi2_p": _number(p.chi2_p),
            "wall_time_s": sum(c["wall_time_s"] for c in cs)}
    return scenes


def stiffness_comparison(scenes: dict) -> dict:
    """Each softened scene against physical stiffness (x1) at the same rod speed."""
    from diffdem.statistics import compare_means

    out = {}
    for name, s in scenes.items():
        ref = scenes.get(f"s1_v{s['rod_speed_m_s']:g}")
        if ref is None or s["stiffness_scale"] == 1:
            continue
        out[name] = {"reference": f"s1_v{s['rod_speed_m_s']:g}", **compare_means(
            s["F_n_mean_N"], s["F_n_sem_N"], ref["F_n_mean_N"], ref["F_n_sem_N"],
            STIFFNESS_TOLERANCE)}
    return out


def pooled_section(results: dict) -> list[str]:
    scenes = pool_scenes(results)
    if not scenes:
        return []
    lines = ["## Each scene over its replicas, and softened against physical stiffness", "",
             "Each replica (`run.first_replica`; replica 0 starts at rest, the others from "
             "random velocities and settle into beds of their own) counts once, by its longest "
             "case; the means are weighted by their averaging windows. The standard error is "
             "the larger of the replicas' block errors combined and their scatter; chi2 p is "
             "the probability of a scatter at least as large if the block errors were right "
             "(diffdem.statistics.pool).", "",
             "| scene | cases | window [s] | F_n [N] | SE block / scatter [N] | chi2 p | "
             "wall [s] |", "|---|---|---|---|---|---|---|"]
    for name, s in scenes.items():
        scatter = "-" if s["F_n_sem_scatter_N"] is None else f"{s['F_n_sem_scatter_N']:.3f}"
        p = "-" if s["chi2_p"] is None else f"{s['chi2_p']:.2f}"
        lines.append(f"| {name} | {', '.join(s['cases'])} | {s['window_s']:.2f} | "
                     f"{s['F_n_mean_N']:.3f} ± {s['F_n_sem_N']:.3f} | "
                     f"{s['F_n_sem_block_N']:.3f} / {scatter} | {p} | "
                     f"{s['wall_time_s']:.0f} |")
    comparison = stiffness_comparison(scenes)
    if comparison:
        tol = 100 * STIFFNESS_TOLERANCE
        lines += ["", f"Softened stiffness against physical (x1) at the same rod speed: within "
                  f"{tol:g} % is claimed only when the difference plus two combined standard "
                  f"errors stays below {tol:g} %.", "",
                  "| scene | against | difference | verdict |", "|---|---|---|---|"]
        for name, c in comparison.items():
            verdict = c["verdict_text"]
            if "window_factor" in c:
                verdict += f" (needs ~{c['window_factor']:.1f}x both windows)"
            lines.append(f"| {name} | {c['reference']} | {100 * c['relative_difference']:+.1f} "
                         f"% ± {100 * c['relative_se']:.1f} % | {verdict} |")
    return ["", *lines, ""]


def _number(x: float) -> float | None:
    """A float for the JSON, None where it is undefined (one replica has no scatter)."""
    return None if x != x else x


#: what a starred error means, under every table that stars one
STARRED = ("\\* the block error had not levelled off: the window is short against the force's "
           "correlation time, and the error is a lower bound.")


def _f_n(c: dict) -> str:
    """A run's mean F_n ± its block error, the error starred where it had not levelled off
    (the window is short against the force's correlation time: a lower bound)."""
    star = "" if c.get("F_n_sem_converged", True) else "*"
    return f"{c['F_n_mean_N']:.3f} ± {c['F_n_sem_N']:.3f}{star}"


def _window(c: dict) -> float:
    lo, hi = c["window_s"]
    return hi - lo


def _flags(c: dict) -> list[str]:
    """What makes a case's mean untrustworthy: spheres through a wall or the floor (the walls
    did not hold them), a mean carried by spikes, a window that is not stationary. Spheres
    thrown over the rim are the scene's own (both peers lose as many at 1 m/s): the table
    counts them, and they do not flag a case."""
    tunnelled = c["under_floor"] + c["through_wall"]
    flags = []
    if tunnelled:
        flags.append(f"{tunnelled} sphere(s) went through a wall ({c['under_floor']} under the "
                     f"floor, {c['through_wall']} through the bowl's wall)")
    if not c.get("F_n_stationary", True):
        flags.append(f"F_n is not stationary over the window (halves "
                     f"{c['F_n_halves_z']:.1f} standard errors apart)")
    if c["F_n_std_N"] > 5 * c["F_n_std_lowpass_N"]:
        flags.append(f"the raw std is {c['F_n_std_N'] / c['F_n_std_lowpass_N']:.0f}x the "
                     "low-pass one: the mean is carried by rare force spikes")
    return flags


#: cases taken out of results.json, and why (their numbers were wrong, not just uncertain)
WITHDRAWN = {
    "s0.01_v1_rev1.25": "run (2026-12-15) when the analytic bowl wall held a sphere that came "
                        "down outside it, below the rim, as in contact as deep as its distance "
                        "from the wall: the kicks gave -5.795 ± 1.905 N with 22 spheres lost "
                        "and a raw std 6x the low-pass one; the wall is now a shell that ends "
                        "at its rim (diffdem.walls.Cylinder), and s0.01_v1_rev6.25 replaces it",
}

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
    means = []  # each case against the mean of the peers' runs of its scene
    for name, c in results["cases"].items():
        seen, same = set(), []
        for pname, p in peers.items():
            if (p.get("F_n_mean_N") is None or p.get("speed_only")
                    or p.get("rod_speed_m_s") != c.get("rod_speed_m_s")
                    or p.get("stiffness_scale") != c.get("stiffness_scale")
                    or p.get("steps") != c.get("steps")):  # the same revolutions
                continue
            seen.add(p.get("code", pname.split("_")[0]))
            same.append(p)
            diff = c["F_n_mean_N"] - p["F_n_mean_N"]
            sigma = math.hypot(c["F_n_sem_N"], p["F_n_sem_N"])
            rel = abs(diff) / abs(p["F_n_mean_N"])
            sem_ok = max(c["F_n_sem_N"] / abs(c["F_n_mean_N"]),
                         p["F_n_sem_N"] / abs(p["F_n_mean_N"])) < CRITERIA["sem_relative"]
            rows.append(f"| {name} | {pname} | {_f_n(c)} | {_f_n(p)} | {100 * rel:.1f} % | "
                        f"{abs(diff) / sigma:.2f} | "
                        f"{'yes' if rel < CRITERIA['relative'] else 'no'} / "
                        f"{'yes' if abs(diff) < CRITERIA['sigmas'] * sigma else 'no'} / "
                        f"{'yes' if sem_ok else 'no'} |")
        if len(same) > 1:
            mean = sum(p["F_n_mean_N"] for p in same) / len(same)
            se = math.sqrt(sum(p["F_n_sem_N"] ** 2 for p in same)) / len(same)
            rel = (c["F_n_mean_N"] - mean) / abs(mean)
            pooled = {"F_n_mean_N": mean, "F_n_sem_N": se,  # starred if any peer's is
                      "F_n_sem_converged": all(p.get("F_n_sem_converged", True) for p in same)}
            means.append(f"| {name} | {_f_n(c)} | {_f_n(pooled)} ({len(same)} peers) | "
                         f"{100 * rel:+.1f} % | "
                         f"{'yes' if abs(rel) < CRITERIA['relative'] else 'no'} |")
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
            *rows, "", STARRED, "", *missing, *need, "",
            *(["Against the peers' mean (the mean of their runs of the scene; its error "
               "from theirs):", "", "| case | diffdem F_n [N] | peers' mean F_n [N] | "
               "difference | within 5 % |", "|---|---|---|---|---|", *means, "", STARRED, ""]
              if means else [])]


if __name__ == "__main__":
    main()
