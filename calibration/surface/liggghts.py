"""The rod's normal stress by angle: diffdem's surface map against LIGGGHTS'
``fix mesh/surface/stress`` on the identical bowl.

Usage:
    python calibration/surface/liggghts.py                 # long_facets (4.25 rev): ~4 min
    python calibration/surface/liggghts.py --case long --reuse   # the analytic rod against it
    python calibration/surface/liggghts.py --case paper    # 1.25 rev: ~2 min
    python calibration/surface/liggghts.py --reuse         # compare an existing run again

LIGGGHTS runs the reference input of benchmarks/peers/liggghts_bowl/ (64-segment bowl,
24-segment rod, skin 0.3 mm, the packaged packing; stiffness x0.01, dt 0.25 r_min
sqrt(rho / E_ceramic), 0.25 s settling, then the case's revolutions at 0.5 m/s) with one line
added
before the drag: ``dump mesh/vtk`` of the rod every ``--dump-every`` steps with its
per-triangle stress (``normal_stress_average``: |f . n| / area of the force the spheres put on
the triangle at that step, LIGGGHTS' fix_mesh_surface_stress.cpp). Its rod's side facets span
the full height, so the comparison is by angle only: each 15 deg segment (two triangles) of
the 24-gon against the column of diffdem's side patches in that angle bin (a case of
calibration/surface/run.py: ``long_facets``, the identical bowl, diffdem's facet walls with
LIGGGHTS' segments; ``long`` and ``paper``, diffdem's analytic walls; default patches, the
same window from 0.25 revolutions to the end, records whose middle lies in it; the normal
stress of a column is its patches' normal-force integral over the window's time and the
column's area).
LIGGGHTS' samples are block-averaged (diffdem.statistics.block_sem) for their standard error.
LIGGGHTS books a contact on the rim edge (side meets cap) on the cap's triangle, whose stress
|f . n| keeps only its vertical part; diffdem counts it on the side. The per-triangle force
vectors (``stresscomponents``) give the cap triangles' push towards the rod's axis, which no
flat face contact gives: added back to the side segment at the same angle, it is the
profile's second comparison (``with_rim``).
Angles are counted in the rod's frame from its direction of motion towards the bowl's wall.
Writes
liggghts_CASE.json, liggghts_CASE.md and liggghts_CASE.png here.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from report import heading, saved, wrote

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(HERE))
PEER = ROOT / "benchmarks" / "peers" / "liggghts_bowl"
RUNS = HERE / "runs"
#: the share of bins whose means must agree within two combined standard errors
AGREE_SHARE = 0.8


def case_config(case: str):
    """The bowl config of a case of run.py."""
    from run import CASES

    from diffdem.config import load_bowl_config

    return load_bowl_config(None, {("surface", "map"): "on", **CASES[case]})


def run_liggghts(work: Path, cfg, dump_every: int) -> dict:
    """The reference input with the rod's stress dumped, run in ``work``; its facts."""
    from diffdem.scenes import bowl

    scene = bowl.scene(cfg)
    dt = scene.schedule.dt
    period = scene.schedule.unit_seconds
    nsettle = round(cfg["run"]["settle_time"] / dt)
    ndrag = round(cfg["run"]["revolutions"] * period / dt)
    if work.exists():
        shutil.rmtree(work)
    (work / "post").mkdir(parents=True)
    shutil.copy(ROOT / "src" / "diffdem" / "data" / "bowl_initial_packing.csv", work)
    subprocess.run([sys.executable, str(PEER / "make_inputs.py")], cwd=work, check=True)
    text = (PEER / "in.bowl").read_text()
    dump = (f"dump dmesh all mesh/vtk {dump_every} post/rod_*.vtk output face stress "
            "stresscomponents rod\n")
    assert text.rstrip().endswith("run ${ndrag}")
    (work / "in.stress").write_text(text.rstrip()[:-len("run ${ndrag}")] + dump
                                    + "run ${ndrag}\n")
    cmd = ["liggghts", "-in", "in.stress", "-var", "escale",
           repr(cfg["run"]["stiffness_scale"]), "-var", "dt", repr(dt), "-var", "nsettle",
           str(nsettle), "-var", "ndrag", str(ndrag), "-var", "period", repr(period),
           "-log", "full.log"]
    t0 = time.perf_counter()
    with open(work / "screen.txt", "w") as fh:
        subprocess.run(cmd, cwd=work, check=True, stdout=fh, stderr=subprocess.STDOUT,
                       env=dict(os.environ, OMP_NUM_THREADS="1"))
    version = re.search(r"LIGGGHTS \(([^)]*)\)", (work / "screen.txt").read_text())
    facts = {"command": " ".join(cmd), "wall_s": time.perf_counter() - t0,
             "version": version.group(1) if version else "unknown", "dt_s": dt,
             "nsettle": nsettle, "ndrag": ndrag, "period_s": period,
             "dump_every": dump_every}
    (work / "facts.json").write_text(json.dumps(facts, indent=2) + "\n")
    return facts


