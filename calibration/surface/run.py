"""Contact intensities on the rod of the paper's bowl: the maps, and the runs the convergence
study, the stiffness check and the LIGGGHTS comparison read.

Usage:
    python calibration/surface/run.py                  # every case below (resumable)
    python calibration/surface/run.py --cases paper fine

Cases (each ``diffdem bowl --surface-map --out runs/CASE.h5`` through the library, its resume
file kept in runs/):

* ``paper``: the paper's scene as ``diffdem bowl`` runs it (stiffness x0.01, 0.5 m/s, 1.25
  revolutions, window 0.25-1.25), the default patches: the maps of the README and docs;
* ``fine``: the same run with the patches halved in angle and height, the cap's rings doubled,
  the impact threshold at 0.01 m/s and twice the histogram bins: convergence.py merges its
  patches back (exactly: the sums add) and moves the threshold along its histograms;
* ``long``: the paper's scene over 4.25 revolutions (window 0.25-4.25), the default patches:
  the comparison with LIGGGHTS (liggghts.py) and the maps with four times the window;
* ``long_facets``: the same with the walls as LIGGGHTS' reference input has them: a 64-segment
  bowl and a 24-segment rod of flat facets (the identical bowl of the comparison);
* ``long_triangles``: long_facets mapped by the rod's own triangles (surface.assignment =
  "facets"), as LIGGGHTS' fix mesh/surface/stress maps its own: each contact on the triangle
  it touches, an edge's contacts on the triangle diffdem's mesh gives them;
* ``small_x0.01`` and ``small_x1``: a smaller bed (the lowest 500 spheres, 0.1 s of settling,
  0.35 revolutions, window 0.1-0.35) at stiffness x0.01 and x1 (physical, dt 10x smaller):
  stiffness.py sets the statistics of the two against each other.

Each case's summary (with its ``surface`` entry) goes to results.json, with the machine, the
versions and the command; the paper and long cases' heat maps and spectra are copied beside
this script (CASE_surface.png, CASE_impacts.png).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
RUNS = HERE / "runs"

SMALL = {("media", "count"): 500, ("run", "settle_time"): 0.1, ("run", "revolutions"): 1.1,
         ("run", "window_start"): 0.1, ("run", "window_end"): 1.1}
CASES = {
    "paper": {},
    "fine": {("surface", "angle_bins"): 48, ("surface", "height_step"): 0.0025,
             ("surface", "cap_rings"): 4, ("surface", "impact_speed"): 0.01,
             ("surface", "histogram_bins"): 60},
    "long": {("run", "revolutions"): 4.25, ("run", "window_end"): 4.25},
    "long_facets": {("run", "revolutions"): 4.25, ("run", "window_end"): 4.25,
                    ("walls", "model"): "facets", ("walls", "segments"): 64,
                    ("walls", "rod_segments"): 24},
    "long_triangles": {("run", "revolutions"): 4.25, ("run", "window_end"): 4.25,
                       ("walls", "model"): "facets", ("walls", "segments"): 64,
                       ("walls", "rod_segments"): 24, ("surface", "assignment"): "facets"},
    "small_x0.01": dict(SMALL),
    "small_x1": {**SMALL, ("run", "stiffness_scale"): 1.0},
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", choices=tuple(CASES), default=list(CASES))
    args = ap.parse_args(argv)

    from diffdem import study
    from diffdem.config import load_bowl_config
    from diffdem.provenance import provenance
    from diffdem.scenes import bowl

    RUNS.mkdir(exist_ok=True)
    path = HERE / "results.json"
    results = json.loads(path.read_text()) if path.is_file() else {"cases": {}}
    for name in args.cases:
        cfg = load_bowl_config(None, {("surface", "map"): "on", **CASES[name]})
        progress = study.progress_line(name, sys.stderr)
        summary, res = study.simulate(bowl.scene(cfg), out=RUNS / f"{name}.h5",
                                      progress=progress)
        summary["overrides"] = {f"{t}.{k}": v for (t, k), v in CASES[name].items()}
        summary["file"] = str((RUNS / f"{name}.h5").relative_to(HERE))
        results["cases"][name] = summary
        results["provenance"] = provenance(sys.argv)
        results["command"] = " ".join(["python", *sys.argv])
        path.write_text(json.dumps(results, indent=2, default=str) + "\n")
        if name in ("paper", "long"):
            for suffix in ("_surface.png", "_impacts.png"):
                shutil.copy(RUNS / f"{name}{suffix}", HERE / f"{name}{suffix}")
        t = summary["surface"]["totals"]
        print(f"{name}: F_n {summary['F_n_mean_N']:.3f} +- {summary['F_n_sem_N']:.3f} N, "
              f"patches sum {t['force_along_N']:.3f} N, {t['impacts_per_s']:.4g} impacts/s, "
              f"{summary['wall_time_s']:.0f} s")


if __name__ == "__main__":
    main()
