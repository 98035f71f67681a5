"""Contact intensities on the workpiece (diffdem.surface, diffdem.surface_maps): the patches'
forces add up to the rod's recorded force, one sphere thrown at the rod makes one impact on
its patch with the peak force and duration of an independent solve of that contact, the smooth
assignment is differentiable and agrees with finite differences, a resumed run tallies what
the uninterrupted run tallies, and bad input is one line with exit code 2."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffdem import driver, engine, surface_maps
from diffdem.cli import main
from diffdem.config import load_bowl_config
from diffdem.contact import hertz_stiffness
from diffdem.errors import InputError
from diffdem.integrate import Model, Params
from diffdem.materials import Material, effective_modulus, harmonic, sphere_mass
from diffdem.observables import summarise
from diffdem.restitution import damping_alpha
from diffdem.scenes import bowl
from diffdem.surface import HISTOGRAMS, Bins, Patches, Q
from diffdem.walls import SolidCylinder

SMALL = {("media", "count"): 150, ("rod", "bottom"): 0.004, ("run", "settle_time"): 0.02,
         ("run", "revolutions"): 0.08, ("run", "window_start"): 0.02,
         ("run", "window_end"): 0.08, ("surface", "map"): "on"}


@pytest.fixture(scope="module", params=["nearest", "smooth"])
def small(request):
    cfg = load_bowl_config(None, {**SMALL, ("surface", "assignment"): request.param})
    scene = bowl.scene(cfg)
    res = driver.run(scene)
    return scene, res, summarise(scene, res)


def test_the_patches_forces_add_up_to_the_rods_recorded_force(small):
    """Summed over every patch (side and cap), the impulse per window time is the mean force
    the records give (F_n, F_t, F_z of the summary), to rounding; the window's time is the
    records' in the window."""
    scene, res, summary = small
    m = surface_maps.maps(scene.tally, res["tally"])
    tot = surface_maps.totals(scene.tally, m, res["tally"])
    scale = math.sqrt(sum(summary[f"{k}_mean_N"] ** 2 for k in ("F_n", "F_t", "F_z")))
    for ours, theirs in (("force_along_N", "F_n"), ("force_radial_N", "F_t"),
                         ("force_z_N", "F_z")):
        assert abs(tot[ours] - summary[f"{theirs}_mean_N"]) < 1e-12 * scale
    t = summary["series"]["time_s"]
    lo, hi = summary["window_s"]
    in_window = np.sum((t >= lo) & (t <= hi))
    assert m["window_s"] == pytest.approx(in_window * scene.schedule.record_dt, rel=1e-12)
    assert scale > 0.01 and tot["impacts_per_s"] > 0  # the rod was pushed and hit


@pytest.mark.parametrize("walls", ["facets", "stl"])
def test_a_mesh_rod_is_mapped_by_its_triangles(tmp_path, walls):
    """A facet rod (surface.assignment = "facets") or an STL rod: its own triangles are the
    patches, each contact on the triangle it touches; their forces add up to the recorded
    mean force, and the files are written."""
    keys = {**SMALL, ("walls", "model"): "facets", ("walls", "rod_segments"): 12,
            ("surface", "assignment"): "facets"}
    cfg = load_bowl_config(None, keys)
    if walls == "stl":  # the same rod's triangles as an STL file (mm), the bowl as well
        from diffdem.io.stl import write_stl

        surf = bowl.scene(cfg).surfaces(0.0)
        write_stl(tmp_path / "bowl.stl", 1e3 * surf["bowl"])
        write_stl(tmp_path / "rod.stl", 1e3 * surf["rod"])
        keys = {k: v for k, v in keys.items() if k[0] != "walls" and k != ("surface",
                                                                          "assignment")}
        keys.update({("walls", "model"): "stl", ("walls", "stl_scale"): 0.001,
                     ("walls", "bowl_stl"): str(tmp_path / "bowl.stl"),
                     ("walls", "rod_stl"): str(tmp_path / "rod.stl")})
        cfg = load_bowl_config(None, keys)
    scene = bowl.scene(cfg)
    assert scene.tally.count == 3 * 12 and scene.tally.side_mask().sum() == 24
    res = driver.run(scene)
    summary = summarise(scene, res)
    m = surface_maps.maps(scene.tally, res["tally"])
    tot = surface_maps.totals(scene.tally, m, res["tally"])
    scale = abs(summary["F_n_mean_N"]) + abs(summary["F_z_mean_N"])
    assert abs(tot["force_along_N"] - summary["F_n_mean_N"]) < 1e-12 * scale
    assert abs(tot["force_z_N"] - summary["F_z_mean_N"]) < 1e-12 * scale
    assert tot["impacts_per_s"] > 0
    one = surface_maps.grouped(scene.tally, res["tally"], np.zeros(scene.tally.count, int))
    assert one["force_along_N"][0] == pytest.approx(tot["force_along_N"], rel=1e-12)
    from diffdem import outputs

    series = summary.pop("series")
    written = outputs.write_run(tmp_path / "o.h5", scene, res, summary, series, m)
    assert any(w.endswith("_surface.vtu") for w in written)
    assert surface_maps.read(tmp_path / "o.h5")[0].count == 36


