"""``diffdem bowl``: the drag-finishing bowl; the mean force on the rod, with its error."""

from __future__ import annotations

import hashlib
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from diffdem.errors import InputError, SimulationError, plain

HELP = ("simulate the drag-finishing bowl and report the force on the rod; with no CONFIG, the "
        "paper's scene (docs/bowl.md)")

#: command-line option -> (table, key) of the config it overrides
OVERRIDES = {"stiffness_scale": ("run", "stiffness_scale"), "revolutions": ("run", "revolutions"),
             "settle_time": ("run", "settle_time"), "dt": ("run", "dt"),
             "rod_speed": ("rod", "speed"), "particles": ("media", "count"),
             "walls": ("walls", "model"), "replicas": ("run", "replicas"),
             "preset": ("run", "preset")}
#: simulated seconds per chunk: progress, overflow check and a resumable save after each
CHUNK_SECONDS = 0.005
#: what a resume file holds (a file of another layout is ignored, as one of another scene);
#: format 4 is format 5 without the wall clock, and is continued with the time before unknown
RESUME_FORMAT = 5
#: the lists are cut to size (engine.refit) when the bed has settled, once the rod has moved
#: for STIR_SECONDS and where the averaging window starts (a stirred bed has far fewer
#: touching pairs than a bed at rest, and the contact law runs on slots sized for them; the
#: stirred bed goes on loosening after the rod's start: on the packaged scene its touching
#: pairs fell from ~1860 per chunk at the first refit to ~1100-1430 from the window on,
#: measured per chunk, 2026-12-22), each only when at least this many steps follow before
#: the next refit or the end: the step then runs faster, but a refit compiles the step again
#: (~9 s on a CPU core, as long as ~25 000 steps of the paper's bowl take), which a short
#: stretch never earns (the paper's bowl refits after STIR_SECONDS and at the window)
REFIT_MIN_STEPS = 40_000
#: simulated seconds of rod motion before the stirred bed's refit. The rod's start loosens the
#: bed at once: on the packaged scene the touching pairs fell to about half within the first
#: chunk after it (measured per chunk, 2026-12-21), and stayed there; the refit used to wait
#: for the averaging window (53 000 steps later at stiffness x0.01, each running the contact
#: law on slots sized for the bed at rest)
STIR_SECONDS = 2 * CHUNK_SECONDS
#: a refit cuts the lists to this many times what they hold, and they grow by as much after it
REFIT_FACTOR = 1.15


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
    p.add_argument("--out", metavar="FILE.h5", help="write the force series, parameters, "
                   "provenance and final state (HDF5), and FILE.png; a run killed before it "
                   "ended resumes from its last chunk when the same command is given again")
    p.add_argument("--vtk", metavar="DIR", help="write VTK files for ParaView into DIR at the "
                   "start and every 5 ms of simulated time (replica 0): particles (velocity, "
                   "spin, contact force, contact number), the interaction network (normal force "
                   "per contact), the bowl and the rod")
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


#: config keys a resume file need not match: the run's length and the averaging window do not
#: change the trajectory up to where the shorter run ends, so a finished run's resume file is
#: continued by the same scene asked for more revolutions
EXTENDABLE = (("run", "revolutions"), ("run", "window_start"), ("run", "window_end"))


def _fingerprint(cfg, x, r, walls) -> str:
    """What a resume file must match: the config but for :data:`EXTENDABLE`, the packing, the
    version and the walls' geometry itself (a tessellation that changed between versions of
    the same scene must not continue a run started on the other)."""
    import jax

    from diffdem import __version__

    values = {t: dict(v) if isinstance(v, dict) else v for t, v in cfg.values.items()}
    for table, key in EXTENDABLE:
        values.get(table, {}).pop(key, None)
    values.get("run", {}).pop("preset", None)  # it only sets keys that are here themselves
    blob = json.dumps(values, sort_keys=True, default=str).encode()
    geometry = b"".join(np.asarray(a).tobytes() for a in jax.tree_util.tree_leaves(walls))
    return hashlib.sha256(blob + x.tobytes() + r.tobytes() + geometry
                          + __version__.encode()).hexdigest()


