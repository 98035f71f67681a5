"""`diffdem drop`: output contract and one-line errors with exit code 2."""

import json
import subprocess
import sys

import numpy as np
import pytest

from diffdem.cli import main


def run_cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_drop_json_reports_paper_impacts(capsys):
    code, out, err = run_cli(capsys, "drop", "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["tension"] == "allow" and len(doc["impacts"]) == 3
    first = doc["impacts"][0]
    assert set(first) >= {"time_s", "peak_force_N", "contact_duration_s", "v_in_m_s",
                          "v_out_m_s", "restitution"}
    assert first["peak_force_N"] == pytest.approx(19.6, abs=0.1)
    assert first["restitution"] == pytest.approx(0.68, rel=1e-3)


def test_drop_config_overrides_and_force_record(tmp_path, capsys):
    cfg = tmp_path / "exp.toml"
    cfg.write_text('[ball]\nradius = 2.5e-3\n[test]\ndrop_height = 0.02\nimpacts = 2\n'
                   '[contact]\nrestitution = 0.5\ntension = "clamp"\n')
    out_csv = tmp_path / "rec" / "force.csv"
    code, out, err = run_cli(capsys, "drop", str(cfg), "--restitution", "0.6", "--out",
                             str(out_csv), "--sample-rate", "2e6")
    assert code == 0, err
    assert "no tension" in out and "e_n = 0.6" in out
    data = np.loadtxt(out_csv, delimiter=",", skiprows=1)
    assert data.shape[1] == 2 and np.all(np.diff(data[:, 0]) > 0)
    assert data[:, 1].max() > 1.0 and data[0, 1] == 0.0
    code, out, _ = run_cli(capsys, "drop", str(cfg), "--json", "--no-tension")
    doc = json.loads(out)
    assert len(doc["impacts"]) == 2 and doc["impacts"][0]["restitution"] == pytest.approx(
        0.5, rel=1e-3)


@pytest.mark.parametrize("content, argv, needle", [
    ("[ball]\nradius = -3e-3\n", [], "ball.radius"),
    ("[ball]\ncolour = 1\n", [], "ball.colour is not a known key"),
    ("[ball]\nradius = 'big'\n", [], "must be a number"),
    ("[ball]\npoisson_ratio = 0.5\n", [], "ball.poisson_ratio"),
    ("[contact]\nrestitution = 1.3\n", [], "contact.restitution"),
    ("[contact]\ntension = 'maybe'\n", [], "contact.tension"),
    ("[wobble]\nx = 1\n", [], "unknown table [wobble]"),
    ("[test]\nimpacts = 0\n", [], "test.impacts"),
    ("radius = = 3\n", [], "not valid TOML"),
    ("", ["--restitution", "1.3"], "--restitution"),
    ("", ["--restitution", "nan"], "--restitution"),
])
def test_bad_input_gives_one_line_and_exit_2(tmp_path, capsys, content, argv, needle):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(content)
    code, out, err = run_cli(capsys, "drop", str(cfg), *argv)
    assert code == 2
    assert needle in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_missing_file_and_usage_errors_exit_2(capsys):
    code, _, err = run_cli(capsys, "drop", "/no/such/exp.toml")
    assert code == 2 and "/no/such/exp.toml" in err
    with pytest.raises(SystemExit) as exc:
        main(["drop", "--restitution", "abc"])
    assert exc.value.code == 2


def test_console_script_runs_without_traceback():
    proc = subprocess.run([sys.executable, "-m", "diffdem.cli", "drop", "--impacts", "1"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "impact" in proc.stdout and "Traceback" not in proc.stderr


@pytest.mark.parametrize("name", ["force.csv", "force.csv.gz", "force.h5"])
def test_drop_force_record_reads_back_in_every_format(tmp_path, capsys, name):
    from diffdem.io.records import read_record

    code, _, err = run_cli(capsys, "drop", "--impacts", "1", "--out", str(tmp_path / name))
    assert code == 0, err
    rec = read_record(tmp_path / name)
    assert rec.sample_interval == pytest.approx(1e-6, rel=1e-9)
    assert rec.force.max() == pytest.approx(19.6, abs=0.1)
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]  # no partial file left


def test_bad_precision_variable_is_one_line_and_exit_2(tmp_path):
    import os
    import shutil

    script = shutil.which("diffdem", path=os.path.dirname(sys.executable)) or shutil.which(
        "diffdem")
    if script is None:
        pytest.skip("the diffdem console script is not installed")
    env = {**os.environ, "DIFFDEM_PRECISION": "float16"}
    proc = subprocess.run([script, "drop"], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 2
    assert "DIFFDEM_PRECISION" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
