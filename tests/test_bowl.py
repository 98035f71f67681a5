"""The drag-finishing bowl, small: settles to rest under its own weight, the rod is resisted,
a killed run resumes to the same result, and bad input is one line with exit code 2."""

import json
import math
import time

import numpy as np
import pytest

from conftest import forbid_config_readers
from diffdem import driver
from diffdem.cli import main
from diffdem.config import load_bowl_config
from diffdem.errors import InputError
from diffdem.io.checkpoint import load_checkpoint
from diffdem.observables import replica, summarise
from diffdem.scenes import bowl


def run_scene(cfg, **options):
    """The bowl of ``cfg`` built once and run by the driver."""
    return driver.run(bowl.scene(cfg), **options)


def analyse(cfg, res):
    return summarise(bowl.scene(cfg), res)


def replica_velocities(cfg, n):
    return bowl.scene(cfg).replicas.velocities(n)

SMALL = {("media", "count"): 150, ("rod", "bottom"): 0.004, ("run", "settle_time"): 0.02,
         ("run", "revolutions"): 0.08, ("run", "window_start"): 0.02,
         ("run", "window_end"): 0.08}


@pytest.fixture(scope="module")
def small():
    """The small bowl as an ensemble of two replicas (one vmapped batch; the command's test
    runs the same scene as one run). The scene is built once: the run, its summary and its
    files never call a function of diffdem.scenes.bowl that reads the config."""
    import tempfile
    from pathlib import Path

    from diffdem import outputs

    cfg = load_bowl_config(None, {**SMALL, ("run", "replicas"): 2})
    scene = bowl.scene(cfg)
    with pytest.MonkeyPatch.context() as mp, tempfile.TemporaryDirectory() as tmp:
        forbid_config_readers(mp, bowl)
        with pytest.raises(AssertionError, match="called after the build"):
            bowl.time_step(cfg, scene.radius)  # the guard is on
        res = driver.run(scene, particles=True)
        summary = summarise(scene, res)
        series = dict(summary)
        series.pop("series")
        outputs.write_run(Path(tmp) / "small.h5", scene, res, series, summary["series"])
    return cfg, res, summary


@pytest.mark.parametrize("k", [0, 1])
def test_momentum_balance_of_the_media_closes_and_the_rod_is_resisted(small, k):
    """The media's momentum changes only by the walls' forces and gravity (pair forces cancel):
    P(t2) - P(t1) = -sum(wall forces) dt - M g dt. The leapfrog satisfies it exactly, so it
    checks the recorded wall forces (every contact counted once, with the right sign), for
    each replica of the batch."""
    cfg, ens, summary = small
    res, out = replica(ens, k), summary["replicas"][k]
    rec, dt = res["records"], res["dt"] * res["record_every"]
    mass = 4 / 3 * math.pi * res["r"] ** 3 * cfg["ceramic"]["density"]
    momentum = np.einsum("i,tij->tj", mass, rec.velocity)
    impulse = -np.cumsum(rec.wall_force_mean.sum(axis=1), axis=0) * dt
    impulse[:, 2] -= mass.sum() * 9.81 * dt * np.arange(1, len(rec.time) + 1)
    scale = mass.sum() * 9.81 * rec.time[-1]
    np.testing.assert_allclose(momentum - momentum[0], impulse - impulse[0], rtol=0,
                               atol=1e-9 * scale)
    # dragging: the media push against the rod's motion
    assert out["F_n_mean_N"] < 0 and out["F_n_sem_N"] < abs(out["F_n_mean_N"])
    assert out["F_n_std_lowpass_N"] < out["F_n_std_N"]
    assert out["in_bowl"] == 150 and out["under_floor"] == 0 and out["through_wall"] == 0
    assert 0.005 < out["bed_height_m"] < 0.03


def test_replicas_start_apart_and_combine_into_one_error(small):
    """Replica 0 starts at rest, replica 1 at the stated rms speed, so the beds differ; the
    ensemble's mean is the mean of the replicas' means and its error the larger of their
    combined block errors and their scatter."""
    cfg, ens, out = small
    v = replica_velocities(cfg, len(ens["r"]))
    assert not v[0].any()
    assert np.sqrt(np.mean(np.sum(v[1] ** 2, axis=1))) == pytest.approx(0.01, rel=0.15)
    x = np.asarray(ens["state"].position)
    assert x.shape == (2, 150, 3) and np.abs(x[0] - x[1]).max() > 1e-4
    means = [r["F_n_mean_N"] for r in out["replicas"]]
    sems = [r["F_n_sem_N"] for r in out["replicas"]]
    assert means[0] != means[1]
    assert out["F_n_mean_N"] == pytest.approx(np.mean(means), rel=1e-12)
    block = np.sqrt(np.sum(np.square(sems))) / 2
    scatter = np.std(means, ddof=1) / np.sqrt(2)
    assert out["F_n_sem_N"] == pytest.approx(max(block, scatter), rel=1e-12)
    assert out["in_bowl"] == 300 and -1 <= out["replica_correlation"] <= 1
    assert 0 <= out["F_n_replica_chi2_p"] <= 1


