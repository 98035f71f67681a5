"""Observables of a run and their statistics over an averaging window, for every scene.

Two kinds of function live here. Functions of the state, pure JAX, that a scene's ``observe``
evaluates inside the scan (:func:`free_surface`); and host functions of the recorded series:
:func:`window_summary` (mean, standard deviation raw and low-pass, block-averaged standard
error, and a stationarity check: the window's first half against its second), which every
scene, the peers' script and calibration share, and :func:`summarise`, a scene's whole
summary, one replica or an ensemble (:func:`pooled`).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from diffdem.errors import InputError
from diffdem.statistics import block_sem, lowpass, pool

#: a window's halves whose means differ by more than this many combined standard errors are
#: not stationary (the flow is still settling or drifting): its mean is then not the
#: long-run mean
STATIONARY_Z = 3.0
#: replicas whose low-pass series correlate more than this (mean over pairs) are not
#: independent: their scatter then understates the error of the mean
MAX_REPLICA_CORRELATION = 0.3
#: the fewest records a window may hold (block averaging needs blocks of several records)
MIN_RECORDS = 16


def in_frame(time, vector, omega: float, start: float):
    """(along, radial, axial): lab-frame vectors (T, 3) at ``time`` (T,) in the frame of a body
    turning about the z axis at ``omega`` (rad/s) from ``start`` (s): along its velocity,
    (-sin theta, cos theta, 0), radial outward, (cos theta, sin theta, 0), and z."""
    theta = omega * np.maximum(np.asarray(time) - start, 0.0)
    f = np.asarray(vector)
    along = -np.sin(theta) * f[:, 0] + np.cos(theta) * f[:, 1]
    radial = np.cos(theta) * f[:, 0] + np.sin(theta) * f[:, 1]
    return along, radial, f[:, 2]


def window_summary(t, y, window, record_rate: float, lowpass_hz: float = math.inf,
                   hint: str = "lengthen the run or record more often") -> dict:
    """Statistics of the series ``y`` (T,) at times ``t`` (T,) over ``window`` = (lo, hi) s:
    ``mean``, ``std`` (ddof 1), ``max_abs``, ``std_lowpass`` (after a 4th-order zero-phase
    Butterworth at ``lowpass_hz``, at most 0.45 of ``record_rate``), ``sem`` (block averaging,
    :func:`diffdem.statistics.block_sem`), ``sem_converged``, ``block_length``, and the
    stationarity check: ``halves_z``, the second half's mean minus the first's over their
    combined block errors, and ``stationary`` (``|halves_z|`` below :data:`STATIONARY_Z`).
    InputError (with ``hint``) when the window holds fewer than :data:`MIN_RECORDS` records."""
    t, y = np.asarray(t), np.asarray(y)
    lo, hi = window
    win = (t >= lo) & (t <= hi)
    if win.sum() < MIN_RECORDS:
        raise InputError(f"the averaging window holds {int(win.sum())} records; {hint}")
    w = y[win]
    sem = block_sem(w)
    cut = min(lowpass_hz, 0.45 * record_rate)
    half = len(w) // 2
    a, b = block_sem(w[:half], min_blocks=4), block_sem(w[half:], min_blocks=4)
    spread = math.hypot(a.sem, b.sem)
    z = float((w[half:].mean() - w[:half].mean()) / spread) if spread > 0 else 0.0
    return {"mean": float(w.mean()), "std": float(w.std(ddof=1)),
            "max_abs": float(np.max(np.abs(w))),
            "std_lowpass": float(lowpass(y, record_rate, cut)[win].std(ddof=1)),
            "sem": sem.sem, "sem_converged": sem.converged, "block_length": sem.block_length,
            "halves_z": z, "stationary": abs(z) < STATIONARY_Z, "lowpass_hz": cut}


#: the window-summary entries that carry the series' unit (the others are numbers or flags)
_WITH_UNIT = ("mean", "std", "max_abs", "std_lowpass", "sem")


def named(stats: dict, name: str, unit: str) -> dict:
    """A window summary under the keys a report gives it: ``F_n_mean_N``, ``F_n_sem_N``,
    ``F_n_sem_converged``, ``F_n_halves_z``, ``F_n_stationary``."""
    out = {f"{name}_{k}_{unit}": stats[k] for k in _WITH_UNIT}
    out.update({f"{name}_{k}": stats[k] for k in ("sem_converged", "halves_z", "stationary")})
    return out


def _one(scene, res) -> dict:
    s = scene.schedule
    series = scene.series(scene, res["records"])
    out, blocks = {}, None
    for name, unit in scene.summarised:
        stats = window_summary(series["time_s"], series[f"{name}_{unit}"], s.window,
                               1.0 / s.record_dt, s.lowpass_hz, scene.window_hint)
        blocks = stats["block_length"] if blocks is None else blocks
        out.update(named(stats, name, unit))
        cut = stats["lowpass_hz"]
    out["sem_blocks"] = {"method": "block averaging (Flyvbjerg-Petersen): blocks doubled from "
                         "one record while at least 8 remain; the largest estimate",
                         "block_length_records": blocks}
    out["window_s"] = list(s.window)
    out["lowpass_hz"] = cut
    out.update(scene.census(np.asarray(res["state"].position), scene.radius))
    out["through_wall"] = len(res["tunnelled"])
    out["series"] = series
    return out


def pooled(scene, each: list, record_rate: float) -> dict:
    """The summary of an ensemble from its replicas' (``each``): for every series the mean of
    the replicas' means with ``*_sem_block`` (their block errors combined), ``*_sem_replicas``
    (their scatter, std / sqrt(R)) and ``*_sem`` the larger; the first series'
    ``replica_chi2_p`` (the probability of a scatter at least as large if the block errors
    were right) and ``replica_correlation`` (the mean correlation of the replicas' low-pass
    series about their linear trends: near 0, independent); census counts summed."""
    from scipy.signal import detrend

    n_rep = len(each)
    series = {"time_s": each[0]["series"]["time_s"]}
    out = {}
    for k, (name, unit) in enumerate(scene.summarised):
        key = f"{name}_{unit}"
        series[key] = np.stack([e["series"][key] for e in each])
        p = pool([e[f"{name}_mean_{unit}"] for e in each], [e[f"{name}_sem_{unit}"] for e in each])
        out.update({f"{name}_mean_{unit}": p.mean, f"{name}_sem_{unit}": p.sem,
                    f"{name}_sem_block_{unit}": p.sem_block,
                    f"{name}_sem_replicas_{unit}": p.sem_scatter,
                    f"{name}_std_{unit}": float(np.sqrt(np.mean([e[f"{name}_std_{unit}"] ** 2
                                                                 for e in each]))),
                    f"{name}_std_lowpass_{unit}": float(np.sqrt(np.mean(
                        [e[f"{name}_std_lowpass_{unit}"] ** 2 for e in each]))),
                    f"{name}_max_abs_{unit}": max(e[f"{name}_max_abs_{unit}"] for e in each),
                    f"{name}_sem_converged": all(e[f"{name}_sem_converged"] for e in each),
                    f"{name}_stationary": all(e[f"{name}_stationary"] for e in each)})
        if k == 0:
            out[f"{name}_replica_chi2_p"] = p.chi2_p
            first = key
    lo, hi = each[0]["window_s"]
    t = series["time_s"]
    win = (t >= lo) & (t <= hi)
    # fluctuations about each replica's linear trend: a shared drift (the bed still settling
    # into the motion) is the mean's business, not a sign of dependence
    smooth = np.stack([detrend(lowpass(f, record_rate, each[0]["lowpass_hz"])[win])
                       for f in series[first]])
    c = np.corrcoef(smooth)
    out["replica_correlation"] = float(c[np.triu_indices(n_rep, 1)].mean())
    out["sem_blocks"] = dict(each[0]["sem_blocks"], replicas=(
        f"{n_rep} replicas: the standard error is the larger of the replicas' block errors "
        "combined and their scatter"))
    out["window_s"], out["lowpass_hz"] = each[0]["window_s"], each[0]["lowpass_hz"]
    for key in each[0]:
        if isinstance(each[0][key], int) and not isinstance(each[0][key], bool):
            out[key] = sum(e[key] for e in each)  # census counts
    for key in scene.census_means:
        out[key] = float(np.mean([e[key] for e in each]))
    out["replicas"] = [{k: v for k, v in e.items() if k not in ("series", "sem_blocks")}
                       for e in each]
    out["series"] = series
    return out


def summarise(scene, res) -> dict:
    """A run's summary over the scene's window: :func:`window_summary` of each series the
    scene names (``scene.summarised``) under :func:`named` keys, the census of the final
    state and the spheres that left through a wall (``through_wall``), the series themselves
    under ``"series"``; an ensemble pooled (:func:`pooled`)."""
    n_rep = res.get("replicas", 1)
    if n_rep == 1:
        return _one(scene, res)
    each = [_one(scene, replica(res, k)) for k in range(n_rep)]
    return pooled(scene, each, 1.0 / scene.schedule.record_dt)


def member(tree, k: int):
    """Replica ``k`` of a batched pytree (a Run, its state)."""
    import jax

    return jax.tree_util.tree_map(lambda a: a[k], tree)


def replica(res: dict, k: int) -> dict:
    """The result of replica ``k`` of an ensemble (:func:`diffdem.driver.run`), as one run's
    result."""
    if res.get("replicas", 1) == 1:
        return res
    one = dict(res, replicas=1, state=member(res["state"], k), run=member(res["run"], k),
               tunnelled=res["tunnelled"][k])
    one["records"] = member(res["records"], k)
    return one


def free_surface(position, velocity, radius, across: int, up: int, bins: int, lo: float,
                 hi: float):
    """The free surface of a bed, seen along the horizontal axis that is neither ``across``
    nor ``up`` (coordinate indices 0, 1, 2): the highest
    sphere top in each of ``bins`` equal bins of the ``across`` coordinate over [lo, hi] m,
    and the least-squares line through those tops (each bin that holds a sphere counted
    once). Returns (slope angle (rad, positive where the surface rises towards +across), the
    mean velocity of the bins' top spheres along +across and along +up (m/s), the number of
    bins used). Pure JAX, for a scene's ``observe``: it runs inside the scan, not on stored
    positions."""
    x = position[:, across]
    top = position[:, up] + radius
    k = jnp.clip(jnp.floor((x - lo) / (hi - lo) * bins).astype(jnp.int32), 0, bins - 1)
    inside = (x >= lo) & (x <= hi)
    height = jnp.full(bins, -jnp.inf).at[k].max(jnp.where(inside, top, -jnp.inf))
    used = jnp.isfinite(height)
    centre = lo + (jnp.arange(bins) + 0.5) * (hi - lo) / bins
    wgt = used.astype(position.dtype)
    n = jnp.maximum(wgt.sum(), 1.0)
    h = jnp.where(used, height, 0.0)
    cx, ch = (wgt * centre).sum() / n, (wgt * h).sum() / n
    sxx = (wgt * (centre - cx) ** 2).sum()
    sxh = (wgt * (centre - cx) * (h - ch)).sum()
    angle = jnp.arctan2(sxh, sxx)
    # the sphere that tops its bin: the one whose top equals the bin's height
    is_top = inside & (top >= height[k]) & used[k]
    count = jnp.maximum(jnp.sum(is_top), 1)
    v_across = jnp.sum(jnp.where(is_top, velocity[:, across], 0.0)) / count
    v_up = jnp.sum(jnp.where(is_top, velocity[:, up], 0.0)) / count
    return angle, v_across, v_up, wgt.sum()
