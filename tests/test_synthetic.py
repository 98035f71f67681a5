"""The independent (scipy) synthetic drop generator: the ideal records stay as they were, and the
sprung sensor plate, the non-flat baseline and the speed-dependent e obey their physics.

Each check would fail on a wrong generator: energy and momentum balances, the plate's ringing
frequency and decay, the heavy-and-stiff limit against the rigid sensor, and a least-squares
read-back of drift and hum from the record.
"""

import math
from functools import lru_cache

import numpy as np
import pytest

from diffdem.calibrate.drop.synthetic import (
    SyntheticDrop,
    make_record,
    sensor_plate,
    simulate_contacts,
)

PLATE = dict(plate_mass=0.02, sensor_frequency=40e3)  # a 20 g top plate on a 40 kHz sensor


def _ball_mass(s):
    return s.density * 4.0 / 3.0 * math.pi * s.radius**3


def _weightless(**kw):
    """A set-up whose gravity is negligible during a contact (its impulse m g t_c is ~1e-12 of
    m v), so the rebound ratio of an ideal contact is exactly the material e; the drop height
    keeps the default impact speed."""
    g = 9.81e-9
    v = math.sqrt(2 * SyntheticDrop().drop_height * SyntheticDrop().gravity)
    return SyntheticDrop(gravity=g, drop_height=v**2 / (2 * g), **kw)


def test_ideal_record_is_the_one_head_made():
    """Values the module gave at commit bad3d86, before the sensor, baseline and slope options:
    studies regenerate their records from seeds, so the draws and the physics must not move."""
    t, f, truth = make_record(SyntheticDrop(), seed=3)
    assert t.size == 183776
    assert truth["release_time"] == pytest.approx(0.005000085649167144, rel=1e-12)
    assert truth["impact_time"] == pytest.approx(
        [0.05015244974774023, 0.11157487716877172, 0.15334388263045298, 0.1817487023703733],
        rel=1e-10)
    assert truth["v_out"] == pytest.approx(
        [0.30117112939721025, 0.20476259684555342, 0.13920208085958025, 0.09461799429313345],
        rel=1e-9)
    assert truth["clean_force"][50161] == pytest.approx(19.64286256546034, rel=1e-9)
    assert [f[0], f[-1], f[50161]] == pytest.approx(
        [-0.2555665031314182, -0.002777472731298296, 19.70983315892505], rel=1e-9)
    assert float(np.sum(f)) == pytest.approx(560.2071099012878, rel=1e-9)
    np.testing.assert_array_equal(truth["sensor_force_clean"], truth["clean_force"])
    np.testing.assert_array_equal(truth["contact_force_clean"], truth["clean_force"])
    assert np.all(truth["baseline"] == 0.0)


def test_new_fields_at_their_defaults_are_the_ideal_record():
    plain = make_record(SyntheticDrop(impacts=2), seed=3)
    spelled = make_record(SyntheticDrop(impacts=2, restitution_slope=0.0, plate_mass=0.0,
                                        drift=0.0, hum_amplitude=0.0, hum_harmonics=()), seed=3)
    for a, b in zip(plain[:2], spelled[:2], strict=True):
        assert a.tobytes() == b.tobytes()
    assert plain[2]["clean_force"].tobytes() == spelled[2]["clean_force"].tobytes()


@pytest.mark.parametrize("restitution, slope", [(0.68, 0.0), (0.8, -0.3), (0.5, 0.4)])
def test_ideal_rebound_is_the_speed_dependent_material_e(restitution, slope):
    contacts = simulate_contacts(_weightless(restitution=restitution, restitution_slope=slope,
                                             impacts=3))
    for c in contacts:
        assert c.restitution == pytest.approx(restitution + slope * c.v_in, rel=1e-15)
        assert c.v_out / c.v_in == pytest.approx(c.restitution, rel=1e-9)
    assert contacts[1].v_in == contacts[0].v_out  # the flight between is the exact parabola


@lru_cache(maxsize=1)
def _undamped():
    """Elastic contact (e = 1 - 1e-12) on an undamped sensor, two impacts."""
    s = SyntheticDrop(restitution=1 - 1e-12, sensor_damping_ratio=0.0, impacts=2, noise=0.0,
                      **PLATE)
    return s, make_record(s, seed=1)[2]