def test_every_count_is_a_patch_of_the_rod_and_impacts_have_histograms(small):
    scene, res, _ = small
    sums = res["tally"]["sums"][-1]
    hist = res["tally"]["hist"]
    impacts = sums[:, Q["impacts"]]
    assert np.all(sums[:, Q["contact_time"]] >= 0) and np.all(impacts >= 0)
    assert sums[:, Q["touches"]].sum() >= impacts.sum() > 0
    # every impact counted at its first touch is in each first-touch histogram, on its patch
    for k in range(4):
        assert np.allclose(hist[:, k].sum(-1), impacts)
    # an impact's end histograms hold the impacts that ended (at most as many)
    assert np.all(hist[:, 4].sum(-1) <= impacts + 1e-9)


def test_one_sphere_thrown_at_a_facet_rod_is_one_impact_on_its_triangle():
    """A mesh rod lists a sphere once per triangle near it: the impact is counted once, on the
    triangle the sphere touches, whatever entry comes first in the list."""
    from diffdem.mesh import cylinder_mesh
    from diffdem.walls import Moving, Rotation

    r, R = 0.003, 0.005
    rod = Moving(cylinder_mesh(R, 0.0, 0.1, 24, 1, inside=False, cap_lower=True),
                 Rotation.make(0.0))
    params = Params.of([r], (Material(77e9, 0.19, 2656.0), Material(210e9, 0.30)),
                       [[0.86, 0.68], [0.68, 0.68]], [[0.34, 0.28], [0.28, 0.28]],
                       (0.0, 0.0, 0.0), (rod,))
    phi = math.radians(52.0)  # a facet's middle (its flats span 15 deg)
    radial = np.array([math.sin(phi), math.cos(phi)])
    x = np.array([[*((R + r + 2e-5) * radial), 0.05]])
    v = np.array([[*(-0.57 * radial), 0.0]])
    dt = 5e-8  # the flat lies 43 um inside the circle: ~110 us to the touch, ~20 us in it
    run = engine.setup(x, params, [0], [1], Model(dt=dt), velocity=v,
                       domain=((-0.02, -0.02, -0.01), (0.02, 0.02, 0.11)))
    corners = np.asarray(rod.mesh.triangle_corners, float)
    bins = tuple(Bins(0.0, 2.0, 20) for _ in range(3)) + (
        Bins(1e-9, 1e-2, 20, True), Bins(1.0, 1e4, 20, True), Bins(1e-6, 1e-3, 20, True))
    patches = Patches(wall=0, center=(0.0, 0.0), forward=(0.0, 1.0), radius=R, bottom=0.0,
                      top=0.1, angles=24, heights=20, rings=2, impact_speed=0.05,
                      record_dt=dt, bins=bins, facets=tuple(corners.reshape(-1).tolist()))
    run = engine.tallying(run, patches, (0.0, 1.0))
    out, _, _ = engine.advance(run, params, 4000, 1, particles=False)
    sums = np.asarray(out.tally.sums[0])
    hit = np.flatnonzero(sums[:, Q["impacts"]])
    assert sums[:, Q["impacts"]].sum() == 1 and len(hit) == 1
    angle, _ = patches.centres()
    assert abs(angle[hit[0]] - 52.0) < 7.5 and patches.side_mask()[hit[0]]
    assert not bool(out.tally.touching[0]) and float(out.tally.lasted[0]) > 0


