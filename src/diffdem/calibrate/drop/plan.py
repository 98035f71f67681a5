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
    MASS_PRIOR_FACTOR,
    FitData,
    FitOptions,
    FitOutput,
    fit_data,
    fit_many,
    fit_one,
    names,
    options_for,
    stack,
    std_of,
    unstack,
)
from diffdem.calibrate.drop.preprocess import Prepared, prepare
from diffdem.calibrate.least_squares import verdict_reasons
from diffdem.config import FIT_TABLE, DropConfig
from diffdem.errors import InputError
from diffdem.io.records import Record, read_record
from diffdem.materials import check_nonnegative, check_range
from diffdem.restitution import min_restitution
from diffdem.scenes.drop import DropParams, DropSetup, simulate_drop_jit

DEFAULT_START = FIT_TABLE["start"].default
#: a fit whose reduced chi^2 exceeds this reports no e_n (fit.max_chi2_red overrides)
DEFAULT_MAX_CHI2_RED = FIT_TABLE["max_chi2_red"].default
#: fit the modulus factor under fit_modulus = "auto" when a contact spans this many samples
MODULUS_SAMPLES = 10.0
SAMPLE_CONFIG = Path(__file__).resolve().parents[2] / "data" / "sample_drop.toml"
#: the plate mass a mass-spring fit starts from when the config gives neither it nor the
#: sensor's stiffness (a steel plate of some tens of grams); it then has a log-normal prior
#: of MASS_PRIOR_FACTOR around it, and e_n's error bar carries that
PLATE_MASS_GUESS = 0.02
#: the resonance and damping a mass-spring fit starts from when the record shows no ringing
SENSOR_FREQUENCY_GUESS = 40e3
DAMPING_RATIO_GUESS = 0.03
#: why a sensor fit with neither the plate mass nor the stiffness given reports no e_n: the
#: ringing fixes k_s / m_p and the record does not tell m_p itself. Measured over the study's
#: sensor grid (real_setups.py, no [sensor] table, before this rule): true plates of 10 and 50 g
#: were fitted near the 20 g start with chi^2_red ~ 1, e_n off by 1.7e-3 to 2.8e-3 (40 kHz) with
#: sigma ~ 5e-5: confident wrong numbers
UNRESOLVED_MASS = ("the record rings at {f:.4g} kHz after the impacts (the plate rings on its "
                   "sensor): the material's e_n then depends on the plate's mass, which the "
                   "record does not resolve (the ringing gives only stiffness / mass); give "
                   "sensor.plate_mass (weigh the plate with the sensor's moving part) or "
                   "sensor.stiffness")
#: a per-impact restitution further than this many sigma from the fitted law is inconsistent
PER_IMPACT_SIGMAS = 4.0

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
    sensor_reason: str = "ideal sensor"
    sensor_start: tuple = (PLATE_MASS_GUESS, 0.0, DAMPING_RATIO_GUESS)
    sensor_free: tuple = (0.0, 0.0, 0.0)
    mass_prior: bool = False
    slope_start: float = 0.0

    def data(self, length: int | None = None) -> FitData:
        return fit_data(self.prep, self.config.params, self.start, self.height_tolerance,
                        self.fit_modulus, length, self.sensor_start, self.sensor_free,
                        self.mass_prior, self.slope_start)


def slope_from_flights(prep: Prepared, gravity: float) -> float:
    """e_1 of the linear law from the flight-time ratios (0.0 with fewer than two).

    A flight T_k between impacts k and k+1 gives v_out,k = g T_k / 2, so the ratio of two
    successive flights is the restitution of the impact between them, at v_in = g T_(k-1) / 2,
    whatever the release height. (Contact durations are ~1e-3 of a flight: a start, not a fit.)
    """
    peaks = list(prep.centroid)
    if prep.next_peak_time is not None:
        peaks.append(prep.next_peak_time)
    flights = np.diff(peaks)
    if flights.size < 3:
        return 0.0
    e = flights[1:] / flights[:-1]
    v = 0.5 * gravity * flights[:-1]
    slope = float(np.polyfit(v, e, 1)[0])
    return slope if math.isfinite(slope) else 0.0


