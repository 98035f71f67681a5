"""Fits of records from real set-ups (independent scipy records, calibrate.drop.synthetic):
a plate ringing on its sensor, a drifting and humming baseline, e that depends on the speed.

The floors are the ones a user of a real drop rig needs: with the sensor described, e_n within
0.005 and inside 2 sigma; with it not described, either recovered within 0.01 or refused
(exit 4) by name; never a confident wrong e_n.
"""

from dataclasses import replace

import numpy as np
import pytest

from diffdem.calibrate.drop.plan import plan_record, run_plans, summary
from diffdem.calibrate.drop.preprocess import detect_ringing, fit_baseline
from diffdem.calibrate.drop.synthetic import SyntheticDrop, make_record, write_csv
from diffdem.cli import main
from diffdem.config import parse_drop_config
from diffdem.errors import InputError
from diffdem.io.records import Record

RING = dict(plate_mass=0.02, sensor_frequency=40e3, sensor_damping_ratio=0.03)
K_S = 0.02 * (2 * np.pi * 40e3) ** 2
SENSOR_GIVEN = {"model": "mass-spring", "plate_mass": 0.02, "stiffness": K_S,
                "damping_ratio": 0.03}


def _fit(syn: SyntheticDrop, seed: int, sensor=None, law="constant", steps=2000,
         defaults=False):
    t, f, truth = make_record(syn, seed=seed)
    doc = {"test": {"impacts": 3}, "contact": {"restitution_law": law}}
    if sensor is not None:
        doc["sensor"] = sensor
    cfg = parse_drop_config(doc, "<test>")
    p = plan_record(cfg, Record(t, f, f"seed {seed}"), cfg.setup, 0.6, 1e-3)
    if not defaults:  # a coarser grid than the command's, for speed
        p = replace(p, opts=replace(p.opts, steps=steps, feature_steps=500))
    (out,), _ = run_plans([p])
    return summary(p, out), truth


@pytest.fixture(scope="module")
def ringing_record():
    return SyntheticDrop(**RING)


def test_with_the_sensor_given_e_n_is_within_0_005_and_2_sigma(ringing_record):
    r, truth = _fit(ringing_record, 11, SENSOR_GIVEN, defaults=True)  # what the command does
    assert r["converged"] and r["sensor"]["model"] == "mass-spring"
    assert abs(r["e_n"] - 0.68) < 0.005
    assert abs(r["e_n"] - 0.68) < 2 * r["e_n_std"]
    # each impact's own restitution (its flight times) is the material's; the ball's rebound
    # ratio is below it (the plate keeps some of the energy) and is the generator's
    for imp, ball in zip(r["impacts"], truth["restitution_ball"], strict=False):
        assert abs(imp["restitution"] - 0.68) < 0.005
        if imp["ball_rebound_ratio"] is not None:
            assert abs(imp["ball_rebound_ratio"] - ball) < 3 * imp["restitution_std"]
    assert r["impacts"][0]["ball_rebound_ratio"] < 0.678


def test_auto_finds_the_ringing_and_refuses_without_the_plate_mass(ringing_record):
    """The ringing gives stiffness / mass only; the plate mass moves e_n by ~3e-3 per factor 2
    and the record does not resolve it: no e_n, and the warning says what to give."""
    r, _ = _fit(ringing_record, 12)
    assert "rings at" in r["sensor"]["why"] and r["sensor"]["model"] == "mass-spring"
    freq = r["sensor"]["ringing"]["frequency_Hz"]
    assert freq == pytest.approx(40e3 * np.sqrt(1 - 0.03**2), rel=5e-3)
    assert not r["converged"] and r["e_n"] is None
    assert any("sensor.plate_mass" in w and "rings at" in w for w in r["warnings"])


@pytest.mark.slow  # a third sensor fit (~40 s); the study covers the case on 27 set-ups
def test_auto_with_the_plate_mass_given_fits_stiffness_and_damping(ringing_record):
    r, _ = _fit(ringing_record, 16, {"plate_mass": 0.02})
    assert r["converged"] and r["sensor"]["model"] == "mass-spring"
    assert abs(r["e_n"] - 0.68) < 0.005 and abs(r["e_n"] - 0.68) < 3 * r["e_n_std"]
    assert r["sensor"]["resonance_Hz"] == pytest.approx(40e3, rel=1e-3)
    assert r["sensor"]["sensor_damping_ratio"]["value"] == pytest.approx(0.03, rel=0.05)


@pytest.mark.slow  # a CLI run of its own (~45 s); the refusal's reason is checked by name
def test_an_ideal_sensor_on_a_ringing_record_is_refused_by_name(ringing_record, tmp_path,
                                                                capsys):
    t, f, _ = make_record(ringing_record, seed=13)
    write_csv(tmp_path / "rec.csv", t, f)
    (tmp_path / "cfg.toml").write_text('[data]\nfile = "rec.csv"\n[sensor]\nmodel = "ideal"\n'
                                       '[fit]\nsteps_per_contact = 1000\n')
    code = main(["fit-restitution", str(tmp_path / "cfg.toml"), "--json"])
    assert code == 4
    out = capsys.readouterr().out
    assert "rings at" in out and "sensor.model" in out and '"e_n": null' in out


def test_drift_and_hum_at_250_khz_are_removed():
    syn = SyntheticDrop(sample_rate=250e3, noise=0.1, drift=3.0, hum_amplitude=0.1,
                        hum_frequency=50.0)
    r, _ = _fit(syn, 14)
    assert r["converged"] and abs(r["e_n"] - 0.68) < 0.01
    bm = r["baseline_model"]
    assert bm["drift_N_per_s"] == pytest.approx(3.0, abs=5 * bm["drift_std_N_per_s"] + 0.05)
    assert bm["hum_frequency_Hz"] == pytest.approx(50.0, abs=0.1)
    assert bm["hum_amplitudes_N"][0] == pytest.approx(0.1, rel=0.1)


