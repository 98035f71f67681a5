"""Fitting e_n to independent (scipy) synthetic drop records: accuracy, starts, failure modes.

One vmapped fit of a small batch is compiled once (module fixture) and shared by the tests;
the full grid and the coverage trials live in calibration/drop_test/ (and the slow test here).
"""

import json
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffdem.calibrate.drop.fit import FitOptions, fit_many, sample_residuals, stack
from diffdem.calibrate.drop.plan import expected_first_impact, plan_record, run_plans, summary
from diffdem.calibrate.drop.preprocess import prepare, robust_level
from diffdem.calibrate.drop.synthetic import SyntheticDrop, make_record, write_csv
from diffdem.cli import main
from diffdem.config import parse_drop_config
from diffdem.errors import InputError
from diffdem.io.records import Record
from diffdem.scenes.drop import DropParams, DropSetup

OPTS = FitOptions(impacts=3, steps=1000, feature_steps=500)
LENGTH = 256  # common window length of the batch (one compiled shape)


def _record(seed=0, **kw):
    syn = SyntheticDrop(**{"impacts": 4, **kw})
    t, f, truth = make_record(syn, seed=seed)
    return Record(t, f, f"synthetic seed {seed}"), truth


def _plan(rec, params=None, start=0.6, tol=1e-3, tension="allow", impacts=3):
    params = params or DropParams()
    cfg = parse_drop_config({"ball": {"radius": params.radius},
                             "test": {"drop_height": params.drop_height, "impacts": impacts},
                             "contact": {"tension": tension}})
    p = plan_record(cfg, rec, DropSetup(impacts=impacts, tension=tension), start, tol)
    return replace(p, opts=replace(OPTS, impacts=impacts, tension=tension))


def _shift_third_impact(rec, truth, by):
    """Move the third pulse by ``by`` seconds: no e and height within tolerance explain it."""
    t, f = rec.time, rec.force.copy()
    on, dur = truth["impact_time"][2], truth["contact_duration"][2]
    sel = (t > on - 5e-6) & (t < on + dur + 5e-6)
    pulse = f[sel].copy()
    f[sel] = np.median(f)
    k = int(round(by / np.median(np.diff(t))))
    idx = np.flatnonzero(sel) + k
    f[idx] = pulse
    return Record(t, f, rec.source + " (tampered)")


CASES = [  # (name, synthetic kwargs, seed, start, config radius/height)
    ("e0.40 250kHz start0.95", dict(restitution=0.40, sample_rate=250e3, noise=0.3, offset=0.2),
     1, 0.95),
    ("e0.68 1MHz start0.2", dict(restitution=0.68, sample_rate=1e6, noise=0.1, offset=-0.3), 2,
     0.2),
    ("e0.68 1MHz start0.95", dict(restitution=0.68, sample_rate=1e6, noise=0.1, offset=-0.3), 2,
     0.95),
    ("e0.92 r4mm h15mm 250kHz start0.2", dict(restitution=0.92, sample_rate=250e3, noise=0.3,
                                              radius=4e-3, drop_height=0.015), 3, 0.2),
    ("clamp e0.6 250kHz", dict(restitution=0.6, sample_rate=250e3, noise=0.3, tension="clamp"),
     4, 0.5),
]


@pytest.fixture(scope="module")
def batch():
    plans, truths = [], []
    for _name, kw, seed, start in CASES:
        rec, _ = _record(seed, **kw)
        params = DropParams(radius=kw.get("radius", 3e-3),
                            drop_height=kw.get("drop_height", 0.010) * 1.01)  # 1 % off
        plans.append(_plan(rec, params, start, tol=0.05 * params.drop_height,
                           tension=kw.get("tension", "allow")))
        truths.append(kw["restitution"])
    rec, truth = _record(5, restitution=0.7, sample_rate=250e3, noise=0.3)
    plans.append(_plan(_shift_third_impact(rec, truth, 12e-3), start=0.6))
    truths.append(None)
    # the clamped record needs its own compiled variant; keep the allow ones in one batch
    allow = [i for i, p in enumerate(plans) if p.opts.tension == "allow"]
    datas = [plans[i].data(LENGTH) for i in allow]
    out = jax.block_until_ready(fit_many(stack(datas), OPTS))
    outs = {i: jax.tree_util.tree_map(lambda x, j=j: x[j], out) for j, i in enumerate(allow)}
    rest = [i for i in range(len(plans)) if i not in allow]
    outs.update(zip(rest, run_plans([plans[i] for i in rest])[0], strict=True))
    reports = [summary(plans[i], outs[i]) for i in range(len(plans))]
    return plans, truths, reports, [outs[i] for i in range(len(plans))]


