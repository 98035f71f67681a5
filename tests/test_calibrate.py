"""``diffdem calibrate``: the bowl's line of runs as an experiment (closed forms), the fit of
independent groups apart, the command on run files, its refusals and its bad input."""

import json
import math

import jax.numpy as jnp
import numpy as np
import pytest

from diffdem.calibrate import bowl as be
from diffdem.calibrate.experiment import Experiment, components, fit, fit_all, joint, rename
from diffdem.calibrate.joint import default_values
from diffdem.calibrate.least_squares import Interval, Shifted
from diffdem.cli import main
from diffdem.config import load_bowl_config
from diffdem.errors import InputError
from diffdem.scenes.bowl import BOWL_TABLES, stored_parameters

MU = "contact.friction_cs"


def _runs(values, a=-1.9, b=-2.0, centre=0.28, sem=0.05, wiggle=()):
    wiggle = list(wiggle) or [0.0] * len(values)
    return [be.Run(v, a + b * (v - centre) + w, sem, f"run{v}")
            for v, w in zip(values, wiggle, strict=True)]


def test_response_is_the_weighted_least_squares_line():
    rng = np.random.default_rng(3)
    values = [0.1, 0.2, 0.35, 0.5]
    sems = [0.05, 0.1, 0.07, 0.2]
    runs = [be.Run(v, -1.9 - 2.0 * (v - 0.28) + rng.normal(0, s), s, "x")
            for v, s in zip(values, sems, strict=True)]
    resp = be.response(MU, 0.28, runs)
    x = np.array(values) - 0.28
    y = np.array([r.F_n for r in runs])
    w = 1 / np.array(sems) ** 2
    a = np.column_stack([np.ones_like(x), x])
    cov = np.linalg.inv(a.T @ (w[:, None] * a))
    coef = cov @ a.T @ (w * y)
    np.testing.assert_allclose(resp.coef, coef, rtol=1e-10)
    np.testing.assert_allclose(resp.cov, cov, rtol=1e-10)
    assert resp.dof == 2 and resp.chi2 == pytest.approx(float(np.sum(w * (y - a @ coef) ** 2)))
    f, s = resp.predict(0.4)
    assert f == pytest.approx(coef[0] + coef[1] * 0.12)
    assert s == pytest.approx(math.sqrt(cov[0, 0] + 2 * 0.12 * cov[0, 1] + 0.12**2 * cov[1, 1]))


def test_bowl_fit_inverts_the_line_and_carries_its_error_into_the_error_bar():
    """Runs on an exact line, measured F_n at mu = 0.33: the fit gives 0.33, and its sigma is
    the measurement's and the line's error at 0.33, divided by the slope (linear propagation,
    close here because the slope is resolved 40-fold)."""
    resp = be.response(MU, 0.28, _runs([0.18, 0.38], sem=0.02))
    f_true = -1.9 - 2.0 * (0.33 - 0.28)
    exp = be.bowl_experiment("bowl", resp, f_true, 0.05, Interval(0.0, 2.0))
    r = fit(exp)
    assert r.values[MU] == pytest.approx(0.33, abs=1e-8)
    _, line_sd = resp.predict(0.33)
    assert r.std[MU] == pytest.approx(math.hypot(0.05, line_sd) / 2.0, rel=0.03)
    assert not any(be.checks(resp, r.values[MU]).values())


def test_checks_refuse_an_unresolved_slope_an_extrapolation_and_runs_off_a_line():
    flat = be.response(MU, 0.28, _runs([0.18, 0.38], b=-0.2, sem=0.1))
    assert list(be.checks(flat, 0.3).values()) == [True, False, False, False]
    steep = be.response(MU, 0.28, _runs([0.18, 0.38], sem=0.01))
    assert list(be.checks(steep, 0.7).values()) == [False, False, True, False]
    assert list(be.checks(steep, 0.42).values()) == [False, False, False, False]  # within 25 %
    bent = be.response(MU, 0.28, _runs([0.1, 0.28, 0.5], sem=0.01, wiggle=[0.0, 0.2, 0.0]))
    assert list(be.checks(bent, 0.3).values()) == [False, True, False, False]


