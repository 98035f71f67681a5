"""The calibration interface: the generic least-squares fit against closed forms, and a second
experiment (a drop record from another height) fitted jointly with a first through it."""

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffdem.calibrate.drop import drop_experiment, run_plans, summary
from diffdem.calibrate.drop.fit import FitOptions
from diffdem.calibrate.drop.plan import plan_record
from diffdem.calibrate.drop.synthetic import SyntheticDrop, make_record
from diffdem.calibrate.experiment import Experiment, fit, joint
from diffdem.calibrate.least_squares import Around, Interval, Log, Shifted
from diffdem.config import parse_drop_config
from diffdem.io.records import Record
from diffdem.scenes.drop import DropSetup


def _line(sigma=0.1, noise_scale=1.0, seed=0):
    rng = np.random.default_rng(seed)
    x = np.linspace(0.0, 1.0, 40)
    y = 2.0 * x + 0.5 + noise_scale * sigma * rng.normal(size=x.size)
    exp = Experiment("line", {"slope": Shifted(0.0, 1.0), "offset": Around(0.0, 2.0)},
                     {"slope": 1.0, "offset": 0.0},
                     lambda th: (jnp.asarray(y) - th["slope"] * x - th["offset"]) / sigma)
    return exp, x, y, sigma


def test_generic_fit_gives_the_linear_least_squares_answer_and_covariance():
    exp, x, y, sigma = _line()
    r = fit(exp)
    a = np.column_stack([x, np.ones_like(x)])
    exact, *_ = np.linalg.lstsq(a, y, rcond=None)
    cov = np.linalg.inv(a.T @ a) * sigma**2
    assert r.converged and not r.reasons
    assert r.values["slope"] == pytest.approx(float(exact[0]), abs=1e-9)
    assert r.values["offset"] == pytest.approx(float(exact[1]), abs=1e-9)
    np.testing.assert_allclose(r.covariance, cov, rtol=1e-6)
    assert 0.5 < r.chi2_red < 1.6 and r.dof == x.size - 2


def test_misfit_inflates_the_error_bar_and_a_gross_misfit_reports_no_value():
    exp, *_ = _line(noise_scale=1.0)
    base = fit(exp)
    worse, *_ = _line(noise_scale=1.8)  # the data scatter 1.8x the stated sigma
    inflated = fit(worse)
    assert inflated.chi2_red > 2.0 and inflated.converged
    # Birge: std = sqrt(diag cov) * sqrt(chi2_red)
    assert inflated.std["slope"] == pytest.approx(
        float(np.sqrt(inflated.covariance[0, 0] * inflated.chi2_red)), rel=1e-9)
    assert inflated.std["slope"] > 1.4 * float(np.sqrt(inflated.covariance[0, 0]))
    assert inflated.std["slope"] > base.std["slope"]
    gross, *_ = _line(noise_scale=5.0)
    refused = fit(gross, max_chi2_red=4.0)
    assert not refused.converged and "reduced chi^2" in refused.reasons[0]


def test_bounded_maps_round_trip_and_fixed_parameters_stay():
    for b, v in ((Interval(0.1, 1.0), 0.68), (Around(0.01, 0.002), 0.0113), (Log(0.1), 1.3),
                 (Shifted(2.0, 1e-6), 2.000003)):
        assert float(b.value(b.z(v))) == pytest.approx(v, rel=1e-12)
    exp, *_ = _line()
    r = fit(exp._replace(fixed=frozenset({"offset"})))
    assert r.values["offset"] == 0.0 and r.std["offset"] == 0.0


def test_joint_needs_distinct_names():
    exp, *_ = _line()
    with pytest.raises(ValueError, match="distinct names"):
        joint(exp, exp)


OPTS = FitOptions(impacts=3, steps=1000, feature_steps=500)


def _drop_plan(height, seed):
    t, f, _ = make_record(SyntheticDrop(restitution=0.68, drop_height=height, impacts=4,
                                        sample_rate=1e6, noise=0.1), seed=seed)
    cfg = parse_drop_config({"test": {"drop_height": height * 1.01}})
    p = plan_record(cfg, Record(t, f, f"h = {height} m"), DropSetup(impacts=3), 0.6,
                    0.05 * height)
    return replace(p, opts=OPTS)


@pytest.mark.slow  # ~60 s: a joint drop fit compiled (the interface: closed forms above)
def test_two_drop_heights_fitted_jointly_share_e_and_shrink_its_error_bar():
    """The second experiment needs no code of its own: two records (10 and 20 mm, e = 0.68,
    independent scipy generator) go through drop_experiment and joint; e_n is fitted once,
    each record keeps its height, time and offset."""
    plans = [_drop_plan(0.010, 11), _drop_plan(0.020, 12)]
    outs, _ = run_plans(plans)
    single = [summary(p, o) for p, o in zip(plans, outs, strict=True)]
    assert all(s["converged"] for s in single)
    both = joint(drop_experiment(plans[0], outs[0], "h10"),
                 drop_experiment(plans[1], outs[1], "h20"))
    assert {"e_n", "h10.drop_height", "h20.drop_height", "h20.offset"} <= set(both.bounds)
    r = jax.block_until_ready(fit(both, iterations=15))
    assert r.converged, r.reasons
    assert abs(r.values["e_n"] - 0.68) < max(4 * r.std["e_n"], 1e-5)
    assert r.std["e_n"] < min(s["e_n_std_statistical"] for s in single)
    for tag, s in (("h10", single[0]), ("h20", single[1])):
        assert r.values[f"{tag}.drop_height"] == pytest.approx(
            s["nuisance"]["drop_height"]["value"], abs=5 * s["nuisance"]["drop_height"]["std"])
