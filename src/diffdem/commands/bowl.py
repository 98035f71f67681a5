"""``diffdem bowl``: the drag-finishing bowl; the mean force on the rod, with its error."""

from __future__ import annotations

import hashlib
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from diffdem.errors import InputError, SimulationError, plain

HELP = ("simulate the drag-finishing bowl and report the force on the rod; with no CONFIG, the "
        "paper's scene (docs/bowl.md)")

#: command-line option -> (table, key) of the config it overrides
OVERRIDES = {"stiffness_scale": ("run", "stiffness_scale"), "revolutions": ("run", "revolutions"),
             "settle_time": ("run", "settle_time"), "dt": ("run", "dt"),
             "rod_speed": ("rod", "speed"), "particles": ("media", "count"),
             "walls": ("walls", "model")}
#: simulated seconds per chunk: progress, overflow check and a resumable save after each
CHUNK_SECONDS = 0.005
#: what a resume file holds (a file of another layout is ignored, as one of another scene)
RESUME_FORMAT = 2


def add_arguments(p):
    p.add_argument("config", nargs="?", help="scene TOML (every key: docs/bowl.md)")
    p.add_argument("--stiffness-scale", type=float, metavar="S",
                   help="factor on both Young's moduli (run.stiffness_scale)")
    p.add_argument("--revolutions", type=float, metavar="N", help="revolutions of the rod")
    p.add_argument("--settle-time", type=float, metavar="T", help="settling time (s)")
    p.add_argument("--dt", type=float, metavar="DT", help="time step (s)")
    p.add_argument("--rod-speed", type=float, metavar="V", help="speed of the rod's axis (m/s)")
    p.add_argument("--walls", choices=("analytic", "facets"),
                   help="bowl and rod as analytic surfaces or as triangle facets (walls.model)")
    p.add_argument("--particles", type=int, metavar="N",
                   help="use the lowest N spheres of the packing (media.count)")
    p.add_argument("--out", metavar="FILE.h5", help="write the force series, parameters, "
                   "provenance and final state (HDF5), and FILE.png; a run killed before it "
                   "ended resumes from its last chunk when the same command is given again")
    p.add_argument("--json", action="store_true", help="print one JSON object to stdout")
    p.add_argument("--quiet", action="store_true", help="no progress line on stderr")


def _progress(stream):
    def show(p):
        frac = p.steps_done / p.steps_total
        left = p.wall_seconds * (1 - frac) / max(frac, 1e-9)
        stream.write(f"\r  bowl: {100 * frac:5.1f} % of {p.steps_total} steps, t = "
                     f"{p.sim_time:.4f} s, {p.wall_seconds:.0f} s elapsed, ~{left:.0f} s left ")
        stream.flush()
        if p.steps_done >= p.steps_total:
            stream.write("\n")

    return show


def _fingerprint(cfg, x, r) -> str:
    from diffdem import __version__

    blob = json.dumps(cfg.values, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob + x.tobytes() + r.tobytes() + __version__.encode()).hexdigest()


def run_scene(cfg, *, progress=None, resume_file: Path | None = None, stop_after=None,
              particles: bool = False):
    """Settle and drag; returns a dict of the records (numpy), the final state and the run's
    facts. ``resume_file``: saved after every chunk and continued from when it matches this
    run; ``stop_after`` (chunks, for tests) interrupts the run as a kill would; ``particles``
    also records every sphere's position, velocity and spin at every record."""
    import jax

    from diffdem import engine
    from diffdem.integrate import Model
    from diffdem.io.checkpoint import load_checkpoint, save_checkpoint
    from diffdem.scenes import bowl

    x, r = bowl.read_packing(cfg.packing or bowl.packaged_packing(), cfg["media"].get("count"))
    bowl.check_geometry(cfg, x, r)
    dt, steps_per_contact = bowl.time_step(cfg, r)
    params, wall_material, omega, rod_wall = bowl.build(cfg, x, r)
    timing = cfg["run"]
    t_end = timing["settle_time"] + timing["revolutions"] * 2 * math.pi / omega
    record_every = max(1, round(timing["record_interval"] / dt))
    n_records = math.ceil(t_end / (dt * record_every))
    chunk = max(1, round(CHUNK_SECONDS / (dt * record_every)))
    model = Model(dt=dt, tension=cfg["contact"]["tension"])
    run = engine.setup(x, params, np.zeros(len(x), int), list(wall_material), model,
                       domain=bowl.domain(cfg, r))
    fingerprint = _fingerprint(cfg, x, r)
    done, parts, tunnelled = 0, [], set()
    enlarged = 0  # list enlargements (each redoes a chunk and compiles the step again)
    saved = None if resume_file is None else load_checkpoint(resume_file)
    if (saved is not None and saved.get("fingerprint") == fingerprint
            and saved.get("format") == RESUME_FORMAT):
        run = jax.tree_util.tree_map(jax.numpy.asarray, saved["run"])
        done, parts, tunnelled = saved["done"], saved["parts"], set(saved["tunnelled"])
        enlarged = saved["enlarged"]
    start = {"done": done, "position": np.asarray(run.state.position),
             "caps": _capacities(run.spec.lists), "chunks": 0}

    def on_chunk(now, rec):  # census, resume file, the interruption a test asks for
        nonlocal done, enlarged
        after = np.asarray(now.state.position)
        tunnelled.update(bowl.escaped_through_wall(cfg, start["position"], after).tolist())
        parts.append(rec)
        done += len(rec.time)
        caps = _capacities(now.spec.lists)
        enlarged += caps != start["caps"]
        start.update(position=after, caps=caps, chunks=start["chunks"] + 1)
        if resume_file is not None:
            save_checkpoint(resume_file, {"format": RESUME_FORMAT, "fingerprint": fingerprint,
                                          "run": jax.tree_util.tree_map(np.asarray, now),
                                          "done": done, "parts": parts,
                                          "tunnelled": sorted(tunnelled), "enlarged": enlarged})
        if stop_after is not None and start["chunks"] >= stop_after and done < n_records:
            raise KeyboardInterrupt

    def report(p):  # the whole run's steps, not only those since a resume
        progress(p._replace(steps_done=p.steps_done + start["done"] * record_every,
                            steps_total=n_records * record_every))

    if done < n_records:
        run, _ = engine.simulate(run, params, n_records - done, record_every,
                                 chunk_records=chunk, on_chunk=on_chunk, particles=particles,
                                 progress=None if progress is None else report)
    recs = engine.Recorded(*(np.concatenate([getattr(p, f) for p in parts])
                             for f in engine.Recorded._fields))
    state = run.state
    if not np.all(np.isfinite(recs.wall_force_mean)):
        raise SimulationError("the force on the walls became non-finite (unstable time step?)")
    return {"records": recs, "state": state, "x": x, "r": r, "dt": dt, "omega": omega,
            "steps": n_records * record_every, "record_every": record_every,
            "steps_per_contact": steps_per_contact, "tunnelled": sorted(tunnelled),
            "wall_material": wall_material, "rod_wall": rod_wall, "list_enlargements": enlarged,
            "list_builds": int(run.nbrs.builds)}


