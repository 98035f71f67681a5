"""Bowl sensitivities two ways: long finite differences of independent runs against the
truncated-window derivatives of ``diffdem sensitivity bowl``.

    python calibration/bowl_sensitivity/run.py [--summary-only]

* **Secants** of the mean F_n (the paper's scene, stiffness x0.01, window 0.25-1.25 rev) from
  pairs of independent runs: ceramic-steel friction mu_cs at 0.18 and 0.38, ceramic-ceramic
  friction mu_cc at 0.24 and 0.44 (``diffdem bowl CASE.toml --out runs/<case>.h5``; a case whose
  HDF5 exists is read, not rerun), and the rod speed from the validation's own runs at 0.25
  and 0.5 m/s (calibration/bowl/results.json). Each run settles its own bed, so the runs are
  independent and the secant's error is sqrt(SE_a^2 + SE_b^2) / (b - a).
* **Long secants** (the comparison that decides): the same, over 9.25 revolutions (mean over
  0.25-9.25 rev, about a third of the short runs' standard errors): mu_cs at 0.19 and 0.34
  (calibration/bowl_friction's runs), mu_cc at 0.24 and 0.44 (runs here in long/, ``--make-run
  PARAMETER VALUE`` makes one, so that two can run at once, 15-25 min each on a core), and the
  rod speed from calibration/bowl's x0.01 runs at 0.25 m/s pooled against bowl_friction's run at
  the configured mu_cs, 0.5 m/s.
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
#: the long scene (9.25 revolutions, mean over 0.25-9.25 rev), shared with bowl_friction/
LONG_SCENE = ROOT / "calibration" / "bowl_friction" / "scene.toml"
#: parameter -> (folder of its long runs, the two values of its long secant); mu_cs's runs are
#: bowl_friction's (0.19 and 0.34, its closest pair about the configured 0.28: F_n bends there)
LONG = {"contact.friction_cs": (ROOT / "calibration" / "bowl_friction" / "long", (0.19, 0.34)),
        "contact.friction_cc": (HERE / "long", (0.24, 0.44))}


def _diffdem() -> str:
    return str(Path(sys.executable).with_name("diffdem"))


def case(table: str, key: str, value: float, run: bool = True) -> dict | None:
    """The summary and provenance of one case (run first if its HDF5 is missing)."""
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
    return {**read(out, value), "config": str(toml.relative_to(ROOT))}


def read(out: Path, value: float) -> dict:
    """A `diffdem bowl --out` file's mean F_n, its summary and provenance."""
    import h5py

    with h5py.File(out) as fh:
        summary = json.loads(fh.attrs["summary_json"])
        prov = json.loads(fh.attrs["provenance_json"])
    return {"value": value, "output": str(out.relative_to(ROOT)),
            "F_n_mean_N": summary["F_n_mean_N"], "F_n_sem_N": summary["F_n_sem_N"],
            "summary": summary, "provenance": prov}


def long_case(parameter: str, value: float, run: bool = True) -> dict | None:
    """A run of the long scene (LONG_SCENE) at ``parameter = value``, made if missing."""
    from diffdem.calibrate.joint import make_run, run_file

    folder, _ = LONG[parameter]
    out = run_file(folder, parameter, value)
    if not out.is_file():
        if not run:
            return None
        make_run(LONG_SCENE, parameter, value, folder)
    return {**read(out, value), "config": f"{LONG_SCENE.relative_to(ROOT)} with {parameter} "
            f"= {value:g}"}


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
    names = {v: f"s0.01_v{v:g}_rev1.25" for v in (0.25, 0.5)}
    if not all(n in cases for n in names.values()):
        return None
    a, b = ({"value": v, "F_n_mean_N": cases[n]["F_n_mean_N"],
             "F_n_sem_N": cases[n]["F_n_sem_N"]} for v, n in names.items())
    return {**secant(a, b), "source": "calibration/bowl/results.json "
                                      f"({', '.join(names.values())})"}


def long_rod_speed_secant(run: bool = True) -> dict | None:
    """0.25 m/s: calibration/bowl's x0.01 runs pooled (14.8 s of window); 0.5 m/s: the long
    scene at the configured mu_cs (bowl_friction's run)."""
    path = ROOT / "calibration" / "bowl" / "results.json"
    slow = json.loads(path.read_text()).get("pooled", {}).get("s0.01_v0.25") \
        if path.is_file() else None
    from diffdem.config import load_bowl_config

    configured = load_bowl_config(LONG_SCENE)["contact"]["friction_cs"]
    fast = long_case("contact.friction_cs", configured, run)  # the 0.5 m/s run
    if slow is None or fast is None:
        return None
    a = {"value": 0.25, "F_n_mean_N": slow["F_n_mean_N"], "F_n_sem_N": slow["F_n_sem_N"]}
    return {**secant(a, {**fast, "value": 0.5}),
            "source": f"calibration/bowl/results.json pooled s0.01_v0.25 ({len(slow['cases'])} "
                      f"runs), {fast['output']}"}


