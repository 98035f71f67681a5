"""What the scene commands (``bowl``, ``drum``) read from their command line alike: options
that override config keys, and the output paths (checked before anything runs)."""

from __future__ import annotations

import math
from pathlib import Path

from diffdem.errors import InputError, plain


def add_outputs(p, series: str, frames: str):
    """``--out``, ``--vtk``, ``--json``, ``--quiet`` (``series``: what FILE.h5 holds;
    ``frames``: when a VTK frame is written)."""
    p.add_argument("--out", metavar="FILE.h5", help=f"write {series}, the parameters, the "
                   "provenance and the final state (HDF5), FILE.png and FILE_network.png; a "
                   "run killed before it ended resumes from its last chunk when the same "
                   "command is given again")
    p.add_argument("--vtk", metavar="DIR", help=f"write VTK files for ParaView into DIR {frames} "
                   "(replica 0): particles (velocity, spin, contact force, contact number), the "
                   "interaction network (normal force per contact) and the walls")
    p.add_argument("--json", action="store_true", help="print one JSON object to stdout")
    p.add_argument("--quiet", action="store_true", help="no progress line on stderr")


def overrides(args, options: dict) -> dict:
    """{(table, key): value} of the ``options`` (option -> (table, key)) given on the command
    line; a non-finite number is refused by name (the config reader checks the rest and
    names the key)."""
    out = {}
    for opt, target in options.items():
        v = getattr(args, opt)
        if isinstance(v, float) and not math.isfinite(v):
            raise InputError(f"--{opt.replace('_', '-')} must be finite, got {plain(v)}")
        if v is not None:
            out[target] = v
    return out


def outputs(args) -> tuple[Path | None, Path | None]:
    """(``--out`` FILE.h5, ``--vtk`` DIR, made): InputError for a FILE not named .h5 or
    .hdf5, or a DIR that exists and is not a folder."""
    out = Path(args.out) if args.out else None
    if out is not None and out.suffix.lower() not in (".h5", ".hdf5"):
        raise InputError(f"--out {args.out}: the output is HDF5; name it .h5 or .hdf5")
    vtk_dir = Path(args.vtk) if args.vtk else None
    if vtk_dir is not None:
        if vtk_dir.exists() and not vtk_dir.is_dir():
            raise InputError(f"--vtk {args.vtk}: exists and is not a folder")
        vtk_dir.mkdir(parents=True, exist_ok=True)
    return out, vtk_dir