def test_a_measurement_beyond_a_levelled_off_force_is_named_as_such():
    """Runs that fall steeply and then level off (as the bowl's F_n in mu_cs does), and a
    measured mean beyond the plateau: the check says the force has levelled off where it comes
    nearest, naming that run; a measurement inside the runs' range, or beyond a run whose
    neighbour still differs from it, is not flagged."""
    values = [0.1, 0.2, 0.3, 0.4, 0.7]
    forces = [-1.6, -1.8, -2.0, -2.04, -2.07]
    plateau = be.response(MU, 0.28, [be.Run(v, f, 0.04, f"run{v}")
                                     for v, f in zip(values, forces, strict=True)])
    why = [w for w, applies in be.checks(plateau, 1.1, measured=-2.59).items() if applies]
    assert any("levelled off" in w and f"{MU} = 0.7" in w for w in why)
    for sigma, words in ((0.66, "within its error"), (0.1, "a gap in what the runs hold")):
        assert any(words in w for w, a in be.checks(plateau, 1.1, -2.59, sigma).items() if a)
    assert not any("levelled off" in w
                   for w, a in be.checks(plateau, 0.25, measured=-1.9).items() if a)
    assert be.levelled_off(plateau, -1.9) is None  # inside the runs' range
    steep = be.response(MU, 0.28, _runs([0.18, 0.38], sem=0.01))
    assert be.levelled_off(steep, -3.0) is None  # the nearest run's neighbour differs
    assert not any("levelled off" in w for w, a in be.checks(steep, 0.7, -3.0).items() if a)


def test_response_needs_two_distinct_values():
    with pytest.raises(InputError, match="two or more distinct values"):
        be.response(MU, 0.28, _runs([0.2, 0.2]))


def _line(name, slope, shared=("slope",)):
    x = jnp.array([0.0, 1.0, 2.0])
    y = slope * x + 1.0
    return Experiment(name, {"slope": Shifted(0.0, 1.0), "offset": Shifted(0.0, 1.0)},
                      {"slope": 0.0, "offset": 0.0},
                      lambda th: (y - th["slope"] * x - th["offset"]) / 0.1,
                      frozenset(shared))


def test_fit_all_fits_unconnected_groups_apart_with_the_joint_optimum():
    a = rename(_line("a", 2.0), {"slope": "s1"})
    b = rename(_line("b", -1.0), {"slope": "s2"})
    c = rename(_line("c", 2.0), {"slope": "s1"})
    groups = components([a, b, c])
    assert sorted(sorted(e.name for e in g) for g in groups) == [["a", "c"], ["b"]]
    r = fit_all(a, b, c)
    together = fit(joint(a, b, c))
    for k in together.values:
        assert r.values[k] == pytest.approx(together.values[k], abs=1e-8)
    assert r.values["s1"] == pytest.approx(2.0) and r.values["s2"] == pytest.approx(-1.0)
    assert r.dof == together.dof and r.converged


# ---------------------------------------------------------------- the command on run files
def _write_run(path, cfg, value, f_n, sem, change=None):
    from diffdem.io.hdf5 import write_hdf5

    params = stored_parameters(cfg)
    params[MU] = value
    params.update(change or {})
    write_hdf5(path, {"parameters": {}}, group_attrs={"parameters": params},
               attrs={"summary_json": json.dumps({"F_n_mean_N": f_n, "F_n_sem_N": sem,
                                                  "F_n_sem_converged": True}),
                      "provenance_json": "{}"})


def _study(tmp_path, measured, runs, extra=""):
    cfg = load_bowl_config(None)
    names = []
    for v, f in runs:
        p = tmp_path / f"r{v}.h5"
        _write_run(p, cfg, v, f, 0.03)
        names.append(p.name)
    toml = tmp_path / "cal.toml"
    toml.write_text(f"[bowl]\nmeasured_F_n_N = {measured}\nmeasured_sigma_N = 0.05\n"
                    f"values = []\nextra_runs = {json.dumps(names)}\n{extra}")
    return toml


def test_command_recovers_the_friction_of_a_run_it_did_not_see(tmp_path, capsys):
    """Three runs on F_n = -1.9 - 2 (mu - 0.28): a measurement made at mu = 0.31 comes back."""
    toml = _study(tmp_path, -1.96, [(0.18, -1.70), (0.28, -1.90), (0.38, -2.10)])
    out = tmp_path / "res" / "cal.json"
    assert main(["calibrate", str(toml), "--json", "--quiet", "--out", str(out)]) == 0
    doc = json.loads(capsys.readouterr().out)
    p = doc["parameters"][MU]
    assert abs(p["value"] - 0.31) < p["std"] and 0.01 < p["std"] < 0.05
    assert doc["bowl"]["response"]["slope_N_per_unit"] == pytest.approx(-2.0, rel=1e-9)
    assert json.loads(out.read_text())["parameters"] == doc["parameters"]


def test_command_gives_no_value_where_the_runs_cannot_fix_it(tmp_path, capsys):
    toml = _study(tmp_path, -2.59, [(0.18, -1.70), (0.38, -2.10)])  # far outside the runs
    assert main(["calibrate", str(toml), "--quiet"]) == 4
    text = capsys.readouterr().out
    assert f"{MU}: no value" in text and "extrapolated" in text