def truncated(run: bool = True) -> dict | None:
    path = HERE / "truncated" / "sensitivity.json"
    if not path.is_file() and run:
        cmd = [_diffdem(), "sensitivity", "bowl", "--params",
               "contact.friction_cc,contact.friction_cs,rod.speed", "--out", str(path.parent)]
        print(" ".join(cmd), flush=True)
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return json.loads(path.read_text()) if path.is_file() else None


def compare(secants: dict, trunc: dict | None) -> list[dict]:
    """Each secant against the truncated derivative of the same parameter, with a verdict."""
    rows = []
    for name, sec in secants.items():
        row = {"parameter": name, **sec, "verdict": "–"}
        if trunc is not None and name in trunc["sensitivities"]["F_n_mean_N"]:
            g = trunc["sensitivities"]["F_n_mean_N"][name]
            e = trunc["stderr"]["F_n_mean_N"][name]
            d = abs(g - sec["slope"]) / math.hypot(e, sec["se"])
            ratio = g / sec["slope"] if sec["slope"] else float("inf")
            row.update(truncated=g, truncated_se=e, difference_in_se=d,
                       verdict="agree (within 2 SE)" if d < 2 else
                       f"disagree: truncated {ratio:.1f}x the secant")
        rows.append(row)
    return rows


def table(rows: list[dict]) -> list[str]:
    lines = ["| parameter | secant over | secant dF_n/dθ ± SE | truncated dF_n/dθ ± SE | "
             "difference in combined SE | verdict |", "|---|---|---|---|---|---|"]
    for r in rows:
        t = (f"{r['truncated']:.3g} ± {r['truncated_se']:.2g}" if "truncated" in r else "–")
        d = f"{r['difference_in_se']:.2f}" if "difference_in_se" in r else "–"
        lines.append(f"| {r['parameter']} | {r['from']:g} to {r['to']:g} | {r['slope']:.3g} ± "
                     f"{r['se']:.2g} | {t} | {d} | {r['verdict']} |")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--summary-only", action="store_true",
                    help="use what exists, run nothing")
    ap.add_argument("--make-run", nargs=2, metavar=("PARAMETER", "VALUE"),
                    help="make (or resume) one run of the long scene, then stop")
    args = ap.parse_args(argv)
    from diffdem.provenance import provenance

    if args.make_run is not None:
        long_case(args.make_run[0], float(args.make_run[1]))
        return 0
    (HERE / "runs").mkdir(exist_ok=True)
    run = not args.summary_only
    secants, cases = {}, {}
    for name, (table_, key, (lo, hi)) in SECANTS.items():
        pair = [case(table_, key, v, run) for v in (lo, hi)]
        if None not in pair:
            cases[name] = pair
            secants[name] = secant(*pair)
    rs = rod_speed_secant()
    if rs is not None:
        secants["rod.speed"] = rs
    long_secants, long_cases = {}, {}
    for name, (_, values) in LONG.items():
        pair = [long_case(name, v, run) for v in values]
        if None not in pair:
            long_cases[name] = pair
            long_secants[name] = secant(*pair)
    rs = long_rod_speed_secant(run)
    if rs is not None:
        long_secants["rod.speed"] = rs
    trunc = truncated(run)
    rows, long_rows = compare(secants, trunc), compare(long_secants, trunc)
    result = {"provenance": provenance(argv if argv is not None else sys.argv),
              "comparison": rows, "cases": cases,
              "long_comparison": long_rows, "long_cases": long_cases,
              "truncated": None if trunc is None else {
                  k: trunc[k] for k in ("segment_steps", "segments", "window_start_s",
                                        "values", "sensitivities", "stderr", "provenance")}}
    lines = ["# Bowl sensitivities: long secants against truncated windows (written by run.py; "
             "do not edit)", "", f"`{result['provenance']['command']}`", "",
             "Mean F_n on the rod, the paper's scene (stiffness x0.01, rod at 0.5 m/s).", "",
             "## Long windows (9.25 revolutions, mean over 0.25-9.25 rev)", "",
             *table(long_rows), "",
             "The rod speed's secant takes 0.25 m/s from calibration/bowl's x0.01 runs pooled "
             "(their windows are longer still). A secant is the mean slope over its interval, "
             "a derivative the slope at the configured value (mu_cs 0.28, mu_cc 0.34, 0.5 m/s); "
             "they differ also where F_n bends over the interval.", "",
             "## Short windows (1.25 revolutions, mean over 0.25-1.25 rev; the first look)", "",
             *table(rows), "",
             "A truncated derivative is the force's response within one window of a change "
             "made with the bed as it is; a secant of independent runs includes the bed's "
             "reorganisation to the new value. Where they disagree, the short-time response "
             "is not the steady one, and the truncated derivative must not be used as the "
             "gradient of the long-time mean (a fit on it would be confidently wrong)."]
    if trunc is not None:
        lines += ["", f"Truncated: {trunc['segments']} windows of {trunc['segment_steps']} steps "
                  f"from t = {trunc['window_start_s']:.4f} s (`diffdem sensitivity bowl`, "
                  f"{trunc['provenance']['utc']})."]
    lines += ["", "Runs:", ""]
    for name, pair in [*long_cases.items(), *cases.items()]:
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
