"""Bad input, generated (hypothesis): configs of every scene command with one key given a wrong
type, a unit-less string, an out-of-range, NaN, infinite or huge number, an unknown key, a
duplicate key, or an empty or garbage file; drop records with missing columns, non-monotonic
or repeated times, NaN and inf, empty and huge files. Each ends in exit 2 with one line that
names the file, key or value, or is a valid input; never a traceback, never an output file.

A valid input is stopped where its run would start (the simulation is replaced by a sentinel):
what is generated here is the input layer; the runs are the other tests' business (a handful
of valid configs run for a few steps at the end). Kept small for CI (examples per command
below); ``benchmarks/faults.py`` runs the same generators with many more examples.
"""

import json
import math
import os
import re

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from diffdem.calibrate.joint import TABLES as CALIBRATE_TABLES  # noqa: E402
from diffdem.cli import main  # noqa: E402
from diffdem.scenes.bowl import BOWL_TABLES  # noqa: E402
from diffdem.scenes.drop import DROP_TABLES  # noqa: E402
from diffdem.scenes.drum import DRUM_TABLES  # noqa: E402
from diffdem.schema import INTEGER, NUMBER, NUMBERS, STRING  # noqa: E402

#: examples per command in CI (the campaign script runs more: DIFFDEM_FAULT_EXAMPLES)
EXAMPLES = int(os.environ.get("DIFFDEM_FAULT_EXAMPLES", "25"))
SCENES = {"bowl": BOWL_TABLES, "drum": DRUM_TABLES, "fit-restitution": DROP_TABLES,
          "drop": DROP_TABLES, "calibrate": CALIBRATE_TABLES, "sensitivity bowl": BOWL_TABLES,
          "sensitivity drop": DROP_TABLES}


class Ran(Exception):
    """The input was valid: the command got as far as starting its run."""


@pytest.fixture
def stop_at_the_run(monkeypatch):
    def ran(*args, **kwargs):
        raise Ran

    import importlib

    plan = importlib.import_module("diffdem.calibrate.drop.plan")  # (the package shadows it)
    driver = importlib.import_module("diffdem.driver")

    drop = importlib.import_module("diffdem.scenes.drop")
    monkeypatch.setattr(importlib.import_module("diffdem.sensitivity"), "drop_sensitivities",
                        ran)
    monkeypatch.setattr(driver, "run", ran)
    monkeypatch.setattr(plan, "run_plans", ran)
    monkeypatch.setattr(drop, "simulate_drop_jit", ran)


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def bad_values(key):
    """Values a user could type for ``key``: wrong types, out of range, non-finite, huge."""
    wrong = st.one_of(st.booleans(), st.lists(st.integers(-3, 3), max_size=3),
                      st.dictionaries(st.sampled_from("ab"), st.integers(0, 2), max_size=2),
                      st.text(max_size=8))
    numbers = st.one_of(st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300, 0.0,
                                         -1.0, 1e-300]),
                        st.floats(allow_nan=True, allow_infinity=True),
                        st.integers(-10**20, 10**20))
    if key.kind in (NUMBER, INTEGER, NUMBERS):
        edges = [b for b in (key.lo, key.hi) if b is not None]
        near = st.sampled_from([b + d for b in edges for d in (-1e-9, 0.0, 1e-9)] or [0.0])
        return st.one_of(wrong, numbers, near, st.sampled_from(["1 m", "0.5 s", "fast"]))
    if key.kind == STRING:
        return st.one_of(wrong.filter(lambda v: not isinstance(v, str)), numbers,
                         st.sampled_from(["", " ", "ANALYTIC", "no-such-choice", "../x",
                                          "\u00e9\u00e8"] + [c.upper() for c in key.choices]))
    return st.one_of(wrong, numbers)


def _keys(tables):
    return [(t, k, key) for t, keys in tables.items() for k, key in keys.items()]


def configs(command):
    """(TOML text, what it mutates) of one bad edit, or a whole bad file."""
    keys = _keys(SCENES[command])
    one = st.sampled_from(keys).flatmap(
        lambda tk: bad_values(tk[2]).map(
            lambda v: (f"[{tk[0]}]\n{tk[1]} = {toml_value(v)}\n", f"{tk[0]}.{tk[1]}")))
    unknown = st.sampled_from(keys).map(
        lambda tk: (f"[{tk[0]}]\n{tk[1]}_typo = 1\n", f"{tk[1]}_typo"))
    table = st.sampled_from(["nosuchtable", "Bowl", "run.extra"]).map(
        lambda t: (f"[{t}]\nx = 1\n", t.split(".")[0]))
    dup = st.sampled_from(keys).map(
        lambda tk: (f"[{tk[0]}]\n{tk[1]} = 1\n{tk[1]} = 2\n", "toml"))
    whole = st.sampled_from([("", None), ("\x00\x01\x02 not toml [[[", "toml"),
                             ("[run\nx=1", "toml"), ("x" * 300_000 + " = ", "toml"),
                             ("=" * 10, "toml")])
    return st.one_of(one, one, one, unknown, table, dup, whole)