def read_vtk(path: Path):
    """(points (V, 3), normal_stress_average and shear_stress_average per cell) of one dump."""
    lines = path.read_text().split("\n")
    k = next(i for i, s in enumerate(lines) if s.startswith("POINTS"))
    n = int(lines[k].split()[1])
    vals, j = [], k + 1
    while len(vals) < 3 * n:
        vals += lines[j].split()
        j += 1
    points = np.asarray(vals[:3 * n], float).reshape(n, 3)
    fields = []
    for name in ("normal_stress_average", "shear_stress_average"):
        k = next(i for i, s in enumerate(lines) if s.startswith(name))
        cells = int(lines[k].split()[2])
        vals, j = [], k + 1
        while len(vals) < cells:
            vals += lines[j].split()
            j += 1
        fields.append(np.asarray(vals[:cells], float))
    vector = None  # stresscomponents: each triangle's force / area (absent in older runs)
    k = next((i for i, s in enumerate(lines) if s.startswith("stress 3")), None)
    if k is not None:
        cells = int(lines[k].split()[2])
        vals, j = [], k + 1
        while len(vals) < 3 * cells:
            vals += lines[j].split()
            j += 1
        vector = np.asarray(vals[:3 * cells], float).reshape(cells, 3)
    return points, fields[0], fields[1], vector