def test_one_replica_of_a_split_ensemble_runs_as_it_does_in_the_batch(small):
    """run.first_replica = 1 alone starts as replica 1 of the batch and follows the same
    trajectory (compared over the first 2 ms, before round-off in a chaotic flow could part
    them): an ensemble split over processes is the same ensemble."""
    cfg, ens, _ = small
    v = replica_velocities(cfg, len(ens["r"]))
    alone = load_bowl_config(None, {**SMALL, ("run", "first_replica"): 1})
    np.testing.assert_array_equal(replica_velocities(alone, len(ens["r"]))[0], v[1])
    batch = run_scene(cfg, until=0.002)
    one = run_scene(alone, until=0.002)
    x1 = np.asarray(replica(batch, 1)["state"].position)
    assert np.abs(x1 - np.asarray(replica(batch, 0)["state"].position)).max() > 1e-6
    np.testing.assert_allclose(np.asarray(one["state"].position), x1, rtol=0, atol=1e-12)


def test_workpiece_frame_follows_the_rod():
    omega, t = 20.0, np.array([0.0, 0.25, 0.25 + math.pi / 40])  # rod at 0 and 90 degrees
    f = np.array([[0.0, -1.0, 0.5], [0.0, -1.0, 0.5], [1.0, 0.0, 0.0]])
    fn, ft, fz = bowl.workpiece_forces(t, f, omega, start=0.25)
    # at theta = 0 the rod moves along +y; at 90 degrees along -x, radial is +y
    np.testing.assert_allclose(fn, [-1.0, -1.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(ft, [0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(fz, [0.5, 0.5, 0.0])


def test_a_run_resumed_after_a_refit_grows_its_lists_as_the_uninterrupted_run():
    from diffdem.driver import REFIT_FACTOR, REFIT_MIN_STEPS, refit_plan
    from diffdem.engine import GROW_FACTOR

    n = 3 * REFIT_MIN_STEPS  # records of one step each: refits at both points are due
    points = (REFIT_MIN_STEPS, 2 * REFIT_MIN_STEPS)
    assert refit_plan(points, 0, n, 1) == ((REFIT_MIN_STEPS, 2 * REFIT_MIN_STEPS), GROW_FACTOR)
    assert refit_plan(points, REFIT_MIN_STEPS + 7, n, 1) == ((REFIT_MIN_STEPS - 7,),
                                                            REFIT_FACTOR)
    assert refit_plan(points, n - 1, n, 1) == ((), REFIT_FACTOR)
    # too few steps after a point: no refit there, so no refit's growth after it either
    assert refit_plan((n - 10,), n - 5, n, 1) == ((), GROW_FACTOR)
    # too few before the next refit: only the later one (one compilation fewer)
    close = (REFIT_MIN_STEPS, 2 * REFIT_MIN_STEPS - 10)
    assert refit_plan(close, 0, n, 1) == ((2 * REFIT_MIN_STEPS - 10,), GROW_FACTOR)


def test_a_killed_run_resumes_to_the_uninterrupted_result(small, tmp_path):
    cfg, res, _ = small
    resume = tmp_path / "run.h5.resume"
    with pytest.raises(KeyboardInterrupt):
        run_scene(cfg, resume_file=resume, stop_after=2, particles=True)
    assert resume.is_file()
    first = load_checkpoint(resume)["wall_s"]  # the first invocation's time up to its kill
    t0 = time.perf_counter()
    again = run_scene(cfg, resume_file=resume, particles=True)
    second = time.perf_counter() - t0
    for field in ("time", "wall_force_mean", "position"):
        np.testing.assert_array_equal(getattr(again["records"], field),
                                      getattr(res["records"], field))
    # the wall time reported is the whole run's: the part before the kill and the rest
    assert again["invocations"] == 2
    assert first + 0.5 * second < again["wall_s"] <= first + second
    assert 0 <= again["compile_s"] <= again["wall_s"]


def test_command_writes_json_and_hdf5(tmp_path, capsys):
    import h5py

    cfg = tmp_path / "small.toml"
    cfg.write_text("[media]\ncount = 150\n[rod]\nbottom = 0.004\n[run]\nsettle_time = 0.02\n"
                   "revolutions = 0.08\nwindow_start = 0.02\nwindow_end = 0.08\n")
    out = tmp_path / "out" / "run.h5"
    vtk = tmp_path / "vtk"
    assert main(["bowl", str(cfg), "--json", "--quiet", "--out", str(out), "--vtk",
                 str(vtk)]) == 0
    doc = json.loads(capsys.readouterr().out)
    for key in ("F_n_mean_N", "F_n_sem_N", "F_n_std_N", "F_t_mean_N", "F_z_mean_N",
                "bed_height_m", "steps", "dt_s", "wall_time_s", "particle_steps_per_s"):
        assert key in doc
    with h5py.File(out) as fh:
        assert fh["force/F_n_N"].shape == fh["force/time_s"].shape
        assert fh["parameters"].attrs["run.stiffness_scale"] == 0.01
        assert json.loads(fh.attrs["summary_json"])["F_n_mean_N"] == doc["F_n_mean_N"]
    # the resume file is kept: a longer run of the same scene continues from it
    assert out.with_suffix(".png").is_file() and (out.parent / "run.h5.resume").exists()
    assert (out.parent / "run_network.png").is_file()
    # a frame at the start and after each chunk of 5 ms; the bowl once
    frames = len(list(vtk.glob("particles_*.vtu")))
    assert frames == math.ceil(doc["steps"] * doc["dt_s"] / 0.005 - 1e-9) + 1
    assert len(list(vtk.glob("network_*.vtu"))) == len(list(vtk.glob("rod_*.vtu"))) == frames
    assert (vtk / "bowl.vtu").is_file()


def _packing(tmp_path, rows, header="x_m,y_m,z_m,radius_m"):
    p = tmp_path / "pack.csv"
    p.write_text(header + "\n" + "\n".join(rows) + "\n")
    return p


@pytest.mark.parametrize("toml, packing, argv, needle", [
    ("", None, ["--stiffness-scale", "0"], "run.stiffness_scale must be > 0 and <= 1, got 0"),
    ("", None, ["--dt", "1e-4"], "run.dt"),
    ("", None, ["--preset", "quick"], 'run.preset must be one of "physical", "fast"'),
    ("[rod]\naxis_distance = 0.047\n", None, [], "the rod does not fit in the bowl"),
    ("[bowl]\ncolour = 1\n", None, [], "bowl.colour is not a known key"),
    ("", ["0,0,0.01"], [], "missing column(s) radius_m"),
    ("", ["0,0,nan,0.003"], [], "line 2: a non-finite value"),
    ("", ["0.049,0,0.01,0.003"], [], "sphere 0 at (0.049, 0.0, 0.01) m, radius 0.003 m, "
                                     "reaches through the bowl's wall"),
    ("", ["-0.02,0,0.001,0.003"], [], "reaches through the floor"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, toml, packing, argv, needle):
    cfg = tmp_path / "bad.toml"
    if packing is not None:
        header = "x_m,y_m,z_m" if "missing" in needle else "x_m,y_m,z_m,radius_m"
        _packing(tmp_path, packing, header)
        toml += '[media]\npacking = "pack.csv"\n'
    cfg.write_text(toml)
    out = tmp_path / "o" / "run.h5"
    assert main(["bowl", str(cfg), "--quiet", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_a_preset_sets_its_keys_unless_the_file_or_the_command_line_does(tmp_path):
    cfg = tmp_path / "scene.toml"
    cfg.write_text('[run]\npreset = "physical"\ndt_fraction = 0.2\n')
    c = load_bowl_config(cfg)
    assert (c["run"]["stiffness_scale"], c["run"]["dt_fraction"]) == (1.0, 0.2)
    c = load_bowl_config(cfg, {("run", "stiffness_scale"): 0.1})
    assert c["run"]["stiffness_scale"] == 0.1
    for name, keys in bowl.PRESETS.items():
        c = load_bowl_config(None, {("run", "preset"): name})
        assert all(c[t][k] == v for (t, k), v in keys.items())


def _one_step_wall_forces(model_name, x, r, config=None):
    from diffdem import engine
    from diffdem.integrate import Model

    cfg = load_bowl_config(config, {("walls", "model"): model_name})
    params, wall_material, _, rod_wall = bowl.build(cfg, x, r)
    run = engine.setup(x, params, np.zeros(len(x), int), list(wall_material),
                       Model(dt=1e-7), domain=bowl.domain(cfg, r), overlap_tolerance=0.05)
    _, rec = engine.simulate(run, params, 1, 1)
    return rec.wall_force[0], rod_wall


@pytest.mark.slow  # ~75 s: compiles the facet-mesh contact program (test_walls covers meshes in CI)
def test_facet_walls_give_the_analytic_forces_on_flat_faces():
    """A sphere pressed into the floor and one into the rod's bottom cap: both surfaces are flat
    in either wall model, so the forces agree to round-off (the facets' assembly, listing and
    feature rules add nothing, lose nothing)."""
    r = np.array([3.2e-3, 3.2e-3])
    x = np.array([[-0.02, 0.01, 3.2e-3 - 2e-5],  # 20 um into the floor
                  [0.0252, 0.0003, 0.015 - 3.2e-3 + 1e-5]])  # 10 um into the rod's bottom cap
    analytic, rod_a = _one_step_wall_forces("analytic", x, r)
    facets, rod_f = _one_step_wall_forces("facets", x, r)
    assert rod_a == rod_f == 2
    np.testing.assert_allclose(facets[0], analytic[0], rtol=1e-9, atol=1e-12)  # floor
    np.testing.assert_allclose(facets[rod_f], analytic[rod_a], rtol=1e-9, atol=1e-12)  # rod
    assert analytic[0][2] < -1.0 and analytic[rod_a][2] > 0.1  # pushed down / up


@pytest.mark.slow  # ~3 min: facet contacts are ~20x slower than analytic ones (not yet profiled)
def test_facet_bowl_matches_the_analytic_bowl_within_the_statistics(small):
    cfg, _, out = small
    facets = load_bowl_config(None, {**SMALL, ("walls", "model"): "facets"})
    res = run_scene(facets)
    got = analyse(facets, res)
    assert got["in_bowl"] == 150 and got["under_floor"] == 0 and got["through_wall"] == 0
    assert abs(got["F_n_mean_N"] - out["F_n_mean_N"]) < 3 * np.hypot(got["F_n_sem_N"],
                                                                     out["F_n_sem_N"])


def _stl_scene(tmp_path):
    """The facet model's own bowl (floor and wall) and rod written as STL files in mm."""
    from diffdem.io.stl import write_stl

    surf = bowl.scene(load_bowl_config(None)).surfaces(0.0)
    write_stl(tmp_path / "bowl.stl", 1e3 * surf["bowl"])
    write_stl(tmp_path / "rod.stl", 1e3 * surf["rod"], binary=False)
    cfg = tmp_path / "stl.toml"
    cfg.write_text('[walls]\nmodel = "stl"\nbowl_stl = "bowl.stl"\nrod_stl = "rod.stl"\n'
                   "stl_scale = 0.001\n")
    return cfg


def test_stl_walls_are_the_surfaces_of_the_files(tmp_path):
    """walls.model = "stl": the bowl and the rod are the files' triangles in metres (mm files,
    stl_scale = 0.001), the rod turning about the z axis from where the file puts it; the
    census and the grid follow the STL bowl's bounding cylinder."""
    cfg = load_bowl_config(_stl_scene(tmp_path))
    walls, rod_wall = bowl.walls_of(cfg)
    surf = bowl.scene(load_bowl_config(None)).surfaces(0.0)
    assert rod_wall == 1 and len(walls) == 2

    def key(c):
        return np.round(np.sort(c.reshape(len(c), -1), axis=1), 9)

    def same(a, b):  # the same triangles, in any order
        np.testing.assert_allclose(np.sort(key(a), axis=0), np.sort(key(b), axis=0), atol=1e-9)

    same(np.asarray(walls[0].triangle_corners), surf["bowl"])
    later = bowl.scene(cfg).surfaces(cfg["run"]["settle_time"] + 0.01)
    same(later["rod"], bowl.scene(load_bowl_config(None)).surfaces(
        cfg["run"]["settle_time"] + 0.01)["rod"])
    R, floor, rim = bowl.extent(cfg)
    assert R == pytest.approx(0.05, rel=1e-6) and floor == 0.0 and rim == pytest.approx(0.1)
    assert bowl.rod_reach(cfg) == pytest.approx(0.03, rel=1e-6)


@pytest.mark.slow  # ~2 min on 2 cores: two mesh-contact programs compiled
def test_stl_walls_give_the_facet_forces(tmp_path):
    """User STL walls: the facet model's own triangles, written in mm and read back with
    stl_scale = 0.001, push a sphere in the floor and one on the rod's cap as the facet model
    does (one surface for floor and wall: the bowl is wall 0, the rod wall 1)."""
    cfg = _stl_scene(tmp_path)
    r = np.array([3.2e-3, 3.2e-3])
    x = np.array([[-0.02, 0.01, 3.2e-3 - 2e-5], [0.0252, 0.0003, 0.015 - 3.2e-3 + 1e-5]])
    facets, rod_f = _one_step_wall_forces("facets", x, r)
    stl, rod_s = _one_step_wall_forces("stl", x, r, config=cfg)
    assert rod_s == 1 and len(stl) == 2
    np.testing.assert_allclose(stl[0], facets[0] + facets[1], rtol=1e-7, atol=1e-12)  # bowl
    np.testing.assert_allclose(stl[rod_s], facets[rod_f], rtol=1e-7, atol=1e-12)  # rod
    assert stl[0][2] < -1.0


@pytest.mark.parametrize("walls, files, needle", [
    ('model = "stl"\nrod_stl = "rod.stl"\n', {"rod.stl": None}, "needs walls.bowl_stl"),
    ('model = "stl"\nbowl_stl = "bowl.stl"\nrod_stl = "rod.stl"\n',
     {"bowl.stl": "solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nendloop\n",
      "rod.stl": None}, "bowl.stl"),
    ('model = "stl"\nbowl_stl = "bowl.stl"\nrod_stl = "none.stl"\n', {"bowl.stl": None},
     "none.stl: cannot read"),
])
def test_bad_stl_is_one_line_and_exit_2(tmp_path, capsys, walls, files, needle):
    good = _stl_scene(tmp_path)  # writes bowl.stl and rod.stl
    for name, text in files.items():
        if text is not None:
            (tmp_path / name).write_text(text)
    assert good.is_file()
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[walls]\n" + walls)
    out = tmp_path / "o" / "run.h5"
    assert main(["bowl", str(cfg), "--quiet", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_a_finished_run_is_extended_to_the_longer_runs_result(tmp_path):
    """A finished run's resume file carries it on when the same scene is asked for more
    revolutions (and a later window end): the records are those of a run that long from the
    start. A run asked for fewer revolutions than the file holds is refused, naming the file,
    and the file is left as it was (a run started afresh would overwrite it)."""
    short = {**SMALL, ("run", "revolutions"): 0.05, ("run", "window_end"): 0.05}
    resume = tmp_path / "run.h5.resume"
    first = run_scene(load_bowl_config(None, short), resume_file=resume)
    done = load_checkpoint(resume)["done"]
    assert done == len(first["records"].time)
    cfg = load_bowl_config(None, SMALL)
    longer = run_scene(cfg, resume_file=resume)
    straight = run_scene(cfg)
    assert len(straight["records"].time) > done
    for field in ("time", "wall_force_mean"):
        np.testing.assert_array_equal(getattr(longer["records"], field),
                                      getattr(straight["records"], field))
    assert longer["invocations"] == 2
    kept = resume.read_bytes()
    with pytest.raises(InputError, match="more than the .* this run asks for") as err:
        run_scene(load_bowl_config(None, short), resume_file=resume)
    assert str(resume) in str(err.value) and resume.read_bytes() == kept


def test_the_fast_preset_is_the_cheapest_stiffness_shown_within_5_percent_of_physical():
    """`--preset fast` names a stiffness because calibration/bowl's runs show it: its scene,
    pooled over its replicas, is resolved within 5 % of physical stiffness at the same rod
    speed, and no softer scene is. Recomputed here from the runs' own records (results.json's
    cases), so neither a typed verdict nor a stale preset passes."""
    import importlib.util
    from pathlib import Path

    here = Path(__file__).resolve().parents[1] / "calibration" / "bowl"
    spec = importlib.util.spec_from_file_location("bowl_runs", here / "run.py")
    runs = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(runs)
    results = json.loads((here / "results.json").read_text())
    scenes = runs.pool_scenes(results)
    comparison = runs.stiffness_comparison(scenes)
    assert results["stiffness_comparison"] == comparison  # the file is what its runs say
    within = {scenes[name]["stiffness_scale"] for name, c in comparison.items()
              if c["verdict"] == "within"}
    fast = bowl.PRESETS["fast"][("run", "stiffness_scale")]
    assert fast in within, comparison
    assert fast == min(within)
    assert bowl.PRESETS["physical"][("run", "stiffness_scale")] == 1.0
