"""``diffdem sensitivity drop``: derivatives of a scene's outputs with respect to its parameters."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from diffdem.errors import InputError

HELP = ("derivatives of the drop test's peak forces, impact times and contact durations with "
        "respect to its parameters (forward mode through the scene), normalised, with a "
        "tornado chart")


def add_arguments(p):
    p.add_argument("scene", choices=("drop",), help="the scene (the bowl's sensitivities need "
                   "the stable estimator for chaotic flows and are not offered yet)")
    p.add_argument("config", nargs="?", help="experiment TOML (docs/drop.md); default: the "
                   "paper's drop test")
    p.add_argument("--params", metavar="LIST",
                   help="comma-separated parameter names (default: restitution, youngs_modulus, "
                        "poisson_ratio, radius, density, drop_height, plate_youngs_modulus; the "
                        "sensor's too under a mass-spring sensor)")
    p.add_argument("--steps", type=int, default=4000, metavar="N",
                   help="contact-grid steps per impact (default 4000)")
    p.add_argument("--json", action="store_true", help="print one JSON object to stdout")
    p.add_argument("--out", metavar="DIR", help="write sensitivity.json and tornado.png here")


def run(args) -> int:
    from dataclasses import replace

    from diffdem.config import load_drop_config
    from diffdem.provenance import provenance
    from diffdem.sensitivity import drop_sensitivities, plot_tornado
    from diffdem.sensitivity.drop import default_parameters

    cfg = load_drop_config(args.config)
    if args.steps < 100:
        raise InputError(f"--steps must be an integer >= 100, got {args.steps}")
    setup = replace(cfg.setup, steps_per_contact=args.steps)
    cfg.params.checked(setup.tension)
    names = ([n.strip() for n in args.params.split(",") if n.strip()] if args.params
             else list(default_parameters(setup)))
    if not names:
        raise InputError("--params: no parameter named")
    out_dir = None
    if args.out:
        out_dir = Path(args.out)
        if out_dir.exists() and not out_dir.is_dir():
            raise InputError(f"--out {args.out}: exists and is not a folder")
    rep = drop_sensitivities(cfg.params, setup, names)
    report = {"scene": "drop", "config": cfg.source, "tension": setup.tension,
              "sensor": "mass-spring" if setup.sensor else "ideal",
              "steps_per_contact": setup.steps_per_contact, **rep,
              "units": "sensitivities in SI units of output per SI unit of parameter; "
                       "normalised = (dy/dθ) θ / y", "provenance": provenance()}
    if out_dir is not None:
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
            plot_tornado(rep, out_dir / "tornado.png.partial.png",
                         title=f"drop test sensitivities ({cfg.source})")
            (out_dir / "tornado.png.partial.png").replace(out_dir / "tornado.png")
            tmp = out_dir / "sensitivity.json.partial"
            tmp.write_text(json.dumps(report, indent=2) + "\n")
            tmp.replace(out_dir / "sensitivity.json")
        except OSError as err:
            raise InputError(f"--out {args.out}: cannot write ({err})") from None
        report["outputs"] = str(out_dir)
    if args.json:
        json.dump(report, sys.stdout, indent=2)
        print()
        return 0
    print(f"drop-test sensitivities: {cfg.source} ({report['sensor']} sensor, "
          f"{setup.steps_per_contact} steps per contact)")
    width = max(len(n) for n in names)
    for out, row in rep["normalised"].items():
        print(f"  {out} = {rep['values'][out]:.6g}")
        for n in sorted(names, key=lambda k: -abs(row[k] or 0.0)):
            v = row[n]
            print(f"    {n:<{width}}  d/dθ {rep['sensitivities'][out][n]:+.5g}   "
                  f"normalised {'n/a' if v is None else f'{v:+.4f}'}")
    if out_dir is not None:
        print(f"written: {out_dir / 'sensitivity.json'}, {out_dir / 'tornado.png'}")
    return 0
