"""VTK files for ParaView, through meshio (its VTU writer; no hand-written VTK).

Three kinds of file, each one ``.vtu`` (XML, binary, zlib-compressed) written whole or not at
all; a numbered series (``particles_0000.vtu``, ``particles_0001.vtu``, ...) opens in ParaView
as one time series:

* :func:`write_particles` — the sphere centres as vertices with point data (``radius`` and
  any per-particle field: velocity, force, contact number ...; show them with the "Point
  Gaussian" representation scaled by ``radius``, or a Glyph filter);
* :func:`write_network` — the interaction network: one line cell per contact between the two
  centres, with cell data (the normal force of the contact; a network without a contact holds
  the centres as vertex cells, its fields 0);
* :func:`write_surface` — triangles (a wall: the bowl, the rod at its current pose).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from diffdem.io._atomic import replacing


def _write(path, points, cells, point_data=None, cell_data=None):
    import meshio

    mesh = meshio.Mesh(np.asarray(points, float), cells, point_data=point_data or {},
                       cell_data=cell_data or {})
    with replacing(path) as tmp:
        # meshio picks the format from the suffix; the partial file's is ".partial"
        meshio.write(tmp, mesh, file_format="vtu")


def write_particles(path: str | Path, position, radius, fields: dict | None = None):
    """``position`` (N, 3) m, ``radius`` (N,), ``fields``: name -> (N,) or (N, 3) arrays."""
    x = np.asarray(position, float)
    data = {"radius": np.asarray(radius, float) * np.ones(len(x))}
    for name, value in (fields or {}).items():
        data[name] = np.asarray(value)
    cells = [("vertex", np.arange(len(x)).reshape(-1, 1))]
    _write(path, x, cells, point_data=data)


def write_network(path: str | Path, position, i, j, fields: dict):
    """Line cells from ``position[i]`` to ``position[j]`` (one per contact), ``fields``: name
    -> (contacts,) cell data (e.g. the normal force, N)."""
    x = np.asarray(position, float)
    lines = np.column_stack([np.asarray(i, np.int64), np.asarray(j, np.int64)])
    if not len(lines):  # no contact: the centres as vertices, every field 0 (meshio can
        # neither write nor read a file without cells)
        _write(path, x, [("vertex", np.arange(len(x)).reshape(-1, 1))],
               cell_data={name: [np.zeros(len(x))] for name in fields})
        return
    _write(path, x, [("line", lines)],
           cell_data={name: [np.asarray(v, float)] for name, v in fields.items()})


def write_surface(path: str | Path, corners):
    """Triangles from (T, 3, 3) corner coordinates (m)."""
    c = np.asarray(corners, float).reshape(-1, 3)
    _write(path, c, [("triangle", np.arange(len(c)).reshape(-1, 3))])


def write_polygons(path: str | Path, polygons, fields: dict) -> Path:
    """One polygon cell per entry of ``polygons`` ((V, 3) corners in order, m), ``fields``:
    name -> (cells,) cell data, and a ``patch`` field with each cell's index (VTU keeps
    polygons of one corner count per block: the cells are grouped by it)."""
    points, blocks = [], {}
    start = 0
    for k, poly in enumerate(polygons):
        poly = np.asarray(poly, float)
        points.append(poly)
        blocks.setdefault(len(poly), []).append((k, np.arange(start, start + len(poly))))
        start += len(poly)
    cells, order = [], []
    for _, members in sorted(blocks.items()):
        cells.append(("polygon", np.stack([idx for _, idx in members])))
        order.append(np.array([k for k, _ in members]))
    data = {name: [np.asarray(v, float)[o] for o in order] for name, v in fields.items()}
    data["patch"] = [o.astype(float) for o in order]
    _write(path, np.concatenate(points), cells, cell_data=data)
    return Path(path)