def liggghts_profile(work: Path, facts: dict, angles: int, window) -> dict:
    """Per angle bin of the rod's side: LIGGGHTS' mean normal stress over the window's dumps
    and its block-averaged standard error; the cap's too."""
    from diffdem.statistics import block_sem

    files = sorted((work / "post").glob("rod_*.vtk"), key=lambda p: int(p.stem.split("_")[1]))
    dt, nsettle, period = facts["dt_s"], facts["nsettle"], facts["period_s"]
    omega = 2 * math.pi / period
    d = 0.025
    samples, shear, rim, phi, side = [], [], [], None, None
    for f in files:
        step = int(f.stem.split("_")[1])
        t_drag = (step - nsettle) * dt  # time since the rod started
        if not window[0] <= t_drag <= window[1]:
            continue
        points, stress, tangential, vector = read_vtk(f)
        if phi is None:  # the triangles in the rod's frame, from this dump's pose
            theta = omega * t_drag
            c, s = math.cos(theta), math.sin(theta)
            tri = points.reshape(-1, 3, 3).mean(axis=1)
            body = np.column_stack([c * tri[:, 0] + s * tri[:, 1] - d,
                                    -s * tri[:, 0] + c * tri[:, 1], tri[:, 2]])
            # body frame: x outward (the radial direction at angle 0), y along the motion
            phi = np.degrees(np.arctan2(body[:, 0], body[:, 1])) % 360.0
            normals = np.cross(*(np.diff(points.reshape(-1, 3, 3), axis=1)[:, k]
                                 for k in (0, 1)))
            side = np.abs(normals[:, 2]) < 1e-6 * np.linalg.norm(normals, axis=1)
        samples.append(stress)
        shear.append(tangential)
        if vector is not None:  # the cap triangles' push towards the rod's axis (N)
            theta = omega * t_drag
            centre = points.reshape(-1, 3, 3).mean(axis=1)[:, :2]
            e_r = centre - d * np.array([math.cos(theta), math.sin(theta)])
            e_r /= np.linalg.norm(e_r, axis=1, keepdims=True)
            tri = points.reshape(-1, 3, 3)
            area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]),
                                        axis=1)
            rim.append(np.where(side, 0.0, -np.sum(vector[:, :2] * e_r, axis=1) * area))
    samples, shear = np.asarray(samples), np.asarray(shear)
    bins = np.floor(phi / (360.0 / angles)).astype(int) % angles
    out = {"samples": len(samples), "mean_Pa": [], "sem_Pa": [], "sem_converged": [],
           "shear_Pa": [], "shear_sem_Pa": []}
    for b in range(angles):
        series = samples[:, side & (bins == b)].mean(axis=1)  # equal areas
        e = block_sem(series)
        out["mean_Pa"].append(float(series.mean()))
        out["sem_Pa"].append(e.sem)
        out["sem_converged"].append(e.converged)
        # |the triangles' tangential force| / area, averaged over the segment's two
        tangential = shear[:, side & (bins == b)].mean(axis=1)
        out["shear_Pa"].append(float(tangential.mean()))
        out["shear_sem_Pa"].append(block_sem(tangential).sem)
    if rim:  # the side's load with the rim's contacts LIGGGHTS books on the cap given back
        rim = np.asarray(rim)
        tri = points.reshape(-1, 3, 3)
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]),
                                    axis=1)
        out["with_rim_Pa"], out["with_rim_sem_Pa"] = [], []
        for b in range(angles):
            a_side = area[side & (bins == b)].sum()
            load = (samples[:, side & (bins == b)] * area[side & (bins == b)]).sum(1) \
                + rim[:, ~side & (bins == b)].sum(1)
            out["with_rim_Pa"].append(float(load.mean() / a_side))
            out["with_rim_sem_Pa"].append(block_sem(load / a_side).sem)
        out["cap_horizontal_push_N"] = float(rim.sum(1).mean())
    cap = samples[:, ~side].mean(axis=1)
    out["cap_mean_Pa"], out["cap_sem_Pa"] = float(cap.mean()), block_sem(cap).sem
    # the rod's force along its motion over the same window (force.csv: every 20 steps)
    f = np.loadtxt(work / "force.csv", delimiter=",", skiprows=1)
    first = -(-(nsettle + 1) // 20) * 20  # fix print fires on steps that 20 divides
    t = (first + 20 * np.arange(len(f)) - nsettle) * dt
    fn = -np.sin(omega * t) * f[:, 0] + np.cos(omega * t) * f[:, 1]
    win = (t >= window[0]) & (t <= window[1])
    out["F_n_mean_N"], out["F_n_sem_N"] = float(fn[win].mean()), block_sem(fn[win]).sem
    out["F_z_mean_N"], out["F_z_sem_N"] = float(f[win, 2].mean()), block_sem(f[win, 2]).sem
    return out


def diffdem_profile(path: Path) -> dict:
    """Per angle bin: the normal stress of diffdem's side column (its patches' normal-force
    integrals over the window's time and the column's area) and its standard error (the
    column merged into one patch before the ratio: surface_maps.coarsened), and the cap's."""
    from diffdem import surface_maps as sm

    patches, tally, replicas = sm.read(path)
    a = patches.angles
    if patches.facets:  # the mesh's triangles into the angle bins of their centres, the cap
        angle, _ = patches.centres()
        side = patches.side_mask()
        labels = np.where(side, np.floor(angle / (360.0 / a)).astype(int) % a, a)
        m = sm.grouped(patches, tally, labels, replicas)
        m["areas_m2"] = patches.areas() @ (labels[:, None] == np.arange(a + 1)).astype(float)
        m["window_s"] = float(np.sum(np.asarray(tally["time"])[-1]))
    else:
        column, merged = sm.coarsened(patches, tally, 1, patches.heights, patches.rings)
        m = sm.maps(column, merged, replicas)
    # LIGGGHTS' shear stress is |the triangle's summed tangential force| / area at a step,
    # diffdem's the sum of its contacts' |F_t| / area: the same with one contact per
    # triangle (the rod holds about four at a time), an upper bound with more
    return {"tangential_Pa": m["tangential_stress_Pa"][:a].tolist(),
            "tangential_sem_Pa": m["tangential_stress_Pa_sem"][:a].tolist(),
            "mean_Pa": m["normal_stress_Pa"][:a].tolist(),
            "sem_Pa": m["normal_stress_Pa_sem"][:a].tolist(),
            "sem_converged": m["normal_stress_Pa_converged"][:a].tolist(),
            "cap_mean_Pa": float(np.sum(m["normal_stress_Pa"][a:] * m["areas_m2"][a:])
                                 / np.sum(m["areas_m2"][a:])),
            "cap_sem_Pa": float(np.sqrt(np.sum((m["normal_stress_Pa_sem"][a:]
                                                * m["areas_m2"][a:]) ** 2))
                                / np.sum(m["areas_m2"][a:])),
            "angles": a, "window_s": m["window_s"],
            "F_n_mean_N": float(m["force_along_N"].sum()),
            "F_z_mean_N": float(m["force_z_N"].sum()),
            "F_z_cap_N": float(m["force_z_N"][a:].sum())}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="long_facets",
                    choices=("long_facets", "long_triangles", "long", "paper"),
                    help="the case of run.py whose diffdem run is compared (LIGGGHTS runs its "
                    "scene, once per length: cases of one length share its run)")
    ap.add_argument("--reuse", action="store_true", help="compare the LIGGGHTS run in runs/")
    ap.add_argument("--dump-every", type=int, default=100)
    args = ap.parse_args(argv)


    cfg = case_config(args.case)
    work = RUNS / f"liggghts_rev{cfg['run']['revolutions']:g}"
    facts = (json.loads((work / "facts.json").read_text()) if args.reuse
             else run_liggghts(work, cfg, args.dump_every))
    ours = diffdem_profile(RUNS / f"{args.case}.h5")
    period = facts["period_s"]
    window = (cfg["run"]["window_start"] * period, cfg["run"]["window_end"] * period)
    theirs = liggghts_profile(work, facts, ours["angles"], window)
    a, b = np.asarray(ours["mean_Pa"]), np.asarray(theirs["mean_Pa"])
    sa, sb = np.asarray(ours["sem_Pa"]), np.asarray(theirs["sem_Pa"])
    empty = (a == 0) & (b == 0)  # no contact in either code over the window: they agree
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.where(empty, 0.0, (a - b) / np.hypot(sa, sb))
    agree = empty | (np.abs(z) <= 2.0)
    touched = ~empty
    with np.errstate(invalid="ignore", divide="ignore"):
        zt = np.where(empty, 0.0, (np.asarray(ours["tangential_Pa"]) - theirs["shear_Pa"])
                      / np.hypot(ours["tangential_sem_Pa"], theirs["shear_sem_Pa"]))
    if "with_rim_Pa" in theirs:
        with np.errstate(invalid="ignore", divide="ignore"):
            zr = np.where(empty, 0.0, (a - np.asarray(theirs["with_rim_Pa"]))
                          / np.hypot(sa, theirs["with_rim_sem_Pa"]))
        rim_agree = empty | (np.abs(zr) <= 2.0)
        rim = {"z_with_rim": zr.tolist(), "share_agreeing_with_rim": float(rim_agree.mean()),
               "share_agreeing_with_rim_where_touched": float(rim_agree[touched].mean())}
    else:
        rim = {}
    doc = {"case": args.case, "walls": cfg["walls"]["model"], "z_tangential": zt.tolist(), **rim,
           "window_rev": [cfg["run"]["window_start"], cfg["run"]["window_end"]],
           "diffdem": ours, "liggghts": theirs, "liggghts_run": facts,
           "z": z.tolist(), "agree_within_2se": agree.tolist(), "empty_in_both": empty.tolist(),
           "share_agreeing": float(agree.mean()),
           "share_agreeing_where_touched": float(agree[touched].mean()),
           "required_share": AGREE_SHARE,
           # the test: at least 80 % of the angle bins (a bin neither code's spheres
           # touched agrees exactly); the touched bins' share is the stricter view, beside it
           "passed": bool(agree.mean() >= AGREE_SHARE),
           "passed_where_touched": bool(agree[touched].mean() >= AGREE_SHARE),
           }
    saved(doc, f"liggghts_{args.case}", markdown)
    plot(doc, HERE / f"liggghts_{args.case}.png")


