"""Walls: facets vs analytic walls, cylinders, moving walls, wall force/torque, STL input."""

import functools
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffdem import engine
from diffdem.contact import hertz_stiffness
from diffdem.errors import InputError
from diffdem.integrate import (
    Model,
    Params,
    compute_forces,
    initial_state,
    make_layout,
    rollout,
)
from diffdem.io.stl import write_stl
from diffdem.materials import effective_modulus
from diffdem.mesh import Mesh, cylinder_mesh, load_stl, rectangle
from diffdem.walls import (
    Cylinder,
    Disc,
    Moving,
    Plane,
    Rotation,
    SolidCylinder,
    Translation,
)

R = 3e-3
E_BALL, NU_BALL, RHO = 7.7e8, 0.19, 2656.0
E_WALL, NU_WALL = 2.1e9, 0.30
MU = 0.28


def _params(radius, walls, gravity=(0.0, 0.0, -9.81), mu=MU):
    n = len(radius)
    return Params(jnp.asarray(radius, dtype=float), jnp.array([E_BALL, E_WALL]),
                  jnp.array([NU_BALL, NU_WALL]), jnp.array([RHO, 7610.0]),
                  jnp.array([[0.86, 0.68], [0.68, 0.68]]), jnp.full((2, 2), mu),
                  jnp.asarray(gravity, dtype=float), tuple(walls)), np.zeros(n, int)


def _forces(x, v, w, walls, radius=R, t=0.0):
    """Forces of one step on independent spheres (no sphere-sphere pairs); a mesh wall lists
    every (particle, triangle) combination."""
    x = np.atleast_2d(x)
    n = len(x)
    r = np.full(n, radius)
    params, mats = _params(r, walls)
    wall_pairs, listed_spring = [], []
    for wall in walls:
        if wall.mesh is not None:
            t_count = wall.mesh.topology.n_triangles
            p = np.repeat(np.arange(n, dtype=np.int32), t_count)
            tri = np.tile(np.arange(t_count, dtype=np.int32), n)
            wall_pairs.append((jnp.asarray(p), jnp.asarray(tri)))
            listed_spring.append(jnp.zeros((len(p), 3)))
        else:
            wall_pairs.append(None)
            listed_spring.append(None)
    layout = make_layout(mats, [1] * len(walls), pairs=(np.zeros(0, np.int32),) * 2,
                         wall_pairs=wall_pairs)
    s = initial_state(x, v, w, n_pairs=0, n_walls=len(walls))
    s = replace(s, listed_spring=tuple(listed_spring), time=jnp.asarray(t))
    return _jit_forces(s, params, layout, Model(dt=1e-6))


_jit_forces = jax.jit(compute_forces, static_argnums=3)


def _flat_points(mesh_h):
    """Sphere centres over faces, shared edges (axis-parallel and diagonal) and vertices of
    valence 4 and 8 of ``rectangle`` with cell ``mesh_h`` starting at the origin."""
    h = mesh_h
    pts = [(0.3 * h, 0.6 * h), (1.5 * h, 1.0 * h), (1.0 * h, 1.5 * h), (0.5 * h, 0.5 * h),
           (2.5 * h, 2.5 * h), (1.0 * h, 1.0 * h), (2.0 * h, 1.0 * h), (1.0 * h, 2.0 * h),
           (2.0 * h, 2.0 * h), (1.0 * h + 1e-14, 1.0 * h)]
    rng = np.random.default_rng(0)
    pts += [tuple(p) for p in rng.uniform(0.2 * h, 3.8 * h, (20, 2))]
    return np.array(pts)


