"""Reading measured force records (formats in docs/records.md): CSV, ``.csv.gz`` and HDF5.

A record is two float64 arrays, time (s, strictly increasing) and force (N). Everything a user can
get wrong about a file is an :class:`InputError` naming the file, the column or dataset, and for
row problems the line number as an editor shows it (the header is line 1).
"""

from __future__ import annotations

import csv
import gzip
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from diffdem.errors import InputError, plain
from diffdem.schema import STRING, Key

HDF5_SUFFIXES = (".h5", ".hdf5", ".hdf", ".he5")


@dataclass(frozen=True)
class DataSpec:
    """Where a measured record lives and how its columns/datasets are named (the [data] table
    of a config)."""

    file: Path | None = None
    time_column: str = "time_s"
    force_column: str = "force_N"
    time_dataset: str = "time_s"
    force_dataset: str = "force_N"


#: the [data] table of a config (where a record lives and how its columns are named)
DATA_TABLE = {
    "file": Key(STRING, None, "–", "the record: CSV, `.csv.gz` or HDF5 (`.h5`, `.hdf5`, `.hdf`, "
                "`.he5`). A relative path is relative to the folder of the TOML file. "
                "`fit-restitution --data FILE` overrides it; that path is relative to the current "
                "directory"),
    "time_column": Key(STRING, "time_s", "–", "CSV column of the time stamps (s)"),
    "force_column": Key(STRING, "force_N", "–", "CSV column of the force (N, compression "
                        "positive)"),
    "time_dataset": Key(STRING, "time_s", "–", "HDF5 dataset of the time stamps (s)"),
    "force_dataset": Key(STRING, "force_N", "–", "HDF5 dataset of the force (N)"),
}


@dataclass(frozen=True)
class Record:
    """A force-sensor record: ``time`` (s, increasing) and ``force`` (N), same length."""

    time: np.ndarray
    force: np.ndarray
    source: str

    @property
    def sample_interval(self) -> float:
        """Median spacing of the time stamps (s)."""
        return float(np.median(np.diff(self.time)))


def read_record(path: str | Path, spec: DataSpec | None = None) -> Record:
    """Read and validate a record; the format follows the file name (.h5/.hdf5 or CSV)."""
    spec = spec or DataSpec()
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such data file")
    if not path.is_file():
        raise InputError(f"{path}: not a file")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: the data file is empty")
    if path.suffix.lower() in HDF5_SUFFIXES:
        time, force = _read_hdf5(path, spec.time_dataset, spec.force_dataset)
        names = (spec.time_dataset, spec.force_dataset)
        row_of = lambda i: f"element {i}"  # noqa: E731
    else:
        time, force, lines = _read_csv(path, spec.time_column, spec.force_column)
        names = (spec.time_column, spec.force_column)
        row_of = lambda i: f"line {lines[i]}"  # noqa: E731
    return _validated(path, time, force, names, row_of)


def _open_text(path: Path):
    if path.suffix.lower() == ".gz":
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8", newline="")
    return path.open("r", encoding="utf-8", newline="")


def _read_csv(path: Path, time_col: str, force_col: str):
    try:
        with _open_text(path) as fh:
            reader = csv.reader(_skip_comments(fh))
            header = None
            for header in reader:
                if any(cell.strip() for cell in header):
                    break
            else:
                raise InputError(f"{path}: the data file is empty (no header row)")
            header = [h.strip() for h in header]
            cols = []
            for name, key in ((time_col, "data.time_column"), (force_col, "data.force_column")):
                if name not in header:
                    raise InputError(f"{path}: no column '{name}' ({key}); the header has: "
                                     f"{', '.join(header)}")
                cols.append(header.index(name))
            it, i_f = cols
            time, force, lines = [], [], []
            for row in reader:
                if not any(cell.strip() for cell in row):
                    continue
                line = reader.line_num
                for idx, name, out in ((it, time_col, time), (i_f, force_col, force)):
                    cell = row[idx].strip() if idx < len(row) else ""
                    try:
                        value = float(cell)
                    except ValueError:
                        raise InputError(f"{path}: line {line}, column '{name}': not a number "
                                         f"({cell!r})") from None
                    if not math.isfinite(value):
                        raise InputError(f"{path}: line {line}, column '{name}': {cell!r} is "
                                         "not a finite number")
                    out.append(value)
                lines.append(line)
    except (OSError, EOFError, UnicodeDecodeError, gzip.BadGzipFile, csv.Error) as err:
        raise InputError(f"{path}: cannot read as CSV ({err})") from None
    return np.asarray(time, float), np.asarray(force, float), lines