def sensor_choice(cfg: DropConfig, prep: Prepared):
    """(use the mass-spring model?, why, start (m_p, k_s, ζ), which are fitted, mass prior?)."""
    table = cfg.sensor or {"model": "auto"}
    model = table.get("model", "auto")
    given = {k: table[k] for k in ("plate_mass", "stiffness", "damping_ratio") if k in table}
    ring = prep.ringing
    heard = (f"the record rings at {ring.frequency / 1e3:.4g} kHz after the first impact "
             f"(decay {ring.decay:.4g} 1/s, ζ ≈ {ring.damping_ratio:.3g}, amplitude "
             f"{ring.amplitude:.3g} N, Δχ² = {ring.delta_chi2:.4g})" if ring and ring.found
             else "no ringing after the first impact")
    if model == "ideal":
        use, why = False, f"sensor.model = \"ideal\" ({heard})"
    elif model == "mass-spring":
        use, why = True, f"sensor.model = \"mass-spring\" ({heard})"
    elif len(given) == 3:
        use, why = True, f"auto: [sensor] describes the sensor ({heard})"
    else:
        use = bool(ring and ring.found)
        why = (f"auto: {heard}: the plate rings on its sensor, so the mass-spring model is "
               "fitted" if use else f"auto: {heard}: the ideal sensor")
    f_n = ring.natural_frequency if ring and ring.found else SENSOR_FREQUENCY_GUESS
    if "plate_mass" in given and "stiffness" in given and not (ring and ring.found):
        f_n = math.sqrt(given["stiffness"] / given["plate_mass"]) / (2 * math.pi)
    zeta = given.get("damping_ratio",
                     ring.damping_ratio if ring and ring.found else DAMPING_RATIO_GUESS)
    w2 = (2 * math.pi * f_n) ** 2
    m = given.get("plate_mass", given["stiffness"] / w2 if "stiffness" in given
                  else PLATE_MASS_GUESS)
    k = given.get("stiffness", m * w2)
    free = tuple(0.0 if n in given else 1.0 for n in ("plate_mass", "stiffness", "damping_ratio"))
    prior = use and "plate_mass" not in given and "stiffness" not in given
    if prior:
        why += ("; neither sensor.plate_mass nor sensor.stiffness is given, so no e_n is "
                "reported (see the warnings)")
    return use, why, (float(m), float(k), float(max(zeta, 1e-4))), free, prior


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
    use, why, s_start, s_free, prior = sensor_choice(cfg, prep)
    opts = replace(options_for(setup.impacts, setup.tension, iters, steps), sensor=use,
                   law=setup.restitution_law)
    slope = (slope_from_flights(prep, float(cfg.params.gravity)) if opts.law == "linear"
             else 0.0)
    return Plan(cfg, record, prep, opts, float(start), float(tol), bool(fit_e), reason,
                sensor_reason=why, sensor_start=s_start, sensor_free=s_free, mass_prior=prior,
                slope_start=slope)


def batch_pays() -> bool:
    """Whether several fits should run as one vmapped call: on an accelerator. On a CPU the
    fits one after another were faster (benchmarks/fit_speed.py, 64 records on 2 AMD EPYC
    cores: 34 s against 54 s for the batch, whose program also compiled 3.5x longer)."""
    return jax.default_backend() != "cpu"


def run_plans(plans: list[Plan], batch: bool | None = None) -> tuple[list[FitOutput], float]:
    """Fit all plans; returns the outputs (in order) and the wall time of the fits (s).

    With ``batch``, plans with equal options are fitted together by one vmapped, jitted call
    (windows padded to a common length); otherwise one jitted call per plan (the same program
    for plans with equal options). None: :func:`batch_pays`.
    """
    if batch is None:
        batch = batch_pays()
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