@pytest.mark.parametrize("jitter", [0.0, 0.2])
def test_sphere_on_triangulated_flat_gets_the_plane_force(jitter):
    h = 0.01
    mesh = rectangle((0.0, 0.0), (4 * h, 4 * h), 4, 4, jitter=jitter)
    xy = _flat_points(h)
    delta = 2e-5
    x = np.column_stack([xy, np.full(len(xy), R - delta)])
    rng = np.random.default_rng(1)
    v = rng.normal(0, 0.05, x.shape)
    w = rng.normal(0, 20.0, x.shape)
    f_mesh = _forces(x, v, w, (mesh,))
    f_plane = _forces(x, v, w, (Plane.make(),))
    # (one centre lies 1e-14 m off a vertex, inside the tie band: its contact point snaps to
    # the vertex, which tilts the normal by ~1e-11 rad)
    np.testing.assert_allclose(np.asarray(f_mesh.force), np.asarray(f_plane.force), rtol=1e-9,
                               atol=1e-14)
    np.testing.assert_allclose(np.asarray(f_mesh.torque), np.asarray(f_plane.torque), rtol=1e-9,
                               atol=1e-14)
    np.testing.assert_allclose(np.asarray(f_mesh.wall_force), np.asarray(f_plane.wall_force),
                               rtol=1e-10)
    np.testing.assert_allclose(np.asarray(f_mesh.wall_torque), np.asarray(f_plane.wall_torque),
                               rtol=1e-9, atol=1e-16)
    assert np.all(np.asarray(f_plane.force[:, 2]) > 0)


_listed = jax.jit(lambda mesh, *a: mesh.contact_listed(*a))


def test_flat_mesh_counts_each_contact_once_at_every_feature():
    mesh = rectangle((0.0, 0.0), (1.0, 1.0), 4, 4)
    t = mesh.topology.n_triangles
    xs = [(0.25, 0.25), (0.5, 0.5), (0.25, 0.5), (0.5, 0.25), (0.375, 0.375), (0.5, 0.6),
          (0.0, 0.0), (1.0, 0.5), (0.5 + 1e-12, 0.5 - 1e-12)]
    for x, y in xs:
        p = jnp.tile(jnp.array([[x, y, 0.01]]), (t, 1))
        wc = _listed(mesh, p, jnp.full(t, 0.3), jnp.arange(t), 0.0)
        d = np.asarray(wc.delta)
        assert (d > 0).sum() == 1, (x, y)
        assert d[d > 0][0] == pytest.approx(0.29, rel=1e-12)


def test_convex_edge_of_a_box_gives_one_rounded_contact():
    # a cube: a sphere off an edge or corner touches that edge/vertex once
    v = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], float)
    faces = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    tris = np.array([t for a, b, c, d in faces for t in ((a, b, c), (a, c, d))])
    cube = Mesh.from_triangles(v, tris)
    t = cube.topology.n_triangles
    for p, nearest in (((1.1, 0.5, 1.1), (1, 0.5, 1)), ((1.1, 1.1, 1.1), (1, 1, 1)),
                       ((0.5, 0.5, 1.1), (0.5, 0.5, 1)), ((0.3, -0.1, 0.7), (0.3, 0, 0.7))):
        pp = jnp.tile(jnp.asarray([p], dtype=float), (t, 1))
        wc = _listed(cube, pp, jnp.full(t, 0.2), jnp.arange(t), 0.0)
        d = np.asarray(wc.delta)
        assert (d > 0).sum() == 1, p
        gap = np.linalg.norm(np.subtract(p, nearest))
        assert d[d > 0][0] == pytest.approx(0.2 - gap, rel=1e-12)
        k = int(np.argmax(d))
        np.testing.assert_allclose(np.asarray(wc.normal[k]), np.subtract(p, nearest) / gap,
                                   atol=1e-12)


def _flat_hertz(delta, radius=R):
    e_eq = effective_modulus(E_BALL, NU_BALL, E_WALL, NU_WALL)
    return float(hertz_stiffness(e_eq, radius)) * np.maximum(delta, 0.0) ** 1.5