@pytest.mark.parametrize("case", range(len(CASES)), ids=[c[0] for c in CASES])
def test_recovers_e_within_floor_and_error_bar(batch, case):
    plans, truths, reports, _outs = batch
    r = reports[case]
    floor = 0.005 if plans[case].prep.sample_interval < 2e-6 else 0.01
    assert r["converged"], r["warnings"]
    assert abs(r["e_n"] - truths[case]) <= floor
    # much better than the floor, and consistent with the reported 1-sigma
    assert abs(r["e_n"] - truths[case]) <= max(4 * r["e_n_std"], 1e-5)
    assert 0 < r["e_n_std"] < 1e-3
    assert 0.5 < r["chi2_red"] < 3.0
    assert r["tension"] == plans[case].opts.tension


def test_same_optimum_from_both_ends_of_the_start_range(batch):
    _plans, _truths, reports, _outs = batch
    a, b = reports[1], reports[2]
    assert (a["start"], b["start"]) == (0.2, 0.95)
    assert abs(a["e_n"] - b["e_n"]) < 0.1 * a["e_n_std"]


def test_inconsistent_record_is_not_converged(batch):
    _plans, _truths, reports, _outs = batch
    r = reports[-1]
    assert not r["converged"] and r["e_n"] is None and r["e_n_std"] is None
    assert any("NOT CONVERGED" in w for w in r["warnings"])


def test_reduced_chi2_gate_withholds_e(batch):
    """A fit worse than fit.max_chi2_red reports no e_n; the same fit is accepted above it."""
    plans, _truths, reports, outs = batch
    r = reports[1]
    assert r["converged"] and r["max_chi2_red"] == 4.0
    assert len(r["start_chi2_red"]) == r["starts"] == 5
    strict = summary(replace(plans[1], max_chi2_red=0.5 * r["chi2_red"]), outs[1])
    assert not strict["converged"] and strict["e_n"] is None
    assert any("fit.max_chi2_red" in w for w in strict["warnings"])


def test_noise_and_offset_estimated_from_record(batch):
    plans, _truths, reports, _outs = batch
    assert reports[1]["noise_sigma_N"] == pytest.approx(0.1, rel=0.03)
    assert reports[1]["nuisance"]["offset"]["value"] == pytest.approx(-0.3, abs=0.003)
    assert reports[0]["noise_sigma_N"] == pytest.approx(0.3, rel=0.03)
    # the modulus factor is fitted only where a contact spans >= 10 samples
    assert reports[1]["nuisance"]["modulus_factor"]["fitted"]
    assert not reports[0]["nuisance"]["modulus_factor"]["fitted"]
    assert reports[1]["nuisance"]["modulus_factor"]["value"] == pytest.approx(1.0, abs=0.01)
    # the height was configured 1 % high: the fit moves it back within its tolerance
    assert reports[1]["nuisance"]["drop_height"]["value"] == pytest.approx(0.010, rel=2e-3)


def test_gradient_of_sample_loss_matches_finite_differences():
    rec, _ = _record(7, restitution=0.7, sample_rate=250e3, noise=0.3)
    p = _plan(rec)
    d = p.data()
    theta0 = jnp.array([0.7, 0.010, 0.0, float(d.baseline), 1.0])

    def loss(e):
        return 0.5 * jnp.sum(sample_residuals(theta0.at[0].set(e), d, OPTS, 1000)[0] ** 2)

    # near, but not at, the optimum: the first impact onset is taken from the record
    t1 = float(p.prep.centroid[0]) - 10.5e-6
    theta0 = theta0.at[2].set(t1)
    # the interpolated contact grids make the loss piecewise smooth: finite differences agree
    # with the exact gradient once the step stays within one piece (1e-8 here, 1e-6 spans kinks)
    g = jax.grad(loss)(0.701)
    h = 1e-8
    fd = (loss(0.701 + h) - loss(0.701 - h)) / (2 * h)
    assert abs(float(g)) > 1e4
    assert float(g) == pytest.approx(float(fd), rel=1e-4)


def test_detection_baseline_and_bad_records():
    rec, _ = _record(8, restitution=0.68, sample_rate=250e3, noise=0.3, offset=0.7)
    base, sig = robust_level(rec.force)
    assert base == pytest.approx(0.7, abs=0.02) and sig == pytest.approx(0.3, rel=0.05)
    tc, peaks = expected_first_impact(DropParams(), 1e-3, "allow")
    prep = prepare(rec, 3, tc, peaks)
    assert prep.found == 4 and len(prep.impacts) == 3
    assert [i.peak_force for i in prep.impacts] == sorted(
        [i.peak_force for i in prep.impacts], reverse=True)
    with pytest.raises(InputError, match=r"found 4 impact\(s\), 5 requested"):
        prepare(rec, 5, tc, peaks)
    kn = Record(rec.time, rec.force / 1000.0, "kN.csv")  # the same record in kN
    with pytest.raises(InputError, match="far below .* wrong force unit"):
        prepare(kn, 3, tc, peaks)
    flat = Record(rec.time, np.random.default_rng(0).normal(0, 0.3, rec.time.size), "flat.csv")
    with pytest.raises(InputError, match="no impact found"):
        prepare(flat, 3, tc, peaks)


