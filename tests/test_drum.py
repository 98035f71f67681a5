"""The rotating drum: its free-surface observable against a surface of known slope, a small
drum that settles level and then climbs, the torque on it against the angular-momentum
balance of its bed, and bad input as one line with exit code 2."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from conftest import forbid_config_readers
from diffdem import driver, outputs
from diffdem.cli import main
from diffdem.observables import free_surface, summarise
from diffdem.scenes import drum

#: a small drum: 2.5 cm radius, 1 cm long, about 60 spheres of 2 mm; 0.3 revolutions
SMALL = {("drum", "radius"): 0.025, ("drum", "length"): 0.01, ("media", "radius"): 0.002,
         ("drum", "fill"): 0.3, ("run", "settle_time"): 0.15, ("run", "revolutions"): 0.3,
         ("run", "window_start"): 0.1, ("run", "window_end"): 0.3,
         ("run", "record_interval"): 2e-3, ("run", "stiffness_scale"): 0.001}


def test_the_free_surface_of_a_tilted_layer_is_its_tilt():
    """Spheres whose tops lie on a line at 30 degrees (and spheres buried under them, which
    must not count): the fitted angle is 30 degrees, the top spheres' velocity their mean."""
    x = np.linspace(-0.02, 0.02, 9)
    r = np.full(9, 1e-3)
    top = np.column_stack([x, np.zeros(9), np.tan(math.radians(30)) * x - r])
    buried = top - np.array([0.0, 0.0, 3e-3])
    pos = np.concatenate([top, buried])
    vel = np.concatenate([np.tile([0.1, 0.0, -0.05], (9, 1)), np.tile([5.0, 0.0, 5.0], (9, 1))])
    angle, vx, vz, used = free_surface(jnp.asarray(pos), jnp.asarray(vel),
                                       jnp.asarray(np.concatenate([r, r])), across=0,
                                       up=2, bins=9, lo=-0.0225, hi=0.0225)
    assert math.degrees(float(angle)) == pytest.approx(30.0, abs=1e-9)
    assert float(vx) == pytest.approx(0.1) and float(vz) == pytest.approx(-0.05)
    assert int(used) == 9


@pytest.fixture(scope="module")
def small():
    cfg = drum.load(None, SMALL)
    scene = drum.scene(cfg)
    with pytest.MonkeyPatch.context() as mp:  # built once: nothing reads the config again
        forbid_config_readers(mp, drum)
        res = driver.run(scene, particles=True)
        return scene, res, summarise(scene, res)


def test_the_bed_settles_level_and_climbs_once_the_drum_turns(small):
    """At rest the settled bed's surface is level within a few degrees (the lattice it fell
    from was level); once the drum turns, the bed climbs on the side the drum lifts it and
    its surface stands at a positive angle below the angle of a sliding block on the walls."""
    scene, res, s = small
    t = res["records"].time
    angle = np.asarray(res["records"].observed["angle_deg"])
    at_rest = angle[(t > 0.1) & (t <= scene.schedule.settle_time)]
    assert np.all(np.abs(at_rest) < 8.0), at_rest
    assert 10.0 < s["angle_mean_deg"] < 60.0 and s["angle_sem_deg"] < 3.0
    assert s["in_drum"] == len(scene.radius) and s["out_of_drum"] == 0
    assert s["surface_velocity_mean_m_s"] > 0  # the surface flows downhill


def test_the_torque_on_the_drum_balances_the_weight_of_the_lifted_bed(small):
    """The bed's angular momentum about the axis changes by gravity's torque and the walls':
    so the torque of the media on the drum is M g x_cm (x_cm the bed's centre of mass, to the
    -x side of the axis, where the bed climbs) minus the bed's dL/dt, over the window."""
    scene, res, s = small
    rec = res["records"]
    mass = 4 / 3 * math.pi * scene.radius ** 3 * 2656.0
    lo, hi = scene.schedule.window
    t = rec.time
    win = (t >= lo) & (t <= hi)
    x_cm = np.einsum("i,ti->t", mass, rec.position[:, :, 0]) / mass.sum()
    gravity = mass.sum() * 9.81 * x_cm  # about +y, of the weight on the bed
    inertia = 0.4 * mass * scene.radius ** 2
    orbital = np.cross(rec.position, mass[None, :, None] * rec.velocity)[..., 1].sum(axis=1)
    ang = orbital + (inertia * rec.spin[:, :, 1]).sum(axis=1)
    k = np.flatnonzero(win)
    dldt = (ang[k[-1]] - ang[k[0] - 1]) / (t[k[-1]] - t[k[0] - 1])
    torque = rec.wall_torque_mean[:, :3, 1].sum(axis=1)
    # the walls' torque on the bed is minus the media's on the drum: -T = dL/dt - gravity
    expected = gravity[k[0] - 1:k[-1]].mean() - dldt
    assert torque[k[0]:k[-1] + 1].mean() == pytest.approx(expected, rel=0.05)
    assert s["torque_mean_Nm"] < 0  # the media resist the turning drum
    assert x_cm[win].mean() < -1e-3  # the bed climbed on the -x side


def test_a_drum_run_writes_its_files(small, tmp_path):
    import h5py

    scene, res, s = small
    series = s.pop("series")
    out = tmp_path / "drum.h5"
    files = outputs.write_run(out, scene, res, s, series)
    assert [p.split("/")[-1] for p in files] == ["drum.h5", "drum.png", "drum_network.png"]
    with h5py.File(out) as fh:
        np.testing.assert_array_equal(fh["series/angle_deg"], series["angle_deg"])
        assert fh["parameters"].attrs["drum.froude"] == 0.01


@pytest.mark.parametrize("over, needle", [
    ({("drum", "fill"): 0.9}, "drum.fill"),
    ({("drum", "length"): 0.004}, "shorter than a sphere"),
    ({("run", "window_end"): 2.0}, "must lie inside"),
    ({("media", "count"): 100000}, "do not fit"),
])
def test_bad_drums_are_refused_in_one_line(tmp_path, capsys, over, needle):
    cfg = tmp_path / "drum.toml"
    tables = {}
    for (table, key), value in {**SMALL, **over}.items():
        tables.setdefault(table, {})[key] = value
    cfg.write_text("".join(f"[{t}]\n" + "".join(f"{k} = {v}\n" for k, v in keys.items())
                           for t, keys in tables.items()))
    out = tmp_path / "o" / "run.h5"
    assert main(["drum", str(cfg), "--quiet", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()