def test_tessellated_bowl_wall_matches_analytic_within_tessellation_error():
    big_r, segments = 0.05, 96
    sag = big_r * (1 - np.cos(np.pi / segments))
    mesh = cylinder_mesh(big_r, 0.0, 0.1, segments, rings=4, inside=True)
    ang = np.linspace(0, 2 * np.pi, 23, endpoint=False) + 0.013
    ang = np.concatenate([ang, 2 * np.pi * np.arange(4) / segments])  # over vertices too
    delta = 1e-4
    rho = big_r - R + delta
    x = np.column_stack([rho * np.cos(ang), rho * np.sin(ang), np.linspace(0.01, 0.09, len(ang))])
    zeros = np.zeros_like(x)
    f_mesh = np.asarray(_forces(x, zeros, zeros, (mesh,)).force)
    cyl = Cylinder.make(big_r, inside=True, hertz_curvature=False)
    f_cyl = np.asarray(_forces(x, zeros, zeros, (cyl,)).force)
    radial = np.column_stack([x[:, :2] / rho, np.zeros(len(x))])
    np.testing.assert_allclose(f_cyl, -_flat_hertz(delta) * radial, rtol=1e-9, atol=1e-12)
    mag = np.linalg.norm(f_mesh, axis=1)
    assert np.all(mag >= _flat_hertz(delta) * (1 - 1e-9))  # facets lie inside the circle
    assert np.all(mag <= _flat_hertz(delta + sag) * (1 + 1e-9))  # by at most the sagitta
    cosang = np.sum(f_mesh * f_cyl, 1) / (mag * np.linalg.norm(f_cyl, axis=1))
    assert np.all(cosang >= np.cos(np.pi / segments) - 1e-12)
    # the physical (curved) Hertz contact is stiffer for a concave wall: R_eq = 1/(1/r - 1/R)
    f_curved = np.asarray(_forces(x, zeros, zeros, (Cylinder.make(big_r, inside=True),)).force)
    ratio = np.linalg.norm(f_curved, axis=1) / np.linalg.norm(f_cyl, axis=1)
    np.testing.assert_allclose(ratio, np.sqrt(1 / (1 / R - 1 / big_r) / R), rtol=1e-9)