def markdown(doc: dict) -> str:
    ours, theirs = doc["diffdem"], doc["liggghts"]
    n = ours["angles"]
    lines = [*heading("The rod's normal stress by angle: diffdem against LIGGGHTS",
                      "liggghts.py"),
             wrote(doc)[:-1] + "; LIGGGHTS "
             f"{doc['liggghts_run']['version']}: `{doc['liggghts_run']['command']}` "
             f"({doc['liggghts_run']['wall_s']:.0f} s).", "",
             f"The paper's bowl (stiffness x0.01, 0.5 m/s), window {doc['window_rev'][0]:g}-"
             f"{doc['window_rev'][1]:g} revolutions; diffdem's {doc['walls']} walls and default "
             f"patches (the `{doc['case']}` case of run.py), "
             f"LIGGGHTS' 24-segment rod mesh sampled every {doc['liggghts_run']['dump_every']} "
             f"steps ({theirs['samples']} samples). Angle from the rod's direction of motion "
             "towards the bowl's wall; mean normal stress over the rod's side at that angle "
             "(full height), Pa +- standard error (block averaging; * : not levelled off).", "",
             "| angle (deg) | diffdem (Pa) | LIGGGHTS (Pa) | z | within 2 SE | tangential: "
             "diffdem (Pa) | LIGGGHTS (Pa) | z |", "|---|---|---|---|---|---|---|---|"]

    def v(x, e, ok):
        return f"{x:.1f} +- {e:.1f}{'' if ok else '*'}"

    for k in range(n):
        if doc["empty_in_both"][k]:
            lines.append(f"| {(k + 0.5) * 360 / n:.1f} | 0 | 0 | - | yes (no contact in "
                         "either) | 0 | 0 | - |")
            continue
        lines.append(f"| {(k + 0.5) * 360 / n:.1f} | "
                     f"{v(ours['mean_Pa'][k], ours['sem_Pa'][k], ours['sem_converged'][k])} | "
                     f"{v(theirs['mean_Pa'][k], theirs['sem_Pa'][k], theirs['sem_converged'][k])}"
                     f" | {doc['z'][k]:+.2f} | {'yes' if doc['agree_within_2se'][k] else 'no'} | "
                     f"{ours['tangential_Pa'][k]:.1f} +- {ours['tangential_sem_Pa'][k]:.1f} | "
                     f"{theirs['shear_Pa'][k]:.1f} +- {theirs['shear_sem_Pa'][k]:.1f} | "
                     f"{doc['z_tangential'][k]:+.2f} |")
    if "with_rim_Pa" in theirs:
        lines += ["", "LIGGGHTS books a contact on the rod's rim edge on the cap's triangle, "
                  "whose |f . n| counts only its vertical part: its cap triangles took "
                  f"{theirs['cap_horizontal_push_N']:.3f} N of push towards the rod's axis. With "
                  "that push given back to the side segment at its angle, the side's profile "
                  f"agrees with diffdem's in {100 * doc['share_agreeing_with_rim']:.0f} % of "
                  f"the bins ({100 * doc['share_agreeing_with_rim_where_touched']:.0f} % of the "
                  "touched), z by angle: " + ", ".join(
                      f"{(k + 0.5) * 360 / n:.1f}: {z:+.1f}" for k, z in
                      enumerate(doc["z_with_rim"]) if not doc["empty_in_both"][k]) + "."]
    lines += ["", f"The rod's F_n over the window: diffdem {ours['F_n_mean_N']:.3f} N (the "
              f"patches' sum), LIGGGHTS {theirs['F_n_mean_N']:.3f} +- {theirs['F_n_sem_N']:.3f} N "
              "(its force.csv).", "", f"Cap (bottom face, mean over its area): diffdem "
              f"{ours['cap_mean_Pa']:.1f} +- {ours['cap_sem_Pa']:.1f} Pa, LIGGGHTS "
              f"{theirs['cap_mean_Pa']:.1f} +- {theirs['cap_sem_Pa']:.1f} Pa. The two define it "
              "differently at the rim: diffdem counts a contact on the rim as the cap's when its "
              "normal points more than 45 deg below the horizontal, LIGGGHTS counts an edge "
              "contact on the triangle that owns the edge. The rod's whole vertical force: "
              f"diffdem {ours['F_z_mean_N']:.3f} N ({ours['F_z_cap_N']:.3f} N of it on the cap), "
              f"LIGGGHTS {theirs['F_z_mean_N']:.3f} +- {theirs['F_z_sem_N']:.3f} N.", "",
              "Bins agreeing within two combined standard errors: "
              f"{100 * doc['share_agreeing']:.0f} % of all {n} (a bin neither code's spheres "
              f"touched agrees exactly); required: at least {100 * doc['required_share']:.0f} "
              "%: " + ("**passed**" if doc["passed"] else "**not passed**")
              + f". Of the {sum(not e for e in doc['empty_in_both'])} bins either code's "
              f"spheres touched: {100 * doc['share_agreeing_where_touched']:.0f} % ("
              + ("at least" if doc["passed_where_touched"] else "**below**")
              + f" {100 * doc['required_share']:.0f} %); the bins apart by more: "
              + (", ".join(f"{(k + 0.5) * 360 / n:.1f} deg ({doc['z'][k]:+.1f})"
                           for k in range(n) if not doc["agree_within_2se"][k]) or "none")
              + "."]
    return "\n".join(lines) + "\n"


