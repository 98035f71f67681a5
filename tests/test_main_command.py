"""The README's main job: `diffdem fit-restitution` with no argument fits the packaged sample
record (made by the independent scipy generator with e_n = 0.68) and reports e_n with its error
bar. A user's first command: it runs in the default test run."""

import json

from diffdem.calibrate.drop.plan import SAMPLE_CONFIG
from diffdem.cli import main


def test_packaged_sample_is_shipped_inside_the_package():
    assert SAMPLE_CONFIG.is_file()
    assert (SAMPLE_CONFIG.parent / "sample_drop_record.csv.gz").is_file()


def test_main_command_fits_the_packaged_sample(capsys):
    assert main(["fit-restitution", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["converged"] and report["config"].endswith("sample_drop.toml")
    assert abs(report["e_n"] - 0.68) < max(4 * report["e_n_std"], 1e-4)
    assert 0 < report["e_n_std"] < 1e-3