def test_tessellated_rod_with_cap_matches_solid_cylinder():
    rod_r, segments = 5e-3, 64
    sag = rod_r * (1 - np.cos(np.pi / segments))
    mesh = cylinder_mesh(rod_r, 0.015, 0.115, segments, inside=False, cap_lower=True)
    solid = SolidCylinder.make(rod_r, 0.015, 0.115, hertz_curvature=False)
    delta = 3e-5
    ang = np.linspace(0, 2 * np.pi, 17, endpoint=False) + 0.1
    side = np.column_stack([(rod_r + R - delta) * np.cos(ang), (rod_r + R - delta) * np.sin(ang),
                            np.full(len(ang), 0.05)])
    cap = np.array([[0.0, 0.0, 0.015 - R + delta], [1e-3, 2e-3, 0.015 - R + delta],
                    [rod_r * np.cos(0.3) * 0.7, rod_r * np.sin(0.3) * 0.7, 0.015 - R + delta]])
    x = np.concatenate([side, cap])
    zeros = np.zeros_like(x)
    f_mesh = np.asarray(_forces(x, zeros, zeros, (mesh,)).force)
    f_solid = np.asarray(_forces(x, zeros, zeros, (solid,)).force)
    mag_m, mag_s = np.linalg.norm(f_mesh, axis=1), np.linalg.norm(f_solid, axis=1)
    ns = len(side)
    np.testing.assert_allclose(mag_s[:ns], _flat_hertz(delta), rtol=1e-9)
    assert np.all(mag_m[:ns] <= mag_s[:ns] * (1 + 1e-9))  # facets inside the circle
    assert np.all(mag_m[:ns] >= _flat_hertz(delta - sag) * (1 - 1e-9))
    # the flat cap (a triangle fan with a 64-valent centre vertex) is exact
    np.testing.assert_allclose(f_mesh[ns:], f_solid[ns:], rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(f_solid[ns:, 2], -_flat_hertz(delta), rtol=1e-9)


def test_solid_cylinder_rim_and_disc_are_single_rounded_contacts():
    solid = SolidCylinder.make(5e-3, 0.0, 0.1)
    disc = Disc.make(5e-3)
    g = 1e-3
    # off the rim at 45 degrees: distance to the rim circle
    p = np.array([[5e-3 + g / np.sqrt(2), 0.0, -g / np.sqrt(2)]])
    for wall in (solid, disc):
        wc = wall.contact(jnp.asarray(p), jnp.array([2e-3]), 0.0)
        assert float(wc.delta[0]) == pytest.approx(2e-3 - g, rel=1e-12)
        np.testing.assert_allclose(np.asarray(wc.normal[0]), [1 / np.sqrt(2), 0, -1 / np.sqrt(2)],
                                   atol=1e-12)
    wc = solid.contact(jnp.array([[7e-3, 0.0, 0.05]]), jnp.array([2.5e-3]), 0.0)
    assert float(wc.delta[0]) == pytest.approx(0.5e-3) and float(wc.wall_radius[0]) == 5e-3


def test_rotating_wall_surface_velocity_is_exact_and_corotating_sphere_feels_no_shear():
    omega, c, t = 7.0, np.array([0.01, -0.02, 0.0]), 0.37
    rot = Rotation.make(omega, center=c, axis=(0, 0, 1), start_time=0.1)
    # a paddle: the plane x = 0.04 of the body frame, facing -x
    paddle = Moving(Plane.make(point=(0.04, 0, 0), normal=(-1, 0, 0)), rot)
    angle = omega * (t - 0.1)
    ca, sa = np.cos(angle), np.sin(angle)
    body_pts = np.array([[0.04 - R + 1e-5, 0.003, 0.01], [0.04 - R + 2e-5, -0.01, -0.004]])
    x = (body_pts - c) @ np.array([[ca, sa, 0], [-sa, ca, 0], [0, 0, 1]]) + c
    wc = paddle.contact(jnp.asarray(x), jnp.full(2, R), t)
    n_lab = np.array([-ca, -sa, 0.0])
    np.testing.assert_allclose(np.asarray(wc.normal), np.tile(n_lab, (2, 1)), atol=1e-14)
    np.testing.assert_allclose(np.asarray(wc.delta), [1e-5, 2e-5], rtol=1e-9)
    q = x - (R - 0.5 * np.asarray(wc.delta))[:, None] * n_lab
    expect = np.cross([0, 0, omega], q - c)
    np.testing.assert_allclose(np.asarray(wc.point_velocity), np.asarray(expect), rtol=1e-13,
                               atol=1e-16)
    # before the start time the paddle is at rest
    assert np.all(np.asarray(paddle.contact(jnp.asarray(x), jnp.full(2, R), 0.05).point_velocity)
                  == 0.0)
    # a sphere moving rigidly with the paddle: zero relative velocity -> pure elastic force
    v = np.cross([0, 0, omega], x - c)
    w = np.tile([0, 0, omega], (2, 1))
    f = _forces(x, v, w, (paddle,), t=t)
    f_rest = _forces(body_pts, np.zeros_like(x), np.zeros_like(x),
                     (Plane.make(point=(0.04, 0, 0), normal=(-1, 0, 0)),))
    fn = np.asarray(f.force) @ n_lab
    np.testing.assert_allclose(fn, np.asarray(f_rest.force)[:, 0] * -1, rtol=1e-9)
    tangential = np.asarray(f.force) - fn[:, None] * n_lab
    assert np.max(np.abs(tangential)) < 1e-12 * np.max(np.abs(fn))
    assert np.max(np.abs(np.asarray(f.torque))) < 1e-15


def test_wall_torque_is_the_moment_of_the_contact_forces():
    x = np.array([[0.01, 0.02, R - 1e-5], [-0.03, 0.005, R - 2e-5]])
    v = np.array([[0.1, 0.0, -0.1], [0.0, -0.2, 0.0]])
    f = _forces(x, v, np.zeros_like(x), (Plane.make(),))
    fw = -np.asarray(f.force)
    delta = np.array([1e-5, 2e-5])
    q = x - (R - 0.5 * delta)[:, None] * [0, 0, 1]
    np.testing.assert_allclose(np.asarray(f.wall_torque[0]), np.sum(np.cross(q, fw), 0), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(f.wall_force[0]), np.asarray(fw.sum(0)), rtol=1e-12)


def _settled_on(walls, gravity, n_steps, dt=2e-6, skin=1e-4, x0=(0.0, 0.0), records=10,
                velocity=(0.0, 0.0, 0.0)):
    params, mats = _params([R], walls, gravity)
    e_eq = effective_modulus(E_BALL, NU_BALL, E_WALL, NU_WALL)
    m = RHO * 4 / 3 * np.pi * R**3
    g_n = -gravity[2]
    d_eq = (m * g_n / float(hertz_stiffness(e_eq, R))) ** (2 / 3)
    x = np.array([[x0[0], x0[1], R - d_eq]])
    run = engine.setup(x, params, mats, [1] * len(walls), Model(dt=dt), skin=skin,
                       velocity=np.array([velocity]))
    run, rec = engine.simulate(run, params, records, n_steps // records)
    return run.state, run.nbrs, rec, m


def test_sphere_on_translating_plate_is_carried_by_friction():
    """Belt at V under a sphere at rest: it slides with a = mu g until it rolls at 2V/7
    (angular momentum about the contact line is conserved), at t* = 2V / (7 mu g)."""
    big_v, g = 0.1, 9.81
    plate = Moving(Plane.make(), Translation.make((big_v, 0.0, 0.0)))
    t_star = 2 * big_v / (7 * MU * g)
    s, _, rec, _ = _settled_on((plate,), (0.0, 0.0, -g), 12000, records=24)
    vx = rec.velocity[:, 0, 0]
    early = rec.time < 0.8 * t_star
    np.testing.assert_allclose(vx[early], MU * g * rec.time[early], rtol=0.03)
    late = rec.time > 1.3 * t_star
    assert late.sum() >= 3
    np.testing.assert_allclose(vx[late], 2 * big_v / 7, rtol=0.01)
    np.testing.assert_allclose(rec.spin[late, 0, 1], -5 * big_v / (7 * R), rtol=0.01)
    assert np.all(rec.wall_force_mean[late, 0, 0] < 1e-6)  # rolling: no more friction


def test_sphere_rolling_down_a_facet_incline_keeps_its_spring_across_relisting():
    """Rolling down a 20 degree incline, the contact sticks with |F_t| = 2/7 m g sin(theta) and
    the sphere accelerates at 5/7 g sin(theta). On a mesh of 0.08 mm triangles with a tiny skin,
    the sphere changes triangle and is re-listed many times: same motion as on the plane."""
    th = np.deg2rad(20.0)
    g = 9.81 * np.array([np.sin(th), 0.0, -np.cos(th)])
    h = 0.08e-3
    mesh = rectangle((-0.6e-3, -0.4e-3), (1.0e-3, 0.4e-3), 20, 10, jitter=0.15)
    n_steps = 8000
    s_p, _, rec_p, m = _settled_on((Plane.make(),), g, n_steps, skin=1e-6)
    s_m, nbrs, rec_m, _ = _settled_on((mesh,), g, n_steps, skin=1e-6)
    assert int(nbrs.builds) > 20
    travelled = float(s_m.position[0, 0])
    assert travelled > 3 * h  # crossed several triangles
    np.testing.assert_allclose(rec_m.position, rec_p.position, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rec_m.velocity, rec_p.velocity, rtol=0, atol=1e-10)
    np.testing.assert_allclose(rec_m.wall_force_mean, rec_p.wall_force_mean, rtol=1e-7,
                               atol=1e-12)
    a = np.polyfit(rec_m.time[2:], rec_m.velocity[2:, 0, 0], 1)[0]
    assert a == pytest.approx(5 / 7 * 9.81 * np.sin(th), rel=0.01)
    ft = rec_m.wall_force_mean[2:, 0, 0]  # friction on the sphere is up the slope
    np.testing.assert_allclose(ft, 2 / 7 * m * 9.81 * np.sin(th), rtol=0.02)


def test_stl_ascii_and_binary_round_trip(tmp_path):
    mesh = cylinder_mesh(0.05, 0.0, 0.1, 24, rings=2, inside=True, cap_lower=True)
    for binary in (True, False):
        path = tmp_path / f"bowl_{binary}.stl"
        write_stl(path, mesh, binary=binary)
        back = load_stl(path)
        assert back.topology.n_triangles == mesh.topology.n_triangles
        np.testing.assert_allclose(np.sort(back.triangle_corners.reshape(-1, 3), 0),
                                   np.sort(mesh.triangle_corners.reshape(-1, 3), 0),
                                   atol=1e-8 if binary else 1e-15)
        # shared vertices were welded: the fan centre has 24 incident edges
        k_back = back.topology.vertex_edges.array.shape[1]
        assert k_back == mesh.topology.vertex_edges.array.shape[1]
    mm = load_stl(tmp_path / "bowl_False.stl", scale=1e-3)
    assert float(jnp.max(mm.vertices)) == pytest.approx(1e-4)


def test_bad_mesh_inputs_raise_input_error(tmp_path):
    junk = tmp_path / "junk.stl"
    junk.write_text("this is not a mesh\n1 2 3\n")
    with pytest.raises(InputError, match="not an STL file"):
        load_stl(junk)
    png = tmp_path / "img.stl"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(200))
    with pytest.raises(InputError, match="not an STL file"):
        load_stl(png)
    with pytest.raises(InputError, match="cannot read"):
        load_stl(tmp_path / "missing.stl")
    with pytest.raises(InputError, match="degenerate"):
        Mesh.from_triangles([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]], [[0, 1, 2], [0, 1, 3]])
    bad = tmp_path / "short.stl"
    bad.write_text("solid x\n facet normal 0 0 1\n outer loop\n vertex 0 0 0\n vertex 1 0 0\n"
                   " endloop\n endfacet\nendsolid x\n")
    with pytest.raises(InputError, match="multiple of 3"):
        load_stl(bad)


