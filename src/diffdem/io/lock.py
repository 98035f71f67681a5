"""One writer per output: a lock file beside it, held while a run writes it.

Two processes given the same output would both save its resume file after every chunk, each
overwriting the other's, and the run that resumes from it would continue a mixture. The lock
is an advisory ``fcntl.flock`` on ``.NAME.lock`` beside the output, taken without waiting: the
second process is refused at once, naming the output and the process that holds it. The
kernel drops the lock when its holder dies (a kill, SIGKILL included), so a run killed while it
held the lock never keeps the next one out; the empty lock file stays behind, harmlessly.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from diffdem.errors import InputError


@contextlib.contextmanager
def holding(path):
    """Hold the lock of output ``path`` for the block; InputError when another process holds
    it. Where the platform has no ``fcntl`` (Windows), the block runs unlocked."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not on the platforms CI runs
        yield
        return
    path = Path(path)
    lock = path.with_name(f".{path.name}.lock")
    try:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
        raise InputError(f"{path}: cannot create its lock file {lock} ({err.strerror})") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            raise InputError(f"{path}: another diffdem process (pid {holder}) is writing this "
                             "output; wait for it to end, or give this run another "
                             "output") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        yield
    finally:
        os.close(fd)
