"""How the bowl's mean F_n depends on the ceramic-steel friction: a long finite difference of
independent runs, the reference for gradient estimators of the chaotic flow.

    python calibration/bowl_sensitivity/run.py [--mu 0.18 0.38] [--revolutions 1.25]

Each case is the paper's scene (stiffness x0.01, 0.5 m/s, window 0.25-1.25 rev) with
``contact.friction_cs`` set, run by ``diffdem bowl CASE.toml --out runs/mu_cs_<mu>.h5`` (a
case whose HDF5 exists is read, not rerun; a killed case resumes from its resume file). The
runs are independent (each settles its own bed: friction acts in the settling too), so the
difference of their means has the error sqrt(SE_a^2 + SE_b^2), and

    dF_n/dmu_cs ~ (F_n(mu_b) - F_n(mu_a)) / (mu_b - mu_a)

is the secant over the interval, with that error over (mu_b - mu_a). It is what a gradient of
the long-time mean must agree with; benchmarks/gradient_horizon.py compares its truncated
estimator with it. Writes results.json and summary.md here (never by hand).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def case(mu: float, revolutions: float) -> dict:
    """The summary and provenance of one case, running it first if its HDF5 is missing."""
    import h5py

    name = f"mu_cs_{mu:g}" + ("" if revolutions == 1.25 else f"_rev{revolutions:g}")
    toml = HERE / f"{name}.toml"
    toml.write_text(f"[contact]\nfriction_cs = {mu!r}\n[run]\nrevolutions = {revolutions!r}\n"
                    f"window_end = {revolutions!r}\n")
    out = HERE / "runs" / f"{name}.h5"
    if not out.is_file():
        cmd = [str(Path(sys.executable).with_name("diffdem")), "bowl", str(toml), "--quiet",
               "--out", str(out)]
        print(" ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)
    with h5py.File(out) as fh:
        summary = json.loads(fh.attrs["summary_json"])
        prov = json.loads(fh.attrs["provenance_json"])
    return {"mu_cs": mu, "config": str(toml.relative_to(HERE.parent.parent)),
            "output": str(out.relative_to(HERE.parent.parent)), "summary": summary,
            "provenance": prov}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mu", type=float, nargs=2, default=[0.18, 0.38])
    ap.add_argument("--revolutions", type=float, default=1.25)
    args = ap.parse_args(argv)
    from diffdem.provenance import provenance

    (HERE / "runs").mkdir(exist_ok=True)
    a, b = (case(mu, args.revolutions) for mu in args.mu)
    sa, sb = a["summary"], b["summary"]
    dmu = b["mu_cs"] - a["mu_cs"]
    slope = (sb["F_n_mean_N"] - sa["F_n_mean_N"]) / dmu
    err = math.hypot(sa["F_n_sem_N"], sb["F_n_sem_N"]) / abs(dmu)
    result = {"provenance": provenance(argv if argv is not None else sys.argv),
              "cases": [a, b], "secant_dF_n_dmu_cs_N": slope, "secant_se_N": err,
              "note": "independent runs: the error of the difference is the two standard "
                      "errors added in quadrature"}
    (HERE / "results.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = ["# Bowl: F_n against the ceramic-steel friction (written by run.py; do not edit)",
             "", f"`{result['provenance']['command']}`", "",
             "| mu_cs | F_n mean [N] | SE (block) | SE levelled off | bed [mm] | out of bowl | "
             "command run on |", "|---|---|---|---|---|---|---|"]
    for c in (a, b):
        s, p = c["summary"], c["provenance"]
        lines.append(f"| {c['mu_cs']:g} | {s['F_n_mean_N']:.3f} | {s['F_n_sem_N']:.3f} | "
                     f"{'yes' if s['F_n_sem_converged'] else 'no'} | "
                     f"{1e3 * s['bed_height_m']:.1f} | {s['out_of_bowl']} | "
                     f"{p['utc']}, {p['machine']['cpu']} |")
    lines += ["", f"Secant: dF_n/dmu_cs = {slope:.2f} ± {err:.2f} N (standard error; "
              f"{abs(slope) / err:.1f} of it from zero) over mu_cs = {a['mu_cs']:g} to "
              f"{b['mu_cs']:g}.", ""]
    (HERE / "summary.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
