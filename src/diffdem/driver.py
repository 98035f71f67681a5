"""One driver for every many-particle scene: :func:`run` takes a :class:`diffdem.scene.Scene`
and runs its schedule, knowing nothing of bowls or drums.

It sets the run up (:func:`diffdem.engine.setup`, replicas as one vmapped batch), runs it in
chunks (:func:`diffdem.engine.simulate`: lists grown and the chunk redone on an overflow, the
scene's observables evaluated inside the scan), cuts the lists to size at the scene's refit
times (:func:`refit_plan`, one rule for every scene), checks each replica's health after every
chunk (:func:`diffdem.health.check`) and redoes a refused chunk from the last good state at
half the step (:func:`_recovered`; SimulationError once the scene's retries are spent, the
resume file kept), follows the spheres that leave through a wall (the scene's ``escaped``)
and takes those that left the scene out of the run (its ``lost``,
:func:`diffdem.engine.parked`), saves a resume file after every chunk and continues from it
when the same scene is run again (a file that does not belong is refused,
:func:`_resumed`), and times the run and its compilation over all its invocations. One chunk loop
(:func:`diffdem.engine.chunked`) serves both strategies: one device (or a vmapped batch of
replicas) and the spheres partitioned by space over several devices (:class:`Partition`,
:mod:`diffdem.domains`), as diffrax's ``diffeqsolve`` takes its solver as an object.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from diffdem import __version__
from diffdem.errors import InputError, SimulationError, Unstable
from diffdem.observables import member
from diffdem.scene import Scene

#: what a resume file holds; a file of another layout, another diffdem version, another scene
#: or a longer run is refused (InputError, the file left in place), never overwritten
RESUME_FORMAT = 8
#: the lists are cut to size (engine.refit) at a scene's refit times (the bowl: when the bed
#: has settled, once the rod has stirred it and where the averaging window starts: a stirred
#: bed has far fewer touching pairs than a bed at rest, and the contact law runs on slots
#: sized for them), each only when at least this many steps follow before the next refit or
#: the end: the step then runs faster, but a refit compiles the step again (~9 s on a CPU
#: core, as long as ~25 000 steps of the paper's bowl take), which a short stretch never earns
REFIT_MIN_STEPS = 40_000
#: a refit cuts the lists to this many times what they hold, and they grow by as much after it
REFIT_FACTOR = 1.15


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


def start(scene: Scene):
    """(Run, params) at the scene's start: one Run, or with ``scene.replicas.count`` > 1 a
    batch of them (replica 0 at rest, the others with their random start velocities); a
    single replica of a split ensemble (``first`` > 0) starts with its own velocities."""
    import jax.numpy as jnp

    from diffdem import engine

    rep = scene.replicas
    run = engine.setup(scene.position, scene.params, scene.materials, list(scene.wall_material),
                       scene.model, domain=scene.domain, settling=True)
    if scene.tally is not None:  # every step adds its contacts with the wall's patches
        run = engine.tallying(run, scene.tally, scene.schedule.window)
    params = scene.params
    if rep.count > 1:
        run = engine.broadcast(run, rep.count)
        run = replace(run, state=replace(run.state, velocity=jnp.asarray(
            rep.velocities(len(scene.radius)))))
        params = engine.broadcast(params, rep.count)
    elif rep.first > 0:
        run = replace(run, state=replace(run.state, velocity=jnp.asarray(
            rep.velocities(len(scene.radius))[0])))
    return run, params


@dataclass(frozen=True)
class Partition:
    """How :func:`run` drives a scene with its spheres partitioned by space over ``devices``
    (:mod:`diffdem.domains`: slabs along ``axis``, None the packing's longest extent, halos
    ``margin`` m beyond the contact reach, None the default), in the same chunk loop as one
    device: the same checks, resume files and records."""

    devices: tuple
    axis: int | None = None
    margin: float | None = None


def _view(scene: Scene, whole):
    """A one-device Run at a partitioned run's state (host ``Whole``), its lists built afresh:
    what the health checks, the census and the pictures read (its springs are not carried)."""
    from diffdem import engine

    return engine.setup(whole.position, scene.params, scene.materials,
                        list(scene.wall_material), scene.model, velocity=whole.velocity,
                        spin=whole.spin, domain=scene.domain, time=whole.time,
                        overlap_tolerance=math.inf)


def _taken_out(run) -> int:
    """How many spheres have left ``run``'s scene (rows its layout no longer holds live)."""
    live = run.layout.live
    return 0 if live is None else int((~np.asarray(live, bool)).sum())