def test_a_refused_fit_holds_no_confident_number():
    """A record whose e depends on the impact speed, refused by the constant-e fit: every
    derived value of its report is null or has a 2-sigma interval that holds the truth (each
    impact's own e, its approach speed, the last iterate against the impacts' range); the
    fitted nuisances carry no error bar of the refused model."""
    syn = SyntheticDrop(restitution=0.6, restitution_slope=0.2)
    r, truth = _fit(syn, 15)
    assert not r["converged"] and r["e_n"] is None and r["e_n_std"] is None
    e_true = np.asarray(truth["restitution_material"], float)
    for imp, e in zip(r["impacts"], e_true, strict=False):
        assert abs(imp["restitution"] - e) <= 2 * imp["restitution_std"], (imp, e)
        assert "refused" in imp
    v_true = np.asarray(truth["v_in"], float)
    for imp, v in zip(r["impacts"], v_true, strict=False):
        assert abs(imp["v_in_m_s"] - v) <= 2 * imp["v_in_std_m_s"], (imp, v)
    k = len(r["impacts"])
    lo, hi = e_true[:k].min(), e_true[:k].max()
    e, s = r["e_n_last_iterate"], r["e_n_last_iterate_std"]
    assert e - 2 * s <= lo and hi <= e + 2 * s  # covers every impact's e, not just one
    for name, entry in r["nuisance"].items():
        if entry["fitted"]:
            assert entry["std"] is None and "refused" in entry, name


@pytest.mark.slow  # two fits, two compilations (~90 s)
def test_speed_dependent_e_is_refused_by_one_e_n_and_fitted_by_the_linear_law():
    syn = SyntheticDrop(restitution=0.6, restitution_slope=0.2)
    r_const, truth = _fit(syn, 15)
    assert not r_const["converged"] and r_const["e_n"] is None
    assert any("restitution_law" in w for w in r_const["warnings"])
    r, _ = _fit(syn, 15, law="linear")
    assert r["converged"]
    for imp, e_true in zip(r["impacts"], truth["restitution_material"], strict=False):
        assert abs(imp["restitution"] - e_true) < 0.005
    law = r["restitution_law"]
    assert abs(law["e_0"] - 0.6) < 3 * law["e_0_std"] + 0.005
    assert abs(law["e_1_s_per_m"] - 0.2) < 3 * law["e_1_std_s_per_m"] + 0.02


def test_baseline_fit_finds_drift_and_hum_and_nothing_in_white_noise():
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 0.2, 4e-6)
    noise = rng.normal(0.0, 0.1, t.size)
    quiet = np.ones(t.size, bool)
    flat = fit_baseline(t, noise, quiet, 0.1)
    assert flat.drift == 0.0 and flat.hum_frequency == 0.0
    f = noise + 2.0 * (t - 0.1) + 0.1 * np.cos(2 * np.pi * 59.7 * t + 1.0)
    b = fit_baseline(t, f, quiet, 0.1)
    assert b.drift == pytest.approx(2.0, abs=5 * b.drift_std)
    assert b.hum_frequency == pytest.approx(59.7, abs=0.06)
    assert b.hum_amplitudes[0] == pytest.approx(0.1, rel=0.05)


def test_ringing_detector_reads_frequency_and_decay_and_ignores_noise():
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 1e-3, 1e-6)
    ring = 5.0 * np.exp(-7000.0 * t) * np.cos(2 * np.pi * 38e3 * t + 0.3)
    found = detect_ringing(t, ring + rng.normal(0, 0.1, t.size), 0.1, 0.0, 1e-3)
    assert found.found
    assert found.frequency == pytest.approx(38e3, rel=1e-3)
    assert found.decay == pytest.approx(7000.0, rel=0.02)
    assert not detect_ringing(t, rng.normal(0, 0.1, t.size), 0.1, 0.0, 1e-3).found


@pytest.mark.parametrize("table, key", [
    ({"plate_mass": -0.02}, "sensor.plate_mass"),
    ({"damping_ratio": 1.0}, "sensor.damping_ratio"),
    ({"damping_ratio": -0.1}, "sensor.damping_ratio"),
    ({"model": "piezo"}, "sensor.model"),
    ({"stiffness": 0}, "sensor.stiffness"),
])
def test_bad_sensor_values_are_input_errors_naming_the_key(table, key, tmp_path, capsys):
    with pytest.raises(InputError, match=key.replace(".", r"\.")):
        parse_drop_config({"sensor": table}, "<x>")
    keys = "\n".join(f"{k} = {v!r}".replace("'", '"') for k, v in table.items())
    (tmp_path / "bad.toml").write_text(f"[sensor]\n{keys}\n")
    assert main(["fit-restitution", str(tmp_path / "bad.toml")]) == 2
    assert key in capsys.readouterr().err


def test_drop_simulates_the_described_sensor_and_refuses_half_a_description(tmp_path, capsys):
    cfg = tmp_path / "s.toml"
    cfg.write_text(f"[sensor]\nplate_mass = 0.02\nstiffness = {K_S}\ndamping_ratio = 0.03\n")
    assert main(["drop", str(cfg), "--json"]) == 0
    out = capsys.readouterr().out
    assert '"sensor": "mass-spring"' in out
    cfg.write_text('[sensor]\nmodel = "mass-spring"\nplate_mass = 0.02\n')
    assert main(["drop", str(cfg)]) == 2
    assert "sensor.stiffness" in capsys.readouterr().err
