"""STL files: triangle corners (T, 3, 3) from and to ASCII or binary STL.

Only the geometry is read (the facet normals of the file are recomputed from the corners by
whoever needs them); coincident corners are welded into shared vertices by
:meth:`diffdem.mesh.Mesh.from_soup`, not here.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from diffdem.errors import InputError

_BINARY = np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])


def read_stl(path) -> np.ndarray:
    """The (T, 3, 3) triangle corners of an ASCII or binary STL file, as written.

    Raises InputError naming the file if it cannot be read or is not an STL file.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read mesh file ({exc.strerror})") from None
    return parse_stl(data, str(path))


def parse_stl(data: bytes, name: str = "STL") -> np.ndarray:
    """The (T, 3, 3) triangle corners of STL bytes (binary when the size matches the count in
    the header, else ASCII); ``name`` names the source in errors."""
    if len(data) >= 84:
        (count,) = struct.unpack_from("<I", data, 80)
        if len(data) == 84 + 50 * count and count > 0:
            rec = np.frombuffer(data, dtype=_BINARY, count=count, offset=84)
            return rec["v"].astype(float)
    head = data[:1024].lstrip().lower()
    if head.startswith(b"solid"):
        try:
            text = data.decode("ascii")
        except UnicodeDecodeError:
            raise InputError(f"{name}: not an STL file (neither binary nor ASCII STL)") from None
        coords = []
        for line_no, line in enumerate(text.splitlines(), 1):
            words = line.split()
            if words and words[0].lower() == "vertex":
                try:
                    coords.append([float(w) for w in words[1:4]])
                except ValueError:
                    raise InputError(f"{name}:{line_no}: bad vertex line {line.strip()!r}"
                                     ) from None
                if len(words) != 4:
                    raise InputError(f"{name}:{line_no}: bad vertex line {line.strip()!r}")
        if not coords or len(coords) % 3:
            raise InputError(f"{name}: ASCII STL with {len(coords)} vertices (need a positive "
                             f"multiple of 3)")
        return np.asarray(coords).reshape(-1, 3, 3)
    raise InputError(f"{name}: not an STL file (neither binary nor ASCII STL)")


def write_stl(path, triangles, binary: bool = True, name: str = "diffdem"):
    """Write triangles as STL: ``triangles`` is (T, 3, 3) corners, or a mesh (anything with
    ``triangle_corners``, e.g. :class:`diffdem.mesh.Mesh`). Binary STL stores float32; ASCII
    keeps every digit of float64."""
    corners = np.asarray(getattr(triangles, "triangle_corners", triangles), dtype=float)
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    if binary:
        rec = np.zeros(len(corners), dtype=_BINARY)
        rec["n"], rec["v"] = normals, corners
        Path(path).write_bytes(name.encode()[:80].ljust(80, b" ")
                               + struct.pack("<I", len(corners)) + rec.tobytes())
        return
    lines = [f"solid {name}"]
    for nrm, tri in zip(normals, corners, strict=True):
        lines.append(f"  facet normal {nrm[0]:.17g} {nrm[1]:.17g} {nrm[2]:.17g}")
        lines.append("    outer loop")
        lines += [f"      vertex {p[0]:.17g} {p[1]:.17g} {p[2]:.17g}" for p in tri]
        lines += ["    endloop", "  endfacet"]
    lines.append(f"endsolid {name}")
    Path(path).write_text("\n".join(lines) + "\n")