def _capacities(spec) -> tuple:
    return spec.cell_capacity, spec.pair_capacity, spec.facet_capacity


def analyse(cfg, res) -> dict:
    """Workpiece-frame forces over the window: means, raw and low-pass std, block-averaged
    standard errors, the bed census."""
    from diffdem.scenes import bowl
    from diffdem.statistics import block_sem, lowpass

    rec, run = res["records"], cfg["run"]
    t = rec.time - 0.5 * res["dt"] * res["record_every"]  # mid-interval of each mean
    fn, ft, fz = bowl.workpiece_forces(t, rec.wall_force_mean[:, res["rod_wall"]], res["omega"],
                                       run["settle_time"])
    period = 2 * math.pi / res["omega"]
    lo = run["settle_time"] + run["window_start"] * period
    hi = run["settle_time"] + run["window_end"] * period
    win = (t >= lo) & (t <= hi)
    if win.sum() < 16:
        raise InputError(f"the averaging window holds {int(win.sum())} force records; lengthen "
                         "run.revolutions or shorten run.record_interval")
    rate = 1.0 / (res["dt"] * res["record_every"])
    out, sems = {}, {}
    for name, series in (("F_n", fn), ("F_t", ft), ("F_z", fz)):
        w = series[win]
        sem = sems[name] = block_sem(w)
        cut = min(run["lowpass_hz"], 0.45 * rate)
        out.update({f"{name}_mean_N": float(w.mean()), f"{name}_std_N": float(w.std(ddof=1)),
                    f"{name}_max_abs_N": float(np.max(np.abs(w))),
                    f"{name}_std_lowpass_N": float(lowpass(series, rate, cut)[win].std(ddof=1)),
                    f"{name}_sem_N": sem.sem, f"{name}_sem_converged": sem.converged})
    out["sem_blocks"] = {"method": "block averaging (Flyvbjerg-Petersen): blocks doubled from "
                         "one record while at least 8 remain; the largest estimate",
                         "block_length_records": sems["F_n"].block_length}
    out["window_s"] = [lo, hi]
    out["lowpass_hz"] = min(run["lowpass_hz"], 0.45 * rate)
    census = bowl.census(cfg, np.asarray(res["state"].position), res["r"])
    census["through_wall"] = len(res["tunnelled"])
    out.update(census)
    out["series"] = {"time_s": t, "F_n_N": fn, "F_t_N": ft, "F_z_N": fz}
    return out


def _write_h5(path: Path, cfg, res, summary: dict, series: dict):
    from diffdem.io.hdf5 import write_hdf5
    from diffdem.provenance import provenance

    force = {k: np.asarray(v) for k, v in series.items()}
    force["lab_N"] = res["records"].wall_force_mean[:, res["rod_wall"]]
    parameters = {f"{table}.{k}": v for table, keys in cfg.values.items() for k, v in keys.items()}
    parameters["packing"] = str(cfg.packing or "packaged")
    final = {"position_m": np.asarray(res["state"].position),
             "velocity_m_s": np.asarray(res["state"].velocity), "radius_m": res["r"]}
    write_hdf5(path, {"force": force, "parameters": {}, "final_state": final},
               group_attrs={"parameters": parameters},
               attrs={"summary_json": json.dumps(summary),
                      "provenance_json": json.dumps(provenance(), default=str)})


