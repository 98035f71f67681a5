"""Which surface statistics the x0.01 softening leaves alone, and which it does not: the same
bed at stiffness x1 (physical) and x0.01.

Usage:
    python calibration/surface/stiffness.py     # after run.py --cases small_x0.01 small_x1

The two ``small`` cases of run.py (the lowest 500 spheres of the packaged packing, 0.1 s of
settling, the rod at 0.5 m/s for 1.1 revolutions, window 0.1-1.1) differ only in the
stiffness scale (and the default time step with it: 10x smaller at x1). For each statistic of
the whole rod (its patches merged: diffdem.surface_maps.totals) the table gives both values
with their standard errors, their ratio x1 / x0.01 and its distance from 1 in combined
standard errors; for the impacts' peak normal force and duration (medians of their
histograms) the ratio beside the Hertz scaling of one impact at a given speed, E^(2/5) and
E^(-2/5) (6.31 and 0.158 for a factor 100). Writes stiffness.json and stiffness.md here.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from report import heading, saved, wrote

HERE = Path(__file__).resolve().parent
#: statistics of the whole rod set side by side, and what the docs expect of them
COMPARED = (("impacts_per_s", "impacts per second", "independent"),
            ("touches_per_s", "contacts begun per second", "independent"),
            ("mean_impact_speed_m_s", "mean impact normal speed (m/s)", "independent"),
            ("preston_rate_N_m_s", "Preston rate F_n |v_t| (N m/s)", "independent"),
            ("force_along_N", "mean force along the motion (N)", "independent"),
            ("impact_power_W", "impact power 1/2 m v_n^2 per s (W)", "independent"),
            ("contacts", "mean number of contacts", "depends (contacts last longer when soft)"))


def median(counts, edges) -> float | None:
    """The median of a histogram (log-linear inside its bin)."""
    c = np.cumsum(counts)
    if not c[-1]:
        return None
    k = int(np.searchsorted(c, 0.5 * c[-1]))
    lo, hi = edges[k], edges[k + 1]
    before = c[k - 1] if k else 0.0
    f = (0.5 * c[-1] - before) / max(counts[k], 1e-300)
    return float(lo * (hi / lo) ** f) if lo > 0 else float(lo + f * (hi - lo))


def main(argv=None):
    from diffdem import surface_maps as sm
    from diffdem.config import load_bowl_config
    from diffdem.surface import HISTOGRAMS

    cases = {}
    for name in ("small_x0.01", "small_x1"):
        patches, tally, replicas = sm.read(HERE / "runs" / f"{name}.h5")
        m = sm.maps(patches, tally, replicas)
        tot = sm.totals(patches, m, tally, replicas)
        hist = m["hist"].sum(0)
        for q in ("peak_force", "duration"):
            k = HISTOGRAMS.index(q)
            tot[f"median_{q}"] = median(hist[k], m["edges"][k])
        cases[name] = tot
    soft, hard = cases["small_x0.01"], cases["small_x1"]
    rows = []
    for key, label, expect in COMPARED:
        a, b = soft[key], hard[key]
        ea, eb = soft[f"{key}_sem"], hard[f"{key}_sem"]
        spread = math.hypot(ea or 0.0, eb or 0.0)
        rows.append({"statistic": key, "label": label, "expected": expect, "x0.01": a,
                     "x0.01_sem": ea, "x1": b, "x1_sem": eb,
                     "ratio": b / a if a else None,
                     "z_from_equal": (b - a) / spread if spread else None})
    scaling = 100.0 ** 0.4
    for key, label, hertz in (("median_peak_force", "median peak normal force of an impact (N)",
                               scaling),
                              ("median_duration", "median duration of an impact (s)",
                               1 / scaling)):
        a, b = soft[key], hard[key]
        rows.append({"statistic": key, "label": label, "expected": f"Hertz: x {hertz:.3g}",
                     "x0.01": a, "x1": b, "ratio": b / a if a and b else None,
                     "hertz_ratio": hertz})
    cfg = load_bowl_config(None)
    period = 2 * math.pi * cfg["rod"]["axis_distance"] / cfg["rod"]["speed"]
    doc = {"cases": cases, "rows": rows, "window_rev": soft["window_s"] / period}
    saved(doc, "stiffness", markdown)


def markdown(doc: dict) -> str:
    soft = doc["cases"]["small_x0.01"]
    lines = [*heading("Surface statistics at stiffness x1 and x0.01", "stiffness.py"),
             wrote(doc) + " The lowest 500 spheres of the paper's bowl, rod at 0.5 m/s, "
             f"window {soft['window_s']:.3f} s ({doc['window_rev']:.2g} revolutions), the whole "
             "rod's statistics "
             "(patches merged) with block-averaged standard errors.", "",
             "| statistic | x0.01 | x1 (physical) | x1 / x0.01 | (x1 - x0.01) / SE | expected |",
             "|---|---|---|---|---|---|"]

    def v(x, e=None):
        if x is None:
            return "-"
        return f"{x:.4g}" + ("" if e is None else f" +- {e:.2g}")

    for r in doc["rows"]:
        z = r.get("z_from_equal")
        lines.append(f"| {r['label']} | {v(r['x0.01'], r.get('x0.01_sem'))} | "
                     f"{v(r['x1'], r.get('x1_sem'))} | {v(r['ratio'])} | "
                     f"{'-' if z is None else f'{z:+.2f}'} | {r['expected']} |")
    same = [r["label"] for r in doc["rows"] if r.get("z_from_equal") is not None
            and abs(r["z_from_equal"]) < 2]
    differ = [r["label"] for r in doc["rows"] if r.get("z_from_equal") is not None
              and abs(r["z_from_equal"]) >= 2]
    scaled = [f"{r['label']}: x {r['ratio']:.3g} (Hertz x {r['hertz_ratio']:.3g})"
              for r in doc["rows"] if "hertz_ratio" in r and r["ratio"] is not None]
    lines += ["", "Within two combined standard errors of each other at x1 and x0.01: "
              + ("; ".join(same) or "none") + ". Apart by more: " + ("; ".join(differ) or "none")
              + ". Per impact, " + "; ".join(scaled) + ". A softened run's maps stand for "
              "the physical bed in the statistics that agree here, not in the others; its "
              "peak forces and contact times are to be scaled by Hertz's law or taken at x1."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
