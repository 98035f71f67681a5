"""Fitting e_n to drop-test records described by configs: the pieces the CLI and studies share.

``plan`` reads a config's record and prepares it (every bad input is an InputError before any
fitting starts), ``run_plans`` fits one or many (many through one vmapped jitted function per
group of equal static options), ``summary`` turns a fit into the JSON-ready report.
"""

from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass, replace
from pathlib import Path

import jax
import numpy as np

from diffdem.calibrate.drop.fit import (
    THETA,
    FitData,
    FitOptions,
    FitOutput,
    fit_data,
    fit_many,
    fit_one,
    options_for,
    stack,
    std_of,
    unstack,
)
from diffdem.calibrate.drop.preprocess import Prepared, prepare
from diffdem.calibrate.least_squares import verdict_reasons
from diffdem.config import FIT_TABLE, DropConfig
from diffdem.errors import InputError
from diffdem.materials import check_nonnegative, check_range
from diffdem.records import Record, read_record
from diffdem.restitution import min_restitution
from diffdem.scenes.drop import DropParams, DropSetup, simulate_drop_jit

DEFAULT_START = FIT_TABLE["start"].default
#: a fit whose reduced chi^2 exceeds this reports no e_n (fit.max_chi2_red overrides)
DEFAULT_MAX_CHI2_RED = FIT_TABLE["max_chi2_red"].default
#: fit the modulus factor under fit_modulus = "auto" when a contact spans this many samples
MODULUS_SAMPLES = 10.0
SAMPLE_CONFIG = Path(__file__).resolve().parents[2] / "data" / "sample_drop.toml"

TENSION_TEXT = {
    "allow": "tension allowed (the paper's model: the damped force may turn slightly tensile at "
             "the end of a contact; e_n is exactly the restitution of an isolated collision)",
    "clamp": "no tension (normal force clamped at zero, as in Yade; e_n is the restitution "
             "actually produced by the clamped law)",
}


@dataclass(frozen=True)
class Plan:
    """One record ready to fit."""

    config: DropConfig
    record: Record
    prep: Prepared
    opts: FitOptions
    start: float
    height_tolerance: float
    fit_modulus: bool
    modulus_reason: str
    max_chi2_red: float = DEFAULT_MAX_CHI2_RED

    def data(self, length: int | None = None) -> FitData:
        return fit_data(self.prep, self.config.params, self.start, self.height_tolerance,
                        self.fit_modulus, length)


def expected_first_impact(params: DropParams, tolerance: float, tension: str):
    """(longest first-contact duration, (lowest, highest) first peak) the config allows, s and N."""
    setup = DropSetup(impacts=1, tension=tension, steps_per_contact=400)
    lo_e = max(0.2, min_restitution(tension) * 2)
    h_lo = max(params.drop_height - tolerance, 0.05 * params.drop_height)
    soft = simulate_drop_jit(params.replace(restitution=lo_e, drop_height=h_lo), setup)
    hard = simulate_drop_jit(params.replace(restitution=0.999,
                                            drop_height=params.drop_height + tolerance), setup)
    return (float(soft.contact_duration[0]),
            (float(soft.peak_force[0]), float(hard.peak_force[0])))


def plan(cfg: DropConfig, data: str | Path | None = None, tension: str | None = None,
         start: float | None = None) -> Plan:
    """Read and prepare the record of ``cfg`` (``data`` overrides data.file)."""
    setup = cfg.setup if tension is None else replace(cfg.setup, tension=tension)
    fit = dict(cfg.fit)
    path = data if data is not None else cfg.data.file
    if path is None:
        raise InputError(f"{cfg.source}: no data file (set data.file or pass --data)")
    h = cfg.params.drop_height
    tol = fit.get("height_tolerance", 0.2 * h)
    tol = check_nonnegative(tol, f"{cfg.source}: fit.height_tolerance")
    if tol >= h:
        raise InputError(f"{cfg.source}: fit.height_tolerance = {tol:g} m must be below the drop "
                         f"height ({h:g} m)")
    lo = min_restitution(setup.tension)
    start = fit.get("start", DEFAULT_START) if start is None else start
    start = check_range(start, f"{cfg.source}: fit.start", lo, 1.0, closed=False)
    # types and single-key bounds were checked when the config was read (config.FIT_TABLE)
    iters = fit.get("max_iterations")
    steps = fit.get("steps_per_contact")
    mode = fit.get("fit_modulus", "auto")
    max_chi2 = fit.get("max_chi2_red", DEFAULT_MAX_CHI2_RED)
    p = plan_record(cfg, read_record(path, cfg.data), setup, start, tol, iters, steps, mode)
    return replace(p, max_chi2_red=float(max_chi2))


