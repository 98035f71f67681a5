"""Resume files: what a long run saves after every chunk to continue after a kill.

A checkpoint is a pickled mapping; the caller decides what goes in (host arrays, not device
ones: convert with ``jax.tree_util.tree_map(numpy.asarray, ...)``) and when a saved one belongs
to the run at hand (e.g. a fingerprint of its inputs). The file starts with a line that names
it and the SHA-256 of the pickle after it, so a file cut short or with a single byte changed is
refused before anything is unpickled, never continued from. Only read checkpoints this program
wrote: unpickling runs code.
"""

from __future__ import annotations

import hashlib
import pickle
from pathlib import Path

from diffdem.errors import InputError
from diffdem.io._atomic import replacing

#: the first bytes of every resume file, then the pickle's SHA-256 (hex) and a newline
MAGIC = b"diffdem resume file sha256 "


def save_checkpoint(path, payload: dict):
    """Pickle ``payload`` to ``path`` behind its checksum, replacing the previous checkpoint
    only when complete."""
    blob = pickle.dumps(payload, protocol=pickle.HIGHEST_PROTOCOL)
    with replacing(path) as tmp, open(tmp, "wb") as fh:
        fh.write(MAGIC + hashlib.sha256(blob).hexdigest().encode() + b"\n")
        fh.write(blob)


def load_checkpoint(path) -> dict | None:
    """The payload saved at ``path``, or None when there is none. A file that is not a resume
    file, does not match its checksum (truncated, corrupt) or cannot be read back (naming a
    class this version does not have) is an InputError naming it; the file is left as it
    is."""
    path = Path(path)
    if not path.is_file():
        return None
    keep = ("it is left in place: remove it to start the run afresh, or give the run another "
            "output")
    data = path.read_bytes()
    head, _, blob = data.partition(b"\n")
    if not head.startswith(MAGIC):
        raise InputError(f"{path}: not a diffdem resume file (or one of a diffdem before "
                         f"resume files carried a checksum); {keep}")
    if hashlib.sha256(blob).hexdigest().encode() != head[len(MAGIC):]:
        raise InputError(f"{path}: the resume file does not match its checksum (truncated or "
                         f"corrupt); {keep}")
    try:
        return pickle.loads(blob)
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, ValueError,
            TypeError, IndexError, KeyError, MemoryError, OverflowError) as err:
        raise InputError(f"{path}: the resume file cannot be read ({type(err).__name__}: "
                         f"{err}); {keep}") from None
