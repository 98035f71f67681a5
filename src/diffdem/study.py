"""A scene's run, summarised, checked and written: what every scene command does.

:func:`simulate` runs a :class:`diffdem.scene.Scene` through :func:`diffdem.driver.run`
(resumable from ``FILE.h5.resume`` when an output is named), summarises it over its window
(:func:`diffdem.observables.summarise`), states in ``warnings`` everything that limits what
the numbers mean, and writes the outputs (:func:`diffdem.outputs.write_run`).
"""

from __future__ import annotations

import math
from pathlib import Path

from diffdem import driver, outputs, surface_maps
from diffdem.health import MIN_OVERLAP_ULPS
from diffdem.io.lock import holding
from diffdem.observables import MAX_REPLICA_CORRELATION, summarise


def facts(scene, res) -> dict:
    """What a summary says of the run itself: size, time step, timing and list work."""
    wall = res["wall_s"] if math.isfinite(res["wall_s"]) else None
    return {"config": scene.source, "particles": len(scene.radius), "steps": res["steps"],
            "dt_s": res["dt"], "steps_per_contact": res["steps_per_contact"],
            "wall_time_s": wall, "compile_time_s": None if wall is None else res["compile_s"],
            "invocations": res["invocations"], "list_builds": res["list_builds"],
            "list_enlargements": res["list_enlargements"], "replicas_run": res["replicas"],
            "max_overlap_fraction": res["max_overlap"],
            "overlap_float_steps": (res["overlap_ulps"] if math.isfinite(res["overlap_ulps"])
                                    else None),
            "particle_steps_per_s": outputs.speed(res),
            # chunks the health checks refused, redone at half the step (driver.run)
            "dt_events": res.get("dt_events", []),
            # spheres that left the scene, held where they went and out of the lists
            "spheres_taken_out": res.get("taken_out", 0)}


def warnings(scene, summary: dict, res: dict) -> list[str]:
    """Everything that limits what the summary means: chunks redone at a smaller step, an
    unknown wall time, the census (the
    scene's own), a standard error of the headline series (the scene's first) that had not
    levelled off or a window over which it is not stationary, overlaps below float
    resolution, replicas that are not independent."""
    out = []
    events = summary.get("dt_events") or []
    if events:
        first = events[0]
        out.append(f"the run was unstable at dt = {first['dt_before_s']:.4g} s after t = "
                   f"{first['time_s']:.4g} s ({first['cause']}) and was redone from there at "
                   f"a smaller step ({len(events)} time(s), on to dt = "
                   f"{events[-1]['dt_after_s']:.4g} s; dt_events): give run.dt that small, "
                   "and compare it only with runs at the same dt")
    if summary["wall_time_s"] is None:
        out.append("the run was resumed from a file of an earlier diffdem that kept no wall "
                   "clock: its wall time and speed are unknown")
    if scene.census_warnings is not None:
        out += scene.census_warnings(summary)
    name = scene.summarised[0][0]  # the headline series (the others are in the summary)
    if not summary[f"{name}_sem_converged"]:
        out.append(f"the block-averaged standard error of {name} had not levelled off: the "
                   "window is short against its correlation time; run longer")
    if not summary[f"{name}_stationary"]:
        z = summary.get(f"{name}_halves_z")
        out.append(f"{name} is not stationary over the window (its halves' means differ"
                   + (f" by {abs(z):.1f} standard errors" if z is not None else "")
                   + "): the flow is still changing; start the window later or run longer")
    if res["overlap_ulps"] < MIN_OVERLAP_ULPS:
        out.append(f"the median overlap spans only {res['overlap_ulps']:.0f} steps of the "
                   "positions' floating-point numbers (float32?): the contact forces are "
                   "resolved to worse than 1.5 %")
    if res["replicas"] > 1:
        first = scene.summarised[0][0]
        if summary["replica_correlation"] > MAX_REPLICA_CORRELATION:
            corr = summary["replica_correlation"]
            out.append(f"the replicas' low-pass {first} correlate ({corr:.2f} on average): "
                       "they are not independent, and their scatter understates the error; "
                       "give the replicas faster start velocities or settle longer")
        p = summary[f"{first}_replica_chi2_p"]
        if p < 0.01:
            out.append("the replicas' means scatter more than their block errors allow "
                       f"(p = {p:.2g}): the standard error given is their scatter")
    return out


def simulate(scene, *, out: Path | None = None, progress=None, vtk_dir: Path | None = None
             ) -> tuple[dict, dict]:
    """Run the scene and summarise it: its summary (with ``warnings``) and the run. With
    ``out`` (FILE.h5): resumable from FILE.h5.resume, and FILE.h5, FILE.png and
    FILE_network.png written at its end (``summary["outputs"]``). The resume file is kept
    when the run ends: the same scene asked to run longer continues from it where the scene
    allows it. While it runs, a second process given the same ``out`` is refused
    (:func:`diffdem.io.lock.holding`)."""
    if out is None:
        return _simulate(scene, None, progress, vtk_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    with holding(out):  # one process writes an output and its resume file
        return _simulate(scene, out, progress, vtk_dir)


def _simulate(scene, out, progress, vtk_dir):
    resume = None if out is None else out.with_name(out.name + ".resume")
    frame = None
    if vtk_dir is not None:
        def frame(index, run1):
            outputs.write_vtk_frame(vtk_dir, index, run1, scene.params, scene)
    res = driver.run(scene, progress=progress, resume_file=resume, on_frame=frame)
    summary = summarise(scene, res)
    series = summary.pop("series")
    summary.update(facts(scene, res))
    summary.update(scene.reported)
    summary["warnings"] = warnings(scene, summary, res)
    surface = surface_maps.report(scene, res)
    if surface is not None:  # the contact intensities on the workpiece's patches
        summary["surface"] = surface[0]
        summary["warnings"] += surface[0]["warnings"]
    if out is not None:
        summary["outputs"] = outputs.write_run(out, scene, res, summary, series,
                                               None if surface is None else surface[1])
    return summary, res


def progress_line(label: str, stream):
    """A progress report for :func:`diffdem.driver.run` as one line rewritten in place."""
    def show(p):
        frac = p.steps_done / p.steps_total
        left = p.wall_seconds * (1 - frac) / max(frac, 1e-9)
        stream.write(f"\r  {label}: {100 * frac:5.1f} % of {p.steps_total} steps, t = "
                     f"{p.sim_time:.4f} s, {p.wall_seconds:.0f} s elapsed, ~{left:.0f} s left ")
        stream.flush()
        if p.steps_done >= p.steps_total:
            stream.write("\n")

    return show
