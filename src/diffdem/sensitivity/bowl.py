"""Sensitivities of the bowl's mean forces on the rod, by truncated windows.

The bowl's flow is chaotic: the derivative of one trajectory's window mean with respect to a
contact parameter grows exponentially with the window and soon means nothing
(benchmarks/results/gradient_horizon_cpu.md measures where). The estimator here keeps the
derivative bounded by truncating it: the window is cut into
``segments`` segments of ``length`` steps along one trajectory, and in each the derivative of
the segment's mean force is taken with the state at the segment's start held fixed (forward
mode, one tangent per parameter); the estimate is the mean over the segments and its standard
error their scatter / sqrt(segments). It measures the response of the force within ``length``
steps of a change (the contact law's own response and the flow's short-time one); a response
carried by the bed's structure over longer times (a packing that compacts differently) is not
in it, and it matters: on the paper's scene, against long finite differences of independent
runs, the truncated derivative agreed for mu_cs but was several times steeper for mu_cc and
for the rod speed (calibration/bowl_sensitivity/summary.md). It is the short-time response,
not the derivative of the long-time mean.

Parameters are named ``table.key`` as in the bowl's TOML (:data:`BOWL_PARAMETERS`); Young's
moduli are the physical ones (the run uses them times ``run.stiffness_scale``).
"""

from __future__ import annotations

import math
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np

from diffdem import compilation
from diffdem.errors import InputError

#: parameter name -> (Params field, entries of its table it sets)
BOWL_PARAMETERS = {
    "contact.restitution_cc": ("restitution", ((0, 0),)),
    "contact.restitution_cs": ("restitution", ((0, 1), (1, 0), (1, 1))),
    "contact.friction_cc": ("friction", ((0, 0),)),
    "contact.friction_cs": ("friction", ((0, 1), (1, 0), (1, 1))),
    "ceramic.youngs_modulus": ("youngs_modulus", ((0,),)),
    "ceramic.poisson_ratio": ("poisson_ratio", ((0,),)),
    "ceramic.density": ("density", ((0,),)),
    "steel.youngs_modulus": ("youngs_modulus", ((1,),)),
    "steel.poisson_ratio": ("poisson_ratio", ((1,),)),
}
#: the rod's speed (m/s): within a window the rod turns on from where it stands at the window's
#: start at omega = speed / rod.axis_distance (a phase-continuous change: a change of speed
#: does not move the rod's angle at the start, which the state held fixed there assumes)
ROD_SPEED = "rod.speed"
DEFAULT_PARAMETERS = ("contact.restitution_cc", "contact.restitution_cs", "contact.friction_cc",
                      "contact.friction_cs", "ceramic.youngs_modulus", "ceramic.poisson_ratio",
                      ROD_SPEED)
OUTPUTS = ("F_n_mean_N", "F_t_mean_N", "F_z_mean_N")


def check_parameters(names) -> tuple[str, ...]:
    names = tuple(names)
    for n in names:
        if n not in BOWL_PARAMETERS and n != ROD_SPEED:
            raise InputError(f"--params: unknown bowl parameter {n!r} (known: "
                             f"{', '.join([*BOWL_PARAMETERS, ROD_SPEED])})")
    if len(set(names)) != len(names):
        raise InputError(f"--params: a parameter is named twice ({', '.join(names)})")
    return names


def parameter_values(cfg, names) -> dict:
    """The configured value of each named parameter (``table.key``)."""
    return {n: float(cfg[n.split(".")[0]][n.split(".")[1]]) for n in names}


def with_parameters(params, theta: dict, stiffness_scale: float):
    """``params`` with the named parameters set (traced values welcome)."""
    fields = {}
    for name, value in theta.items():
        if name == ROD_SPEED:  # the rod's motion: see segment_outputs
            continue
        field, entries = BOWL_PARAMETERS[name]
        arr = fields.get(field, getattr(params, field))
        v = value * stiffness_scale if field == "youngs_modulus" else value
        for e in entries:
            arr = arr.at[e].set(v)
        fields[field] = arr
    return replace(params, **fields)