def replica_velocities(cfg, n: int) -> np.ndarray:
    """(replicas, n, 3) start velocities of replicas ``run.first_replica`` onwards: zero for
    replica 0, for the others random directions with root-mean-square speed
    ``run.replica_speed`` (seeded by ``run.seed``). Replica k's velocities do not depend on
    how the ensemble is split: the draw for replicas 0 ... k is a prefix of a longer one."""
    w = cfg["run"]
    first = w["first_replica"]
    rng = np.random.default_rng(w["seed"])
    v = rng.normal(0.0, w["replica_speed"] / math.sqrt(3.0), (first + w["replicas"], n, 3))
    v[0] = 0.0
    return v[first:]


def member(tree, k: int):
    """Replica ``k`` of a batched pytree (a Run, its state)."""
    import jax

    return jax.tree_util.tree_map(lambda a: a[k], tree)


def run_scene(cfg, *, progress=None, resume_file: Path | None = None, stop_after=None,
              particles: bool = False, vtk_dir: Path | None = None,
              until: float | None = None):
    """Settle and drag; returns a dict of the records (numpy), the final state and the run's
    facts. With ``run.replicas`` R > 1 the R replicas run as one vmapped batch and the records
    and the state have a leading replica axis (``res["replicas"]`` says R). ``resume_file``:
    saved after every chunk and continued from when it matches this run; ``stop_after``
    (chunks, for tests) interrupts the run as a kill would; ``particles`` also records every
    sphere's position, velocity and spin at every record; ``until``: stop at this simulated
    time (s) rather than at the run's end; ``vtk_dir``: a VTK frame of replica
    0 at the start and after every chunk (:func:`write_vtk_frame`). After every chunk the
    health of each replica is checked (diffdem.health: a non-finite state, an overlap above
    5 % of a radius, a sphere faster than the run can make it): SimulationError, the resume
    file kept. ``res["wall_s"]`` and ``res["compile_s"]``: the wall time of the run and the
    part of it spent compiling, over all its invocations (each chunk's resume file carries
    them so far; NaN when a resume file of format 4 did not), ``res["invocations"]``."""
    import jax

    from diffdem import engine, health
    from diffdem.compilation import compile_clock
    from diffdem.integrate import Model
    from diffdem.io.checkpoint import load_checkpoint, save_checkpoint
    from diffdem.scenes import bowl

    x, r = bowl.read_packing(cfg.packing or bowl.packaged_packing(), cfg["media"].get("count"))
    bowl.check_geometry(cfg, x, r)
    dt, steps_per_contact = bowl.time_step(cfg, r)
    params, wall_material, omega, rod_wall = bowl.build(cfg, x, r)
    timing = cfg["run"]
    replicas = timing["replicas"]
    batched = replicas > 1
    t_end = timing["settle_time"] + timing["revolutions"] * 2 * math.pi / omega
    if until is not None:
        t_end = until
    record_every = max(1, round(timing["record_interval"] / dt))
    n_records = math.ceil(t_end / (dt * record_every))
    chunk = max(1, round(CHUNK_SECONDS / (dt * record_every)))
    model = Model(dt=dt, tension=cfg["contact"]["tension"])
    run = engine.setup(x, params, np.zeros(len(x), int), list(wall_material), model,
                       domain=bowl.domain(cfg, r), settling=True)
    run_params = params
    if batched:
        run = engine.broadcast(run, replicas)
        run = replace(run, state=replace(run.state, velocity=jax.numpy.asarray(
            replica_velocities(cfg, len(x)))))
        run_params = engine.broadcast(params, replicas)
    elif timing["first_replica"] > 0:  # one replica of a split ensemble, not at rest
        run = replace(run, state=replace(run.state, velocity=jax.numpy.asarray(
            replica_velocities(cfg, len(x))[0])))
    fingerprint = _fingerprint(cfg, x, r, params.walls)
    done, parts, tunnelled = 0, [], [set() for _ in range(replicas)]
    enlarged = 0  # list enlargements (each redoes a chunk and compiles the step again)
    worst = 0.0  # largest overlap (fraction of a radius) any chunk's end showed
    clock = {"t0": time.perf_counter(), "compiling": compile_clock(), "before": 0.0,
             "compiled_before": 0.0, "invocations": 1}
    saved = None if resume_file is None else load_checkpoint(resume_file)
    if (saved is not None and saved.get("fingerprint") == fingerprint
            and saved.get("format") in (4, RESUME_FORMAT) and saved["done"] <= n_records):
        run = jax.tree_util.tree_map(jax.numpy.asarray, saved["run"])
        done, parts = saved["done"], saved["parts"]
        tunnelled = [set(t) for t in saved["tunnelled"]]
        enlarged, worst = saved["enlarged"], saved["max_overlap"]
        clock.update(before=saved.get("wall_s", math.nan),
                     compiled_before=saved.get("compile_s", math.nan),
                     invocations=saved.get("invocations", 1) + 1)
    members = [member(run, k) for k in range(replicas)] if batched else [run]
    wall_speed = omega * bowl.rod_reach(cfg)
    start = {"done": done, "position": [np.asarray(m.state.position) for m in members],
             "health": [health.health(m, params) for m in members],
             "caps": _capacities(run.spec.lists), "chunks": 0, "ulps": math.inf}

    if vtk_dir is not None and done == 0:
        write_vtk_frame(vtk_dir, 0, members[0], params, cfg)

    def elapsed():  # the wall time of the run so far, this invocation and those before it
        return clock["before"] + time.perf_counter() - clock["t0"]

    def compiled():  # the part of it spent compiling
        return clock["compiled_before"] + clock["compiling"]()

    def on_chunk(now, rec):  # census, health, resume file, the interruption a test asks for
        nonlocal done, enlarged, worst
        now_members = [member(now, k) for k in range(replicas)] if batched else [now]
        for k, m in enumerate(now_members):
            h = health.check(m, params, reference=start["health"][k], wall_speed=wall_speed)
            worst = max(worst, h.max_overlap)
            start["ulps"] = min(start["ulps"], h.overlap_ulps)
            after = np.asarray(m.state.position)
            tunnelled[k].update(
                bowl.escaped_through_wall(cfg, start["position"][k], after).tolist())
            start["position"][k] = after
        parts.append(rec)
        done += rec.time.shape[-1]
        if vtk_dir is not None:
            write_vtk_frame(vtk_dir, math.ceil(done / chunk), now_members[0], params, cfg)
        caps = _capacities(now.spec.lists)
        enlarged += caps != start["caps"]
        start.update(caps=caps, chunks=start["chunks"] + 1)
        if resume_file is not None:
            save_checkpoint(resume_file, {"format": RESUME_FORMAT, "fingerprint": fingerprint,
                                          "run": jax.tree_util.tree_map(np.asarray, now),
                                          "done": done, "parts": parts,
                                          "tunnelled": [sorted(t) for t in tunnelled],
                                          "enlarged": enlarged, "max_overlap": worst,
                                          "wall_s": elapsed(), "compile_s": compiled(),
                                          "invocations": clock["invocations"]})
        if stop_after is not None and start["chunks"] >= stop_after and done < n_records:
            raise KeyboardInterrupt

    def report(p):  # the whole run's steps, not only those since a resume
        progress(p._replace(steps_done=p.steps_done + start["done"] * record_every,
                            steps_total=n_records * record_every))

    # the lists cut to size when the bed has settled (the settling grew them with room to
    # spare), once the rod has stirred it (the stirred bed touches less than the bed at rest)
    # and where the window starts (by then it has loosened further)
    settled = math.ceil(timing["settle_time"] / (dt * record_every))
    stirred = math.ceil((timing["settle_time"] + STIR_SECONDS) / (dt * record_every))
    window = math.ceil((timing["settle_time"] + timing["window_start"] * 2 * math.pi / omega)
                       / (dt * record_every))
    refit, grow = refit_plan((settled, stirred, window), done, n_records, record_every)
    if done < n_records:
        run, _ = engine.simulate(run, run_params, n_records - done, record_every,
                                 chunk_records=chunk, on_chunk=on_chunk, particles=particles,
                                 batched=batched,
                                 progress=None if progress is None else report,
                                 refit_at=refit or None, settling=settled - done,
                                 grow_factor=grow, refit_factor=REFIT_FACTOR)
    axis = 1 if batched else 0
    recs = engine.Recorded(*(np.concatenate([getattr(p, f) for p in parts], axis=axis)
                             for f in engine.Recorded._fields))
    if not np.all(np.isfinite(recs.wall_force_mean)):
        raise SimulationError("the force on the walls became non-finite (unstable time step?)")
    return {"records": recs, "state": run.state, "run": run, "params": params, "x": x, "r": r,
            "dt": dt, "omega": omega, "replicas": replicas,
            "steps": n_records * record_every, "record_every": record_every,
            "steps_per_contact": steps_per_contact,
            "tunnelled": [sorted(t) for t in tunnelled] if batched else sorted(tunnelled[0]),
            "wall_material": wall_material, "rod_wall": rod_wall, "list_enlargements": enlarged,
            "list_builds": int(np.max(run.nbrs.builds)), "max_overlap": worst,
            "overlap_ulps": start["ulps"], "wall_s": elapsed(), "compile_s": compiled(),
            "invocations": clock["invocations"]}


