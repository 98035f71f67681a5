"""``diffdem sensitivity drop|bowl``: derivatives of a scene's outputs by its parameters."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from diffdem.errors import InputError

HELP = ("derivatives of a scene's outputs with respect to its parameters: the drop test's "
        "peak forces, impact times and contact durations (forward mode through the scene), the "
        "bowl's mean forces on the rod (truncated windows of its chaotic flow, with standard "
        "errors); normalised, with a tornado chart")


def add_arguments(p):
    p.add_argument("scene", choices=("drop", "bowl"), help="the scene")
    p.add_argument("config", nargs="?", help="scene TOML (docs/drop.md, docs/bowl.md); default: "
                   "the paper's experiment")
    p.add_argument("--params", metavar="LIST",
                   help="comma-separated parameter names (drop: default restitution, "
                        "youngs_modulus, poisson_ratio, radius, density, drop_height, "
                        "plate_youngs_modulus, the sensor's too under a mass-spring sensor; "
                        "bowl: table.key names, default contact.restitution_cc, "
                        "contact.restitution_cs, contact.friction_cc, contact.friction_cs, "
                        "ceramic.youngs_modulus, ceramic.poisson_ratio, rod.speed)")
    p.add_argument("--steps", type=int, default=4000, metavar="N",
                   help="drop: contact-grid steps per impact (default 4000)")
    p.add_argument("--segment-steps", type=int, default=1000, metavar="L",
                   help="bowl: steps per truncated window (default 1000)")
    p.add_argument("--segments", type=int, default=20, metavar="K",
                   help="bowl: windows averaged, one after another from the averaging "
                        "window's start (default 20)")
    p.add_argument("--json", action="store_true", help="print one JSON object to stdout")
    p.add_argument("--out", metavar="DIR", help="write sensitivity.json and tornado.png "
                   "here (the bowl also keeps bowl_to_window.resume: a killed estimate given "
                   "again resumes its run to the window)")


def run(args) -> int:
    if args.scene == "bowl":
        return run_bowl(args)
    return run_drop(args)


def _write(out_dir: Path, report: dict, rep: dict, title: str, arg: str):
    from diffdem.sensitivity import plot_tornado

    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        plot_tornado(rep, out_dir / "tornado.png.partial.png", title=title)
        (out_dir / "tornado.png.partial.png").replace(out_dir / "tornado.png")
        tmp = out_dir / "sensitivity.json.partial"
        tmp.write_text(json.dumps(report, indent=2) + "\n")
        tmp.replace(out_dir / "sensitivity.json")
    except OSError as err:
        raise InputError(f"--out {arg}: cannot write ({err})") from None


def _finish(args, out_dir, report: dict, rep: dict, names, title: str, header: str) -> int:
    """Write the outputs, then print the JSON or the table (with the standard errors where
    the estimate has them)."""
    if out_dir is not None:
        _write(out_dir, report, rep, title, args.out)
        report["outputs"] = str(out_dir)
    if args.json:
        json.dump(report, sys.stdout, indent=2)
        print()
        return 0
    print(header)
    width = max(len(n) for n in names)
    errors = rep.get("stderr")
    for out, row in rep["normalised"].items():
        print(f"  {out} = {rep['values'][out]:.6g}")
        for n in sorted(names, key=lambda k: -abs(row[k] or 0.0)):
            v = row[n]
            se = "" if errors is None else f" ± {errors[out][n]:.2g}"
            print(f"    {n:<{width}}  d/dθ {rep['sensitivities'][out][n]:+.5g}{se}   "
                  f"normalised {'n/a' if v is None else f'{v:+.4f}'}")
    if out_dir is not None:
        print(f"written: {out_dir / 'sensitivity.json'}, {out_dir / 'tornado.png'}")
    return 0


def _out_dir(args):
    if not args.out:
        return None
    out_dir = Path(args.out)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"--out {args.out}: exists and is not a folder")
    return out_dir


def run_bowl(args) -> int:
    from diffdem.config import load_bowl_config
    from diffdem.provenance import provenance
    from diffdem.sensitivity.bowl import DEFAULT_PARAMETERS, check_parameters, frozen_bed

    cfg = load_bowl_config(args.config)
    if args.segment_steps < 10:
        raise InputError(f"--segment-steps must be an integer >= 10, got {args.segment_steps}")
    if args.segments < 2:
        raise InputError(f"--segments must be an integer >= 2 (the error needs two), got "
                         f"{args.segments}")
    names = check_parameters([n.strip() for n in args.params.split(",") if n.strip()]
                             if args.params else DEFAULT_PARAMETERS)
    if not names:
        raise InputError("--params: no parameter named")
    out_dir = _out_dir(args)
    report, rep = frozen_bed(cfg, names, args.segments, args.segment_steps, out_dir=out_dir)
    report["provenance"] = provenance()
    return _finish(args, out_dir, report, rep, names, f"bowl sensitivities ({cfg.source})",
                   f"bowl sensitivities: {cfg.source}, {args.segments} windows of "
                   f"{report['segment_steps']} steps from t = {report['window_start_s']:.4f} s "
                   "(truncated: the short-time response, not the long-time mean's derivative "
                   "in general; docs/cli.md)")


def run_drop(args) -> int:
    from dataclasses import replace

    from diffdem.config import load_drop_config
    from diffdem.provenance import provenance
    from diffdem.sensitivity import drop_sensitivities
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
    out_dir = _out_dir(args)
    rep = drop_sensitivities(cfg.params, setup, names)
    report = {"scene": "drop", "config": cfg.source, "tension": setup.tension,
              "sensor": "mass-spring" if setup.sensor else "ideal",
              "steps_per_contact": setup.steps_per_contact, **rep,
              "units": "sensitivities in SI units of output per SI unit of parameter; "
                       "normalised = (dy/dθ) θ / y", "provenance": provenance()}
    return _finish(args, out_dir, report, rep, names,
                   f"drop test sensitivities ({cfg.source})",
                   f"drop-test sensitivities: {cfg.source} ({report['sensor']} sensor, "
                   f"{setup.steps_per_contact} steps per contact)")
