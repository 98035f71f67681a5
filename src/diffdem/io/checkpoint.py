"""Resume files: what a long run saves after every chunk to continue after a kill.

A checkpoint is a pickled mapping; the caller decides what goes in (host arrays, not device
ones: convert with ``jax.tree_util.tree_map(numpy.asarray, ...)``) and when a saved one belongs
to the run at hand (e.g. a fingerprint of its inputs). Only read checkpoints this program
wrote: unpickling runs code.
"""

from __future__ import annotations

import pickle
from pathlib import Path

from diffdem.errors import InputError
from diffdem.io._atomic import replacing


def save_checkpoint(path, payload: dict):
    """Pickle ``payload`` to ``path``, replacing the previous checkpoint only when complete."""
    with replacing(path) as tmp, open(tmp, "wb") as fh:
        pickle.dump(payload, fh)


def load_checkpoint(path) -> dict | None:
    """The payload saved at ``path``, or None when there is none. A file that cannot be read
    back (truncated, corrupt, not a checkpoint, or naming a class this version does not
    have) is an InputError naming it; the file is left as it is."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        with open(path, "rb") as fh:
            return pickle.load(fh)
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, ValueError,
            TypeError, IndexError, KeyError, MemoryError, OverflowError) as err:
        raise InputError(f"{path}: the resume file cannot be read ({type(err).__name__}: "
                         f"{err}; truncated or corrupt?); it is left in place: remove it to "
                         "start the run afresh, or give the run another output") from None