def plan_record(cfg: DropConfig, record: Record, setup: DropSetup, start: float, tol: float,
                iters: int | None = None, steps: int | None = None, mode: str = "auto") -> Plan:
    """Prepare an in-memory record (values already validated) for fitting."""
    contact_time, peaks = expected_first_impact(cfg.params, tol, setup.tension)
    prep = prepare(record, setup.impacts, contact_time, peaks)
    per_contact = contact_time / prep.sample_interval
    if mode == "auto":
        fit_e = per_contact >= MODULUS_SAMPLES
        reason = (f"auto: a contact spans {per_contact:.1f} samples "
                  f"({'>=' if fit_e else '<'} {MODULUS_SAMPLES:g}, "
                  f"{'fitted' if fit_e else 'kept at the config value'})")
    else:
        fit_e = mode == "yes"
        reason = f"fit.fit_modulus = '{mode}' (a contact spans {per_contact:.1f} samples)"
    opts = options_for(setup.impacts, setup.tension, iters, steps)
    return Plan(cfg, record, prep, opts, float(start), float(tol), bool(fit_e), reason)


def run_plans(plans: list[Plan], batch: bool = True) -> tuple[list[FitOutput], float]:
    """Fit all plans; returns the outputs (in order) and the wall time of the fits (s).

    With ``batch``, plans with equal options are fitted together by one vmapped, jitted call
    (windows padded to a common length); otherwise one jitted call per plan.
    """
    outs: list[FitOutput | None] = [None] * len(plans)
    t0 = _time.perf_counter()
    groups: dict[tuple, list[int]] = {}
    for i, p in enumerate(plans):
        groups.setdefault((p.opts,), []).append(i)
    for (opts,), idx in groups.items():
        # one window length per group: one compiled shape, batched or not
        length = max(plans[i].prep.times.shape[1] for i in idx)
        if len(idx) == 1 or not batch:
            for i in idx:
                out = jax.block_until_ready(fit_one(plans[i].data(length), opts))
                n = plans[i].prep.times.shape[1]
                outs[i] = out._replace(sim_samples=out.sim_samples[:, :n])
            continue
        batched = jax.block_until_ready(fit_many(stack([plans[i].data(length) for i in idx]),
                                                 opts))
        for j, i in enumerate(idx):
            out = unstack(batched, j)
            n = plans[i].prep.times.shape[1]
            outs[i] = out._replace(sim_samples=out.sim_samples[:, :n])
    return outs, _time.perf_counter() - t0


def _iterations(losses: np.ndarray, opts: FitOptions) -> int:
    """Optimizer steps until each stage's loss stopped changing (the rest of the budget idles)."""
    n = 0
    stages = [opts.feature_iterations, opts.sample_iterations]
    pos = 0
    for size in stages:
        seg = losses[pos:pos + size]
        pos += size
        moving = np.abs(np.diff(seg)) > 1e-11 * np.maximum(1.0, np.abs(seg[1:]))
        n += int(np.flatnonzero(moving)[-1]) + 2 if moving.any() else 1
    return n


