"""The declared config tables: every key checked as declared, defaults filled, and the docs'
key tables written from the same declarations."""

import re
from pathlib import Path

import pytest

from diffdem.calibrate.joint import TABLES as CALIBRATE_TABLES
from diffdem.config import TABLES, parse_drop_config
from diffdem.errors import InputError
from diffdem.scenes.bowl import BOWL_TABLES
from diffdem.scenes.drop import DropParams, DropSetup
from diffdem.scenes.drum import DRUM_TABLES
from diffdem.schema import replace_tables

ROOT = Path(__file__).parents[1]


def test_defaults_are_the_scene_defaults():
    cfg = parse_drop_config({})
    assert cfg.params == DropParams() and cfg.setup == DropSetup()
    assert cfg.fit == {"start": 0.6, "fit_modulus": "auto", "max_chi2_red": 4.0}


@pytest.mark.parametrize("doc, needle", [
    ({"fit": {"max_iterations": 10}}, "x.toml: fit.max_iterations must be >= 30, got 10"),
    ({"fit": {"steps_per_contact": 100}}, "fit.steps_per_contact must be >= 200 and <= 100000"),
    ({"fit": {"max_iterations": 40.0}}, "fit.max_iterations must be an integer, got 40.0"),
    ({"ball": {"poisson_ratio": 0.5}}, "ball.poisson_ratio must be > -1 and < 0.5, got 0.5"),
    ({"contact": {"tension": "maybe"}}, 'contact.tension must be one of "allow", "clamp"'),
    ({"test": {"gravity": float("nan")}}, "test.gravity must be finite, got nan"),
    ({"data": {"file": 3}}, "data.file must be a string, got 3"),
    ({"test": {"impacts": True}}, "test.impacts must be an integer, got True"),
])
def test_each_bound_is_checked_with_the_key_named(doc, needle):
    with pytest.raises(InputError) as info:
        parse_drop_config(doc, "x.toml")
    assert needle in str(info.value)


def test_every_declared_key_is_in_the_docs_with_its_default_and_unit():
    text = (ROOT / "docs" / "drop.md").read_text()
    for table, keys in TABLES.items():
        assert f"[{table}]" in text, table
        for name, key in keys.items():
            row = re.search(rf"^\| `{name}` \|.*$", text[text.index(f"[{table}]"):], re.M)
            assert row, f"docs/drop.md has no row for {table}.{name}"
            assert key.unit in row.group(0), (table, name, key.unit)


@pytest.mark.parametrize("name, tables", [("drop.md", TABLES), ("bowl.md", BOWL_TABLES),
                                          ("calibrate.md", CALIBRATE_TABLES),
                                          ("drum.md", DRUM_TABLES)])
def test_docs_key_tables_are_written_from_the_declarations(name, tables):
    text = (ROOT / "docs" / name).read_text()
    assert text.count("<!-- keys: ") == len(tables)
    assert replace_tables(text, tables) == text, "run: python docs/write_tables.py"


def test_an_unknown_key_names_the_page_that_lists_the_keys():
    with pytest.raises(InputError, match=r"ball.colour is not a known key .*: docs/drop.md"):
        parse_drop_config({"ball": {"colour": 1}}, "x.toml")