def per_impact_restitution(p: Plan, out: FitOutput, sd: dict) -> list[dict]:
    """Each impact's restitution from its own rebound: the flight times around it.

    The ball's onsets in the record are the measured force centroids less the fitted pulses'
    centroids (under a sensor: a matched filter against the fitted sensor pulse,
    :func:`~diffdem.calibrate.drop.fit.matched_onsets`). A flight lasts from the ball's return
    to the plate's rest level to the next onset, so v_out,k = g T_k / 2 = v_in,k+1; the first
    impact's v_in comes from the fitted release height. That is the ball's rebound ratio; the
    material's e at that impact is it times the fitted model's ratio of the two (1 for an ideal
    sensor up to the contact grid's error; below 1 where the plate keeps some energy). An
    impact with no later one in the record has no rebound flight: its value is the fitted
    law's at its v_in, marked so. Each value's 1-sigma is its timings' noise combined with the
    fit's error bar on e.
    """
    prep, g = p.prep, float(p.config.params.gravity)
    theta = np.asarray(out.theta, float)
    cen = np.asarray(out.sim_pulse_centroid, float)
    dur = np.asarray(out.sim_duration, float)
    onset = np.asarray(out.pulse_onset, float)
    onset_s = np.asarray(out.pulse_onset_sigma, float)
    K = len(onset)
    if prep.next_peak_time is not None:  # the next impact, by its peak (no window around it)
        onset = np.append(onset, prep.next_peak_time - cen[-1])
        onset_s = np.append(onset_s, 0.5 * dur[-1] + prep.sample_interval)
    flight = onset[1:] - onset[:-1] - dur[:len(onset) - 1]
    flight_s = np.hypot(onset_s[1:], onset_s[:-1])
    h, h_s = theta[1], float(sd["total"][1])
    v_in = [math.sqrt(2 * g * h)] + [0.5 * g * t for t in flight[:K - 1]]
    v_in_rel = [0.5 * h_s / h] + [s / t for s, t in zip(flight_s[:K - 1], flight[:K - 1],
                                                       strict=True)]
    ratio = np.asarray(out.sim_material_restitution) / np.asarray(out.sim_restitution)
    rows = []
    for k in range(K):
        row = {"v_in_m_s": v_in[k], "v_in_std_m_s": v_in[k] * v_in_rel[k]}
        if k < len(flight):
            e_ball = 0.5 * g * flight[k] / v_in[k]
            rel = math.hypot(flight_s[k] / flight[k], v_in_rel[k])
            # the timings' own noise, and at least the fit's error bar on e (its numerical and
            # model parts reach the flight-time corrections and the sensor's ratio too)
            std = math.hypot(e_ball * ratio[k] * rel, float(sd["total"][0]))
            row.update(restitution=float(e_ball * ratio[k]), restitution_std=std,
                       ball_rebound_ratio=float(e_ball), source="flight times")
        else:
            row.update(restitution=float(out.sim_material_restitution[k]),
                       restitution_std=float(sd["total"][0]), ball_rebound_ratio=None,
                       source="fitted law (no later impact in the record)")
        rows.append(row)
    return rows


def refused_errors(rows: list[dict], law_e: np.ndarray, e_std: float
                   ) -> tuple[list[dict], float]:
    """The per-impact rows of a refused fit, with errors that cover what its model cannot
    resolve, and that spread: the range of the impacts' own restitutions (from flight times)
    and the fitted law's values at them. A refused constant e_n makes every value that
    leans on the fit (the first impact's approach speed comes from the fitted release height,
    each value carries the fitted model's plate ratio) wrong by up to about that much; each
    restitution's error is at least the spread, and the first approach speed's at least its
    relative share."""
    own = [r["restitution"] for r in rows if r["source"] == "flight times"]
    values = np.concatenate([np.asarray(own, float), np.asarray(law_e, float)])
    spread = float(np.ptp(values)) if values.size else 0.0
    spread = max(spread, e_std)
    e_mid = float(np.mean(values)) if values.size else 1.0
    out = []
    for k, r in enumerate(rows):
        r = dict(r, restitution_std=max(r["restitution_std"], spread),
                 refused="from a fit the record refuses: its error covers the spread of the "
                         "impacts' own values")
        if k == 0:
            r["v_in_std_m_s"] = max(r["v_in_std_m_s"], r["v_in_m_s"] * spread / max(e_mid, 1e-9))
        out.append(r)
    return out, spread


