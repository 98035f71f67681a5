"""File formats, apart from the physics: each module reads or writes one kind of file and
imports nothing of the engine (arrays and mappings in, arrays out).

* :mod:`diffdem.io.stl` — triangle soups from and to ASCII or binary STL (a mesh wall is built
  from them by :func:`diffdem.mesh.load_stl`);
* :mod:`diffdem.io.hdf5` — result files written whole or not at all (``diffdem bowl --out``);
* :mod:`diffdem.io.checkpoint` — the resume file a long run saves after every chunk;
* :mod:`diffdem.io.records` — measured force records (CSV, ``.csv.gz``, HDF5): read, checked,
  written (what ``fit-restitution`` reads and ``drop --out`` writes).
"""
