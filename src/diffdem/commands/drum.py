"""``diffdem drum``: the rotating drum; the dynamic angle of repose, the surface velocity and
the torque on the drum, with their errors."""

from __future__ import annotations

import json
import sys

from diffdem.commands.scene_options import add_outputs, outputs, overrides
from diffdem.errors import plain

HELP = ("simulate a rotating drum and report the dynamic angle of repose, the surface velocity "
        "and the drive torque; with no CONFIG, the default drum (docs/drum.md)")

#: command-line option -> (table, key) of the config it overrides
OVERRIDES = {"froude": ("drum", "froude"), "fill": ("drum", "fill"),
             "revolutions": ("run", "revolutions"), "walls": ("walls", "model"),
             "friction_cc": ("contact", "friction_cc"), "dt": ("run", "dt")}


def add_arguments(p):
    p.add_argument("config", nargs="?", help="drum TOML (every key: docs/drum.md)")
    p.add_argument("--froude", type=float, metavar="FR", help="Froude number omega^2 R / g")
    p.add_argument("--fill", type=float, metavar="F", help="share of the drum the bed fills")
    p.add_argument("--revolutions", type=float, metavar="N", help="revolutions after settling")
    p.add_argument("--friction-cc", type=float, metavar="MU", help="ceramic-ceramic friction")
    p.add_argument("--dt", type=float, metavar="DT", help="time step (s)")
    p.add_argument("--walls", choices=("analytic", "facets"),
                   help="the drum as analytic surfaces or as triangle facets (walls.model)")
    add_outputs(p, "the series", "at the start and after every chunk (0.05 s)")


def run(args) -> int:
    from diffdem import study
    from diffdem.compilation import enable_persistent_cache
    from diffdem.scenes import drum

    over = overrides(args, OVERRIDES)
    if args.revolutions is not None:  # a shorter run keeps its window inside it
        over[("run", "window_end")] = args.revolutions
    cfg = drum.load(args.config, over)
    out, vtk_dir = outputs(args)
    enable_persistent_cache()
    scene = drum.scene(cfg)
    progress = None if args.quiet else study.progress_line("drum", sys.stderr)
    s, res = study.simulate(scene, out=out, progress=progress, vtk_dir=vtk_dir)
    if args.json:
        json.dump(s, sys.stdout, indent=2)
        print()
        return 0
    reps = f" x {res['replicas']} replicas" if res["replicas"] > 1 else ""
    print(f"drum: {cfg.source}, {s['particles']} spheres{reps}, Fr {plain(s['froude'])} "
          f"(omega {s['omega_rad_s']:.4g} rad/s), fill {plain(s['fill'])}, stiffness "
          f"x{plain(s['stiffness_scale'])}, dt {s['dt_s']:.4g} s, {s['steps']} steps")
    print(f"  dynamic angle of repose {s['angle_mean_deg']:.2f} deg (standard error "
          f"{s['angle_sem_deg']:.2f}; std {s['angle_std_deg']:.2f})")
    if res["replicas"] > 1:
        print(f"  {res['replicas']} replicas: standard error {s['angle_sem_block_deg']:.2f} "
              f"from their block errors, {s['angle_sem_replicas_deg']:.2f} from their scatter; "
              f"low-pass correlation {s['replica_correlation']:.2f}")
    print(f"  surface velocity {s['surface_velocity_mean_m_s']:.4f} m/s (standard error "
          f"{s['surface_velocity_sem_m_s']:.4f}); torque of the media on the drum "
          f"{s['torque_mean_Nm']:.4g} N m (standard error {s['torque_sem_Nm']:.2g})")
    wall = s["wall_time_s"]
    if wall is not None:
        print(f"  {wall:.0f} s ({s['compile_time_s']:.0f} s of it compiling), "
              f"{s['particle_steps_per_s']:.3g} particle-steps/s")
    for w in s["warnings"]:
        print(f"  warning: {w}")
    if out is not None:
        print(f"  wrote {', '.join(s['outputs'])}")
    return 0
