"""HDF5 result files: groups of datasets and attributes, written whole or not at all."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from diffdem.io._atomic import replacing


def write_hdf5(path, groups: Mapping[str, Mapping[str, object]],
               group_attrs: Mapping[str, Mapping[str, object]] | None = None,
               attrs: Mapping[str, object] | None = None) -> Path:
    """Write ``groups`` (group name -> dataset name -> array), the attributes of each group
    (``group_attrs``, a group that has no datasets is created for them) and of the file
    (``attrs``) to ``path``. The file appears only when complete (see
    :func:`diffdem.io._atomic.replacing`). Returns the path."""
    import h5py

    group_attrs = group_attrs or {}
    with replacing(path) as tmp, h5py.File(tmp, "w") as fh:
        for name in dict.fromkeys([*groups, *group_attrs]):
            g = fh.create_group(name)
            for k, v in groups.get(name, {}).items():
                g.create_dataset(k, data=np.asarray(v))
            for k, v in group_attrs.get(name, {}).items():
                g.attrs[k] = v
        for k, v in (attrs or {}).items():
            fh.attrs[k] = v
    return Path(path)
