"""The drop scene against closed forms, the paper's numbers, and finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffdem.contact import hertz_stiffness
from diffdem.materials import effective_modulus, sphere_mass
from diffdem.scales import hertz_impact
from diffdem.scenes.drop import (
    DropParams,
    DropSetup,
    check_result,
    sample_force,
    simulate_drop,
    simulate_drop_jit,
)

G_TINY = 1e-6  # isolates the collision from gravity while keeping the scene's free flight


def params_for_speed(v, **kw):
    g = kw.pop("gravity", G_TINY)
    return DropParams(drop_height=v**2 / (2 * g), gravity=g, **kw)


def closed_form(p: DropParams, v):
    m = float(sphere_mass(p.radius, p.density))
    kn = float(hertz_stiffness(effective_modulus(p.youngs_modulus, p.poisson_ratio,
                                                 p.plate_youngs_modulus, p.plate_poisson_ratio),
                               p.radius))
    return hertz_impact(m, kn, v), kn  # floats in, floats out (host values for the asserts)


@pytest.mark.parametrize("v", [0.05, 0.2, 0.443, 1.0, 5.0])
def test_undamped_impact_matches_hertz_within_half_percent(v):
    p = params_for_speed(v, restitution=1.0)
    r = check_result(simulate_drop_jit(p, DropSetup(impacts=1)))
    ref, kn = closed_form(p, v)
    delta_max = (float(r.peak_force[0]) / kn) ** (2 / 3)
    assert float(r.peak_force[0]) == pytest.approx(ref.force_max, rel=5e-3)
    assert delta_max == pytest.approx(ref.delta_max, rel=5e-3)
    assert float(r.contact_duration[0]) == pytest.approx(ref.duration, rel=5e-3)
    # far tighter than the floor: report drift if the integrator degrades
    assert abs(float(r.peak_force[0]) / ref.force_max - 1) < 5e-4


@pytest.mark.parametrize("e", [0.1, 0.3, 0.68, 0.9, 0.99])
@pytest.mark.parametrize("tension", ["allow", "clamp"])
def test_restitution_is_the_requested_e_at_every_speed(e, tension):
    for v in (0.05, 0.5, 5.0):
        r = check_result(simulate_drop_jit(params_for_speed(v, restitution=e),
                                           DropSetup(impacts=1, tension=tension)))
        assert float(r.restitution[0]) == pytest.approx(e, rel=2e-3)


def test_no_tension_with_nominal_alpha_reproduces_the_physics_table():
    for nominal, expected in [(0.30, 0.397), (0.68, 0.701), (0.90, 0.902)]:
        r = simulate_drop_jit(params_for_speed(0.443, restitution=nominal),
                              DropSetup(impacts=1, tension="clamp", damping="tsuji"))
        assert float(r.restitution[0]) == pytest.approx(expected, abs=1.5e-3)


def test_paper_drop_first_peak_and_contact_time():
    r = check_result(simulate_drop_jit(DropParams(), DropSetup()))
    assert float(r.v_in[0]) == pytest.approx(np.sqrt(2 * 9.81 * 0.010), rel=1e-12)
    assert float(r.peak_force[0]) == pytest.approx(19.6, abs=0.1)
    assert float(r.contact_duration[0]) * 1e6 == pytest.approx(21.6, abs=0.1)
    # flight times between impacts: 2 e^k v0 / g (plus the contact durations)
    gaps = np.diff(np.asarray(r.impact_time))
    flights = gaps - np.asarray(r.contact_duration[:-1])
    np.testing.assert_allclose(flights, 2 * np.asarray(r.v_out[:-1]) / 9.81, rtol=1e-12)
    np.testing.assert_allclose(flights, 2 * 0.68 ** np.arange(1, 3) * float(r.v_in[0]) / 9.81,
                               rtol=2e-3)


def test_energy_is_conserved_over_many_bounces_when_e_is_one():
    r = check_result(simulate_drop_jit(DropParams(restitution=1.0), DropSetup(impacts=60)))
    drift = float(r.v_out[-1] / r.v_in[0]) ** 2 - 1  # kinetic energy, last rebound vs first impact
    assert abs(drift) < 1e-4, drift  # bound: < 2e-6 per impact (measured 6.5e-5 over 60)


def test_sampled_force_matches_the_contact_grid_and_is_zero_in_flight():
    r = simulate_drop_jit(DropParams(), DropSetup(impacts=2))
    t1, tc = float(r.impact_time[0]), float(r.contact_duration[0])
    times = np.linspace(t1 - tc, t1 + 2 * tc, 2001)
    f = np.asarray(sample_force(r, times))
    assert f.max() == pytest.approx(float(r.peak_force[0]), rel=1e-4)
    assert f[times < t1].max() == 0 and f[times > t1 + 1.01 * tc].max() == 0
    # force impulse = momentum change m (v_in + v_out) (gravity negligible in the contact)
    m = float(sphere_mass(3e-3, 2656.0))
    impulse = np.trapezoid(f, times)
    assert impulse == pytest.approx(m * float(r.v_in[0] + r.v_out[0]), rel=2e-3)


FEATURES = {
    "peak_force": lambda r: r.peak_force[0],
    "rebound_velocity": lambda r: r.v_out[0],
    "second_impact_time": lambda r: r.impact_time[1],
    "third_peak": lambda r: r.peak_force[2],
}
PARAMS = {"restitution": 0.68, "youngs_modulus": 77e9, "radius": 3e-3}


@pytest.fixture(scope="module")
def derivatives():
    """Reverse-mode derivatives of every feature with respect to every parameter (one jacrev,
    one compilation) and their central differences (one compiled forward, six evaluations)."""
    setup = DropSetup(impacts=3)

    def features(x):
        r = simulate_drop(DropParams().replace(**dict(zip(PARAMS, x, strict=True))), setup)
        return jnp.stack([f(r) for f in FEATURES.values()])

    x0 = jnp.asarray(list(PARAMS.values()))
    jac = np.asarray(jax.jit(jax.jacrev(features))(x0))
    forward = jax.jit(features)
    fd = np.zeros_like(jac)
    for k, h in enumerate(1e-4 * np.asarray(x0)):
        step = jnp.zeros(len(PARAMS)).at[k].set(h)
        fd[:, k] = np.asarray(forward(x0 + step) - forward(x0 - step)) / (2 * h)
    return jac, fd, np.asarray(forward(x0))


@pytest.mark.parametrize("name", list(PARAMS))
@pytest.mark.parametrize("feature", list(FEATURES))
def test_gradients_match_central_finite_differences(derivatives, name, feature):
    """Tolerance: 2e-4 relative (the FD step is 1e-4 of the value; both in float64)."""
    jac, fd, value = derivatives
    i, k = list(FEATURES).index(feature), list(PARAMS).index(name)
    grad = float(jac[i, k])
    assert np.isfinite(grad)
    assert grad == pytest.approx(float(fd[i, k]),
                                 rel=2e-4, abs=1e-12 * abs(float(value[i]) / PARAMS[name]))


def test_changing_traced_parameters_does_not_recompile():
    traces = []

    @jax.jit
    def peak(p):
        traces.append(1)
        return simulate_drop(p, DropSetup(impacts=2)).peak_force

    first = peak(DropParams())
    for kw in ({"restitution": 0.5}, {"youngs_modulus": 50e9}, {"radius": 2e-3},
               {"drop_height": 0.02}):
        assert not np.allclose(np.asarray(peak(DropParams().replace(**kw))), np.asarray(first))
    assert len(traces) == 1


def test_gradient_has_no_nan_for_a_grazing_drop():
    # a drop from a tiny height: the contact is shallow, onset terms dominate
    g = jax.grad(lambda h: simulate_drop(DropParams(drop_height=h), DropSetup(impacts=2))
                 .peak_force.sum())(jnp.asarray(1e-7))
    assert np.isfinite(float(g)) and float(g) > 0


# ---------------------------------------------------------------- the plate on a sensor
SENSOR = DropSetup(impacts=2, sensor=True, steps_per_contact=2000)


def _record(result, t0, t1, n):
    t = np.linspace(t0, t1, n)
    return t, np.asarray(sample_force(result, t))


def test_sensor_force_keeps_the_contact_impulse_over_its_ringing():
    """The sensor's base takes the whole momentum the ball gives the plate (impulse balance of
    the plate, which starts and ends at rest): m (v_in + v_out) + m g t_contact."""
    p = DropParams(sensor_damping_ratio=0.1)
    r = simulate_drop_jit(p, SENSOR)
    t, f = _record(r, float(r.impact_time[0]) - 1e-6, float(r.impact_time[1]) - 1e-6, 2_000_001)
    m = sphere_mass(p.radius, p.density)
    expected = m * (r.v_in[0] + r.v_out[0]) + m * p.gravity * r.contact_duration[0]
    assert np.trapezoid(f, t) == pytest.approx(float(expected), rel=1e-6)


def test_sensor_rings_at_its_damped_frequency_and_decays_at_zeta_omega():
    p = DropParams(sensor_damping_ratio=0.05)
    r = simulate_drop_jit(p, SENSOR)
    start = float(r.impact_time[0] + r.grid_time[0, -1])
    t, f = _record(r, start, start + 400e-6, 400_001)
    up = np.flatnonzero((f[:-1] < 0) & (f[1:] >= 0))
    period = np.mean(np.diff(t[up]))
    omega = np.sqrt(p.sensor_stiffness / p.plate_mass)
    wd = omega * np.sqrt(1 - 0.05**2)
    assert 2 * np.pi / period == pytest.approx(wd, rel=1e-4)
    peaks = [np.max(np.abs(f[a:b])) for a, b in zip(up[:-1], up[1:], strict=True)]
    rate = -np.polyfit(t[up[:-1]], np.log(peaks), 1)[0]
    assert rate == pytest.approx(0.05 * omega, rel=2e-3)


def test_a_heavy_stiff_sensor_reads_the_contact_force():
    """A 10 kg plate on a 1 MHz sensor hardly moves: its reading is the rigid plate's force
    (to the quasi-static response's (f_contact / f_sensor)² ~ 1e-3)."""
    heavy = DropParams(plate_mass=10.0, sensor_stiffness=10.0 * (2 * np.pi * 1e6) ** 2,
                       sensor_damping_ratio=0.7)
    rs = simulate_drop_jit(heavy, SENSOR)
    r0 = simulate_drop_jit(heavy, DropSetup(impacts=2, steps_per_contact=2000))
    assert np.asarray(rs.restitution) == pytest.approx(np.asarray(r0.restitution), abs=1e-7)
    assert np.asarray(rs.peak_force) == pytest.approx(np.asarray(r0.peak_force), rel=2e-3)


def test_the_plate_keeps_energy_so_the_ball_rebounds_below_e():
    """With an undamped sensor and e ~ 1, the ball's lost energy is the plate's (½ m v² +
    ½ k y² after separation), and the ball's rebound ratio is below the material's e."""
    p = DropParams(restitution=1.0 - 1e-9, sensor_damping_ratio=0.0)
    r = simulate_drop_jit(p, DropSetup(impacts=1, sensor=True, steps_per_contact=8000))
    m = sphere_mass(p.radius, p.density)
    lost = 0.5 * m * (r.v_in[0] ** 2 - r.v_out[0] ** 2)
    y, v = np.asarray(r.ring[0])
    plate = 0.5 * p.plate_mass * v**2 + 0.5 * p.sensor_stiffness * y**2
    assert float(lost) == pytest.approx(float(plate), rel=1e-3)
    assert float(r.restitution[0]) < 1.0 - 1e-4


def test_linear_law_gives_each_impact_its_own_e():
    p = params_for_speed(0.44, restitution=0.6, restitution_slope=0.2)  # gravity ~ 0 in contact
    r = simulate_drop_jit(p, DropSetup(impacts=3, restitution_law="linear",
                                       steps_per_contact=4000))
    expected = 0.6 + 0.2 * np.asarray(r.v_in)
    assert np.asarray(r.v_in)[1:] == pytest.approx(np.asarray(r.v_out)[:-1], rel=1e-12)
    assert np.asarray(r.material_restitution) == pytest.approx(expected, abs=1e-12)
    assert np.asarray(r.restitution) == pytest.approx(expected, abs=2e-5)