def _one_sphere(v_n: float, v_t: float, phi_deg: float, z: float, smooth=False):
    """One ceramic sphere thrown at a steel rod standing still (no gravity) at a normal speed
    ``v_n`` and a tangential (horizontal) one ``v_t``, at angle ``phi_deg`` from the patches'
    front and height ``z``: (tally after the contact, patches, the contact's Hertz inputs)."""
    r, R = 0.003, 0.005
    ceramic = Material(77e9, 0.19, 2656.0, name="ceramic")
    steel = Material(210e9, 0.30, name="steel")
    rod = SolidCylinder.make(R, 0.0, 0.1)
    e = 0.68
    params = Params.of([r], (ceramic, steel), [[0.86, e], [e, e]], [[0.34, 0.28], [0.28, 0.28]],
                       (0.0, 0.0, 0.0), (rod,))
    phi = math.radians(phi_deg)
    fwd, out = np.array([0.0, 1.0]), np.array([1.0, 0.0])
    radial = math.cos(phi) * fwd + math.sin(phi) * out  # outward from the axis at phi
    tangent = np.array([-radial[1], radial[0]])
    gap = 2e-5
    x = np.array([[*((R + r + gap) * radial), z]])
    v = np.array([[*(-v_n * radial + v_t * tangent), 0.0]])
    e_eq = float(effective_modulus(77e9, 0.19, 210e9, 0.30))
    m = float(sphere_mass(r, 2656.0))
    kn = float(hertz_stiffness(e_eq, float(harmonic(r, R))))
    t_c = 3.22 * (m**2 / (kn**2 * v_n)) ** 0.2
    dt = t_c / 1000
    run = engine.setup(x, params, [0], [1], Model(dt=dt), velocity=v,
                       domain=((-0.02, -0.02, -0.01), (0.02, 0.02, 0.11)))
    bins = (Bins(0.0, 2.0, 40), Bins(0.0, 2.0, 40), Bins(0.0, 90.0, 40),
            Bins(1e-9, 1e-2, 40, True), Bins(1.0, 1e4, 40, True), Bins(1e-6, 1e-3, 40, True))
    patches = Patches(wall=0, center=(0.0, 0.0), forward=(0.0, 1.0), radius=R, bottom=0.0,
                      top=0.1, angles=24, heights=20, rings=2, impact_speed=0.05,
                      record_dt=dt, bins=bins, smooth=smooth)
    run = engine.tallying(run, patches, (0.0, 1.0))
    steps = int((gap / v_n + 1.5 * t_c) / dt)
    out_run, _, _ = engine.advance(run, params, steps, 1, particles=False)
    alpha = float(damping_alpha(jnp.asarray(e), "allow"))
    return out_run.tally, patches, (m, kn, alpha, dt)


def _independent_impact(m, kn, alpha, v_n):
    """(peak normal force, duration) of m x'' = -kn x^1.5 - c x^0.25 x', x(0) = 0, x'(0) = v_n
    with c = alpha sqrt(m kn), by scipy's DOP853 (the contact law written out apart)."""
    from scipy.integrate import solve_ivp

    c = alpha * math.sqrt(m * kn)

    def force(x, u):
        xp = max(x, 0.0)
        return kn * xp**1.5 + c * xp**0.25 * u

    def rhs(_, y):
        return [y[1], -force(y[0], y[1]) / m]

    def out(_, y):
        return y[0]

    out.terminal, out.direction = True, -1
    t_scale = (m**2 / (kn**2 * v_n)) ** 0.2
    sol = solve_ivp(rhs, (0.0, 100 * t_scale), [1e-15, v_n], method="DOP853", rtol=1e-11,
                    atol=1e-18, events=out, dense_output=True, max_step=t_scale / 200)
    t = np.linspace(0.0, sol.t_events[0][0], 20001)
    y = sol.sol(t)
    return float(max(force(a, b) for a, b in zip(*y, strict=True))), float(sol.t_events[0][0])