def _write_case(tmp_path, name="drop.toml", extra=""):
    rec, _ = _record(9, restitution=0.75, sample_rate=250e3, noise=0.2, offset=0.1)
    write_csv(tmp_path / "rec.csv", rec.time, rec.force)
    (tmp_path / name).write_text(
        '[test]\nimpacts = 3\n[data]\nfile = "rec.csv"\n'
        "[fit]\nsteps_per_contact = 1000\nmax_iterations = 120\n" + extra)
    return tmp_path / name


@pytest.mark.parametrize("extra, message", [
    ("start = 1.5\n", "fit.start must be > 0 and < 1, got 1.5"),
    ("fit_modulus = 'maybe'\n", "fit.fit_modulus must be"),
    ("height_tolerance = 0.02\n", "must be below the drop height"),
    ("max_chi2_red = 0.5\n", "fit.max_chi2_red must be >= 1, got 0.5"),
    ("[ball]\nradius = -1.0\n", "ball.radius must be > 0, got -1.0"),
])
def test_cli_bad_config_exit_2_nothing_written(tmp_path, capsys, extra, message):
    cfg = _write_case(tmp_path, extra=extra)
    out = tmp_path / "out"
    assert main(["fit-restitution", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not out.exists()


def test_cli_too_few_impacts_exit_2(tmp_path, capsys):
    cfg = _write_case(tmp_path, extra="")
    cfg.write_text(cfg.read_text().replace("impacts = 3", "impacts = 6"))
    assert main(["fit-restitution", str(cfg), "--json"]) == 2
    err = capsys.readouterr().err
    assert "found 4 impact(s), 6 requested" in err and err.count("\n") == 1


@pytest.mark.slow
def test_cli_json_and_outputs(tmp_path, capsys):
    cfg = _write_case(tmp_path)
    out = tmp_path / "out"
    assert main(["fit-restitution", str(cfg), "--json", "--out", str(out)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert abs(doc["e_n"] - 0.75) < 0.01 and doc["converged"] and doc["tension"] == "allow"
    assert len(doc["impacts"]) == 3 and doc["iterations"] > 0
    assert sorted(p.name for p in out.iterdir()) == ["fit.json", "fit.png", "fitted_force.csv"]
    assert (out / "fit.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
def test_coverage_small():
    """2-sigma coverage over seeded trials (the study runs more; this is a slow spot check)."""
    plans, truths = [], []
    rng = np.random.default_rng(11)
    for seed in range(20):
        rec, _ = _record(100 + seed, restitution=0.68, sample_rate=250e3, noise=0.3)
        plans.append(_plan(rec, start=float(rng.uniform(0.2, 0.95))))
        truths.append(0.68)
    datas = [p.data(LENGTH) for p in plans]
    out = fit_many(stack(datas), OPTS)
    z = []
    for i, p in enumerate(plans):
        r = summary(p, jax.tree_util.tree_map(lambda x, i=i: x[i], out))
        assert r["converged"]
        z.append(abs(r["e_n"] - truths[i]) / r["e_n_std"])
    assert np.mean(np.array(z) <= 2) >= 0.9


@pytest.mark.slow  # ~70 s: a second vmapped fit compiled (the module batch covers vmap)
def test_cli_several_configs_are_fitted_together(tmp_path, capsys):
    """Two CONFIGs in one call: one compiled fit (vmapped on an accelerator, one after another
    on a CPU), each its own report and folder."""
    (tmp_path / "a").mkdir()
    a = _write_case(tmp_path / "a", name="a.toml")
    rec, _ = _record(10, restitution=0.55, sample_rate=250e3, noise=0.2, offset=-0.2)
    (tmp_path / "b").mkdir()
    write_csv(tmp_path / "b" / "rec.csv", rec.time, rec.force)
    b = tmp_path / "b" / "b.toml"
    b.write_text(a.read_text())
    out = tmp_path / "out"
    assert main(["fit-restitution", str(a), str(b), "--json", "--out", str(out),
                 "--compare-sequential"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["converged"] and [f["config"] for f in doc["fits"]] == [str(a), str(b)]
    assert abs(doc["fits"][0]["e_n"] - 0.75) < 0.01 and abs(doc["fits"][1]["e_n"] - 0.55) < 0.01
    timing = doc["timing"]  # the speed-up is the two clocks' ratio (not a number typed in)
    assert timing["records"] == 2 and timing["fit_wall_s"] > 0
    assert timing["speedup"] == pytest.approx(timing["sequential_wall_s"] / timing["fit_wall_s"],
                                              rel=1e-12)
    assert doc["timing"]["batched"] == (jax.default_backend() != "cpu")
    assert sorted(p.name for p in out.iterdir()) == ["01_a", "02_b"]
    assert (out / "02_b" / "fit.json").exists()