def refit_plan(points, done: int, n_records: int, record_every: int) -> tuple[tuple, float]:
    """(the refits still to come, in records from ``done``; the factor an overflow grows the
    lists by now): a refit at each of ``points`` (records) that at least REFIT_MIN_STEPS
    follow before the next refit or the end (decided from the last point back); a run
    resumed after one grows its lists by REFIT_FACTOR, as the uninterrupted run does from then
    on (engine.simulate), not by engine.GROW_FACTOR."""
    from diffdem.engine import GROW_FACTOR

    due, until = [], n_records
    for at in sorted(set(points), reverse=True):
        if (until - at) * record_every >= REFIT_MIN_STEPS:
            due.insert(0, at)
            until = at
    return (tuple(at - done for at in due if at > done),
            REFIT_FACTOR if any(at <= done for at in due) else GROW_FACTOR)


def _capacities(spec) -> tuple:
    return spec.cell_capacity, spec.pair_capacity, spec.facet_capacity, spec.contact_capacity


def replica(res: dict, k: int) -> dict:
    """The result of replica ``k`` of an ensemble, as one run's result."""
    if res.get("replicas", 1) == 1:
        return res
    one = dict(res, replicas=1, state=member(res["state"], k), run=member(res["run"], k),
               tunnelled=res["tunnelled"][k])
    one["records"] = type(res["records"])(*(a[k] for a in res["records"]))
    return one