def test_undamped_plate_takes_what_the_ball_loses():
    """The ball's lost energy in a contact (kinetic and the gravity work, its separation height
    being the plate's) is the plate's energy ½ m_p v² + ½ k_s y², exactly; the second impact
    meets the plate still ringing."""
    s, truth = _undamped()
    m, ks = _ball_mass(s), s.plate_mass * (2 * math.pi * s.sensor_frequency) ** 2
    assert ks == pytest.approx(sensor_plate(s).stiffness, rel=1e-15)
    assert truth["plate_state_in"][0] == (0.0, 0.0)
    assert truth["plate_state_in"][1] != (0.0, 0.0)
    for k in range(2):
        (y0, v0), (y1, v1) = truth["plate_state_in"][k], truth["plate_state_out"][k]
        vin, vout = truth["v_in"][k], truth["v_out"][k]
        ball_loss = 0.5 * m * (vin**2 - vout**2) - m * s.gravity * (y0 - y1)
        plate_gain = 0.5 * s.plate_mass * (v1**2 - v0**2) + 0.5 * ks * (y1**2 - y0**2)
        assert ball_loss == pytest.approx(plate_gain, rel=1e-6)
        assert truth["restitution_ball"][k] == pytest.approx(vout / vin, rel=1e-15)
    assert truth["restitution_ball"][0] < 1 - 1e-3  # the plate kept a visible share


def test_ball_flies_a_parabola_onto_the_ringing_plate():
    """Between contacts the ball is a free parabola from its separation (at the plate's
    height), and the next contact starts where it meets the plate: its height is then the
    plate's displacement, the undamped ringing y1 cos w tau + v1/w sin w tau from separation."""
    s, truth = _undamped()
    g, w = s.gravity, 2 * math.pi * s.sensor_frequency
    tau = truth["impact_time"][1] - truth["impact_time"][0] - truth["contact_duration"][0]
    (y1, v1), (y_on, v_on) = truth["plate_state_out"][0], truth["plate_state_in"][1]
    assert y_on == pytest.approx(y1 * math.cos(w * tau) + v1 / w * math.sin(w * tau), rel=1e-8)
    assert v_on == pytest.approx(-y1 * w * math.sin(w * tau) + v1 * math.cos(w * tau), rel=1e-8)
    vout = truth["v_out"][0]
    assert y1 - vout * tau + 0.5 * g * tau**2 == pytest.approx(y_on, rel=1e-6, abs=1e-15)
    assert truth["v_in"][1] == pytest.approx(g * tau - vout, rel=1e-13)
    assert abs(y_on) > 1e-10  # the check above tells the plate's height from the rest position


def test_light_plate_chatters_in_time_order():
    """A plate as light as the ball on a soft undamped sensor throws the ball off and catches
    it again within a ringing period. Each flight still ends at the first meeting of parabola
    and ringing plate: the ball stays above the plate on a fine grid of every flight, and e
    follows the speed the contact law sees, the ball's relative to the plate."""
    s = SyntheticDrop(plate_mass=3e-4, sensor_frequency=5e3, sensor_damping_ratio=0.0,
                      restitution_slope=-0.2, impacts=5, noise=0.0)
    _t, _f, truth = make_record(s, seed=8)
    g, w = s.gravity, 2 * math.pi * s.sensor_frequency
    flights = (np.diff(truth["impact_time"]) - np.array(truth["contact_duration"][:-1]))
    assert np.all(flights > 0) and flights.min() < 2 * math.pi / w  # some re-contact chatters
    for k, tau in enumerate(flights):
        (y1, v1), (y_on, _v) = truth["plate_state_out"][k], truth["plate_state_in"][k + 1]
        vout = truth["v_out"][k]
        assert y1 - vout * tau + 0.5 * g * tau**2 == pytest.approx(y_on, rel=1e-6, abs=1e-15)
        grid = np.linspace(0, tau, 2 + int(64 * w * tau / (2 * math.pi)))[1:-1]
        gap = y1 - vout * grid + 0.5 * g * grid**2 - (y1 * np.cos(w * grid)
                                                      + v1 / w * np.sin(w * grid))
        assert gap.max() < 1e-9 * abs(y1)
    speeds = np.array(truth["approach_speed"])
    np.testing.assert_allclose(truth["restitution_material"], 0.68 - 0.2 * speeds, rtol=1e-15)
    plate_speeds = [v for _y, v in truth["plate_state_in"]]
    np.testing.assert_allclose(speeds, np.array(truth["v_in"]) - plate_speeds, rtol=1e-15)
    assert max(abs(v) for v in plate_speeds[1:]) > 1e-3  # the two speeds do differ here


