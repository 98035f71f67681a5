"""How fine the rod's patches should be, and where an impact begins: the study behind the
``[surface]`` defaults, from one run.

Usage:
    python calibration/surface/convergence.py     # after run.py --cases fine

The ``fine`` case of run.py tallies the paper's bowl on patches of 7.5 deg x 2.5 mm (the cap in
4 rings) with the impact threshold at 0.01 m/s. Its sums add, so merging its patches in twos
and fours (diffdem.surface_maps.coarsened) gives exactly what runs on the coarser patches
tally: 15 deg x 5 mm (the default) and 30 deg x 10 mm. For each resolution and statistic
(normal stress, Preston rate, impact rate) the table gives its noise, the area-weighted
relative standard error of the side's patches over the paper's window, and what halving the
patches reveals: the area-weighted rms of the halved patches about their parent's value,
relative to it, less (in quadrature) their own noise, the structure the coarser patch hides.
The defaults are the coarsest patches whose halving reveals at most HIDDEN_MAX of every
statistic beyond the noise: finer patches then show noise, not more of the map (a longer
window lowers the noise, and the study is to be run again on it). The threshold's table moves
it along the fine run's histograms of the impacts' normal speed at first touch (bins of 0.025
m/s): impacts per second, their share of all contacts begun, their mean normal speed, the
share of the impacts' energy (v_n^2) above it, and how far the impact-rate map keeps its shape
(its correlation over the patches with the map at 0.05 m/s); the default is the largest
threshold that keeps ENERGY_KEPT of the energy of all contacts begun faster than 0.01 m/s.
Writes convergence.json and convergence.md here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from report import heading, saved, wrote

HERE = Path(__file__).resolve().parent
#: the structure, relative to the map, that halving the default patches may reveal beyond noise
HIDDEN_MAX = 0.10
#: the share of the energy of the contacts begun faster than 0.01 m/s the threshold keeps
ENERGY_KEPT = 0.95
THRESHOLDS = (0.01, 0.025, 0.05, 0.1, 0.2)
STATISTICS = ("normal_stress_Pa", "preston_rate_Pa_m_s", "impact_rate_per_m2_s")


def resolution_rows(patches, tally, replicas) -> list[dict]:
    from diffdem import surface_maps as sm

    rows, maps = [], {}
    for f in (4, 2, 1):
        p, t = sm.coarsened(patches, tally, f, f, f) if f > 1 else (patches, tally)
        maps[f] = (p, sm.maps(p, t, replicas))
    for f in (4, 2, 1):
        p, m = maps[f]
        side = np.arange(p.count) < p.side_count
        w = p.areas()[side]
        row = {"angle_deg": 360.0 / p.angles, "height_mm": 1e3 * (p.top - p.bottom) / p.heights,
               "cap_rings": p.rings, "patches": p.count,
               "contacted_side_patches": int((side & (m["contacts"] > 0)).sum())}
        for name in STATISTICS:
            v, e = m[name][side], m[f"{name}_sem"][side]
            row[f"{name}_noise"] = float(np.sqrt(np.sum(w * e**2) / np.sum(w * v**2)))
        k = int(np.argmax(np.where(side, m["normal_stress_Pa"], -np.inf)))
        row["max_normal_stress_Pa"] = float(m["normal_stress_Pa"][k])
        row["max_normal_stress_sem_Pa"] = float(m["normal_stress_Pa_sem"][k])
        row["max_at_deg_mm"] = [float(p.angle_centres()[k // p.heights]),
                                float(1e3 * p.height_centres()[k % p.heights])]
        if f > 1:  # what halving this resolution reveals beyond the halved patches' noise
            q, fine = maps[f // 2]
            parent = _parents(q, p)
            half = np.arange(q.count) < q.side_count
            wq = q.areas()[half]
            for name in STATISTICS:
                a, b = fine[name][half], m[name][parent][half]
                e = fine[f"{name}_sem"][half]
                hidden = (np.sum(wq * (a - b) ** 2) - np.sum(wq * e**2)) / np.sum(wq * b**2)
                row[f"halved_{name}_hidden"] = float(np.sqrt(max(hidden, 0.0)))
        rows.append(row)
    return rows


def _parents(fine, coarse) -> np.ndarray:
    """For each patch of ``fine`` the index of the ``coarse`` patch it merges into."""
    fa, fh, fr = (fine.angles // coarse.angles, fine.heights // coarse.heights,
                  fine.rings // coarse.rings)
    side = [(a // fa) * coarse.heights + h // fh for a in range(fine.angles)
            for h in range(fine.heights)]
    cap = [coarse.side_count + (a // fa) * coarse.rings + k // fr for a in range(fine.angles)
           for k in range(fine.rings)]
    return np.asarray(side + cap)


def threshold_rows(patches, tally, replicas) -> list[dict]:
    from diffdem import surface_maps as sm
    from diffdem.surface import HISTOGRAMS, Q

    m = sm.maps(patches, tally, replicas)
    k = HISTOGRAMS.index("normal_speed")
    hist = m["hist"][:, k]  # (P, B) impacts above the run's threshold, by first-touch speed
    edges = m["edges"][k]
    mid = 0.5 * (edges[1:] + edges[:-1])
    sums = np.asarray(tally["sums"])[-1]
    touches = float(np.sum(sums[..., Q["touches"]]))
    t = m["window_s"]
    ref = None
    rows = []
    energy = (hist * mid**2).sum(0)  # the impacts' energy by speed bin (equal masses)
    for thr in THRESHOLDS:
        # the run counted impacts from its own threshold up: a lower one keeps every bin
        above = (edges[:-1] >= thr - 1e-12) | (thr <= patches.impact_speed + 1e-12)
        per_patch = hist[:, above].sum(1)
        if abs(thr - 0.05) < 1e-12:
            ref = per_patch
        n = float(per_patch.sum())
        rows.append({"threshold_m_s": thr, "impacts_per_s": n / t,
                     "share_of_contacts_begun": n / touches if touches else None,
                     "mean_normal_speed_m_s": float((hist[:, above] * mid[above]).sum() / n)
                     if n else None, "energy_share": float(energy[above].sum() / energy.sum()),
                     "per_patch": per_patch})
    for row in rows:
        row["map_correlation_with_0.05"] = float(np.corrcoef(row.pop("per_patch"), ref)[0, 1])
    return rows


def main(argv=None):
    from diffdem import surface_maps as sm
    from diffdem.scenes.bowl import BOWL_TABLES

    patches, tally, replicas = sm.read(HERE / "runs" / "fine.h5")
    res = resolution_rows(patches, tally, replicas)
    thr = threshold_rows(patches, tally, replicas)
    keys = BOWL_TABLES["surface"]
    defaults = {"angle_deg": 360.0 / keys["angle_bins"].default,
                "height_mm": 1e3 * keys["height_step"].default,
                "cap_rings": keys["cap_rings"].default,
                "impact_speed_m_s": keys["impact_speed"].default}
    halved = [r for r in res if "halved_normal_stress_Pa_hidden" in r
              and all(r[f"halved_{n}_hidden"] <= HIDDEN_MAX for n in STATISTICS)]
    coarsest = max(halved, key=lambda r: r["angle_deg"]) if halved else None
    kept = [r["threshold_m_s"] for r in thr if r["energy_share"] >= ENERGY_KEPT]
    doc = {"source": "runs/fine.h5", "window_s": sm.maps(patches, tally, replicas)["window_s"],
           "resolutions": res, "thresholds": thr, "defaults": defaults,
           "hidden_max": HIDDEN_MAX, "energy_kept": ENERGY_KEPT, "chosen_patches": coarsest,
           "chosen_threshold_m_s": max(kept) if kept else None,
           "defaults_are_chosen": bool(
               coarsest is not None and abs(coarsest["angle_deg"] - defaults["angle_deg"])
               < 1e-9 and abs(coarsest["height_mm"] - defaults["height_mm"]) < 1e-9
               and kept and abs(max(kept) - defaults["impact_speed_m_s"]) < 1e-12),
           }
    saved(doc, "convergence", markdown)


def markdown(doc: dict) -> str:
    lines = [*heading("Patch size and impact threshold of the rod's surface map",
                      "convergence.py"),
             wrote(doc) + " The paper's bowl (stiffness x0.01, 0.5 m/s), window "
             f"{doc['window_s']:.3f} s (1 revolution), one run on the finest patches merged "
             "into the coarser ones (exact). Side patches; noise: area-weighted relative "
             "standard error; hidden: what halving reveals beyond the halved patches' noise "
             "(area-weighted, relative).", "",
             "| patches (angle x height, cap rings) | contacted side patches | noise: normal "
             "stress / Preston / impact rate | halving, hidden: normal stress / Preston / "
             "impact rate | largest normal stress (Pa) at (deg, mm) |",
             "|---|---|---|---|---|"]

    def three(r, key):
        return " / ".join(f"{100 * r[key.format(n)]:.0f} %" for n in STATISTICS)

    for r in doc["resolutions"]:
        halved = (three(r, "halved_{}_hidden") if "halved_normal_stress_Pa_hidden" in r
                  else "(the finest run)")
        lines.append(
            f"| {r['angle_deg']:g} deg x {r['height_mm']:g} mm, {r['cap_rings']} | "
            f"{r['contacted_side_patches']} | {three(r, '{}_noise')} | {halved} | "
            f"{r['max_normal_stress_Pa']:.0f} +- {r['max_normal_stress_sem_Pa']:.0f} at "
            f"({r['max_at_deg_mm'][0]:g}, {r['max_at_deg_mm'][1]:g}) |")
    d = doc["defaults"]
    c = doc["chosen_patches"]
    lines += ["", f"The coarsest patches whose halving hides at most "
              f"{100 * doc['hidden_max']:.0f} % of every statistic beyond noise: "
              + (f"{c['angle_deg']:g} deg x {c['height_mm']:g} mm" if c else "none")
              + f"; impact threshold keeping {100 * doc['energy_kept']:.0f} % of the energy: "
              + (f"{doc['chosen_threshold_m_s']:g} m/s" if doc["chosen_threshold_m_s"]
                 else "none")
              + f". Defaults (`[surface]`): {d['angle_deg']:g} deg x {d['height_mm']:g} mm, "
              f"{d['cap_rings']} cap rings, {d['impact_speed_m_s']:g} m/s"
              + (" (the study's choice)." if doc["defaults_are_chosen"]
                 else " (**not the study's choice**)."), "",
              "| impact threshold (m/s) | impacts per second | share of contacts begun | mean "
              "normal speed (m/s) | share of the impacts' energy | map correlation with "
              "0.05 m/s |", "|---|---|---|---|---|---|"]
    for r in doc["thresholds"]:
        share = "-" if r["share_of_contacts_begun"] is None else \
            f"{100 * r['share_of_contacts_begun']:.0f} %"
        mean = "-" if r["mean_normal_speed_m_s"] is None else f"{r['mean_normal_speed_m_s']:.3f}"
        lines.append(f"| {r['threshold_m_s']:g} | {r['impacts_per_s']:.4g} | {share} | {mean} | "
                     f"{100 * r['energy_share']:.1f} % | {r['map_correlation_with_0.05']:.3f} |")
    lines.append("")
    lines.append(f"Default threshold: {d['impact_speed_m_s']:g} m/s. The stresses, energies and "
                 "the Preston integral do not depend on it (they sum every contact); the counts "
                 "and the spectra of impacts do, as the table shows.")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
