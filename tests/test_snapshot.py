"""The contacts of a state (diffdem.snapshot) and their VTK files (diffdem.io.vtk): two spheres
pressed together and one pressed into the floor, at rest, against the Hertz force in closed
form; the files read back with meshio."""

import numpy as np
import pytest

from diffdem import engine, snapshot
from diffdem.integrate import Model, Params
from diffdem.materials import Material, effective_modulus
from diffdem.walls import Plane

R = 2e-3
SOFT = (Material(1e8, 0.25, 2500.0, name="ball"), Material(2e9, 0.3, 7800.0, name="floor"))


def _state():
    d_pair, d_wall = 2e-6, 3e-6  # overlaps, m
    x = np.array([[0.0, 0.0, R - d_wall],  # sphere 0 into the floor
                  [2 * R - d_pair, 0.0, R - d_wall],  # sphere 1 pressed against sphere 0
                  [0.0, 0.0, 5 * R]])  # sphere 2 free
    params = Params.of(np.full(3, R), SOFT, [[0.7, 0.7], [0.7, 0.7]], [[0.3, 0.3], [0.3, 0.3]],
                       walls=(Plane.make(),))
    run = engine.setup(x, params, np.zeros(3, int), [1], Model(dt=1e-7))
    return run, params, d_pair, d_wall


def test_contacts_give_the_hertz_forces_and_the_contact_numbers():
    run, params, d_pair, d_wall = _state()
    snap = snapshot.contacts(run, params)
    ball, floor = SOFT
    e_bb = float(effective_modulus(ball.youngs_modulus, ball.poisson_ratio,
                                   ball.youngs_modulus, ball.poisson_ratio))
    e_bf = float(effective_modulus(ball.youngs_modulus, ball.poisson_ratio,
                                   floor.youngs_modulus, floor.poisson_ratio))
    # at rest: the Hertz spring alone, 4/3 E* sqrt(R*) delta^1.5
    pair = 4 / 3 * e_bb * np.sqrt(R / 2) * d_pair**1.5
    wall = 4 / 3 * e_bf * np.sqrt(R) * d_wall**1.5
    assert snap.pair_i.tolist() == [0] and snap.pair_j.tolist() == [1]
    assert snap.normal_force[0] == pytest.approx(pair, rel=1e-9)
    assert sorted(snap.wall_sphere.tolist()) == [0, 1]
    np.testing.assert_allclose(snap.wall_normal_force, [wall, wall], rtol=1e-9)
    np.testing.assert_allclose(snap.wall_point[:, 2], 0.0, atol=2e-6)  # on the floor's plane
    assert snap.contacts.tolist() == [2, 2, 0]
    # the total contact force on sphere 0: pushed up by the floor, along -x by sphere 1
    np.testing.assert_allclose(snap.force[0], [-pair, 0.0, wall], rtol=1e-9, atol=1e-12)


def test_vtk_files_hold_the_contacts(tmp_path):
    meshio = pytest.importorskip("meshio")
    from diffdem.io import vtk
    from diffdem.outputs import network

    run, params, _, _ = _state()
    snap = snapshot.contacts(run, params)
    points, seg, force, wall = network(snap)
    vtk.write_network(tmp_path / "network.vtu", points, seg[:, 0], seg[:, 1],
                      {"normal_force_N": force, "wall": wall})
    vtk.write_particles(tmp_path / "particles.vtu", snap.position, R,
                        {"contacts": snap.contacts, "contact_force_N": snap.force})
    net = meshio.read(tmp_path / "network.vtu")
    assert net.cells[0].type == "line" and len(net.cells[0].data) == 3
    np.testing.assert_allclose(net.cell_data["normal_force_N"][0], force)
    ends = net.points[net.cells[0].data]
    assert np.allclose(ends[0], snap.position[[0, 1]])  # the pair: centre to centre
    part = meshio.read(tmp_path / "particles.vtu")
    np.testing.assert_array_equal(part.point_data["contacts"], [2, 2, 0])
    np.testing.assert_allclose(part.point_data["radius"], R)
    assert not list(tmp_path.glob(".*.partial"))