def _inconsistent_impacts(rows: list[dict], law_e: np.ndarray) -> list[str]:
    """Impacts whose own restitution is further than PER_IMPACT_SIGMAS from the fitted law."""
    bad = []
    for k, (row, e) in enumerate(zip(rows, law_e, strict=True)):
        if row["source"] != "flight times" or not row["restitution_std"] > 0:
            continue
        z = (row["restitution"] - e) / row["restitution_std"]
        if abs(z) > PER_IMPACT_SIGMAS:
            bad.append(f"impact {k + 1}: {row['restitution']:.5f} ± {row['restitution_std']:.2g}"
                       f" at {row['v_in_m_s']:.3g} m/s against {float(e):.5f}")
    return bad


def summary(p: Plan, out: FitOutput) -> dict:
    """The JSON-ready report of one fit."""
    prep = p.prep
    sd = std_of(out)
    theta = np.asarray(out.theta, float)
    e = float(theta[0])
    lo = min_restitution(p.opts.tension)
    keys = names(p.opts)
    per_impact = per_impact_restitution(p, out, sd)
    off_law = _inconsistent_impacts(per_impact, np.asarray(out.sim_material_restitution))
    ring = prep.ringing
    ring_ignored = bool(ring and ring.found and not p.opts.sensor)
    law_hint = ("one e_n does not describe all impacts (" + "; ".join(off_law) + "): the "
                "restitution depends on the impact speed; set contact.restitution_law = "
                "\"linear\"" if p.opts.law == "constant" else
                "the linear law does not describe every impact (" + "; ".join(off_law) + ")")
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
               "e_n ran to the edge of (0, 1)": not (lo + 1e-6 < e < 1 - 1e-6),
               law_hint: bool(off_law),
               UNRESOLVED_MASS.format(f=(ring.natural_frequency if ring and ring.found
                                         else float("nan")) / 1e3): p.mass_prior,
               (f"the record rings at {ring.frequency / 1e3:.4g} kHz after the impacts (a "
                "sensor resonance: the plate rings on the sensor), which sensor.model = "
                "\"ideal\" cannot describe; use \"auto\" or \"mass-spring\"" if ring_ignored
                else "ringing"): ring_ignored and sd["chi2_red"] > 2.0})
    converged = not why
    refused_spread = None
    if not converged:  # the fitted model does not describe the record: nothing it derives is
        # known better than the record's own impacts disagree with each other and with it
        per_impact, refused_spread = refused_errors(per_impact, np.asarray(
            out.sim_material_restitution, float), float(sd["total"][0]))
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
            **per_impact[k],
            "simulated_ball_rebound_ratio": float(out.sim_restitution[k]),
        })
    nuisance = {}
    for i, name in enumerate(keys[1:], 1):
        nuisance[name] = {"value": float(theta[i]), "std": float(sd["total"][i]),
                          "fitted": bool(free[i])}
        if not converged and free[i]:  # fitted under a model the record refuses
            nuisance[name].update(std=None, refused="fitted under a model the record refuses: "
                                  "its value is the last iterate's, not a measurement")
    nuisance["drop_height"]["tolerance"] = p.height_tolerance
    nuisance["drop_height"]["config"] = p.config.params.drop_height
    nuisance["first_impact_time"]["value"] += prep.t_ref
    nuisance["modulus_factor"]["why"] = p.modulus_reason
    law = None
    if "restitution_slope" in nuisance:
        law = {"law": "linear", "e_0": e if converged else None,
               "e_0_std": float(sd["total"][0]) if converged else None,
               "e_1_s_per_m": nuisance["restitution_slope"]["value"] if converged else None,
               "e_1_std_s_per_m": nuisance["restitution_slope"]["std"] if converged else None}
    sensor = {"model": "mass-spring" if p.opts.sensor else "ideal", "why": p.sensor_reason,
              "ringing": None if ring is None else {
                  "found": ring.found, "frequency_Hz": ring.frequency, "decay_per_s": ring.decay,
                  "damping_ratio": ring.damping_ratio if ring.found else None,
                  "amplitude_N": ring.amplitude, "delta_chi2": ring.delta_chi2}}
    if p.opts.sensor:
        for n in ("plate_mass", "sensor_stiffness", "sensor_damping_ratio"):
            sensor[n] = nuisance.pop(n)
        sensor["plate_mass"]["prior"] = (f"{PLATE_MASS_GUESS:g} kg ×/÷ {MASS_PRIOR_FACTOR:g}"
                                         if p.mass_prior else None)
        m, k = sensor["plate_mass"]["value"], sensor["sensor_stiffness"]["value"]
        sensor["resonance_Hz"] = math.sqrt(k / m) / (2 * math.pi)
    bm = prep.baseline_model
    baseline_model = None if bm is None else {
        "drift_N_per_s": bm.drift, "drift_std_N_per_s": bm.drift_std,
        "hum_frequency_Hz": bm.hum_frequency or None,
        "hum_amplitudes_N": list(bm.hum_amplitudes),
        "delta_chi2": bm.delta_chi2, "removed": bool(bm.drift or bm.hum_amplitudes)}
    warnings = []
    if free[1] and abs(theta[1] - p.config.params.drop_height) > 0.99 * p.height_tolerance:
        warnings.append("the release height sits at its tolerance bound (fit.height_tolerance): "
                        "widen it or check test.drop_height")
    if 2.0 < sd["chi2_red"] <= p.max_chi2_red:
        warnings.append(f"reduced chi^2 = {sd['chi2_red']:.3g}: the model does not describe the "
                        "record to its noise level; e_n_std is inflated by sqrt(chi^2_red)")
    if off_law and converged:
        warnings.append(law_hint)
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
        # a refused fit's last iterate, with an error that covers the impacts' disagreement
        "e_n_last_iterate_std": (float(sd["total"][0]) if converged
                                 else math.hypot(float(sd["total"][0]), refused_spread)),
        "converged": converged,
        "iterations": _iterations(np.asarray(out.losses), p.opts),
        "iteration_budget": p.opts.iterations,
        "start": p.start,
        "impacts_requested": p.opts.impacts,
        "impacts_found": prep.found,
        "impacts": impacts,
        "nuisance": nuisance,
        "restitution_law": law or {"law": "constant"},
        "sensor": sensor,
        "noise_sigma_N": prep.sigma,
        "baseline_N": prep.baseline,
        "baseline_model": baseline_model,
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
    from diffdem.calibrate.drop.fit import params_of_theta
    from diffdem.scenes.drop import sample_force, simulate_drop

    theta = np.asarray(out.theta, float)
    t1, off = theta[2], theta[3]
    res = simulate_drop(params_of_theta(theta, p.data(), p.opts), p.opts.setup(p.opts.steps))
    w = float(p.prep.half_width[k])
    centre = float(p.prep.impacts[k].peak_time)
    tail = 0.0 if p.prep.tail is None else float(p.prep.tail[k])
    t = np.linspace(centre - w, centre + w + tail, points)
    t_sim = t - (p.prep.t_ref + t1) + float(res.impact_time[0])
    return t, np.asarray(sample_force(res, t_sim)) + off


def finite_or_none(x):
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else x