def _skip_comments(fh):
    for line in fh:
        if not line.lstrip().startswith("#"):
            yield line
        else:
            yield "\n"  # keep line numbers as an editor shows them


def _read_hdf5(path: Path, time_ds: str, force_ds: str):
    import h5py

    try:
        fh = h5py.File(path, "r")
    except OSError as err:
        raise InputError(f"{path}: cannot read as HDF5 ({err})") from None
    with fh:
        out = []
        for name, key in ((time_ds, "data.time_dataset"), (force_ds, "data.force_dataset")):
            obj = fh.get(name)
            if obj is None or not isinstance(obj, h5py.Dataset):
                have = _dataset_names(fh)
                raise InputError(f"{path}: no dataset '{name}' ({key}); datasets in the file: "
                                 f"{', '.join(have) or 'none'}")
            try:
                arr = np.asarray(obj[()], dtype=float).reshape(-1)
            except (TypeError, ValueError):
                raise InputError(f"{path}: dataset '{name}' is not numeric") from None
            out.append(arr)
    if out[0].shape != out[1].shape:
        raise InputError(f"{path}: datasets '{time_ds}' and '{force_ds}' differ in length "
                         f"({out[0].size} vs {out[1].size})")
    for arr, name in zip(out, (time_ds, force_ds), strict=True):
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise InputError(f"{path}: dataset '{name}', element {bad[0]}: {plain(arr[bad[0]])} is "
                             "not a finite number")
    return out[0], out[1]


def _dataset_names(fh) -> list[str]:
    names: list[str] = []
    fh.visititems(lambda n, o: names.append(n) if hasattr(o, "shape") else None)
    return names


def _validated(path, time, force, names, row_of) -> Record:
    if time.size == 0:
        raise InputError(f"{path}: the data file has a header but no data rows")
    if time.size < 16:
        raise InputError(f"{path}: only {time.size} samples; a drop record needs many more")
    steps = np.diff(time)
    bad = np.flatnonzero(~(steps > 0))
    if bad.size:
        i = int(bad[0]) + 1
        raise InputError(f"{path}: column '{names[0]}' is not increasing at {row_of(i)} "
                         f"({plain(time[i - 1])} then {plain(time[i])})")
    return Record(time, force, str(path))


def write_record(path: str | Path, time, force, *, time_format: str = ".9e",
                 force_digits: int = 9) -> Path:
    """Write a record that :func:`read_record` reads back: HDF5 for the HDF5 suffixes (datasets
    ``time_s`` and ``force_N``), else CSV with a ``time_s,force_N`` header, gzipped when the
    name ends in ``.gz`` (mtime 0, so the same record gives the same bytes). The file appears
    only when complete: it is written beside the target and renamed."""
    import gzip

    path = Path(path)
    time, force = np.asarray(time, float), np.asarray(force, float)
    tmp = path.with_name(f".{path.name}.partial")
    try:
        if path.suffix.lower() in HDF5_SUFFIXES:
            import h5py

            with h5py.File(tmp, "w") as fh:
                fh.create_dataset("time_s", data=time)
                fh.create_dataset("force_N", data=force)
        else:
            body = "time_s,force_N\n" + "".join(
                f"{t:{time_format}},{f:.{force_digits}g}\n" for t, f in zip(time, force,
                                                                           strict=True))
            if path.name.lower().endswith(".gz"):
                with open(tmp, "wb") as raw, gzip.GzipFile(path.name, "wb", 9, raw,
                                                           mtime=0) as fh:  # header: its name
                    fh.write(body.encode())
            else:
                tmp.write_text(body)
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
