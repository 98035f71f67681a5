"""Rewrite the measured-results blocks of the README and the docs from the results files.

Usage: python docs/write_results.py   (tests/test_docs.py fails while the README differs)

A block sits between ``<!-- results: NAME -->`` and ``<!-- /results -->``; its text is written
here from the JSON a study script wrote, never typed, so the README cannot drift from the
measurements (re-run the study, then this script).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _f_n(c: dict) -> str:
    """A run's mean F_n ± its block error, the error starred where it had not levelled off
    (the window is short against the force's correlation time: a lower bound)."""
    star = "" if c.get("F_n_sem_converged", True) else "*"
    return f"{c['F_n_mean_N']:.3f} ± {c['F_n_sem_N']:.3f}{star}"


def _pct(x: float, digits: int = 1) -> str:
    return f"{100 * x:.{digits}f} %"


def drop_study(root: Path = ROOT) -> str:
    """The drop-test study's last run (calibration/drop_test/summary.json)."""
    s = json.loads((root / "calibration/drop_test/summary.json").read_text())["sensors"]
    a, b = s["1MHz"], s["250kHz"]
    fits = sum(x[f"{k}_fits" if k != "coverage" else "coverage_trials"]
               for x in (a, b) for k in ("grid", "coverage", "clamp", "start"))
    conv = sum(x[f"{k}_converged"] for x in (a, b) for k in ("grid", "coverage", "clamp",
                                                             "start"))
    return (f"Its last run (`calibration/drop_test/summary.json`): {conv} of {fits} fits "
            f"converged; largest grid error {a['grid_max_abs_error']:.2g} at 1 MHz and "
            f"{b['grid_max_abs_error']:.2g} at 250 kHz (floors {a['floor']:g} and "
            f"{b['floor']:g}); the 2σ interval covered the truth in "
            f"{_pct(a['coverage_2sigma'])} and {_pct(b['coverage_2sigma'])} of the "
            f"{a['coverage_trials']} + {b['coverage_trials']} trials (1σ: "
            f"{_pct(a['coverage_1sigma'])} and {_pct(b['coverage_1sigma'])}; median σ "
            f"{a['median_std']:.2g} and {b['median_std']:.2g}); from different starts the same "
            f"record gave the same e to {a['start_max_spread_e']:.2g} (1 MHz) and "
            f"{b['start_max_spread_over_sigma']:.2g}σ (250 kHz); the clamped variant came "
            f"within {a['clamp_max_abs_error']:.2g} (1 MHz) and {b['clamp_max_abs_error']:.2g} "
            "(250 kHz) of its own e_n.")


def bowl_headline(root: Path = ROOT) -> str:
    """The README's line on the bowl: diffdem and the peers on the longest 0.25 m/s scene
    that all three ran, with the measured force (calibration/bowl/results.json,
    benchmarks/results/peers_cpu.json)."""
    from diffdem.scenes.bowl import MEASURED_F_N, PAPER_DEM_F_N

    cases = json.loads((root / "calibration/bowl/results.json").read_text())["cases"]
    peers = json.loads((root / "benchmarks/results/peers_cpu.json").read_text())["runs"]
    name = "s0.01_v0.25_rev4.75"
    c = cases[name]
    same = {p["code"]: p for p in peers.values()
            if not p.get("speed_only") and p.get("F_n_mean_N") is not None
            and p.get("rod_speed_m_s") == c["rod_speed_m_s"]
            and p.get("stiffness_scale") == c["stiffness_scale"] and p.get("steps") == c["steps"]}
    codes = ", ".join(f"{code} {p['F_n_mean_N']:.3f} ± {p['F_n_sem_N']:.3f} N"
                      for code, p in sorted(same.items()))
    return (f"- **Bowl** (the paper's scene, rod at {c['rod_speed_m_s']:g} m/s, 4.75 revolutions, "
            f"stiffness x{c['stiffness_scale']:g}; `calibration/bowl`, "
            f"`benchmarks/results/peers_cpu.json`): mean F_n diffdem {c['F_n_mean_N']:.3f} ± "
            f"{c['F_n_sem_N']:.3f} N, {codes} on the identical scene. At the paper's 0.5 m/s "
            f"its Yade model gave {PAPER_DEM_F_N[0]} N, the measurement {MEASURED_F_N[0]} ± "
            f"{MEASURED_F_N[1]} N (the signal's spread).")


def drum_headline(root: Path = ROOT) -> str:
    """The README's line on the drum: diffdem against LIGGGHTS at each fill, and the angle's
    slope in the particles' friction (calibration/drum/results.json)."""
    r = json.loads((root / "calibration/drum/results.json").read_text())
    c = r["cases"]
    pairs = []
    for name in sorted(c):
        if name.endswith("_facets") and name.replace("_facets", "_liggghts") in c:
            a, b = c[name], c[name.replace("_facets", "_liggghts")]
            fill = name.split("_")[0].removeprefix("fill")
            pairs.append(f"fill {fill}: {a['angle_mean_deg']:.2f} ± {a['angle_sem_deg']:.2f} "
                         f"against {b['angle_mean_deg']:.2f} ± {b['angle_sem_deg']:.2f} degrees")
    local = r.get("neighbour_slopes_deg_per_unit", {}).get("mu_cc")
    tail = ("; without rolling resistance the angle rises with the particles' friction by "
            + " and ".join(f"{d:.1f} ± {e:.1f} degrees per unit from {lo:g} to {hi:g}"
                           for lo, hi, d, e in local) if local else "")
    scale = next(v["stiffness_scale"] for k, v in c.items() if k.endswith("_facets"))
    return (f"- **Drum** (Froude 0.01, stiffness x{scale:g}; `calibration/drum`): the dynamic "
            "angle of repose, diffdem with facet walls against LIGGGHTS on the same meshes and "
            "spheres, " + "; ".join(pairs) + tail + ".")


def bowl_study(root: Path = ROOT) -> str:
    """diffdem's bowl cases beside the peers' runs of the same scene, and the speeds
    (calibration/bowl/results.json, benchmarks/results/peers_cpu.json)."""
    calibration = json.loads((root / "calibration/bowl/results.json").read_text())
    cases = calibration["cases"]
    peers = json.loads((root / "benchmarks/results/peers_cpu.json").read_text())["runs"]
    rows = ["| stiffness | rod speed | revolutions | code | F_n mean ± SE [N] | SE / mean | "
            "particle-steps/s | source |", "|---|---|---|---|---|---|---|---|"]
    for name, c in cases.items():
        same = [(p["code"], p) for p in peers.values()
                if not p.get("speed_only") and p.get("F_n_mean_N") is not None
                and p.get("rod_speed_m_s") == c.get("rod_speed_m_s")
                and p.get("stiffness_scale") == c.get("stiffness_scale")
                and p.get("steps") == c.get("steps")]
        tunnelled = c["under_floor"] + c["through_wall"]
        flag = (f" ({tunnelled} spheres through a wall: not trustworthy)" if tunnelled else
                f" ({c['out_of_bowl']} spheres over the rim)" if c["out_of_bowl"] else "")
        rev = re.search(r"rev([0-9.]+)(_r[0-9]+)?$", name)
        rev = rev.group(1) if rev else "?"
        cores = c.get("cores_available")  # recorded since the x1 case; unknown before
        who = f"{cores} core{'s' if cores > 1 else ''}" if cores else ""
        if c.get("replica"):
            who = f"replica {c['replica']}" + (f", {who}" if who else "")
        who = f"diffdem ({who})" if who else "diffdem"
        scene = f"x{c['stiffness_scale']:g} | {c['rod_speed_m_s']:g} m/s | {rev}"
        rows.append(f"| {scene} | {who}{flag} | "
                    f"{_f_n(c)} | "
                    f"{_pct(c['F_n_sem_N'] / abs(c['F_n_mean_N']), 2)} | "
                    f"{c['particle_steps_per_s']:.3g} | calibration/bowl, {name} |")
        for _code, p in sorted(same, key=lambda cp: cp[0]):
            procs = max(p.get("processes", [1]))
            who = "1 thread" if procs == 1 else f"1 thread; some segments {procs} MPI processes"
            rows.append(f"| {scene} | {p['code']} ({who}) | "
                        f"{_f_n(p)} | "
                        f"{_pct(p['F_n_sem_N'] / abs(p['F_n_mean_N']), 2)} | "
                        f"{p['particle_steps_per_s']:.3g} | benchmarks/results/peers_cpu.json |")
    pooled = calibration.get("pooled", {})
    lines = []
    for name, c in calibration.get("stiffness_comparison", {}).items():
        a, b = pooled[name], pooled[c["reference"]]
        lines.append(f"- x{a['stiffness_scale']:g} against x1 at {a['rod_speed_m_s']:g} m/s, "
                     f"each pooled over its replicas ({len(a['cases'])} and {len(b['cases'])} "
                     f"run(s), windows {a['window_s']:.2f} s and {b['window_s']:.2f} s): "
                     f"{a['F_n_mean_N']:.3f} ± {a['F_n_sem_N']:.3f} N against "
                     f"{b['F_n_mean_N']:.3f} ± {b['F_n_sem_N']:.3f} N, "
                     f"{100 * c['relative_difference']:+.1f} % ± {100 * c['relative_se']:.1f} %: "
                     f"{c['verdict_text']}.")
    return ("The paper's scene (1422 spheres, stiffness x0.01 or x1 of the ceramic's, the same dt "
            "in every code at each stiffness; "
            "averaged from 0.25 revolutions to the end of the run; runs on this shared 2-core "
            "machine, whose load differed between runs: speeds are indicative, the same-run "
            "ratios are in `benchmarks/results/bowl_speed_cpu.md`):\n\n" + "\n".join(rows)
            + "\n\n\\* the block error had not levelled off: a lower bound."
            + ("\n\nSoftened against physical stiffness (calibration/bowl/summary.md; within 5 % "
               "only where the difference plus two combined standard errors is below 5 %):\n\n"
               + "\n".join(lines) if lines else ""))


def _fitted(rep: dict, parameter: str) -> str:
    p = rep["parameters"][parameter]
    if p["value"] is None:
        return "no value"
    return f"{p['value']:.3f} ± {p['std']:.3f}"


def _short(reason: str) -> str:
    """A fit's reason for no value without its advice (the text after the colon)."""
    return reason.split(": ")[0]


def friction_fit(root: Path = ROOT) -> str:
    """The bowl friction fit's runs, synthetic checks and the paper's fit
    (calibration/bowl_friction/results/)."""
    res = root / "calibration/bowl_friction/results"
    paper = json.loads((res / "paper.json").read_text())
    parameter = paper["bowl"]["parameter"]
    runs = ", ".join(f"{r['value']:g}: {r['F_n_mean_N']:.3f} ± {r['F_n_sem_N']:.3f} N"
                     for r in sorted(paper["bowl"]["runs"], key=lambda r: r["value"]))
    checks = []
    for path in sorted(res.glob("synthetic_*.json")):
        rep = json.loads(path.read_text())
        true = float(path.stem.split("_")[1])
        p = rep["parameters"][parameter]
        verdict = ("refused: " + "; ".join(_short(w) for w in p["reasons"])
                   if p["value"] is None else
                   f"{abs(p['value'] - true) / p['std']:.1f} σ from the truth")
        checks.append(f"true {true:g} → {_fitted(rep, parameter)} ({verdict})")
    p = paper["parameters"][parameter]
    fit = (f"{_fitted(paper, parameter)}" if p["value"] is not None else
           "no value, because " + "; ".join(_short(w) for w in paper["reasons"]))
    return (f"Bowl runs (`calibration/bowl_friction/summary.md`), mean F_n against {parameter}: "
            f"{runs}. Synthetic checks (a run the measurement, its neighbours the line): "
            f"{'; '.join(checks)}. On the paper's {paper['bowl']['measured_F_n_N']:g} ± "
            f"{paper['bowl']['measured_sigma_N']:g} N: {parameter} {fit}. "
            + paper.get("reach", ""))


def ensemble(root: Path = ROOT) -> str:
    """The whole machine on an ensemble (benchmarks/results/ensemble_cpu.json)."""
    doc = json.loads((root / "benchmarks/results/ensemble_cpu.json").read_text())
    ways = doc["ways"]
    base = ways["liggghts"]["throughput"]["particle_steps_per_s"]
    parts = [f"LIGGGHTS, {doc['replicas']} processes: {base:.3g}"]
    for name, label in (("diffdem_batch", "diffdem, one vmapped batch"),
                        ("diffdem_processes", "diffdem, one process per core")):
        t = ways[name]["throughput"]
        parts.append(f"{label}: {t['particle_steps_per_s']:.3g} "
                     f"({t['particle_steps_per_s'] / base:.2f}x; without compiling "
                     f"{t['without_compile']:.3g}, {t['without_compile'] / base:.2f}x)")
    return (f"{doc['replicas']} replicas of the bowl on all {doc['replicas']} cores at once "
            f"(`benchmarks/results/ensemble_cpu.md`, one invocation), particle-steps/s: "
            + "; ".join(parts) + ".")


def split_pairs(root: Path = ROOT) -> str:
    """One run on several host devices (benchmarks/results/split_pairs_cpu.json): its pair
    list split, or its spheres partitioned by space."""
    doc = json.loads((root / "benchmarks/results/split_pairs_cpu.json").read_text())
    parts = []
    for row in doc["rows"]:
        ps = row["particle_steps_per_s"]
        text = []
        for kind, ways in (("pairs split", ("split", "split, single-threaded")),
                           ("domains", ("domains", "domains, single-threaded"))):
            if ways[0] not in ps:
                continue
            best = max(ways, key=lambda w: ps[w])
            text.append(f"{kind} {ps[best]:.3g} ({best}, {ps[best] / ps['default']:.2f}x "
                        f"and {ps[best] / ps['one core']:.2f}x)")
        parts.append(f"{row['case']}: one device with XLA's threads {ps['default']:.3g}, one "
                     f"pinned core {ps['one core']:.3g}; " + ", ".join(text)
                     + f"; positions {row['max_position_difference_per_radius']:.1g} radii "
                     "apart")
    load = doc["load_average_at_start"][0], doc["load_average_at_end"][0]
    return (f"One run on {doc['devices']} host devices on {doc['cpus']} cores, each ratio "
            "against XLA's threads, then one core "
            f"(`benchmarks/results/split_pairs_cpu.md`, {doc['rounds']} rounds; load average "
            f"{load[0]:.2f} at the start, {load[1]:.2f} at the end), particle-steps/s: "
            + "; ".join(parts) + ".")


def _load(root: Path, name: str) -> dict:
    return json.loads((root / name).read_text())


def surface_study(root: Path = ROOT) -> str:
    """docs/surface.md: the paper's map, the tally's cost, the convergence study, LIGGGHTS and
    the stiffness check (calibration/surface/*.json, benchmarks/results/surface_cost_cpu.json)."""
    paper = _load(root, "calibration/surface/results.json")["cases"]["long"]
    t = paper["surface"]["totals"]
    pr = paper["surface"]["profile"]
    cost = {r["tally"]: r for r in _load(root, "benchmarks/results/surface_cost_cpu.json")["rows"]}
    conv = _load(root, "calibration/surface/convergence.json")
    lig = _load(root, "calibration/surface/liggghts_long_facets.json")
    ana = _load(root, "calibration/surface/liggghts_long.json")
    tri = _load(root, "calibration/surface/liggghts_long_triangles.json")
    one = _load(root, "calibration/surface/liggghts_paper.json")
    stiff = _load(root, "calibration/surface/stiffness.json")

    def touched(d):
        return sum(not e for e in d["empty_in_both"])

    def apart(d):  # the bins outside two standard errors, with diffdem's side of them
        n = len(d["z"])
        return [f"{(k + 0.5) * 360 / n - (360 if (k + 0.5) * 360 / n > 180 else 0):+.1f} deg "
                f"(diffdem {'higher' if d['z'][k] > 0 else 'lower'}, {d['z'][k]:+.1f} SE)"
                for k in range(n) if not d["agree_within_2se"][k]] or ["none"]

    c = conv["chosen_patches"]
    res = {(r["angle_deg"], r["height_mm"]): r for r in conv["resolutions"]}
    coarse = res[(2 * c["angle_deg"], 2 * c["height_mm"])]
    thr = {r["threshold_m_s"]: r for r in conv["thresholds"]}[conv["chosen_threshold_m_s"]]
    same = [r["label"] for r in stiff["rows"] if r.get("z_from_equal") is not None
            and abs(r["z_from_equal"]) < 2]
    differ = [r["label"] for r in stiff["rows"] if r.get("z_from_equal") is not None
              and abs(r["z_from_equal"]) >= 2]
    scaled = {r["statistic"]: r for r in stiff["rows"] if "hertz_ratio" in r}

    def e(key):
        v, err = t[key], t[f"{key}_sem"]
        return f"{v:.3g} ± {err:.2g}" if err is not None else f"{v:.3g}"

    return (
        "- **The paper's bowl** (stiffness x0.01, 0.5 m/s, window 0.25-4.25 rev: the `long` "
        "case of `calibration/surface/run.py`, `long_surface.png`, `long_impacts.png`): "
        f"{e('impacts_per_s')} impacts per second on the rod ({e('impacts_per_s_cap')} on the "
        f"cap), mean normal speed {e('mean_impact_speed_m_s')} m/s, {e('contacts')} contacts at "
        f"any time; Preston rate {e('preston_rate_N_m_s')} N m/s; impact power "
        f"{e('impact_power_W')} W, tangential dissipation {e('tangential_dissipation_W')} W; the "
        f"patches' force {t['force_along_N']:.3f} N along the motion against the records' "
        f"{paper['F_n_mean_N']:.3f} N. Where it is hit: {_pct(pr['front_45_share'], 0)} of the "
        f"side's normal force acts within 45 deg of the front and {_pct(pr['front_90_share'])} "
        f"within 90 deg (the back, in the void the rod leaves behind it, is barely touched); "
        f"{_pct(pr['towards_wall_share'], 0)} on the half facing the bowl's wall, the most "
        f"at {pr['largest_angle_deg']:+.1f} deg (bins of the map: noisy); "
        f"{_pct(pr['lowest_10mm_share'], 0)} on the lowest 10 mm of the side; contacts reach "
        f"{1e3 * pr['highest_touched_m']:.0f} mm up the rod; the cap takes "
        f"{_pct(pr['cap_share'])} of the normal force.\n"
        f"- **Cost** (`benchmarks/surface_cost.py`, the dragged bed): "
        f"{_pct(cost['nearest']['cost_vs_off'])} of the step with nearest assignment, "
        f"{_pct(cost['smooth']['cost_vs_off'])} with smooth; the trajectory is identical.\n"
        f"- **Patch size and threshold** (`calibration/surface/convergence.py`, one run on "
        "patches half the size merged back exactly): halving "
        f"{coarse['angle_deg']:g} deg x {coarse['height_mm']:g} mm patches reveals "
        f"{_pct(coarse['halved_normal_stress_Pa_hidden'], 0)} of the normal stress beyond "
        f"noise; halving {c['angle_deg']:g} deg x {c['height_mm']:g} mm reveals "
        f"{_pct(c['halved_normal_stress_Pa_hidden'], 0)}, and its patches carry "
        f"{_pct(c['normal_stress_Pa_noise'], 0)} noise over one revolution (a longer window "
        f"lowers it): the default. {conv['chosen_threshold_m_s']:g} m/s keeps "
        f"{_pct(thr['energy_share'])} of the impact energy of the contacts begun faster than "
        f"0.01 m/s ({_pct(thr['share_of_contacts_begun'], 0)} of all contacts begun).\n"
        f"- **Against LIGGGHTS** (`calibration/surface/liggghts.py`: the reference input with "
        "`fix mesh/surface/stress` dumped per triangle, compared by angle only, as its rod's "
        f"facets span the full height; window {lig['window_rev'][0]:g}-"
        f"{lig['window_rev'][1]:g} rev, `liggghts_long_facets.md`): on the identical bowl "
        "(diffdem's facet walls with LIGGGHTS' 64 and 24 segments) the side's mean normal "
        f"stress agrees within two combined standard errors in {_pct(lig['share_agreeing'], 0)} "
        f"of the {len(lig['z'])} angle bins ({_pct(lig['share_agreeing_where_touched'], 0)} of "
        f"the {touched(lig)} that either code's spheres touched); with diffdem's analytic rod "
        f"{_pct(ana['share_agreeing'], 0)} ({_pct(ana['share_agreeing_where_touched'], 0)}); "
        f"over the default one revolution {_pct(one['share_agreeing'], 0)} "
        f"({_pct(one['share_agreeing_where_touched'], 0)}). Apart on the identical bowl: "
        + ", ".join(apart(lig)) + "; the rod's F_n over the window "
        f"{lig['diffdem']['F_n_mean_N']:.3f} N against LIGGGHTS' "
        f"{lig['liggghts']['F_n_mean_N']:.3f} ± {lig['liggghts']['F_n_sem_N']:.3f} N. The same "
        "bowl mapped by the rod's own triangles, each contact on the triangle diffdem's mesh "
        f"gives it (`liggghts_long_triangles.md`): {_pct(tri['share_agreeing'], 0)} "
        f"({_pct(tri['share_agreeing_where_touched'], 0)} of the touched); apart: "
        + ", ".join(apart(tri)) + f"; the cap {tri['diffdem']['cap_mean_Pa']:.0f} ± "
        f"{tri['diffdem']['cap_sem_Pa']:.0f} Pa against LIGGGHTS' "
        f"{tri['liggghts']['cap_mean_Pa']:.0f} ± {tri['liggghts']['cap_sem_Pa']:.0f} Pa "
        f"(by the contacts' normals, with the patches: {lig['diffdem']['cap_mean_Pa']:.0f} ± "
        f"{lig['diffdem']['cap_sem_Pa']:.0f} Pa). The difference is where LIGGGHTS books a "
        "contact on the rod's rim edge: on the cap's triangle, whose |f · n| keeps only its "
        f"vertical part (its cap triangles took {lig['liggghts']['cap_horizontal_push_N']:.2f} N "
        "of push towards the rod's axis, which no flat face can give); given back to the side "
        "at its angle, the profiles agree in "
        f"{_pct(lig['share_agreeing_with_rim'], 0)} of the bins "
        f"({_pct(lig['share_agreeing_with_rim_where_touched'], 0)} of the touched; analytic "
        f"rod {_pct(ana['share_agreeing_with_rim'], 0)}, one revolution "
        f"{_pct(one['share_agreeing_with_rim'], 0)}).\n"
        "- **Stiffness** (`calibration/surface/stiffness.py`, the lowest 500 spheres, x1 "
        "against x0.01): within two standard errors of each other: "
        + "; ".join(same) + ". Not: " + ("; ".join(differ) or "none") + "; per impact the "
        f"median peak force x {scaled['median_peak_force']['ratio']:.3g} and duration x "
        f"{scaled['median_duration']['ratio']:.3g} (Hertz at one speed: x "
        f"{scaled['median_peak_force']['hertz_ratio']:.3g} and x "
        f"{scaled['median_duration']['hertz_ratio']:.3g}). A softened run's maps stand for the "
        "physical bed in the statistics that agree here, not in the others; peak forces and "
        "contact times are to be scaled by Hertz's law or taken at x1.")


def surface_gradient(root: Path = ROOT) -> str:
    """docs/surface.md: the map statistic's derivative against central differences
    (calibration/surface/gradient.json)."""
    g = _load(root, "calibration/surface/gradient.json")
    rows = ["| assignment | window (steps) | window (ms) | d/d mu_cs (jvp) | d/d mu_cs (central, "
            f"h = {g['h']:g}) | relative difference |", "|---|---|---|---|---|---|"]
    for r in g["rows"]:
        zero = max(abs(r["derivative_jvp"]), abs(r["derivative_central"])) < 1e-9
        rows.append(f"| {r['assignment']} | {r['steps']} | {1e3 * r['window_s']:.2f} | "
                    f"{r['derivative_jvp']:.4g} | {r['derivative_central']:.4g} | "
                    + ("both zero to rounding (no contact moved a patch's Preston sum) |" if zero
                       else f"{r['relative_difference']:.2g} |"))
    good = [r for r in g["rows"] if r["assignment"] == "smooth"
            and r["relative_difference"] <= 0.05]
    horizon = max(r["steps"] for r in good) if good else None
    return ("The statistic: the coefficient of variation of the Preston rate's angular "
            f"profile, from the dragged bed ({g['state']}, mu_cs = {g['mu_cs']:g}).\n\n"
            + "\n".join(rows) + "\n\n"
            + (f"With smooth assignment the two agree within 5 % up to {horizon} steps "
               f"({1e3 * horizon * g['dt_s']:.2g} ms of the bed's motion): over such windows the "
               "gradient is the derivative of what the map measures. Over longer windows they "
               "part, with either assignment: the trajectory's own sensitivity grows "
               "exponentially (benchmarks/results/gradient_horizon_cpu.md), and a one-"
               "trajectory derivative of a map over a long window is not the derivative of "
               "its mean (the long-run sensitivities are another estimator's business)."
               if horizon else "No window agreed within 5 %."))


def surface_headline(root: Path = ROOT) -> str:
    """The README's line on the surface maps."""
    paper = _load(root, "calibration/surface/results.json")["cases"]["long"]
    t = paper["surface"]["totals"]
    pr = paper["surface"]["profile"]
    lig = _load(root, "calibration/surface/liggghts_long_facets.json")
    cost = {r["tally"]: r for r in _load(root, "benchmarks/results/surface_cost_cpu.json")["rows"]}
    return (f"- **Contact intensities on the rod** (`calibration/surface`, "
            f"[surface.md](docs/surface.md)): on the paper's bowl over 4 revolutions "
            f"{t['impacts_per_s']:.3g} ± "
            f"{t['impacts_per_s_sem']:.2g} impacts per second at a mean normal speed of "
            f"{t['mean_impact_speed_m_s']:.3f} m/s, Preston rate {t['preston_rate_N_m_s']:.3g} ± "
            f"{t['preston_rate_N_m_s_sem']:.2g} N m/s, {_pct(pr['front_45_share'], 0)} of the "
            "side's normal force within 45 deg of the front; the side's "
            f"normal stress by angle agrees with LIGGGHTS' `fix mesh/surface/stress` on the "
            f"identical bowl within two standard errors in {_pct(lig['share_agreeing'], 0)} of "
            f"the angle bins ({_pct(lig['share_agreeing_where_touched'], 0)} of those touched; "
            f"{_pct(lig['share_agreeing_with_rim'], 0)} with the rim's contacts LIGGGHTS books on "
            "its cap given back to the side); the tally costs {_pct(cost['nearest']['cost_vs_off'])} of a step.")


BLOCKS = {"drop_study": drop_study, "bowl_study": bowl_study, "friction_fit": friction_fit,
          "ensemble": ensemble, "split_pairs": split_pairs, "bowl_headline": bowl_headline,
          "drum_headline": drum_headline, "surface_study": surface_study,
          "surface_gradient": surface_gradient, "surface_headline": surface_headline}
#: the files whose results blocks are written here
PAGES = ("README.md", "docs/results.md", "docs/engine.md", "benchmarks/README.md",
         "docs/surface.md")
#: a block may be empty (a new one), so the newline before its end marker is optional: the
#: lazy match must stop at the block's own end marker, never run on to the next block's
PATTERN = re.compile(r"(<!-- results: (\w+) -->\n)(.*?)\n?(<!-- /results -->)", re.S)


def wrapped(block: str, width: int = 100) -> str:
    """``block`` with its paragraphs and list items wrapped at ``width`` (tables as they are)."""
    import textwrap

    out = []
    for line in block.split("\n"):
        if line.startswith("|") or len(line) <= width:
            out.append(line)
        else:
            lead = "  " if line.startswith("- ") else ""
            out.append(textwrap.fill(line, width, subsequent_indent=lead,
                                     break_long_words=False, break_on_hyphens=False))
    return "\n".join(out)


def rewrite(text: str, root: Path = ROOT) -> str:
    def fill(m):
        return m.group(1) + wrapped(BLOCKS[m.group(2)](root)) + "\n" + m.group(4)

    return PATTERN.sub(fill, text)


if __name__ == "__main__":
    for page in PAGES:
        path = ROOT / page
        path.write_text(rewrite(path.read_text()))
        print(f"wrote the results blocks of {path}")