#: replicas whose low-pass F_n series correlate more than this (mean over pairs) are not
#: independent: their scatter then understates the error of the mean
MAX_REPLICA_CORRELATION = 0.3


def analyse(cfg, res) -> dict:
    """Workpiece-frame forces over the window: means, raw and low-pass std, block-averaged
    standard errors, the bed census. An ensemble (``run.replicas`` > 1): each replica's
    summary under ``"replicas"``; on top the mean of the replicas' means with two standard
    errors, ``*_sem_block_N`` (the replicas' block-averaged errors combined) and
    ``*_sem_replicas_N`` (their scatter, std / sqrt(R)), and ``*_sem_N`` the larger of the two;
    ``F_n_replica_chi2_p``: the probability of a scatter at least as large as the one seen if
    the block errors were right; ``replica_correlation``: the mean correlation of the replicas'
    low-pass F_n over the window about its linear trend (near 0: independent)."""
    from scipy.signal import detrend

    from diffdem.statistics import lowpass, pool

    n_rep = res.get("replicas", 1)
    if n_rep == 1:
        return _analyse_one(cfg, res)
    each = [_analyse_one(cfg, replica(res, k)) for k in range(n_rep)]
    series = {"time_s": each[0]["series"]["time_s"]}
    for name in ("F_n_N", "F_t_N", "F_z_N"):
        series[name] = np.stack([e["series"][name] for e in each])
    out = {}
    for name in ("F_n", "F_t", "F_z"):
        pooled = pool([e[f"{name}_mean_N"] for e in each], [e[f"{name}_sem_N"] for e in each])
        out.update({f"{name}_mean_N": pooled.mean, f"{name}_sem_N": pooled.sem,
                    f"{name}_sem_block_N": pooled.sem_block,
                    f"{name}_sem_replicas_N": pooled.sem_scatter,
                    f"{name}_std_N": float(np.sqrt(np.mean([e[f"{name}_std_N"] ** 2
                                                             for e in each]))),
                    f"{name}_std_lowpass_N": float(np.sqrt(np.mean(
                        [e[f"{name}_std_lowpass_N"] ** 2 for e in each]))),
                    f"{name}_max_abs_N": max(e[f"{name}_max_abs_N"] for e in each),
                    f"{name}_sem_converged": all(e[f"{name}_sem_converged"] for e in each)})
        if name == "F_n":
            out["F_n_replica_chi2_p"] = pooled.chi2_p
    lo, hi = each[0]["window_s"]
    t = series["time_s"]
    win = (t >= lo) & (t <= hi)
    rate = 1.0 / (res["dt"] * res["record_every"])
    # fluctuations about each replica's linear trend: a shared drift (the bed still settling
    # into the drag) is the mean's business, not a sign of dependence
    smooth = np.stack([detrend(lowpass(f, rate, each[0]["lowpass_hz"])[win])
                       for f in series["F_n_N"]])
    c = np.corrcoef(smooth)
    out["replica_correlation"] = float(c[np.triu_indices(n_rep, 1)].mean())
    out["sem_blocks"] = dict(each[0]["sem_blocks"], replicas=(
        f"{n_rep} replicas: the standard error is the larger of the replicas' block errors "
        "combined and their scatter"))
    out["window_s"], out["lowpass_hz"] = each[0]["window_s"], each[0]["lowpass_hz"]
    for key in ("in_bowl", "out_of_bowl", "under_floor", "through_wall"):
        out[key] = sum(e[key] for e in each)
    out["bed_height_m"] = float(np.mean([e["bed_height_m"] for e in each]))
    out["replicas"] = [{k: v for k, v in e.items() if k not in ("series", "sem_blocks")}
                       for e in each]
    out["series"] = series
    return out