@pytest.mark.slow  # ~8 s; an extra: gradients w.r.t. wall kinematics
def test_gradient_reaches_wall_kinematics():
    """d(force on a rotating paddle)/d(omega) through the contact velocity, vs finite
    differences."""
    def tangential_force(omega):
        rot = Rotation.make(0.0, axis=(0, 0, 1))
        rot = replace(rot, omega=omega)
        paddle = Moving(Plane.make(point=(0.04, 0, 0), normal=(-1, 0, 0)), rot)
        params, mats = _params([R], (paddle,))
        layout = make_layout(mats, [1])
        s = initial_state([[0.04 - R + 1e-5, 0.0, 0.0]], n_walls=1)
        s, _ = rollout(s, params, layout, Model(dt=1e-6), 2, 10)
        return s.velocity[0, 1]

    w0 = 3.0
    vg = jax.jit(jax.value_and_grad(tangential_force))
    g = vg(w0)[1]
    h = 1e-4
    fd = (vg(w0 + h)[0] - vg(w0 - h)[0]) / (2 * h)
    assert float(g) == pytest.approx(float(fd), rel=1e-6)
    assert abs(float(g)) > 0


def test_mesh_contacts_on_the_near_entries_only_equal_those_on_every_entry():
    """forces.wall_forces with a capacity runs a mesh's rules and the contact law on the
    entries near their triangle's plane (or holding a spring), gathered into slots: the same
    forces, springs and wall force as on every entry, to round-off, and their gradients too;
    with more near entries than slots it runs every entry (the same numbers)."""
    from diffdem.forces import Bodies, wall_forces
    from diffdem.integrate import material_tables

    rng = np.random.default_rng(3)
    mesh = rectangle((0.0, 0.0), (0.02, 0.02), 6, 6, jitter=0.2, seed=1)
    wall = Moving(mesh, Rotation.make(3.0, center=(0.01, 0.01, 0.0)))
    n = 40
    x = np.column_stack([rng.uniform(0.002, 0.018, (n, 2)),
                         rng.uniform(0.8 * R, 1.6 * R, n)])  # about half touch
    params, mats = _params(np.full(n, R), [wall])
    model = Model(dt=1e-6)
    t_count = mesh.topology.n_triangles
    particle = jnp.asarray(np.repeat(np.arange(n, dtype=np.int32), t_count))
    triangle = jnp.asarray(np.tile(np.arange(t_count, dtype=np.int32), n))
    # springs on some entries: contacts of the last step, some of them ended now
    spring = np.where(rng.uniform(size=(len(particle), 1)) < 0.02,
                      rng.normal(0.0, 1e-6, (len(particle), 3)), 0.0)
    tables = material_tables(params, model)
    v = rng.normal(0.0, 0.05, (n, 3))
    w = rng.normal(0.0, 5.0, (n, 3))

    @functools.partial(jax.jit, static_argnums=1)
    def run(pos, capacity):  # the forces and the gradient of a function of them
        def total(pos):
            b = Bodies(pos, jnp.asarray(v), jnp.asarray(w), jnp.asarray(v), jnp.asarray(w),
                       params.radius, jnp.full(n, 1e-3), jnp.zeros(n, int))
            out = wall_forces(b, tables, wall, 1, (particle, triangle), jnp.asarray(spring),
                              jnp.asarray(0.01), model, capacity)
            return jnp.sum(out.on_wall ** 2) + jnp.sum(out.spring ** 2) * 1e12, out

        return jax.grad(total, has_aux=True)(pos)

    grad, every = run(jnp.asarray(x), 0)
    near = int(np.sum(np.asarray(mesh.near_listed(wall.to_body(jnp.asarray(x)[particle], 0.01),
                                                  params.radius[particle], triangle))
                      | np.any(spring != 0, -1)))
    assert 0 < near < len(particle) // 10 and np.any(np.asarray(every.force) != 0)
    for capacity in (near, near - 1):  # the last: more near entries than slots
        got_grad, got = run(jnp.asarray(x), capacity)
        for a, b in zip(got[:-1], every[:-1], strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-15)
        # the contacts' detail (what a surface tally reads): the same where they touch, and
        # no contact where the near entries alone did not run
        touching = np.asarray(every.detail.delta) > 0
        assert np.all(np.asarray(got.detail.delta)[~touching] <= 0) and touching.any()
        for a, b in zip(got.detail, every.detail, strict=True):
            np.testing.assert_allclose(np.asarray(a)[touching], np.asarray(b)[touching],
                                       rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(np.asarray(got_grad), np.asarray(grad), rtol=1e-9,
                                   atol=1e-12)


# --- walls end where their surfaces end: the far side of each analytic wall -----------------


def _delta_normal(wall, points, r=2e-3):
    wc = wall.contact(jnp.asarray(np.atleast_2d(points), dtype=float), jnp.full(len(points), r),
                      0.0)
    return np.asarray(wc.delta), np.asarray(wc.normal), np.asarray(wc.wall_radius)


def test_a_bowl_wall_does_not_hold_a_sphere_outside_it_as_deep_inside():
    # the flaw: a sphere thrown over the rim, coming down outside the bowl's cylinder
    # below the rim, was counted in contact as deep as its distance from the wall (a kick of
    # metres per second at the next step)
    R, r = 0.05, 2e-3
    bowl = Cylinder.make(R, lower=0.0, upper=0.1, inside=True)
    far, graze, inner = [R + 3 * r, 0, 0.05], [R + 0.5 * r, 0, 0.05], [R - 0.5 * r, 0, 0.05]
    d, n, rw = _delta_normal(bowl, [far, graze, inner], r)
    assert d[0] < 0  # well outside: no contact
    assert d[1] == pytest.approx(0.5 * r, rel=1e-12) and d[2] == pytest.approx(0.5 * r, rel=1e-12)
    np.testing.assert_allclose(n[1], [1, 0, 0], atol=1e-12)  # the outer face pushes out
    np.testing.assert_allclose(n[2], [-1, 0, 0], atol=1e-12)  # the inner face pushes in
    assert rw[1] == pytest.approx(R) and rw[2] == pytest.approx(-R)  # convex / concave
    # over the rim: the rim circle, a sharp edge, at any azimuth
    g = 1e-3
    rim = [R + g / np.sqrt(2), 0, 0.1 + g / np.sqrt(2)]
    above = [R, 0, 0.1 + 3 * r]
    d, n, rw = _delta_normal(bowl, [rim, above], r)
    assert d[0] == pytest.approx(r - g, rel=1e-12) and d[1] < 0
    np.testing.assert_allclose(n[0], [1 / np.sqrt(2), 0, 1 / np.sqrt(2)], atol=1e-12)
    assert np.isinf(rw[0])


def test_the_analytic_bowl_wall_agrees_with_its_facets_on_both_sides_and_at_the_rim():
    # the triangulated shell (what the facet model and both peers use) is the reference: on
    # both faces and off the rim the analytic wall gives the same contact, up to the facets'
    # flats (sagitta R (1 - cos(pi/n)), 1.5e-8 m at 4096 segments)
    R, r, top = 0.05, 2e-3, 0.1
    shell = cylinder_mesh(R, 0.0, top, 4096, 1, inside=True)
    wall = Cylinder.make(R, lower=0.0, upper=top, inside=True, hertz_curvature=False)
    rng = np.random.default_rng(5)
    phi = rng.uniform(0, 2 * np.pi, 40)
    rho = R + rng.uniform(-1.5 * r, 1.5 * r, 40)
    z = np.where(np.arange(40) % 2 == 0, rng.uniform(0.01, 0.09, 40),
                 top + rng.uniform(-0.5 * r, 1.5 * r, 40))
    pts = np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)
    f_an = np.asarray(_forces(pts, np.zeros_like(pts), np.zeros_like(pts), (wall,),
                              radius=r).force)
    f_mesh = np.asarray(_forces(pts, np.zeros_like(pts), np.zeros_like(pts), (shell,),
                                radius=r).force)
    touching = np.linalg.norm(f_mesh, axis=1) > 0
    assert touching.sum() > 10 and (~touching).sum() > 3
    np.testing.assert_array_equal(np.linalg.norm(f_an, axis=1) > 0, touching)
    np.testing.assert_allclose(f_an, f_mesh, rtol=2e-2, atol=1e-3 * np.abs(f_mesh).max())