def _check(code, err, path, what, out_dir):
    lines = err.strip().splitlines()
    assert "Traceback" not in err
    assert code == 2, (code, err)
    assert len(lines) == 1, err
    # the file, the key, or the record the config names (a value that makes the record
    # impossible for this ball is named by the record's check: "... or wrong config?")
    named = [str(path), path.name, "sample_drop_record"] + ([what] if what else [])
    # or another key or option the message blames (a heavy ball's dt outgrows a window)
    other = re.search(r"\b[a-z_]+\.[a-z_]+ ?=|--[a-z-]+", lines[0])
    assert (any(n in lines[0] for n in named) or other
            or "toml" in lines[0].lower()), (what, lines[0])
    assert not any(out_dir.iterdir()), list(out_dir.iterdir())  # no output, not half of one


def _run(command, cfg, out_dir, capsys):
    argv = [*command.split(), str(cfg)]
    if command in ("bowl", "drum"):
        argv += ["--quiet", "--out", str(out_dir / "run.h5")]
    elif command == "calibrate":
        argv += ["--quiet", "--out", str(out_dir / "cal.json")]
    elif command.startswith("sensitivity"):
        argv += ["--out", str(out_dir / "sens")]
    else:
        argv += ["--out", str(out_dir / "fit")]
    try:
        code = main(argv)
    except Ran:
        return None, ""
    return code, capsys.readouterr().err


@pytest.mark.parametrize("command", list(SCENES))
def test_generated_configs_end_in_exit_2_by_name_or_are_valid(command, tmp_path_factory,
                                                             capsys, stop_at_the_run):
    from importlib.resources import files

    sample = files("diffdem") / "data" / "sample_drop.toml"

    @settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(configs(command))
    def check(doc):
        text, what = doc
        folder = tmp_path_factory.mktemp("cfg")
        out_dir = folder / "out"
        out_dir.mkdir()
        if command in ("fit-restitution", "drop", "sensitivity drop"):  # the sample, edited
            record = sample.parent / "sample_drop_record.csv.gz"
            base = sample.read_text().replace('file = "sample_drop_record.csv.gz"',
                                              f'file = "{record}"')
            text = _merged(base, text) if text else text
        cfg = folder / "case.toml"
        cfg.write_text(text, encoding="utf-8", errors="surrogateescape")
        code, err = _run(command, cfg, out_dir, capsys)
        if code is None:
            return  # valid: it got as far as its run
        _check(code, err, cfg, what, out_dir)

    check()


def _merged(base: str, edit: str) -> str:
    """``base`` TOML with the one table of ``edit`` put in place of its own keys (an edited
    key replaces the sample's; a new table is appended)."""
    head = edit.splitlines()[0]
    body = edit.splitlines()[1:]
    if head not in base.splitlines() or not head.startswith("["):
        return base + "\n" + edit
    names = {ln.split("=")[0].strip() for ln in body if "=" in ln}
    out, table = [], None
    for ln in base.splitlines():
        if ln.startswith("["):
            table = ln
        if table == head and "=" in ln and ln.split("=")[0].strip() in names:
            continue
        out.append(ln)
        if ln == head:
            out += body
    return "\n".join(out) + "\n"


def records():
    """CSV text of a drop record gone wrong in one way (None: a header-only file, etc.)."""
    n = st.integers(0, 40)

    def table(rows, cols):
        return "\n".join([",".join(cols)] + [",".join(map(repr, r)) for r in rows]) + "\n"

    t = np.arange(40) * 4e-6
    floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
    good_cols = ["time_s", "force_N"]
    return st.one_of(
        st.just(""), st.just("time_s,force_N\n"), st.just("\x89PNG\r\n\x1a\n" + "\x00" * 64),
        st.just("time_s;force_N\n0;1\n"),
        n.map(lambda k: table([(float(t[i]), 0.1) for i in range(k)], ["time", "force_N"])),
        n.map(lambda k: table([(float(t[i]),) for i in range(k)], ["time_s"])),
        st.lists(st.tuples(floats, floats), min_size=1, max_size=30).map(
            lambda rows: table(rows, good_cols)),
        n.map(lambda k: table([(float(t[-1 - i]), 0.1) for i in range(k)], good_cols)),
        n.map(lambda k: table([(0.0, 0.1)] * max(k, 2), good_cols)),
        st.just("time_s,force_N\n" + "0.0,abc\n" * 5),
        st.just("time_s,force_N\n" + "".join(f"{i * 4e-6!r},0.1\n" for i in range(200_000))),
    )


def test_generated_records_end_in_exit_2_by_name_or_are_valid(tmp_path_factory, capsys,
                                                              stop_at_the_run):
    @settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(records())
    def check(text):
        folder = tmp_path_factory.mktemp("rec")
        out_dir = folder / "out"
        out_dir.mkdir()
        rec = folder / "rec.csv"
        rec.write_text(text, encoding="utf-8", errors="surrogateescape")
        cfg = folder / "case.toml"
        cfg.write_text(f'[data]\nfile = "{rec.name}"\n')
        code, err = _run("fit-restitution", cfg, out_dir, capsys)
        if code is None:
            return
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and "Traceback" not in err, (code, err)
        assert rec.name in lines[0] or cfg.name in lines[0], lines[0]
        assert not any(out_dir.iterdir())

    check()