def _analyse_one(cfg, res) -> dict:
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


def stored_parameters(cfg) -> dict:
    """The scene's parameters as ``--out`` stores them (``table.key`` and ``packing``)."""
    out = {f"{table}.{k}": v for table, keys in cfg.values.items() for k, v in keys.items()}
    out["packing"] = str(cfg.packing or "packaged")
    return out


def _write_h5(path: Path, cfg, res, summary: dict, series: dict):
    from diffdem.io.hdf5 import write_hdf5
    from diffdem.provenance import provenance

    force = {k: np.asarray(v) for k, v in series.items()}
    force["lab_N"] = res["records"].wall_force_mean[..., res["rod_wall"], :]
    final = {"position_m": np.asarray(res["state"].position),  # (replicas,) N, 3
             "velocity_m_s": np.asarray(res["state"].velocity), "radius_m": res["r"]}
    write_hdf5(path, {"force": force, "parameters": {}, "final_state": final},
               group_attrs={"parameters": stored_parameters(cfg)},
               attrs={"summary_json": json.dumps(summary),
                      "provenance_json": json.dumps(provenance(), default=str)})


def network(snap):
    """(points (M, 3), segments (C + K, 2) into them, normal force (C + K,), wall (C + K,):
    -1 for a sphere-sphere contact, else the wall's index) of a snapshot's contacts."""
    n = len(snap.force)
    points = np.concatenate([snap.position, snap.wall_point])
    seg = np.concatenate([np.column_stack([snap.pair_i, snap.pair_j]),
                          np.column_stack([snap.wall_sphere,
                                           n + np.arange(len(snap.wall_sphere))])]).astype(int)
    force = np.concatenate([snap.normal_force, snap.wall_normal_force])
    wall = np.concatenate([np.full(len(snap.pair_i), -1), snap.wall_index])
    return points, seg, force, wall


def write_vtk_frame(directory: Path, index: int, run1, params, cfg):
    """One frame of the VTK series (replica 0): particles_NNNN.vtu (radius, velocity, spin,
    contact force, contact number), network_NNNN.vtu (a line per contact: sphere to sphere,
    or sphere to its contact point on a wall; normal force and the wall, -1 for none),
    rod_NNNN.vtu at its pose; bowl.vtu once."""
    from diffdem import snapshot
    from diffdem.io import vtk
    from diffdem.scenes import bowl

    snap = snapshot.contacts(run1, params)
    s = run1.state
    vtk.write_particles(directory / f"particles_{index:04d}.vtu", snap.position,
                        np.asarray(params.radius),
                        {"velocity_m_s": np.asarray(s.velocity), "spin_rad_s": np.asarray(s.spin),
                         "contact_force_N": snap.force, "contacts": snap.contacts})
    points, seg, force, wall = network(snap)
    vtk.write_network(directory / f"network_{index:04d}.vtu", points, seg[:, 0], seg[:, 1],
                      {"normal_force_N": force, "wall": wall})
    surf = bowl.surfaces(cfg, snap.time)
    vtk.write_surface(directory / f"rod_{index:04d}.vtu", surf["rod"])
    if not (directory / "bowl.vtu").is_file():
        vtk.write_surface(directory / "bowl.vtu", surf["bowl"])