@pytest.mark.parametrize("toml, needle", [
    ("", "names no experiment"),
    ("[bowl]\nvalue = [0.1]\n", "bowl.value is not a known key"),
    ("[bowl]\nvalues = 0.2\n", "bowl.values must be a list, got 0.2"),
    ("[bowl]\nvalues = [0.2, -1]\n", "bowl.values[1]"),
    ("[bowl]\nparameter = \"contact.friction\"\n", "bowl.parameter must be one of"),
    ("[bowl]\nmeasured_sigma_N = 0\n", "bowl.measured_sigma_N must be > 0, got 0"),
    ("[bowl]\nvalues = [0.2]\n", "two or more distinct values"),
    ("[bowl]\nvalues = []\nextra_runs = [\"missing.h5\"]\n", "missing.h5: not a `diffdem bowl"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, toml, needle):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(toml)
    if "values = [0.2]" in toml:  # one run of one value, already made
        (tmp_path / "calibrate_runs").mkdir()
        _write_run(tmp_path / "calibrate_runs" / f"{MU}_0.2.h5", load_bowl_config(None), 0.2,
                   -1.9, 0.03)
    assert main(["calibrate", str(cfg), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1


def test_a_run_of_another_scene_is_refused_by_name(tmp_path, capsys):
    cfg = load_bowl_config(None)
    _write_run(tmp_path / "a.h5", cfg, 0.18, -1.7, 0.03)
    _write_run(tmp_path / "b.h5", cfg, 0.38, -2.1, 0.03, {"run.stiffness_scale": 0.1})
    toml = tmp_path / "cal.toml"
    toml.write_text('[bowl]\nvalues = []\nextra_runs = ["a.h5", "b.h5"]\n')
    assert main(["calibrate", str(toml), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "b.h5: run.stiffness_scale = 0.1 in this run but 0.01 in the bowl scene" in err


def test_default_values_stay_inside_the_bounds():
    key = BOWL_TABLES["contact"]["restitution_cs"]
    assert default_values(key, 0.68) == [0.58, 0.78]
    assert default_values(key, 0.95) == [0.85, 0.975]
    assert default_values(BOWL_TABLES["contact"]["friction_cs"], 0.05) == [0.025, 0.15]
    assert default_values(BOWL_TABLES["rod"]["speed"], 0.5) == [0.4, 0.6]


@pytest.mark.slow  # ~60 s: the packaged drop record's fit, then the joint fit
def test_drop_and_bowl_in_one_command(tmp_path, capsys):
    """The joint fit: e_n from the drop record (as contact.restitution_cs), mu_cs from the
    bowl's runs, in one command; the drop's e_n is that of fit-restitution on the same
    record, and a bowl scene whose restitution is far from it is refused."""
    toml = _study(tmp_path, -1.96, [(0.18, -1.70), (0.38, -2.10)], "[drop]\n")
    assert main(["calibrate", str(toml), "--json", "--quiet"]) == 0
    doc = json.loads(capsys.readouterr().out)
    e = doc["parameters"]["contact.restitution_cs"]
    assert e["value"] == pytest.approx(doc["drop"][0]["e_n"], abs=0.1 * e["std"])
    assert abs(doc["parameters"][MU]["value"] - 0.31) < doc["parameters"][MU]["std"]
    far = tmp_path / "far.toml"
    far.write_text(toml.read_text().replace("[bowl]", "[bowl]\nrestitution_tolerance = 0\n"))
    assert main(["calibrate", str(far), "--json", "--quiet"]) == 4
    doc = json.loads(capsys.readouterr().out)
    assert doc["parameters"]["contact.restitution_cs"]["value"] is not None
    assert "set contact.restitution_cs" in doc["parameters"][MU]["reasons"][-1]


@pytest.mark.slow  # ~60 s: two small bowls run by the command, then read again
def test_command_runs_the_bowl_where_a_run_is_missing(tmp_path, capsys):
    scene = tmp_path / "small.toml"
    scene.write_text("[media]\ncount = 150\n[rod]\nbottom = 0.004\n[run]\nsettle_time = 0.02\n"
                     "revolutions = 0.08\nwindow_start = 0.02\nwindow_end = 0.08\n")
    toml = tmp_path / "cal.toml"
    toml.write_text('[bowl]\nconfig = "small.toml"\nvalues = [0.1, 0.6]\nruns = "runs"\n')
    main(["calibrate", str(toml), "--json", "--quiet"])
    first = json.loads(capsys.readouterr().out)
    assert [r["value"] for r in first["bowl"]["runs"]] == [0.1, 0.6]
    assert all((tmp_path / "runs" / f"{MU}_{v}.h5").is_file() for v in (0.1, 0.6))
    main(["calibrate", str(toml), "--json", "--quiet"])  # read, not rerun
    again = json.loads(capsys.readouterr().out)
    assert again["bowl"]["runs"] == first["bowl"]["runs"]
