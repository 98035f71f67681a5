"""Drop-test sensitivities against central differences of the independent scipy solve."""

import json
from dataclasses import replace

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from diffdem.calibrate.drop.synthetic import SyntheticDrop, simulate_contacts
from diffdem.cli import main
from diffdem.scenes.drop import DropParams, DropSetup
from diffdem.sensitivity import drop_sensitivities
from diffdem.sensitivity.drop import output_names

PARAMS = ("restitution", "youngs_modulus", "radius", "drop_height", "density",
          "plate_youngs_modulus")
SETUP = DropSetup(impacts=3, steps_per_contact=4000)


def _scipy_outputs(**kw) -> np.ndarray:
    """Peak forces, onsets since the first and durations from solve_ivp (not diffdem)."""
    contacts = simulate_contacts(SyntheticDrop(impacts=3, **kw))
    peaks = []
    for c in contacts:
        dur, sol, force = c[1], c[4], c[5]

        def neg(tau, sol=sol, force=force):
            d, dd = sol(tau)
            return -float(force(np.array([d]), np.array([dd]))[0])

        best = minimize_scalar(neg, bounds=(0.2 * dur, 0.8 * dur), method="bounded",
                               options={"xatol": 1e-14 * dur})
        peaks.append(-best.fun)
    onsets = np.array([c[0] for c in contacts])
    return np.concatenate([peaks, onsets[1:] - onsets[0], [c[1] for c in contacts]])


@pytest.fixture(scope="module")
def report():
    return drop_sensitivities(DropParams(), SETUP, PARAMS)


@pytest.mark.parametrize("name", PARAMS)
def test_drop_sensitivities_match_central_differences_of_an_independent_solve(report, name):
    base = getattr(DropParams(), name)
    h = 1e-4 * base
    up = _scipy_outputs(**{name: base + h})
    down = _scipy_outputs(**{name: base - h})
    fd = (up - down) / (2 * h)
    for i, out in enumerate(output_names(3)):
        ad = report["sensitivities"][out][name]
        scale = max(abs(fd[i]), 1e-3 * max(abs(v) for v in fd))  # near-zero entries: absolute
        assert abs(ad - fd[i]) <= 1e-4 * scale, (out, ad, fd[i])


def test_normalised_sensitivities_follow_hertz_scaling(report):
    """Peak force ~ E*^{2/5} R^{2} rho^{3/5} h^{3/5} for a Hertz impact (exactly, less damping)."""
    n = report["normalised"]["peak_force_N_1"]
    assert n["radius"] == pytest.approx(2.0, abs=1e-3)
    assert n["density"] == pytest.approx(0.6, abs=1e-3)
    assert n["drop_height"] == pytest.approx(0.6, abs=1e-3)
    assert n["youngs_modulus"] + n["plate_youngs_modulus"] == pytest.approx(0.4, abs=1e-3)
    # the second impact comes after a flight ~ e sqrt(h): d ln t / d ln e = 1, d ln h = 1/2
    t = report["normalised"]["impact_time_s_2"]
    assert t["restitution"] == pytest.approx(1.0, abs=1e-3)
    assert t["drop_height"] == pytest.approx(0.5, abs=1e-3)


def test_sensitivity_command_writes_json_and_tornado(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["sensitivity", "drop", "--params", "restitution,radius", "--steps", "1000",
                 "--out", str(out), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert set(rep["sensitivities"]["peak_force_N_2"]) == {"restitution", "radius"}
    assert rep["normalised"]["peak_force_N_1"]["radius"] == pytest.approx(2.0, abs=2e-3)
    assert (out / "tornado.png").stat().st_size > 0 and (out / "sensitivity.json").is_file()


@pytest.mark.parametrize("args, text", [
    (["--params", "colour"], "unknown drop parameter 'colour'"),
    (["--params", "plate_mass"], "mass-spring sensor"),
    (["--params", "radius,radius"], "named twice"),
    (["--steps", "10"], "--steps"),
])
def test_sensitivity_bad_input_exits_2_by_name(args, text, capsys):
    assert main(["sensitivity", "drop", *args]) == 2
    assert text in capsys.readouterr().err


def test_sensor_parameters_are_offered_under_a_mass_spring_sensor():
    setup = replace(SETUP, sensor=True, impacts=2, steps_per_contact=2000)
    rep = drop_sensitivities(DropParams(), setup, ("sensor_damping_ratio", "plate_mass"))
    # a stiffer-damped sensor reads a lower first peak (less overshoot of the ringing plate)
    assert rep["sensitivities"]["peak_force_N_1"]["sensor_damping_ratio"] < 0
