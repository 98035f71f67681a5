"""Bowl sensitivities by truncated windows (diffdem.sensitivity.bowl): the forward-mode
derivatives of a window's mean force on the rod against central differences from the same
start states, on a sphere the moving rod strikes; bad requests are one line, exit 2."""

import numpy as np
import pytest

from diffdem import engine
from diffdem.cli import main
from diffdem.config import load_bowl_config
from diffdem.integrate import Model
from diffdem.scenes import bowl
from diffdem.sensitivity.bowl import parameter_values, segment_value, truncated_sensitivities

NAMES = ("contact.restitution_cs", "contact.friction_cs", "ceramic.youngs_modulus", "rod.speed")


def _struck():
    """The rod moves from t = 0 (no settling) along +y at 0.5 m/s; a sphere 50 um ahead of its
    side at rest, another resting on the floor far away."""
    cfg = load_bowl_config(None, {("run", "settle_time"): 0.0})
    r = np.array([3.27e-3, 3.27e-3])
    x = np.array([[0.025, 0.005 + r[0] + 5e-5, 0.03], [-0.03, 0.0, r[1]]])
    params, wall_material, omega, rod = bowl.build(cfg, x, r)
    dt, _ = bowl.time_step(cfg, r)
    run = engine.setup(x, params, np.zeros(2, int), list(wall_material), Model(dt=dt),
                       domain=bowl.domain(cfg, r))
    return cfg, run, params, omega, rod


@pytest.mark.slow  # ~35 s on 2 idle cores, mostly compiling the forward-mode rollout
def test_truncated_derivatives_equal_central_differences_on_a_struck_sphere():
    cfg, run, params, omega, rod = _struck()
    length, every = 400, 50
    starts = [run, engine.advance(run, params, 2, 50, particles=False)[0]]
    theta = parameter_values(cfg, NAMES)
    kw = dict(stiffness_scale=cfg["run"]["stiffness_scale"], omega=omega, settle=0.0, rod=rod,
              length=length, every=every, axis_distance=cfg["rod"]["axis_distance"])
    rep = truncated_sensitivities(starts, params, theta, **kw)
    assert rep["values"]["F_n_mean_N"] < -0.01  # the sphere resists the rod
    static = (kw["stiffness_scale"], omega, 0.0, rod, length, every, kw["axis_distance"])

    def value(th, start):  # the compiled function the estimate used (no second compile)
        return segment_value(start, params, th, *static)

    for k, start in enumerate(starts):
        jac = np.asarray(rep["per_segment"]["jacobians"][k])  # (3 outputs, parameters)
        for a, name in enumerate(NAMES):
            h = 1e-6 * theta[name]
            (up, o1), (down, o2) = (value({**theta, name: theta[name] + d}, start)
                                    for d in (h, -h))
            assert not bool(o1) and not bool(o2)
            fd = (np.asarray(up) - np.asarray(down)) / (2 * h)
            # components far below the largest carry the differences' rounding (~1e-5 of it)
            np.testing.assert_allclose(jac[:, a], fd, rtol=1e-5,
                                       atol=1e-5 * np.abs(fd).max() + 1e-12)
    # the rod's speed at its configured value leaves the run as it is (phase-continuous)
    alone = {n: v for n, v in theta.items() if n != "rod.speed"}
    np.testing.assert_allclose(np.asarray(value(alone, starts[1])[0]),
                               np.asarray(value(theta, starts[1])[0]), rtol=1e-12, atol=1e-15)
    mean = np.mean(rep["per_segment"]["jacobians"], axis=0)
    assert rep["sensitivities"]["F_n_mean_N"]["ceramic.youngs_modulus"] == pytest.approx(
        mean[0, 2], rel=1e-12)
    # the error is the two windows' scatter over sqrt(2): |J1 - J2| / 2 for two windows
    jacs = np.asarray(rep["per_segment"]["jacobians"])
    a = NAMES.index("contact.friction_cs")
    assert rep["stderr"]["F_n_mean_N"]["contact.friction_cs"] == pytest.approx(
        abs(jacs[0, 0, a] - jacs[1, 0, a]) / 2, rel=1e-9)


def test_parameters_set_the_right_entries():
    """Names map onto the tables: a ceramic-steel value sets both off-diagonal entries and the
    steel-steel one; Young's moduli are physical (the run's are times the stiffness scale)."""
    from diffdem.sensitivity.bowl import with_parameters

    cfg, _run, params, _omega, _rod = _struck()
    p = with_parameters(params, {"contact.friction_cs": 0.5, "ceramic.youngs_modulus": 1e9},
                        0.01)
    np.testing.assert_allclose(np.asarray(p.friction), [[0.34, 0.5], [0.5, 0.5]])
    assert float(p.youngs_modulus[0]) == pytest.approx(1e7)
    assert float(p.youngs_modulus[1]) == float(params.youngs_modulus[1])
    theta = parameter_values(cfg, NAMES)
    assert theta["ceramic.youngs_modulus"] == 77e9 and theta["contact.friction_cs"] == 0.28
    assert theta["rod.speed"] == 0.5


@pytest.mark.parametrize("argv, needle", [
    (["--params", "contact.colour"], "unknown bowl parameter 'contact.colour'"),
    (["--segments", "1"], "--segments must be an integer >= 2"),
    (["--segments", "400", "--segment-steps", "5000"], "do not fit in the averaging window"),
])
def test_bad_bowl_sensitivity_request_is_one_line_and_exit_2(capsys, argv, needle):
    assert main(["sensitivity", "bowl", *argv]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1, err
