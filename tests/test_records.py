"""Reading force records: formats, column names, and every malformed file named clearly."""

import gzip

import h5py
import numpy as np
import pytest

from diffdem.errors import InputError
from diffdem.io.records import DataSpec, read_record

T = np.arange(40) * 1e-6
F = np.sin(T * 1e5)


def _csv(path, header="time_s,force_N", rows=None):
    rows = rows if rows is not None else [f"{t:.17g},{f:.17g}" for t, f in zip(T, F, strict=True)]
    path.write_text("\n".join([header, *rows]) + "\n")
    return path


def test_csv_roundtrip_exact(tmp_path):
    rec = read_record(_csv(tmp_path / "r.csv"))
    assert np.array_equal(rec.time, T) and np.array_equal(rec.force, F)
    assert rec.sample_interval == pytest.approx(1e-6)


def test_gzip_and_comments_and_custom_columns(tmp_path):
    body = "# sensor: K9333\nforce,t\n" + "".join(f"{f:.17g},{t:.17g}\n" for t, f in zip(T, F,
                                                                                 strict=True))
    path = tmp_path / "r.csv.gz"
    with gzip.open(path, "wt") as fh:
        fh.write(body)
    rec = read_record(path, DataSpec(time_column="t", force_column="force"))
    assert np.array_equal(rec.time, T) and np.array_equal(rec.force, F)


def test_hdf5(tmp_path):
    path = tmp_path / "r.h5"
    with h5py.File(path, "w") as fh:
        fh["daq/t"] = T
        fh["daq/f"] = F
    rec = read_record(path, DataSpec(time_dataset="daq/t", force_dataset="daq/f"))
    assert np.array_equal(rec.force, F)
    with pytest.raises(InputError, match=r"no dataset 'time_s'.*daq/f"):
        read_record(path)


def test_hdf5_nan(tmp_path):
    path = tmp_path / "r.h5"
    bad = F.copy()
    bad[7] = np.nan
    with h5py.File(path, "w") as fh:
        fh["time_s"], fh["force_N"] = T, bad
    with pytest.raises(InputError, match="'force_N', element 7"):
        read_record(path)


@pytest.mark.parametrize("make, message", [
    (lambda p: p, "no such data file"),
    (lambda p: (p.write_text(""), p)[1], "empty"),
    (lambda p: (p.write_text("time_s,force_N\n"), p)[1], "no data rows"),
    (lambda p: _csv(p, header="t,force_N"), r"no column 'time_s' \(data.time_column\)"),
    (lambda p: _csv(p, rows=[f"{t},{f}" if i != 5 else f"{t},abc"
                             for i, (t, f) in enumerate(zip(T, F, strict=True))]),
     r"line 7, column 'force_N': not a number \('abc'\)"),
    (lambda p: _csv(p, rows=[f"{t},{f}" if i != 3 else f"{t},nan"
                             for i, (t, f) in enumerate(zip(T, F, strict=True))]),
     "line 5, column 'force_N': 'nan' is not a finite number"),
    (lambda p: _csv(p, rows=[f"{t},{f}" if i != 9 else f"{T[2]},{f}"
                             for i, (t, f) in enumerate(zip(T, F, strict=True))]),
     rf"'time_s' is not increasing at line 11 \({float(T[8])!r} then {float(T[2])!r}\)"),
    (lambda p: _csv(p, rows=[f"{t},{f}" for t, f in zip(T[:5], F[:5], strict=True)]),
     "only 5 samples"),
])
def test_bad_files(tmp_path, make, message):
    path = make(tmp_path / "bad.csv")
    with pytest.raises(InputError, match=message) as info:
        read_record(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)
    assert "np." not in str(info.value) and "Array(" not in str(info.value)  # plain numbers


def test_corrupt_gzip(tmp_path):
    path = tmp_path / "r.csv.gz"
    path.write_bytes(b"not gzip at all")
    with pytest.raises(InputError, match="cannot read as CSV"):
        read_record(path)