@pytest.mark.parametrize("phi, v_n, v_t", [(67.5, 0.57, 0.1), (202.5, 1.07, 0.0)])
def test_one_sphere_thrown_at_the_rod_is_one_impact_on_its_patch(phi, v_n, v_t):
    """One impact on the patch at (phi, 50 mm), none elsewhere; its first-touch speed in the
    right bin; its peak force and duration those of an independent solve of the same normal
    contact (Hertz with Tsuji damping, the rod's curvature in R_eq) to 0.5 %."""
    tally, patches, (m, kn, alpha, dt) = _one_sphere(v_n, v_t, phi, 0.05)
    sums = np.asarray(tally.sums[0])
    a, h = int(phi // 15), int(0.05 // 0.005)
    k = a * patches.heights + h
    assert sums[:, Q["impacts"]].sum() == 1 and sums[k, Q["impacts"]] == 1
    assert sums[k, Q["impact_speed"]] == pytest.approx(v_n, rel=2e-3)
    hist = np.asarray(tally.hist[:patches.count])
    assert hist[k, HISTOGRAMS.index("normal_speed"), int(v_n / 2.0 * 40)] == 1
    angle = math.degrees(math.atan2(v_t, v_n))
    assert hist[k, HISTOGRAMS.index("angle"), int(angle / 90.0 * 40)] == 1
    assert np.all(hist.sum(-1)[np.arange(len(hist)) != k] == 0)
    peak, duration = _independent_impact(m, kn, alpha, v_n)
    assert float(tally.peak[0]) == pytest.approx(peak, rel=5e-3)
    assert float(tally.lasted[0]) == pytest.approx(duration, rel=5e-3)
    assert abs(float(tally.lasted[0]) - duration) < 2 * dt
    assert not bool(tally.touching[0])  # it left


def test_smooth_assignment_shares_a_contact_and_is_differentiable():
    """Smooth weights: four patches, summing to one; a statistic of the map has the derivative
    its central differences give with respect to the contact's position."""
    bins = tuple(Bins(0.0, 1.0, 8) for _ in range(6))
    p = Patches(wall=0, center=(0.0, 0.0), forward=(0.0, 1.0), radius=0.005, bottom=0.0,
                top=0.05, angles=12, heights=10, rings=2, impact_speed=0.05, record_dt=1e-4,
                bins=bins, smooth=True)

    def spread(z):  # the spread of one contact's weight over the heights: smooth in z
        point = jnp.array([[0.005 * math.sin(0.3), 0.005 * math.cos(0.3), z]])
        where, w = p.assign(point, jnp.array([[1.0, 0.0, 0.0]]))
        heights = jnp.zeros(p.count).at[where[0]].add(w[0])
        idx = jnp.arange(p.count) % p.heights
        return jnp.sum(heights * (idx - 3.0) ** 2)

    where, w = p.assign(jnp.array([[0.0, 0.005, 0.0123]]), jnp.array([[0.0, 1.0, 0.0]]))
    assert np.isclose(float(w.sum()), 1.0) and len(set(np.asarray(where[0]).tolist())) == 4
    z, h = 0.0173, 1e-7
    fd = (spread(z + h) - spread(z - h)) / (2 * h)
    assert float(jax.grad(spread)(z)) == pytest.approx(float(fd), rel=1e-6)
    assert float(jax.grad(spread)(z)) != 0.0


def test_a_resumed_run_tallies_what_the_uninterrupted_run_tallies(small, tmp_path):
    scene, res, _ = small
    resume = tmp_path / "run.resume"
    with pytest.raises(KeyboardInterrupt):
        driver.run(scene, resume_file=resume, stop_after=5)
    again = driver.run(scene, resume_file=resume)
    np.testing.assert_array_equal(again["tally"]["sums"], res["tally"]["sums"])
    np.testing.assert_array_equal(again["tally"]["hist"], res["tally"]["hist"])


def test_a_resumed_map_refuses_a_window_moved_before_where_it_stands(tmp_path):
    cfg = load_bowl_config(None, SMALL)
    resume = tmp_path / "run.resume"
    with pytest.raises(KeyboardInterrupt):
        driver.run(bowl.scene(cfg), resume_file=resume, stop_after=9)  # past the window start
    moved = load_bowl_config(None, {**SMALL, ("run", "window_start"): 0.01})
    with pytest.raises(InputError, match="has tallied the window"):
        driver.run(bowl.scene(moved), resume_file=resume)
    assert resume.is_file()


def test_a_finished_map_extended_is_the_longer_runs_map(tmp_path):
    """A finished run asked for more revolutions continues from its resume file, its window's
    end moved on: the map is the one the longer run makes in one go."""
    resume = tmp_path / "run.resume"
    driver.run(bowl.scene(load_bowl_config(None, SMALL)), resume_file=resume)
    longer = {**SMALL, ("run", "revolutions"): 0.1, ("run", "window_end"): 0.1}
    extended = driver.run(bowl.scene(load_bowl_config(None, longer)), resume_file=resume)
    direct = driver.run(bowl.scene(load_bowl_config(None, longer)))
    # what the first run tallied past its window's end joined the window (added in another
    # order: to rounding)
    np.testing.assert_allclose(extended["tally"]["sums"][-1], direct["tally"]["sums"][-1],
                               rtol=1e-12, atol=1e-300)
    np.testing.assert_array_equal(extended["tally"]["hist"], direct["tally"]["hist"])


def test_the_surface_defaults_are_the_convergence_studys_choice():
    """calibration/surface/convergence.py chose the patches and the threshold from the paper's
    bowl; the [surface] defaults are its choice (a changed default needs the study again)."""
    import json
    from pathlib import Path

    doc = json.loads((Path(__file__).parents[1] / "calibration/surface/convergence.json")
                     .read_text())
    keys = bowl.BOWL_TABLES["surface"]
    assert doc["defaults_are_chosen"]
    assert doc["chosen_patches"]["angle_deg"] == pytest.approx(360 / keys["angle_bins"].default)
    assert doc["chosen_patches"]["height_mm"] == pytest.approx(1e3 * keys["height_step"].default)
    assert doc["chosen_threshold_m_s"] == pytest.approx(keys["impact_speed"].default)


def test_the_command_writes_the_maps(tmp_path, capsys):
    cfg = tmp_path / "small.toml"
    cfg.write_text("[media]\ncount = 150\n[rod]\nbottom = 0.004\n[run]\nsettle_time = 0.02\n"
                   "revolutions = 0.08\nwindow_start = 0.02\nwindow_end = 0.08\n")
    out = tmp_path / "o.h5"
    assert main(["bowl", str(cfg), "--surface-map", "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "rod surface" in text
    for name in ("o_surface.vtu", "o_surface.png", "o_impacts.png"):
        assert (tmp_path / name).stat().st_size > 1000
    import h5py

    with h5py.File(out) as fh:
        stress = np.asarray(fh["surface/normal_stress_Pa"])
    assert stress.shape == (24 * 23 + 48,)
    patches, tally, replicas = surface_maps.read(out)  # the file holds the raw tally too
    np.testing.assert_allclose(surface_maps.maps(patches, tally, replicas)["normal_stress_Pa"],
                               stress, rtol=1e-13, atol=0.0)


def test_finer_patches_merged_are_the_coarser_patches_tally(small):
    """A run with the patches halved in angle and height and the cap's rings doubled,
    merged back (surface_maps.coarsened), tallies what the default patches tally."""
    scene, res, _ = small
    if scene.tally.smooth:
        pytest.skip("the smooth weights of finer patches are not those of coarser ones")
    span = 0.115 - 0.004
    cfg = load_bowl_config(None, {**SMALL, ("surface", "angle_bins"): 48,
                                  ("surface", "height_step"): span / 46 * (1 + 1e-9),
                                  ("surface", "cap_rings"): 4})
    fine = bowl.scene(cfg)
    assert (fine.tally.angles, fine.tally.heights, fine.tally.rings) == (48, 46, 4)
    merged, tally = surface_maps.coarsened(fine.tally, driver.run(fine)["tally"], 2, 2, 2)
    assert merged.count == scene.tally.count
    np.testing.assert_allclose(tally["sums"], res["tally"]["sums"], rtol=1e-11, atol=1e-300)
    np.testing.assert_array_equal(tally["hist"], res["tally"]["hist"])


@pytest.mark.parametrize("toml, needle", [
    ("[surface]\nmap = \"on\"\nprobe_height = 0.2\n", "surface.probe_height = 0.2 m"),
    ("[surface]\nmap = \"yes\"\n", "surface.map must be one of"),
    ("[surface]\nangle_bins = 2\n", "surface.angle_bins must be >= 4"),
    ("[surface]\nmap = \"on\"\nassignment = \"facets\"\n", "needs walls.model"),
    ("[surface]\nmap = \"on\"\nheight_step = 0.000005\n", "patches on the rod"),
    ("[surface]\nmap = \"on\"\nhistogram_bins = 1000\nheight_step = 0.0005\n",
     "histogram cells"),
])
def test_bad_surface_input_is_one_line_and_exit_2(tmp_path, capsys, toml, needle):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(toml)
    assert main(["bowl", str(cfg), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
