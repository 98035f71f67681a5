"""``diffdem drop``: simulate a sphere-drop test and report each impact."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from diffdem.errors import InputError

HELP = "simulate a sphere-drop test; with no CONFIG, the paper's test (docs/drop.md)"


def add_arguments(p):
    p.add_argument("config", nargs="?", help="experiment TOML (every key: docs/drop.md)")
    p.add_argument("--restitution", type=float, metavar="E",
                   help="normal restitution e_n to simulate (overrides contact.restitution)")
    p.add_argument("--no-tension", action="store_true",
                   help="clamp the normal force at zero (Yade-like); e is still honoured exactly")
    p.add_argument("--impacts", type=int, help="number of impacts (overrides test.impacts)")
    p.add_argument("--out", metavar="FORCE.csv", help="write the sampled plate force record")
    p.add_argument("--sample-rate", type=float, default=1e6, metavar="HZ",
                   help="sampling rate of --out (default 1e6)")
    p.add_argument("--json", action="store_true", help="print one JSON object to stdout")


def impacts_table(result) -> list[dict]:
    keys = ("impact_time", "peak_force", "contact_duration", "v_in", "v_out", "restitution",
            "material_restitution")
    names = ("time_s", "peak_force_N", "contact_duration_s", "v_in_m_s", "v_out_m_s",
             "restitution", "material_restitution")
    cols = [np.asarray(getattr(result, k)) for k in keys]
    return [{n: float(c[i]) for n, c in zip(names, cols, strict=True)}
            for i in range(len(cols[0]))]


def run(args) -> int:
    from dataclasses import replace

    from diffdem.config import load_drop_config
    from diffdem.io.records import write_record
    from diffdem.materials import check_restitution
    from diffdem.scenes.drop import check_result, sample_force, simulate_drop_jit

    cfg = load_drop_config(args.config)
    params, setup = cfg.params, cfg.setup
    sensor = cfg.sensor or {}
    if sensor.get("model") == "mass-spring" and not setup.sensor:
        missing = [k for k in ("plate_mass", "stiffness", "damping_ratio") if k not in sensor]
        raise InputError(f"{cfg.source}: sensor.model = \"mass-spring\": `drop` needs "
                         f"sensor.{', sensor.'.join(missing)} to simulate the sensor")
    if args.restitution is not None:
        params = params.replace(restitution=check_restitution(args.restitution, "--restitution"))
    if args.no_tension:
        setup = replace(setup, tension="clamp")
    if args.impacts is not None:
        if args.impacts < 1:
            raise InputError(f"--impacts must be >= 1, got {args.impacts}")
        setup = replace(setup, impacts=args.impacts)
    if not (math.isfinite(args.sample_rate) and args.sample_rate > 0):
        raise InputError(f"--sample-rate must be > 0, got {args.sample_rate}")
    params.checked(setup.tension)
    result = check_result(simulate_drop_jit(params, setup))
    impacts = impacts_table(result)

    out_path = None
    if args.out:
        last = impacts[-1]
        t_end = last["time_s"] + 2 * last["contact_duration_s"]
        if setup.sensor:  # until the last ringing has decayed to 1e-6 of its start
            rate = float(result.sensor[1] / (2 * result.sensor[2]))
            t_end += math.log(1e6) / rate
        times = np.arange(0.0, t_end, 1.0 / args.sample_rate)
        force = np.asarray(sample_force(result, times))
        out_path = Path(args.out)
        try:
            out_path.parent.mkdir(parents=True, exist_ok=True)
            write_record(out_path, times, force)
        except OSError as err:
            raise InputError(f"--out {args.out}: cannot write ({err})") from None

    summary = {
        "config": cfg.source,
        "tension": setup.tension,
        "sensor": "mass-spring" if setup.sensor else "ideal",
        "restitution_law": setup.restitution_law,
        "restitution_nominal": float(params.restitution),
        "impacts": impacts,
    }
    if out_path:
        summary["force_record"] = str(out_path)
    if args.json:
        json.dump(summary, sys.stdout, indent=2)
        print()
        return 0
    variant = ("tension allowed (paper)" if setup.tension == "allow"
               else "no tension (force clamped at 0)")
    print(f"drop test: {cfg.source}, r = {params.radius * 1e3:g} mm, h = "
          f"{params.drop_height * 1e3:g} mm, e_n = {params.restitution:g}, {variant}")
    print(f"{'impact':>6} {'time [ms]':>10} {'peak [N]':>9} {'contact [us]':>12} "
          f"{'v_in [m/s]':>10} {'v_out [m/s]':>11} {'e':>7}")
    for k, imp in enumerate(impacts, 1):
        print(f"{k:>6} {imp['time_s'] * 1e3:>10.4f} {imp['peak_force_N']:>9.3f} "
              f"{imp['contact_duration_s'] * 1e6:>12.3f} {imp['v_in_m_s']:>10.4f} "
              f"{imp['v_out_m_s']:>11.4f} {imp['restitution']:>7.4f}")
    if out_path:
        print(f"force record ({args.sample_rate:g} Hz) written to {out_path}")
    return 0
