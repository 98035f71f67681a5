"""Bowl sensitivities two ways: long finite differences of independent runs against the
truncated-window derivatives of ``diffdem sensitivity bowl``.

    python calibration/bowl_sensitivity/run.py [--summary-only]

* **Secants** of the mean F_n (the paper's scene, stiffness x0.01, window 0.25-1.25 rev) from
  pairs of independent runs: ceramic-steel friction mu_cs at 0.18 and 0.38, ceramic-ceramic
  friction mu_cc at 0.24 and 0.44 (``diffdem bowl CASE.toml --out runs/<case>.h5``; a case whose
  HDF5 exists is read, not rerun), and the rod speed from the validation's own runs at 0.25
  and 0.5 m/s (calibration/bowl/results.json). Each run settles its own bed, so the runs are
  independent and the secant's error is sqrt(SE_a^2 + SE_b^2) / (b - a).
* **Truncated windows**: ``diffdem sensitivity bowl --params contact.friction_cc,
  contact.friction_cs,rod.speed --out truncated`` (20 windows of 1000 steps from the start of
  the averaging window; run if truncated/sensitivity.json is missing).

A secant is the mean slope over its interval and a derivative is local, so they agree only as
far as F_n is linear over the interval; the comparison's question is whether the truncated
estimator misses the slow response of the bed. Writes results.json and summary.md here.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
#: parameter -> (TOML table, key, the two values of its secant)
SECANTS = {"contact.friction_cs": ("contact", "friction_cs", (0.18, 0.38)),
           "contact.friction_cc": ("contact", "friction_cc", (0.24, 0.44))}


def _diffdem() -> str:
    return str(Path(sys.executable).with_name("diffdem"))


def case(table: str, key: str, value: float, run: bool = True) -> dict | None:
    """The summary and provenance of one case (run first if its HDF5 is missing)."""
    import h5py

    short = {"friction_cs": "mu_cs", "friction_cc": "mu_cc"}[key]
    name = f"{short}_{value:g}"
    toml = HERE / f"{name}.toml"
    toml.write_text(f"[{table}]\n{key} = {value!r}\n[run]\nrevolutions = 1.25\n"
                    "window_end = 1.25\n")
    out = HERE / "runs" / f"{name}.h5"
    if not out.is_file():
        if not run:
            return None
        cmd = [_diffdem(), "bowl", str(toml), "--quiet", "--out", str(out)]
        print(" ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)
    with h5py.File(out) as fh:
        summary = json.loads(fh.attrs["summary_json"])
        prov = json.loads(fh.attrs["provenance_json"])
    return {"value": value, "config": str(toml.relative_to(ROOT)),
            "output": str(out.relative_to(ROOT)), "F_n_mean_N": summary["F_n_mean_N"],
            "F_n_sem_N": summary["F_n_sem_N"], "summary": summary, "provenance": prov}


def secant(a: dict, b: dict) -> dict:
    d = b["value"] - a["value"]
    return {"from": a["value"], "to": b["value"],
            "slope": (b["F_n_mean_N"] - a["F_n_mean_N"]) / d,
            "se": math.hypot(a["F_n_sem_N"], b["F_n_sem_N"]) / abs(d)}


def rod_speed_secant() -> dict | None:
    path = ROOT / "calibration" / "bowl" / "results.json"
    if not path.is_file():
        return None
    cases = json.loads(path.read_text())["cases"]
    pick = {c["rod_speed_m_s"]: c for c in cases.values() if c.get("stiffness_scale") == 0.01
            and c["out_of_bowl"] + c["under_floor"] + c["through_wall"] == 0}
    if 0.25 not in pick or 0.5 not in pick:
        return None
    a, b = ({"value": v, "F_n_mean_N": pick[v]["F_n_mean_N"], "F_n_sem_N": pick[v]["F_n_sem_N"]}
            for v in (0.25, 0.5))
    return {**secant(a, b), "source": "calibration/bowl/results.json (s0.01_v0.25, s0.01_v0.5)"}


def truncated(run: bool = True) -> dict | None:
    path = HERE / "truncated" / "sensitivity.json"
    if not path.is_file() and run:
        cmd = [_diffdem(), "sensitivity", "bowl", "--params",
               "contact.friction_cc,contact.friction_cs,rod.speed", "--out", str(path.parent)]
        print(" ".join(cmd), flush=True)
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return json.loads(path.read_text()) if path.is_file() else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--summary-only", action="store_true",
                    help="use what exists, run nothing")
    args = ap.parse_args(argv)
    from diffdem.provenance import provenance

    (HERE / "runs").mkdir(exist_ok=True)
    run = not args.summary_only
    secants, cases = {}, {}
    for name, (table, key, (lo, hi)) in SECANTS.items():
        pair = [case(table, key, v, run) for v in (lo, hi)]
        if None not in pair:
            cases[name] = pair
            secants[name] = secant(*pair)
    rs = rod_speed_secant()
    if rs is not None:
        secants["rod.speed"] = rs
    trunc = truncated(run)
    rows = []
    for name, s in secants.items():
        row = {"parameter": name, **s}
        if trunc is not None and name in trunc["sensitivities"]["F_n_mean_N"]:
            g = trunc["sensitivities"]["F_n_mean_N"][name]
            e = trunc["stderr"]["F_n_mean_N"][name]
            row.update(truncated=g, truncated_se=e,
                       difference_in_se=abs(g - s["slope"]) / math.hypot(e, s["se"]))
        rows.append(row)
    result = {"provenance": provenance(argv if argv is not None else sys.argv),
              "comparison": rows, "cases": cases,
              "truncated": None if trunc is None else {
                  k: trunc[k] for k in ("segment_steps", "segments", "window_start_s",
                                        "values", "sensitivities", "stderr", "provenance")}}
    lines = ["# Bowl sensitivities: long secants against truncated windows (written by run.py; "
             "do not edit)", "", f"`{result['provenance']['command']}`", "",
             "Mean F_n on the rod, the paper's scene (stiffness x0.01, window 0.25-1.25 rev).", "",
             "| parameter | secant over | secant dF_n/dθ ± SE | truncated dF_n/dθ ± SE | "
             "difference in combined SE | verdict |", "|---|---|---|---|---|---|"]
    for r in rows:
        t = (f"{r['truncated']:.3g} ± {r['truncated_se']:.2g}" if "truncated" in r else "–")
        d = f"{r['difference_in_se']:.2f}" if "difference_in_se" in r else "–"
        verdict = "–"
        if "difference_in_se" in r:
            ratio = r["truncated"] / r["slope"] if r["slope"] else float("inf")
            verdict = ("agree (within 2 SE)" if r["difference_in_se"] < 2 else
                       f"disagree: truncated {ratio:.1f}x the secant")
        r["verdict"] = verdict
        lines.append(f"| {r['parameter']} | {r['from']:g} to {r['to']:g} | {r['slope']:.3g} ± "
                     f"{r['se']:.2g} | {t} | {d} | {verdict} |")
    lines += ["", "A truncated derivative is the force's response within one window of a change "
              "made with the bed as it is; a secant of independent runs includes the bed's "
              "reorganisation to the new value. Where they disagree, the short-time response "
              "is not the steady one, and the truncated derivative must not be used as the "
              "gradient of the long-time mean (a fit on it would be confidently wrong)."]
    if trunc is not None:
        lines += ["", f"Truncated: {trunc['segments']} windows of {trunc['segment_steps']} steps "
                  f"from t = {trunc['window_start_s']:.4f} s (`diffdem sensitivity bowl`, "
                  f"{trunc['provenance']['utc']})."]
    lines += ["", "Runs:", ""]
    for name, pair in cases.items():
        for c in pair:
            lines.append(f"- {name} = {c['value']:g}: F_n = {c['F_n_mean_N']:.3f} ± "
                         f"{c['F_n_sem_N']:.3f} N (`{c['config']}`, {c['provenance']['utc']})")
    lines.append("")
    (HERE / "results.json").write_text(json.dumps(result, indent=2) + "\n")  # with verdicts
    (HERE / "summary.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