def _resumed(path: Path, scene: Scene, strategy: str, n_records: int) -> dict | None:
    """The resume file at ``path`` when it continues this run; None when there is none. A file
    that cannot be read, or was written by another diffdem, for another scene, by another
    strategy or for a longer run, is an InputError naming it; it is left as it is (a run
    that started afresh would overwrite it after its first chunk)."""
    from diffdem.io.checkpoint import load_checkpoint

    saved = load_checkpoint(path)
    if saved is None:
        return None
    keep = ("it is left in place: remove it to start the run afresh, or give the run another "
            "output")
    if not isinstance(saved, dict) or "format" not in saved:
        raise InputError(f"{path}: not a diffdem resume file; {keep}")
    if saved["format"] != RESUME_FORMAT or saved.get("version") != __version__:
        raise InputError(f"{path}: written by another version of diffdem (resume format "
                         f"{saved['format']}, diffdem {saved.get('version', 'unrecorded')}; "
                         f"this is format {RESUME_FORMAT}, diffdem {__version__}); {keep}")
    if saved.get("fingerprint") != scene.identity:
        raise InputError(f"{path}: written for another scene (its config, packing or walls "
                         f"differ from {scene.source}'s); {keep}")
    if saved.get("strategy") != strategy:
        raise InputError(f"{path}: written by a run on {saved.get('strategy')}, and this one "
                         f"runs on {strategy}; {keep}")
    tally = getattr(saved.get("run"), "tally", None)
    if scene.tally is not None and tally is not None:  # the map's window is what it tallied
        old = np.asarray(tally.window, float).reshape(-1, 2)[0]
        lo, hi = scene.schedule.window
        now = float(np.max(np.asarray(saved["run"].state.time)))
        last = now - 0.5 * scene.schedule.record_dt  # the middle of the last record run
        # a window's start moves only ahead of the run; its end anywhere ahead of the run or
        # past every record the run made (what it tallied past the old end then joins it)
        if (old[0] != lo and last >= min(old[0], lo)) or (
                old[1] != hi and last > min(old[1], hi) and hi < last):
            raise InputError(f"{path}: its surface map has tallied the window from "
                             f"{old[0]:.6g} s to {old[1]:.6g} s up to t = {now:.6g} s, and this "
                             f"run's window is {lo:.6g} s to {hi:.6g} s (a window can be "
                             f"extended past where the run stands, not moved before it); {keep}")
    if saved["done"] > n_records:
        raise InputError(f"{path}: holds {saved['done']} records, more than the {n_records} "
                         "this run asks for (a shorter run cannot be cut from a longer one); "
                         f"{keep}")
    return saved


def _recovered(err: Unstable, good, events: list, retries: int, partition, done: int,
               every: int, sched):
    """The Run to redo a refused chunk from: the last state the checks passed, at half the
    step (:func:`diffdem.engine.with_dt`); the event is appended to ``events`` and said on
    stderr. Raises ``err`` again, with what was tried, when the retries are spent, the run is
    partitioned (its slabs are not redone) or a smaller step is not the cure."""
    import sys

    from diffdem import engine

    dt = float(good.spec.model.dt)
    tried = (f" (redone {len(events)} time(s), down to dt = {dt:.4g} s, from "
             f"{sched.dt:.4g} s)" if events else "")
    if retries <= len(events) or partition is not None or err.cure_dt is None:
        why = ("" if err.cure_dt is not None or not events else
               "; a smaller step was not the cure")
        off = (" (the recovery by a smaller step is off: run.unstable_retries = 0)"
               if retries == 0 and not events else "")
        raise Unstable(f"{err}{tried}{why}{off}", err.cause, err.cure_dt) from None
    t = float(np.max(np.asarray(good.state.time)))
    event = {"time_s": t, "record": done, "cause": err.cause, "dt_before_s": dt,
             "dt_after_s": dt / 2, "message": str(err)}
    events.append(event)
    print(f"diffdem: unstable chunk after t = {t:.6g} s ({err.cause}): redone from there at "
          f"dt = {dt / 2:.4g} s (was {dt:.4g} s); retry {len(events)} of {retries}",
          file=sys.stderr, flush=True)
    return engine.with_dt(good, dt / 2)