def plot_network(path: Path, run1, params, cfg):
    """PNG of the interaction network at ``run1``'s state, drawn as the paper's Fig. 4b-c
    (Uhlmann et al. 2015): every contact (sphere-sphere, and sphere-wall to the contact point)
    a line coloured from green (no force) to red (the largest normal force) and as wide as its
    force, seen from above and from the side, with the bowl and the rod."""
    import matplotlib

    from diffdem import snapshot

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    snap = snapshot.contacts(run1, params)
    points, seg, f, wall = network(snap)
    f = np.clip(f, 0.0, None)
    top = float(f.max()) if f.size and f.max() > 0 else 1.0
    order = np.argsort(f)  # the strongest chains drawn last, on top
    lines, f = points[seg[order]], f[order]
    from diffdem.scenes.bowl import extent

    R, _, h = extent(cfg)
    rod = cfg["rod"]
    analytic_rod = cfg["walls"]["model"] != "stl"  # an STL rod is not drawn
    theta = (rod["speed"] / rod["axis_distance"]) * max(snap.time - cfg["run"]["settle_time"],
                                                        0.0)
    rx, ry = rod["axis_distance"] * math.cos(theta), rod["axis_distance"] * math.sin(theta)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), gridspec_kw={"width_ratios": [1, 1.25]})
    cmap = plt.get_cmap("RdYlGn_r")
    for ax, (a, b), title in ((axes[0], (0, 1), "from above"),
                              (axes[1], (0, 2), "from the side, all depths")):
        ax.add_collection(LineCollection(1e3 * lines[:, :, [a, b]],
                                         linewidths=0.2 + 3.0 * f / top, colors=cmap(f / top)))
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=9)
    axes[0].add_patch(plt.Circle((0, 0), 1e3 * R, fill=False, color="0.3"))
    if analytic_rod:
        axes[0].add_patch(plt.Circle((1e3 * rx, 1e3 * ry), 1e3 * rod["radius"], color="C0",
                                     alpha=0.5))
    axes[0].set(xlim=(-1.05e3 * R, 1.05e3 * R), ylim=(-1.05e3 * R, 1.05e3 * R),
                xlabel="x (mm)", ylabel="y (mm)")
    axes[1].plot([-1e3 * R, -1e3 * R, 1e3 * R, 1e3 * R], [1e3 * h, 0, 0, 1e3 * h], color="0.3")
    if analytic_rod:
        axes[1].add_patch(plt.Rectangle((1e3 * (rx - rod["radius"]), 1e3 * rod["bottom"]),
                                        2e3 * rod["radius"], 1e3 * (rod["top"] - rod["bottom"]),
                                        color="C0", alpha=0.3))
    zmax = max(float(np.max(snap.position[:, 2])), rod["bottom"]) + 0.01
    axes[1].set(xlim=(-1.05e3 * R, 1.05e3 * R), ylim=(-2, 1e3 * min(h, zmax)),
                xlabel="x (mm)", ylabel="z (mm)")
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, top))
    fig.colorbar(sm, ax=axes, shrink=0.8, label="normal force of the contact (N)")
    n_walls = int((wall >= 0).sum())
    fig.suptitle(f"interaction network at t = {snap.time:.4f} s: {len(f) - n_walls} "
                 f"sphere-sphere and {n_walls} sphere-wall contacts", fontsize=10)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def plot_force(path: Path, series: dict, summary: dict):
    """PNG of F_n(t) with the window, the mean and its error, the measured band and the paper's
    DEM value."""
    import matplotlib

    from diffdem.scenes.bowl import MEASURED_F_N, PAPER_DEM_F_N

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    t = series["time_s"]
    fn = np.atleast_2d(series["F_n_N"])
    for k, f in enumerate(fn):
        ax.plot(t, f, lw=0.4, color="0.6", alpha=1.0 if len(fn) == 1 else 0.5,
                label=None if k else "F_n (record means)" + (
                    f", {len(fn)} replicas" if len(fn) > 1 else ""))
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


