"""``diffdem calibrate``: one fit of contact parameters to several experiments at once.

The TOML names the experiments: drop-test records (``[drop]``, their e_n is the bowl's
``contact.restitution_cs``) and the bowl's measured mean force (``[bowl]``, one parameter
fitted through a line of bowl runs, :mod:`diffdem.calibrate.bowl`). Each becomes an
:class:`~diffdem.calibrate.experiment.Experiment`; they are joined and fitted once. The bowl's
runs are kept (``bowl.runs``): a run whose file exists is read, a killed one resumes, and the
same command again repeats only the fit. Every key: docs/calibrate.md.

Exit codes: 0 a value for every free parameter; 2 bad input; 3 a simulation failed; 4 the fit
reports no value (its report says why, and is still written).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from diffdem.calibrate.joint import TABLES, calibrate, load  # noqa: F401  (TABLES: the docs')
from diffdem.errors import InputError

HELP = ("fit contact parameters to drop-test records and the bowl's measured mean force in one "
        "fit; with no CONFIG, the packaged drop record and the paper's bowl (docs/calibrate.md)")
EXIT_NO_VALUE = 4
#: the bowl's parameter that a drop record's e_n is
def add_arguments(p):
    p.add_argument("config", nargs="?", help="calibration TOML (every key: docs/calibrate.md)")
    p.add_argument("--out", metavar="FILE.json", help="write the report as JSON")
    p.add_argument("--json", action="store_true", help="print one JSON object to stdout")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def _print(rep: dict) -> None:
    print(f"calibrate: {rep['config']}")
    for d in rep.get("drop", []):
        e = f"{d['e_n']:.6f} +/- {d['e_n_std']:.2g}" if d["converged"] else "no value"
        print(f"  drop record {d['data']}: e_n alone {e}")
    b = rep.get("bowl")
    if b:
        s = b["response"]
        print(f"  bowl ({b['config']}): {len(b['runs'])} runs in {b['parameter']}; measured "
              f"F_n {b['measured_F_n_N']:g} +/- {b['measured_sigma_N']:g} N")
        for run in b["runs"]:
            print(f"    {b['parameter']} = {run['value']:g}: F_n = {run['F_n_mean_N']:.3f} +/- "
                  f"{run['F_n_sem_N']:.3f} N ({run['file']})")
        lin = "" if s["linearity_p"] is None else f", linearity p = {s['linearity_p']:.2g}"
        print(f"    line: F_n = {s['F_n_at_configured_N']:.3f} +/- "
              f"{s['F_n_at_configured_std_N']:.3f} N at {b['configured_value']:g}, slope "
              f"{s['slope_N_per_unit']:.3f} +/- {s['slope_std_N_per_unit']:.3f} N per unit{lin}")
    for k, p in rep["parameters"].items():
        if p["value"] is not None:
            print(f"  {k} = {p['value']:.6g} +/- {p['std']:.2g} (1 sigma)")
        else:
            print(f"  {k}: no value (last iterate {p['last_iterate']:.6g}, not a result)")
    if b and b.get("predicted_F_n_N") is not None:
        print(f"  bowl F_n at the fit: {b['predicted_F_n_N']:.3f} +/- "
              f"{b['predicted_F_n_std_N']:.3f} N (on the line)")
    print(f"  chi^2 {rep['chi2']:.3g} for {rep['dof']:g} degrees of freedom")
    for k, p in rep["parameters"].items():
        for why in p["reasons"]:
            print(f"  no value of {k}: {why}")


def run(args) -> int:
    from diffdem.io._atomic import replacing
    from diffdem.provenance import provenance

    spec = load(args.config)
    out = Path(args.out) if args.out else None
    if out is not None and out.exists() and out.is_dir():
        raise InputError(f"--out {args.out}: is a folder; name a .json file")
    rep = calibrate(spec, progress=not args.quiet)
    rep["provenance"] = provenance()
    if out is not None:
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            with replacing(out) as tmp:
                tmp.write_text(json.dumps(rep, indent=2, default=str) + "\n")
        except OSError as err:
            raise InputError(f"--out {args.out}: cannot write ({err})") from None
    if args.json:
        json.dump(rep, sys.stdout, indent=2, default=str)
        print()
    else:
        _print(rep)
    return 0 if rep["converged"] else EXIT_NO_VALUE
