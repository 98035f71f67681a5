"""``diffdem bowl``: the drag-finishing bowl; the mean force on the rod, with its error."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from diffdem.commands.scene_options import add_outputs, outputs, overrides
from diffdem.errors import plain

HELP = ("simulate the drag-finishing bowl and report the force on the rod; with no CONFIG, the "
        "paper's scene (docs/bowl.md)")

#: command-line option -> (table, key) of the config it overrides
OVERRIDES = {"stiffness_scale": ("run", "stiffness_scale"), "revolutions": ("run", "revolutions"),
             "settle_time": ("run", "settle_time"), "dt": ("run", "dt"),
             "rod_speed": ("rod", "speed"), "particles": ("media", "count"),
             "walls": ("walls", "model"), "replicas": ("run", "replicas"),
             "preset": ("run", "preset"), "surface_map": ("surface", "map")}
def add_arguments(p):
    p.add_argument("config", nargs="?", help="scene TOML (every key: docs/bowl.md)")
    p.add_argument("--preset", metavar="NAME",
                   help="physical or fast, a named model (run.preset): physical stiffness, or "
                   "the cheapest model shown within 5 %% of it on the mean F_n; keys set in "
                   "CONFIG or by other options win")
    p.add_argument("--stiffness-scale", type=float, metavar="S",
                   help="factor on both Young's moduli (run.stiffness_scale)")
    p.add_argument("--revolutions", type=float, metavar="N", help="revolutions of the rod")
    p.add_argument("--settle-time", type=float, metavar="T", help="settling time (s)")
    p.add_argument("--dt", type=float, metavar="DT", help="time step (s)")
    p.add_argument("--rod-speed", type=float, metavar="V", help="speed of the rod's axis (m/s)")
    p.add_argument("--walls", choices=("analytic", "facets", "stl"),
                   help="bowl and rod as analytic surfaces, as triangle facets, or from the STL "
                   "files walls.bowl_stl and walls.rod_stl (walls.model)")
    p.add_argument("--particles", type=int, metavar="N",
                   help="use the lowest N spheres of the packing (media.count)")
    p.add_argument("--replicas", type=int, metavar="R",
                   help="R independent replicas in one vmapped batch (run.replicas): the "
                   "mean's standard error from their scatter too")
    p.add_argument("--surface-map", action="store_const", const="on",
                   help="tally the contacts on the rod's surface patch by patch over the "
                   "window (surface.map): stresses, impacts, energies, the Preston integral; "
                   "with --out also FILE_surface.vtu, FILE_surface.png, FILE_impacts.png")
    add_outputs(p, "the force series", "at the start and every 5 ms of simulated time")


def simulate(cfg, *, out: Path | None = None, progress=None, vtk_dir: Path | None = None
             ) -> tuple[dict, dict]:
    """The scene of ``cfg`` built once and run (:func:`diffdem.study.simulate`): its summary
    and the run."""
    from diffdem import study
    from diffdem.scenes import bowl

    return study.simulate(bowl.scene(cfg), out=out, progress=progress, vtk_dir=vtk_dir)


def run(args) -> int:
    from diffdem import study
    from diffdem.compilation import enable_persistent_cache
    from diffdem.config import load_bowl_config
    from diffdem.scenes import bowl

    cfg = load_bowl_config(args.config, overrides(args, OVERRIDES))
    out, vtk_dir = outputs(args)
    enable_persistent_cache()  # a list that grows compiles the step again: keep those programs
    progress = None if args.quiet else study.progress_line("bowl", sys.stderr)
    summary, res = simulate(cfg, out=out, progress=progress, vtk_dir=vtk_dir)
    n, wall, warnings = summary["particles"], summary["wall_time_s"], summary["warnings"]
    if args.json:
        json.dump(summary, sys.stdout, indent=2)
        print()
        return 0
    print(f"bowl: {cfg.source}, {n} spheres"
          + (f" x {res['replicas']} replicas" if res["replicas"] > 1 else "")
          + f", stiffness x{plain(cfg['run']['stiffness_scale'])}, "
          f"dt {res['dt']:.4g} s ({res['steps_per_contact']:.0f} steps per shortest contact), "
          f"{res['steps']} steps")
    print(f"  F_n = {summary['F_n_mean_N']:.3f} N (standard error {summary['F_n_sem_N']:.3f}; "
          f"std {summary['F_n_std_N']:.2f} raw, {summary['F_n_std_lowpass_N']:.2f} after a "
          f"{summary['lowpass_hz']:g} Hz low-pass)")
    if res["replicas"] > 1:
        print(f"  {res['replicas']} replicas: standard error {summary['F_n_sem_block_N']:.3f} "
              f"from their block errors, {summary['F_n_sem_replicas_N']:.3f} from their scatter; "
              f"low-pass correlation {summary['replica_correlation']:.2f}")
    m, sd = bowl.MEASURED_F_N
    print(f"  F_t = {summary['F_t_mean_N']:.3f} N, F_z = {summary['F_z_mean_N']:.3f} N; "
          f"measured F_n: {m} +/- {sd} N")
    runs = (f" over {summary['invocations']} invocations" if summary["invocations"] > 1
            else "")
    print(f"  bed height {1e3 * summary['bed_height_m']:.1f} mm; {summary['in_bowl']} spheres "
          "in the bowl; "
          + (f"{wall:.0f} s{runs} ({summary['compile_time_s']:.0f} s of it compiling), "
             f"{summary['particle_steps_per_s']:.3g} particle-steps/s" if wall is not None
             else "wall time unknown"))
    if "surface" in summary:
        t = summary["surface"]["totals"]
        print(f"  rod surface ({t['patches']} patches): {t['impacts_per_s']:.4g} impacts/s "
              f"(cap {t['impacts_per_s_cap']:.4g}), mean normal speed "
              + ("-" if t["mean_impact_speed_m_s"] is None
                 else f"{t['mean_impact_speed_m_s']:.3g} m/s")
              + f", Preston rate {t['preston_rate_N_m_s']:.3g} N m/s, force along "
              f"{t['force_along_N']:.3f} N summed over the patches")
    for w in warnings:
        print(f"  warning: {w}")
    if out is not None:
        print(f"  wrote {', '.join(summary['outputs'])}")
    if vtk_dir is not None:
        print(f"  VTK series (ParaView) in {vtk_dir}")
    return 0