def plot(doc: dict, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = doc["diffdem"]["angles"]
    ang = ((np.arange(n) + 0.5) * 360 / n + 180.0) % 360.0 - 180.0  # the front in the middle
    order = np.argsort(ang)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    walls = {"analytic": "analytic rod", "facets": "24-segment facet rod"}[doc["walls"]]
    for ax, (ours, theirs, what) in zip(axes, (("mean_Pa", "mean_Pa", "normal"),
                                               ("tangential_Pa", "shear_Pa", "tangential")),
                                        strict=True):
        for key, field, label in (("diffdem", ours, f"diffdem ({walls})"),
                                  ("liggghts", theirs, "LIGGGHTS (24-segment mesh)")):
            d = doc[key]
            err = d["sem_Pa" if field == "mean_Pa" else
                    ("tangential_sem_Pa" if field == "tangential_Pa" else "shear_sem_Pa")]
            ax.errorbar(ang[order], np.asarray(d[field])[order],
                        yerr=2 * np.asarray(err)[order], marker="o", ms=3, capsize=2,
                        label=label)
        ax.set(xlabel="angle from the rod's direction of motion (deg; +90: towards the bowl's "
               "wall)", ylabel=f"mean {what} stress on the side (Pa)", xlim=(-180, 180),
               title=f"rod side, {what}, window {doc['window_rev'][0]:g}-"
               f"{doc['window_rev'][1]:g} rev (bars: 2 SE)")
        ax.set_xticks(range(-180, 181, 45))
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