def test_an_open_tube_is_entered_through_its_end_without_a_kick():
    # a Cylinder with the spheres outside (inside=False) is an open tube: a sphere coming in
    # through the end touches the rim, then the inner face, never the deep far side
    R, r = 0.01, 2e-3
    tube = Cylinder.make(R, lower=0.0, upper=0.1, inside=False)
    d, n, _ = _delta_normal(tube, [[0.0, 0.0, 0.05], [R - 0.5 * r, 0.0, 0.05],
                                   [0.0, 0.0, 0.1 + 0.5 * r]], r)
    assert d[0] < 0 and d[2] < 0  # on the axis, inside or just past the end: free
    assert d[1] == pytest.approx(0.5 * r, rel=1e-12)
    np.testing.assert_allclose(n[1], [-1, 0, 0], atol=1e-12)


def test_a_disc_and_a_solid_rod_are_touched_from_every_side_at_their_nearest_point():
    # a disc is two-sided (a sphere under a floor disc is pushed down, not up through it) and
    # ends at its rim; a solid rod pushes a sphere whose centre got inside it out through the
    # nearest face, and beyond its ends only its rim and caps touch
    r = 2e-3
    disc = Disc.make(0.01)
    d, n, _ = _delta_normal(disc, [[0, 0, -0.5 * r], [0.01 + 3 * r, 0, 0]], r)
    assert d[0] == pytest.approx(0.5 * r, rel=1e-12) and d[1] < 0
    np.testing.assert_allclose(n[0], [0, 0, -1], atol=1e-12)
    rod = SolidCylinder.make(5e-3, 0.0, 0.1)
    d, n, _ = _delta_normal(rod, [[0, 0, 0.1 + 3 * r], [5e-3 + 3 * r, 0, 0.05],
                                  [0, 0, 0.1 - 0.5 * r]], r)
    assert d[0] < 0 and d[1] < 0
    assert d[2] == pytest.approx(1.5 * r, rel=1e-12)  # out through the top cap, the nearest
    np.testing.assert_allclose(n[2], [0, 0, 1], atol=1e-12)


def test_a_plane_is_a_half_space():
    # an infinite plane has no edge to go round: a sphere behind it is inside the solid and
    # is pushed back (the bowl's floor); documented, not a flaw
    d, n, _ = _delta_normal(Plane.make(), [[0.0, 0.0, -1e-3]], 2e-3)
    assert d[0] == pytest.approx(3e-3) and n[0][2] == 1.0