def plot_force(path: Path, series: dict, summary: dict):
    """PNG of F_n(t) with the window, the mean and its error, the measured band and the paper's
    DEM value."""
    import matplotlib

    from diffdem.scenes.bowl import MEASURED_F_N, PAPER_DEM_F_N

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    t = series["time_s"]
    ax.plot(t, series["F_n_N"], lw=0.4, color="0.6", label="F_n (record means)")
    lo, hi = summary["window_s"]
    ax.axvspan(lo, hi, color="C0", alpha=0.06, label="averaging window")
    ax.axhline(summary["F_n_mean_N"], color="C0",
               label=f"diffdem mean {summary['F_n_mean_N']:.2f} ± {summary['F_n_sem_N']:.2f} N")
    (m, sd), dem = MEASURED_F_N, PAPER_DEM_F_N[0]
    ax.axhspan(m - sd, m + sd, color="C3", alpha=0.12,
               label=f"measured {m} ± {sd} N (Uhlmann et al. 2015)")
    ax.axhline(dem, color="C2", ls="--", label=f"paper's Yade model {dem} N")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("F_n on the rod (N)")
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args) -> int:
    from diffdem.config import load_bowl_config
    from diffdem.scenes import bowl

    overrides = {}
    for opt, target in OVERRIDES.items():  # checked by the config reader, which names the key
        v = getattr(args, opt)
        if isinstance(v, float) and not math.isfinite(v):
            raise InputError(f"--{opt.replace('_', '-')} must be finite, got {plain(v)}")
        if v is not None:
            overrides[target] = v
    cfg = load_bowl_config(args.config, overrides)
    out = Path(args.out) if args.out else None
    if out is not None and out.suffix.lower() not in (".h5", ".hdf5"):
        raise InputError(f"--out {args.out}: the output is HDF5; name it .h5 or .hdf5")
    resume = None if out is None else out.with_name(out.name + ".resume")
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    res = run_scene(cfg, progress=None if args.quiet else _progress(sys.stderr),
                    resume_file=resume)
    wall = time.perf_counter() - t0
    summary = analyse(cfg, res)
    series = summary.pop("series")
    n = len(res["r"])
    summary.update({"config": cfg.source, "walls": cfg["walls"]["model"], "particles": n,
                    "steps": res["steps"],
                    "dt_s": res["dt"], "steps_per_contact": res["steps_per_contact"],
                    "stiffness_scale": cfg["run"]["stiffness_scale"],
                    "rod_speed_m_s": cfg["rod"]["speed"], "wall_time_s": wall,
                    "list_builds": res["list_builds"],
                    "list_enlargements": res["list_enlargements"],
                    "particle_steps_per_s": n * res["steps"] / wall})
    warnings = []
    if summary["under_floor"] or summary["through_wall"]:
        warnings.append(f"{summary['under_floor']} sphere(s) under the floor and "
                        f"{summary['through_wall']} through the bowl's wall: the time step or "
                        "the stiffness does not hold the walls")
    if summary["out_of_bowl"]:
        warnings.append(f"{summary['out_of_bowl']} sphere(s) left the bowl")
    if not summary["F_n_sem_converged"]:
        warnings.append("the block-averaged standard error of F_n had not levelled off: the "
                        "window is short against the force's correlation time; run longer")
    summary["warnings"] = warnings
    if out is not None:
        _write_h5(out, cfg, res, summary, series)
        plot_force(out.with_suffix(".png"), series, summary)
        resume.unlink(missing_ok=True)
        summary["outputs"] = [str(out), str(out.with_suffix(".png"))]
    if args.json:
        json.dump(summary, sys.stdout, indent=2)
        print()
        return 0
    print(f"bowl: {cfg.source}, {n} spheres, stiffness x{plain(cfg['run']['stiffness_scale'])}, "
          f"dt {res['dt']:.4g} s ({res['steps_per_contact']:.0f} steps per shortest contact), "
          f"{res['steps']} steps")
    print(f"  F_n = {summary['F_n_mean_N']:.3f} N (standard error {summary['F_n_sem_N']:.3f}; "
          f"std {summary['F_n_std_N']:.2f} raw, {summary['F_n_std_lowpass_N']:.2f} after a "
          f"{summary['lowpass_hz']:g} Hz low-pass)")
    m, sd = bowl.MEASURED_F_N
    print(f"  F_t = {summary['F_t_mean_N']:.3f} N, F_z = {summary['F_z_mean_N']:.3f} N; "
          f"measured F_n: {m} +/- {sd} N")
    print(f"  bed height {1e3 * summary['bed_height_m']:.1f} mm; {summary['in_bowl']} spheres "
          f"in the bowl; {wall:.0f} s, {summary['particle_steps_per_s']:.3g} particle-steps/s")
    for w in warnings:
        print(f"  warning: {w}")
    if out is not None:
        print(f"  wrote {out} and {out.with_suffix('.png')}")
    return 0