def test_plate_lowers_the_rebound_below_the_rigid_one():
    rigid = make_record(SyntheticDrop(impacts=1, noise=0.0), seed=2)[2]
    sprung = make_record(SyntheticDrop(impacts=1, noise=0.0, **PLATE), seed=2)[2]
    assert sprung["restitution_material"] == rigid["restitution_material"] == [0.68]
    assert sprung["restitution_ball"][0] < rigid["restitution_ball"][0] < 0.68


@pytest.mark.parametrize("plate", [PLATE, dict(plate_mass=10.0, sensor_frequency=5e6)])
def test_sensor_impulse_is_the_balls_momentum_change(plate):
    """Over the contact and the ringing after it (50 decay times at zeta = 0.1) the sensor
    transmits the whole contact impulse m (v_in + v_out) + m g t_c: the plate starts and ends
    at rest."""
    s = SyntheticDrop(impacts=1, noise=0.0, sample_rate=10e6, drop_height=2e-3,
                      pre_release=1e-5, post=2e-3, sensor_damping_ratio=0.1, **plate)
    t, _f, truth = make_record(s, seed=4)
    m = _ball_mass(s)
    impulse = float(np.sum(truth["sensor_force_clean"])) * (t[1] - t[0])
    change = m * (truth["v_in"][0] + truth["v_out"][0]) + m * s.gravity * truth[
        "contact_duration"][0]
    assert impulse == pytest.approx(change, rel=1e-4)
    end = sensor_plate(s).zeta * sensor_plate(s).omega * (t[-1] - truth["impact_time"][0])
    assert end > 50


def test_heavy_stiff_plate_is_the_rigid_sensor():
    """10 kg at 5 MHz: the plate moves femtometres, so the ball sees a rigid sensor (rebound,
    next onset, contact force); the sensor force itself still rings where the Tsuji force
    switches on, which the impulse test above checks instead."""
    kw = dict(impacts=2, noise=0.0)
    rigid = make_record(SyntheticDrop(**kw), seed=5)[2]
    heavy = make_record(SyntheticDrop(plate_mass=10.0, sensor_frequency=5e6, **kw), seed=5)[2]
    assert heavy["restitution_ball"] == pytest.approx(rigid["restitution_ball"], rel=1e-6)
    np.testing.assert_allclose(heavy["impact_time"], rigid["impact_time"], rtol=0, atol=1e-9)
    n = min(rigid["clean_force"].size, heavy["clean_force"].size)
    peak = rigid["clean_force"].max()
    np.testing.assert_allclose(heavy["contact_force_clean"][:n], rigid["clean_force"][:n],
                               rtol=0, atol=1e-4 * peak)


def test_plate_rings_at_its_damped_frequency():
    """After separation the record is k_s y + c_s y' of a free damped oscillator: it obeys
    x[n+1] = 2 r cos(w_d dt) x[n] - r² x[n-1], r = exp(-zeta w dt), exactly, and crosses zero
    every half damped period; it continues the integrated contact without a jump."""
    s = SyntheticDrop(impacts=1, noise=0.0, post=1e-3, **PLATE)
    t, _f, truth = make_record(s, seed=6)
    plate, dt = sensor_plate(s), t[1] - t[0]
    wd = plate.omega * math.sqrt(1 - plate.zeta**2)
    x = truth["sensor_force_clean"][t > truth["impact_time"][0] + truth["contact_duration"][0]]
    (p, q), *_ = np.linalg.lstsq(np.column_stack([x[1:-1], x[:-2]]), x[2:], rcond=None)
    r = math.sqrt(-q)
    assert math.acos(p / (2 * r)) / dt == pytest.approx(wd, rel=1e-6)
    assert -math.log(r) / dt == pytest.approx(plate.zeta * plate.omega, rel=1e-6)
    k = np.flatnonzero(np.sign(x[1:]) != np.sign(x[:-1]))
    zeros = t[0] + dt * (k + x[k] / (x[k] - x[k + 1]))  # linear interpolation, any origin
    assert np.mean(np.diff(zeros)) == pytest.approx(math.pi / wd, rel=1e-3)
    c = simulate_contacts(s)[0]
    assert float(c.ring(0.0)) == pytest.approx(float(c.sensor(c.duration)), rel=1e-9)