def simulate(cfg, *, out: Path | None = None, progress=None, vtk_dir: Path | None = None
             ) -> tuple[dict, dict]:
    """Run the scene and analyse it: its summary (with ``warnings``) and the run. With ``out``
    (FILE.h5): resumable from FILE.h5.resume, and FILE.h5, FILE.png and FILE_network.png
    written at its end (``summary["outputs"]``). The resume file is kept when the run ends:
    the same scene asked for more revolutions continues from it (:data:`EXTENDABLE`)."""
    from diffdem import health

    resume = None if out is None else out.with_name(out.name + ".resume")
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
    res = run_scene(cfg, progress=progress, resume_file=resume, vtk_dir=vtk_dir)
    wall = res["wall_s"] if math.isfinite(res["wall_s"]) else None
    summary = analyse(cfg, res)
    series = summary.pop("series")
    n = len(res["r"])
    summary.update({"config": cfg.source, "walls": cfg["walls"]["model"], "particles": n,
                    "steps": res["steps"],
                    "dt_s": res["dt"], "steps_per_contact": res["steps_per_contact"],
                    "stiffness_scale": cfg["run"]["stiffness_scale"],
                    "rod_speed_m_s": cfg["rod"]["speed"], "wall_time_s": wall,
                    "compile_time_s": None if wall is None else res["compile_s"],
                    "invocations": res["invocations"],
                    "list_builds": res["list_builds"],
                    "list_enlargements": res["list_enlargements"],
                    "replicas_run": res["replicas"], "max_overlap_fraction": res["max_overlap"],
                    "overlap_float_steps": (res["overlap_ulps"]
                                            if math.isfinite(res["overlap_ulps"]) else None),
                    "particle_steps_per_s": (res["replicas"] * n * res["steps"] / wall
                                             if wall else None)})
    warnings = []
    if wall is None:
        warnings.append("the run was resumed from a file of an earlier diffdem that kept no "
                        "wall clock: its wall time and speed are unknown")
    if summary["under_floor"] or summary["through_wall"]:
        warnings.append(f"{summary['under_floor']} sphere(s) under the floor and "
                        f"{summary['through_wall']} through the bowl's wall: the time step or "
                        "the stiffness does not hold the walls")
    if summary["out_of_bowl"]:
        warnings.append(f"{summary['out_of_bowl']} sphere(s) left the bowl")
    if not summary["F_n_sem_converged"]:
        warnings.append("the block-averaged standard error of F_n had not levelled off: the "
                        "window is short against the force's correlation time; run longer")
    if res["overlap_ulps"] < health.MIN_OVERLAP_ULPS:
        warnings.append(f"the median overlap spans only {res['overlap_ulps']:.0f} steps of the "
                        "positions' floating-point numbers (float32?): the contact forces are "
                        "resolved to worse than 1.5 %")
    if res["replicas"] > 1:
        if summary["replica_correlation"] > MAX_REPLICA_CORRELATION:
            corr = summary["replica_correlation"]
            warnings.append(f"the replicas' low-pass F_n correlate ({corr:.2f} on average): "
                            "they are not independent, and their scatter "
                            "understates the error; raise run.replica_speed or settle longer")
        if summary["F_n_replica_chi2_p"] < 0.01:
            warnings.append("the replicas' means scatter more than their block errors allow "
                            f"(p = {summary['F_n_replica_chi2_p']:.2g}): the standard error "
                            "given is their scatter")
    summary["warnings"] = warnings
    if out is not None:
        _write_h5(out, cfg, res, summary, series)
        plot_force(out.with_suffix(".png"), series, summary)
        network = out.with_name(out.stem + "_network.png")
        plot_network(network, replica(res, 0)["run"], res["params"], cfg)
        summary["outputs"] = [str(out), str(out.with_suffix(".png")), str(network)]
    return summary, res


def run(args) -> int:
    from diffdem.compilation import enable_persistent_cache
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
    vtk_dir = Path(args.vtk) if args.vtk else None
    if vtk_dir is not None:
        if vtk_dir.exists() and not vtk_dir.is_dir():
            raise InputError(f"--vtk {args.vtk}: exists and is not a folder")
        vtk_dir.mkdir(parents=True, exist_ok=True)
    enable_persistent_cache()  # a list that grows compiles the step again: keep those programs
    summary, res = simulate(cfg, out=out, progress=None if args.quiet else _progress(sys.stderr),
                            vtk_dir=vtk_dir)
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
    for w in warnings:
        print(f"  warning: {w}")
    if out is not None:
        print(f"  wrote {', '.join(summary['outputs'])}")
    if vtk_dir is not None:
        print(f"  VTK series (ParaView) in {vtk_dir}")
    return 0