def segment_outputs(run, params, theta, stiffness_scale, omega, settle, rod, length, every,
                    axis_distance=0.0, checkpoint=False):
    """(3,) mean F_n, F_t, F_z on the rod over ``length`` steps from ``run``, and the overflow
    flag of the lists. The rod (a wall turned by a ``walls.Rotation``) turns on from its angle
    at ``run``'s time at omega, or at ``theta["rod.speed"] / axis_distance``. ``checkpoint``
    (static): each record of ``every`` steps is rematerialised in reverse mode
    (``engine.rollout``); forward mode needs no such thing."""
    from diffdem import engine

    p = with_parameters(params, theta, stiffness_scale)
    # the rod turns on from its angle at the window's start, at omega (or the speed's omega)
    start = jnp.maximum(run.state.time, settle)
    phase = omega * (start - settle)
    turn = p.walls[rod].motion
    w = theta[ROD_SPEED] / axis_distance if ROD_SPEED in theta else jnp.asarray(omega)
    moved = replace(p.walls[rod], motion=replace(turn, omega=w, start_time=start,
                                                  phase=turn.phase + phase))
    p = replace(p, walls=tuple(moved if k == rod else wl for k, wl in enumerate(p.walls)))
    end, rec = engine.rollout(run, p, length // every, every, checkpoint, False)
    f = rec.wall_force_mean[:, rod]
    mid = rec.time - 0.5 * run.spec.model.dt * every
    theta_rod = phase + w * jnp.maximum(mid - start, 0.0)
    s, c = jnp.sin(theta_rod), jnp.cos(theta_rod)
    out = jnp.stack([jnp.mean(-s * f[:, 0] + c * f[:, 1]), jnp.mean(c * f[:, 0] + s * f[:, 1]),
                     jnp.mean(f[:, 2])])
    return out, end.nbrs.overflow


_STATIC = ("stiffness_scale", "omega", "settle", "rod", "length", "every", "axis_distance",
           "checkpoint")
#: the compiled output and its forward-mode Jacobian (one compile per scene and window), with
#: the engine's compiler options (``compilation.jit``: on CPU without XLA's YNNPACK fusions,
#: with which the forward window ran ~1.4x slower; the Jacobian ran alike either way)
segment_value = compilation.jit(segment_outputs, static_argnames=_STATIC)
segment_jacobian = compilation.jit(jax.jacfwd(segment_outputs, argnums=2, has_aux=True),
                                   static_argnames=_STATIC)


def truncated_sensitivities(starts, params, theta: dict, *, stiffness_scale: float,
                            omega: float, settle: float, rod: int, length: int,
                            every: int, axis_distance: float = 0.0) -> dict:
    """The truncated-window estimate over the segments that start at the Runs ``starts``:
    ``{"values", "parameters", "sensitivities", "normalised", "stderr", "per_segment"}``
    (outputs by :data:`OUTPUTS`; SI units)."""

    static = (stiffness_scale, omega, settle, rod, length, every, axis_distance)
    names = list(theta)
    th = {n: jnp.asarray(v, float) for n, v in theta.items()}
    ys, js = [], []
    for run in starts:
        y, over = segment_value(run, params, th, *static)
        j, over_j = segment_jacobian(run, params, th, *static)
        if bool(over) or bool(over_j):
            raise InputError("a neighbour list overflowed inside a sensitivity segment; run "
                             "the scene once more (its lists grow) or shorten the segments")
        ys.append(np.asarray(y))
        js.append(np.stack([np.asarray(j[n]) for n in names], axis=1))  # (3, P)
    ys, js = np.asarray(ys), np.asarray(js)  # (K, 3), (K, 3, P)
    k = len(starts)
    mean_y, mean_j = ys.mean(0), js.mean(0)
    se = js.std(0, ddof=1) / math.sqrt(k) if k > 1 else np.full_like(mean_j, np.nan)
    sens = {o: {n: float(mean_j[i, a]) for a, n in enumerate(names)}
            for i, o in enumerate(OUTPUTS)}
    err = {o: {n: float(se[i, a]) for a, n in enumerate(names)} for i, o in enumerate(OUTPUTS)}
    norm = {o: {n: (float(mean_j[i, a]) * theta[n] / float(mean_y[i])
                    if mean_y[i] != 0 and theta[n] != 0 else None)
                for a, n in enumerate(names)} for i, o in enumerate(OUTPUTS)}
    return {"values": {o: float(v) for o, v in zip(OUTPUTS, mean_y, strict=True)},
            "parameters": dict(theta), "sensitivities": sens, "normalised": norm,
            "stderr": err, "per_segment": {"values": ys.tolist(), "jacobians": js.tolist()}}


def frozen_bed(cfg, names, segments: int, segment_steps: int, out_dir=None
               ) -> tuple[dict, dict]:
    """(report, estimate): the bowl of ``cfg`` built once and run to its window's start
    (:func:`diffdem.driver.run`; with ``out_dir``, resumable from its
    ``bowl_to_window.resume``, which one process at a time writes: a killed estimate keeps
    the run to the window, the long part of its cost), then ``segments`` consecutive windows of
    ``segment_steps`` steps, each differentiated with its start state held fixed
    (:func:`truncated_sensitivities`, forward mode in ``names``): the frozen-bed response.
    InputError when the windows do not fit in the averaging window or the scene has replicas
    (the windows follow one trajectory)."""
    from diffdem import driver, engine
    from diffdem.scenes import bowl

    if cfg["run"]["replicas"] != 1:
        raise InputError(f"{cfg.source}: run.replicas must be 1 for the sensitivities (their "
                         "windows follow one trajectory)")
    scene = bowl.scene(cfg)
    dt, omega, w = scene.schedule.dt, scene.facts["omega"], cfg["run"]
    start, end = scene.schedule.window
    every = max(1, min(segment_steps, round(w["record_interval"] / dt)))
    length = segment_steps // every * every
    span = segments * length * dt
    if start + span > end + 1e-12:
        raise InputError(f"--segments {segments} windows of --segment-steps {length} steps at "
                         f"dt = {dt:.4g} s ({span:.4g} s) do not fit in the averaging window "
                         f"[{start:.4g}, {end:.4g}] s; use fewer or shorter segments, or widen "
                         "run.window_end")
    if out_dir is None:
        res = driver.run(scene, until=start)
    else:  # made once the inputs are known good: a refused config leaves no folder
        from diffdem.io.lock import holding

        out_dir.mkdir(parents=True, exist_ok=True)
        with holding(out_dir / "sensitivity.json"):
            res = driver.run(scene, until=start, resume_file=out_dir / "bowl_to_window.resume")
    params, rod = scene.params, scene.facts["rod_wall"]
    now, starts = res["run"], []
    for _ in range(segments):
        starts.append(now)
        now, _, _ = engine.advance(now, params, length // every, every, particles=False)
    rep = truncated_sensitivities(starts, params, parameter_values(cfg, names),
                                  stiffness_scale=w["stiffness_scale"], omega=omega,
                                  settle=w["settle_time"], rod=rod, length=length, every=every,
                                  axis_distance=cfg["rod"]["axis_distance"])
    per_segment = rep.pop("per_segment")
    report = {"scene": "bowl", "config": cfg.source, "estimator": (
        f"truncated windows: the derivative of each of {segments} consecutive "
        f"{length}-step windows' mean with its start state held fixed (forward mode), "
        "averaged; stderr = their scatter / sqrt(windows). It leaves out the response carried "
        "by the bed over longer times, and is not the derivative of the long-time mean in "
        "general (compare it with a long finite difference before fitting on it; "
        "docs/cli.md)"), "segment_steps": length,
        "segments": segments, "window_start_s": float(start), "dt_s": dt, **rep,
        "per_segment": per_segment,
        "units": "sensitivities in SI units of output per SI unit of parameter; "
                 "normalised = (dy/dθ) θ / y"}
    return report, rep