def test_baseline_drift_and_hum_read_back_from_the_record():
    """force - clean is offset + drift (t - t_mid) + hum + white noise: a least-squares fit
    of those terms recovers the stated drift and hum amplitudes within their standard errors,
    and what is left is white noise of the stated std (the same draws as without the hum)."""
    amps, f_hum, sigma = (0.3, 0.1, 0.05), 50.0, 0.2
    s = SyntheticDrop(impacts=1, noise=sigma, offset=0.4, drift=20.0, hum_amplitude=amps[0],
                      hum_frequency=f_hum, hum_harmonics=amps[1:])
    t, f, truth = make_record(s, seed=7)
    phases, t_mid = truth["hum_phases"], truth["drift_reference_time"]
    assert t_mid == pytest.approx(0.5 * (t[0] + t[-1]), rel=1e-15)  # offset = the mean zero
    assert truth["hum_amplitudes"] == list(amps) and truth["drift"] == 20.0
    hum = sum(a * np.sin(2 * math.pi * k * f_hum * t + phi)
              for k, (a, phi) in enumerate(zip(amps, phases, strict=True), start=1))
    np.testing.assert_allclose(truth["baseline"], 0.4 + 20.0 * (t - t_mid) + hum, rtol=0,
                               atol=1e-12)
    cols = [np.ones_like(t), t - t_mid]
    for k in range(1, len(amps) + 1):
        cols += [np.sin(2 * math.pi * k * f_hum * t), np.cos(2 * math.pi * k * f_hum * t)]
    a = np.column_stack(cols)
    coef, *_ = np.linalg.lstsq(a, f - truth["clean_force"], rcond=None)
    se = sigma * np.sqrt(np.diag(np.linalg.inv(a.T @ a)))
    assert abs(coef[0] - 0.4) < 5 * se[0] and abs(coef[1] - 20.0) < 5 * se[1]
    for k, amp in enumerate(amps):
        assert abs(math.hypot(*coef[2 + 2 * k:4 + 2 * k]) - amp) < 5 * max(se[2 + 2 * k:4 + 2 * k])
    noise = f - truth["clean_force"] - truth["baseline"]
    n = noise.size
    assert abs(noise.mean()) < 5 * sigma / math.sqrt(n)
    assert noise.std() == pytest.approx(sigma, rel=5 / math.sqrt(2 * n))
    assert abs(np.corrcoef(noise[1:], noise[:-1])[0, 1]) < 5 / math.sqrt(n)
    _t, flat, flat_truth = make_record(SyntheticDrop(impacts=1, noise=sigma, offset=0.4), seed=7)
    np.testing.assert_allclose(noise, flat - flat_truth["clean_force"] - 0.4, rtol=0, atol=1e-12)


@pytest.mark.parametrize("field, value", [
    ("plate_mass", -1e-3), ("plate_mass", math.nan), ("sensor_frequency", 0.0),
    ("sensor_frequency", -40e3), ("sensor_damping_ratio", 1.0), ("sensor_damping_ratio", -0.01),
    ("hum_frequency", 0.0), ("hum_frequency", math.inf),
])
def test_bad_sensor_fields_are_refused_by_name(field, value):
    with pytest.raises(ValueError, match=field):
        SyntheticDrop(**{field: value})


@pytest.mark.parametrize("restitution, slope", [(0.9, 0.5), (0.3, -1.0)])
def test_speed_dependent_e_outside_the_unit_interval_is_refused(restitution, slope):
    with pytest.raises(ValueError, match="restitution_slope"):
        make_record(SyntheticDrop(restitution=restitution, restitution_slope=slope, impacts=1))
