"""Files that appear whole or not at all."""

from __future__ import annotations

import contextlib
from pathlib import Path


@contextlib.contextmanager
def replacing(path):
    """Yield a temporary path beside ``path`` (``.NAME.partial``); when the block ends without
    an exception it replaces ``path``, otherwise it is removed. A reader never sees half a file,
    and a kill leaves at most the hidden partial one."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.partial")
    try:
        yield tmp
    except OSError as err:  # a full disk: the message names the file it could not write
        tmp.unlink(missing_ok=True)
        if err.filename is None:
            raise OSError(err.errno, err.strerror or str(err), str(path)) from None
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(path)