def _tally_result(run, tallied, patches) -> dict | None:
    """What a run's tally gives its result: the cumulative window time and sums after every
    chunk (``time`` (C,) s, ``sums`` (C, P, Q); a batch: a replica axis after C) and the final
    ``hist``ograms (P, H, B); None without a tally."""
    if run.tally is None:
        return None
    return {"time": np.stack([t for t, _ in tallied]), "sums": np.stack([s for _, s in tallied]),
            "hist": np.asarray(run.tally.hist[..., :patches.count, :, :])}


def run(scene: Scene, *, progress=None, resume_file: Path | None = None, stop_after=None,
        particles: bool = False, on_frame=None, until: float | None = None,
        partition: Partition | None = None, retries: int | None = None) -> dict:
    """Run ``scene``'s schedule; returns a dict of the records (NumPy ``engine.Recorded``;
    with replicas a leading replica axis, ``res["replicas"]`` says how many), the final
    ``state`` and ``run``, the ``params`` and the run's facts (``dt``, ``steps``,
    ``record_every``, ``steps_per_contact``, ``tunnelled``, ``list_enlargements``,
    ``list_builds``, ``max_overlap``, ``overlap_ulps``, and the scene's ``facts``).

    ``progress(engine.Progress)`` after every chunk, counting the whole run's steps;
    ``resume_file``: saved after every chunk and continued from when it matches this scene;
    ``stop_after`` (chunks, for tests) interrupts the run as a kill would; ``particles``
    also records every sphere's position, velocity and spin at every record; ``until``: stop
    at this simulated time (s) rather than at the schedule's end; ``on_frame(index, run)``:
    called with replica 0 at the start (index 0) and after every chunk (a VTK series). After
    every chunk the health of each replica is checked (a non-finite state, an overlap above
    5 % of a radius, a sphere faster than the run can make it, too few steps per contact); a
    chunk that fails is redone from the last chunk that passed at half the step, and the run
    goes on at that step, at most ``retries`` times (None: the scene's; 0: none), each event in
    ``res["dt_events"]`` and on stderr; then Unstable (a SimulationError), the resume file
    kept. Spheres the scene says have left it are taken out of the run after the chunk
    (``res["taken_out"]``). ``res["wall_s"]`` and ``res["compile_s"]``: the wall time of the
    run and the part of it spent compiling, over all its invocations,
    ``res["invocations"]``. ``partition``: the spheres partitioned by
    space (:class:`Partition`; one replica, no in-scan observables: the slabs do not evaluate
    them); the chunks then run on the slabs, and ``res["run"]`` is a one-device Run at the
    final state (lists built afresh, no springs)."""
    import jax

    from diffdem import engine, health
    from diffdem.compilation import compile_clock
    from diffdem.io.checkpoint import save_checkpoint

    sched = scene.schedule
    params = scene.params
    replicas = scene.replicas.count
    batched = replicas > 1
    record_every = sched.record_every
    n_records = sched.records(sched.t_end if until is None else until)
    chunk = sched.chunk_records
    run, run_params = start(scene)
    base = run  # the Run as set up: what slabs are cut from
    strategy = "one device" if partition is None else "slabs"
    if partition is not None and (batched or scene.observe is not None
                                  or scene.tally is not None):
        raise InputError(f"{scene.source}: a run partitioned by space runs one replica and "
                         "no in-scan observables (this scene has "
                         + ("replicas" if batched else "observables") + ")")
    whole = None  # a partitioned run's state on the host
    done, parts, tunnelled = 0, [], [set() for _ in range(replicas)]
    tallied = []  # after every chunk: (the tally's window time, its sums), cumulative
    enlarged = 0  # list enlargements (each redoes a chunk and compiles the step again)
    worst = 0.0  # largest overlap (fraction of a radius) any chunk's end showed
    steps = 0  # steps run (a chunk redone at a smaller dt runs more of them per record)
    events = []  # the chunks redone at a smaller dt: (time, cause, dt before and after)
    clock = {"t0": time.perf_counter(), "compiling": compile_clock(), "before": 0.0,
             "compiled_before": 0.0, "invocations": 1}
    saved = None if resume_file is None else _resumed(resume_file, scene, strategy, n_records)
    if saved is not None:
        if partition is None:
            run = jax.tree_util.tree_map(jax.numpy.asarray, saved["run"])
        else:
            whole = saved["run"]
            run = _view(scene, whole)
        done, parts = saved["done"], saved["parts"]
        tunnelled = [set(t) for t in saved["tunnelled"]]
        enlarged, worst = saved["enlarged"], saved["max_overlap"]
        steps, events = saved["steps"], list(saved["dt_events"])
        tallied = list(saved["tallied"])
        if scene.tally is not None:  # the window of this run (a longer run moves its end)
            run = replace(run, tally=scene.tally.extended(run.tally, scene.schedule.window))
        clock.update(before=saved["wall_s"], compiled_before=saved["compile_s"],
                     invocations=saved["invocations"] + 1)
    # a run whose chunks were redone at a smaller step records every 2^k steps as many
    every = record_every * 2 ** len(events)
    members = [member(run, k) for k in range(replicas)] if batched else [run]
    first = {"done": done, "position": [np.asarray(m.state.position) for m in members],
             "health": [health.health(m, params) for m in members],
             "caps": _capacities(run.spec.lists), "chunks": 0, "ulps": math.inf,
             "good": run,  # the last state the checks passed: where a refused chunk restarts
             "taken_out": [_taken_out(m) for m in members]}  # per replica

    if on_frame is not None and done == 0:
        on_frame(0, members[0])

    def elapsed():  # the wall time of the run so far, this invocation and those before it
        return clock["before"] + time.perf_counter() - clock["t0"]

    def compiled():  # the part of it spent compiling
        return clock["compiled_before"] + clock["compiling"]()

    def on_chunk(now, rec, kept=None):  # census, health, resume file, a test's interruption
        nonlocal done, enlarged, worst, steps
        now_members = [member(now, k) for k in range(replicas)] if batched else [now]
        checked = [health.check(m, params, reference=first["health"][k],
                                wall_speed=scene.wall_speed)
                   for k, m in enumerate(now_members)]  # all replicas, before anything counts
        for k, (m, h) in enumerate(zip(now_members, checked, strict=True)):
            worst = max(worst, h.max_overlap)
            first["ulps"] = min(first["ulps"], h.overlap_ulps)
            after = np.asarray(m.state.position)
            tunnelled[k].update(scene.escaped(first["position"][k], after).tolist())
            first["position"][k] = after
        changed = None
        if scene.lost is not None and kept is None:  # spheres that left: out of the run
            gone = [np.asarray(scene.lost(first["position"][k], scene.radius), bool)
                    & (np.ones(len(scene.radius), bool) if m.layout.live is None
                       else np.asarray(m.layout.live, bool)) for k, m in enumerate(now_members)]
            if any(g.any() for g in gone):
                now = changed = engine.parked(now, run_params,
                                              np.stack(gone) if batched else gone[0], batched)
                first["taken_out"] = [a + int(g.sum()) for a, g in
                                      zip(first["taken_out"], gone, strict=True)]
        first["good"] = now
        parts.append(rec)
        if now.tally is not None:  # the window's part (past its end: Patches.extended)
            tallied.append((np.asarray(now.tally.time[..., 0]),
                            np.asarray(now.tally.sums[..., 0, :, :])))
        done += rec.time.shape[-1]
        steps += rec.time.shape[-1] * every
        if on_frame is not None:
            on_frame(math.ceil(done / chunk), now_members[0])
        caps = _capacities(now.spec.lists)
        enlarged += kept is None and caps != first["caps"]  # (slabs are cut every chunk)
        first.update(caps=caps, chunks=first["chunks"] + 1)
        if resume_file is not None:
            save_checkpoint(resume_file, {"format": RESUME_FORMAT, "version": __version__,
                                          "fingerprint": scene.identity,
                                          "strategy": strategy,
                                          "run": (jax.tree_util.tree_map(np.asarray, now)
                                                  if kept is None else kept),
                                          "done": done, "parts": parts, "steps": steps,
                                          "dt_events": events, "tallied": tallied,
                                          "tunnelled": [sorted(t) for t in tunnelled],
                                          "enlarged": enlarged, "max_overlap": worst,
                                          "wall_s": elapsed(), "compile_s": compiled(),
                                          "invocations": clock["invocations"]})
        if stop_after is not None and first["chunks"] >= stop_after and done < n_records:
            raise KeyboardInterrupt
        return changed

    def report(p):  # the whole run's steps, not only those since a resume or a redo
        progress(p._replace(steps_done=first["steps0"] + p.steps_done,
                            steps_total=first["steps0"] + first["left"]))

    settled = sched.records(sched.settle_time)
    retries = scene.retries if retries is None else retries
    while done < n_records:
        first.update(steps0=steps, left=(n_records - done) * every)
        refit, grow = refit_plan(tuple(sched.records(t) for t in sched.refit_times), done,
                                 n_records, every)
        try:
            if partition is not None:
                from diffdem import domains

                whole, _, _ = domains.simulate(
                    base, params, n_records - done, every, chunk_records=chunk,
                    devices=tuple(partition.devices), axis=partition.axis,
                    margin=partition.margin, particles=particles,
                    progress=None if progress is None else report,
                    on_chunk=lambda w, rec: on_chunk(_view(scene, w), rec, w), start=whole)
                run = _view(scene, whole)
            else:
                run, _ = engine.simulate(run, run_params, n_records - done, every,
                                         chunk_records=chunk, on_chunk=on_chunk,
                                         particles=particles, batched=batched,
                                         progress=None if progress is None else report,
                                         refit_at=refit or None, settling=settled - done,
                                         grow_factor=grow, refit_factor=REFIT_FACTOR,
                                         observe=scene.observe)
        except Unstable as err:
            run = first["good"] = _recovered(err, first["good"], events, retries, partition,
                                             done, every, sched)
            every *= 2
    recs = engine.concatenated(parts, 1 if batched else 0)
    if not np.all(np.isfinite(recs.wall_force_mean)):
        raise SimulationError("the force on the walls became non-finite (unstable time step?)")
    return {"records": recs, "state": run.state, "run": run, "params": params,
            "x": scene.position, "r": scene.radius, "dt": sched.dt / 2 ** len(events),
            "replicas": replicas, "steps": steps, "record_every": every,
            "steps_per_contact": scene.steps_per_contact * 2 ** len(events),
            "dt_events": events, "tally": _tally_result(run, tallied, scene.tally),
            "taken_out": first["taken_out"] if batched else first["taken_out"][0],
            "tunnelled": [sorted(t) for t in tunnelled] if batched else sorted(tunnelled[0]),
            "wall_material": scene.wall_material, "list_enlargements": enlarged,
            "list_builds": int(np.max(run.nbrs.builds)), "max_overlap": worst,
            "overlap_ulps": first["ulps"], "wall_s": elapsed(), "compile_s": compiled(),
            "invocations": clock["invocations"], **scene.facts}
