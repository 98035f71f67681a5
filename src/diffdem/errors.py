"""Exceptions that diffdem raises for bad input, and how their messages print values.

Every problem a user can cause (a config key, a value out of range, a file that cannot be
read) is an :class:`InputError` whose message names the file, key or value. The CLI turns it
into one line on stderr and exit code 2. Values in messages go through :func:`plain`, so a
user reads ``0.1625``, never ``np.float64(0.1625)`` or ``Array(0.1625, dtype=float64)``.
"""

from __future__ import annotations

import numbers

import numpy as np


class InputError(ValueError):
    """Bad user input: the message names the parameter, key or file and what is wrong."""


class SimulationError(RuntimeError):
    """A simulation could not deliver a trustworthy result (e.g. a contact not resolved)."""


class Unstable(SimulationError):
    """A chunk of a run that the health checks refused: ``cause`` names the check
    (``"non-finite"``, ``"overlap"``, ``"energy"``, ``"speed"``, ``"contact steps"``) and
    ``cure_dt`` is a time step that resolves the run's contacts at its own speed scale (s), or
    None where a smaller step is not the likely cure."""

    def __init__(self, message: str, cause: str, cure_dt: float | None = None):
        super().__init__(message)
        self.cause, self.cure_dt = cause, cure_dt


def plain(value) -> str:
    """``value`` as a message shows it: numbers as plain numbers (shortest round-trip form),
    arrays and sequences as ``[a, b, c]``, strings quoted, anything else by ``repr``.

    >>> plain(np.float64(0.1625)), plain(np.int64(3)), plain([1.5, np.float32(2.0)]), plain("x")
    ('0.1625', '3', '[1.5, 2.0]', "'x'")
    """
    if isinstance(value, str | bytes):
        return repr(value)
    if isinstance(value, bool | np.bool_):
        return str(bool(value))
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        return repr(float(value))
    if isinstance(value, list | tuple):
        return "[" + ", ".join(plain(v) for v in value) + "]"
    if hasattr(value, "__array__"):
        try:
            arr = np.asarray(value)
        except (TypeError, ValueError):
            return repr(value)
        if arr.dtype.kind in "biuf":
            return plain(arr.item()) if arr.ndim == 0 else plain(arr.tolist())
    return repr(value)