def summary(p: Plan, out: FitOutput) -> dict:
    """The JSON-ready report of one fit."""
    prep = p.prep
    sd = std_of(out)
    theta = np.asarray(out.theta, float)
    e = float(theta[0])
    lo = min_restitution(p.opts.tension)
    # the same conditions as fit_core's device-side flag, plus the chi^2 gate, each with a reason
    why = verdict_reasons(
        finite=bool(np.all(np.isfinite(theta)) and np.all(np.isfinite(np.asarray(out.cov)))),
        decrement=float(out.decrement), chi2_red=sd["chi2_red"], max_chi2_red=p.max_chi2_red,
        limit_name="fit.max_chi2_red",
        misfit_hint=f"the best of {len(out.start_losses)} starts does not describe the record (a "
                    "false optimum, or an effect the model lacks: sensor dynamics, plate "
                    "ringing); raise fit.max_chi2_red to accept it with its inflated sigma",
        extra={"a simulated impact does not line up with the measured one":
               not np.asarray(out.matched).all(),
               "a simulated contact did not end": not np.asarray(out.separated).all(),
               "e_n ran to the edge of (0, 1)": not (lo + 1e-6 < e < 1 - 1e-6)})
    converged = not why
    free = np.asarray(out.free) > 0
    sim_samples = np.asarray(out.sim_samples)
    impacts = []
    for k, imp in enumerate(prep.impacts):
        n = int(prep.mask[k].sum())
        impacts.append({
            "impact": k + 1,
            "measured_peak_time_s": imp.peak_time,
            "measured_centroid_time_s": float(prep.centroid[k] + prep.t_ref),
            "simulated_centroid_time_s": float(out.sim_centroid[k] + prep.t_ref),
            "simulated_onset_time_s": float(out.sim_impact_time[k] + prep.t_ref),
            "measured_time_since_first_s": float(prep.centroid[k] - prep.centroid[0]),
            "simulated_time_since_first_s": float(out.sim_centroid[k] - out.sim_centroid[0]),
            "measured_peak_sample_N": float(imp.peak_force),
            "simulated_peak_sample_N": float(np.max(sim_samples[k, :n]) - theta[3]),
            "simulated_peak_N": float(out.sim_peak[k]),
            "measured_impulse_Ns": float(prep.impulse[k]),
            "simulated_contact_duration_s": float(out.sim_duration[k]),
            "matched": bool(out.matched[k]),
        })
    nuisance = {}
    for i, name in enumerate(THETA[1:], 1):
        nuisance[name] = {"value": float(theta[i]), "std": float(sd["total"][i]),
                          "fitted": bool(free[i])}
    nuisance["drop_height"]["tolerance"] = p.height_tolerance
    nuisance["drop_height"]["config"] = p.config.params.drop_height
    nuisance["first_impact_time"]["value"] += prep.t_ref
    nuisance["modulus_factor"]["why"] = p.modulus_reason
    warnings = []
    if free[1] and abs(theta[1] - p.config.params.drop_height) > 0.99 * p.height_tolerance:
        warnings.append("the release height sits at its tolerance bound (fit.height_tolerance): "
                        "widen it or check test.drop_height")
    if 2.0 < sd["chi2_red"] <= p.max_chi2_red:
        warnings.append(f"reduced chi^2 = {sd['chi2_red']:.3g}: the model does not describe the "
                        "record to its noise level; e_n_std is inflated by sqrt(chi^2_red)")
    if not converged:
        warnings.append("NOT CONVERGED: " + "; ".join(why) + ": no e_n is reported")
    return {
        "config": p.config.source,
        "data": p.record.source,
        "tension": p.opts.tension,
        "tension_variant": TENSION_TEXT[p.opts.tension],
        "e_n": e if converged else None,
        "e_n_std": float(sd["total"][0]) if converged else None,
        "e_n_std_statistical": float(sd["stat"][0]),
        "e_n_std_numerical": float(sd["numerical"][0]),
        "e_n_last_iterate": e,
        "converged": converged,
        "iterations": _iterations(np.asarray(out.losses), p.opts),
        "iteration_budget": p.opts.iterations,
        "start": p.start,
        "impacts_requested": p.opts.impacts,
        "impacts_found": prep.found,
        "impacts": impacts,
        "nuisance": nuisance,
        "noise_sigma_N": prep.sigma,
        "baseline_N": prep.baseline,
        "sample_rate_Hz": 1.0 / prep.sample_interval,
        "chi2_red": sd["chi2_red"],
        "birge_ratio": sd["birge"],
        "max_chi2_red": p.max_chi2_red,
        "newton_decrement": float(out.decrement),
        "starts": len(out.start_losses),
        # per start: its final sample-stage loss as a reduced chi^2 (the loss also holds the
        # offset prior and the weak timing anchor, so the best start reads a hair above chi2_red)
        "start_chi2_red": [2.0 * float(v) / max(float(out.dof), 1.0)
                           for v in np.asarray(out.start_losses)],
        "steps_per_contact": p.opts.steps,
        "warnings": warnings,
    }


def sample_force_curve(p: Plan, out: FitOutput, k: int, points: int = 400):
    """(times in the record clock, force incl. offset) of the fitted model around impact k."""
    from diffdem.scenes.drop import sample_force, simulate_drop

    theta = np.asarray(out.theta, float)
    e, h, t1, off, ef = theta
    params = p.config.params
    params = params.replace(restitution=e, drop_height=h,
                            youngs_modulus=params.youngs_modulus * ef,
                            plate_youngs_modulus=params.plate_youngs_modulus * ef)
    res = simulate_drop(params, p.opts.setup(p.opts.steps))
    w = float(p.prep.half_width[k])
    centre = float(p.prep.impacts[k].peak_time)
    t = np.linspace(centre - w, centre + w, points)
    t_sim = t - (p.prep.t_ref + t1) + float(res.impact_time[0])
    return t, np.asarray(sample_force(res, t_sim)) + off


def finite_or_none(x):
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else x
