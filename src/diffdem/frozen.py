"""Read-only NumPy arrays that hash by content: static metadata of pytrees and jit arguments.

Integer tables that never change during a run (a mesh's connectivity, a grid's triangle bins)
are static: they belong in the hashable spec a jitted function is compiled for, not among its
traced inputs. :class:`Frozen` wraps such a table so that equal contents compare and hash equal.
"""

from __future__ import annotations

import hashlib

import numpy as np


class Frozen:
    """A read-only numpy array, hashable by a digest of its bytes and shape.

    >>> a, b = Frozen([[0, 1, 2]]), Frozen(np.array([[0, 1, 2]]))
    >>> a == b and hash(a) == hash(b), a == Frozen([[0, 2, 1]])
    (True, False)
    """

    def __init__(self, array):
        self.array = np.ascontiguousarray(array)
        self.array.setflags(write=False)
        self._digest = hashlib.sha1(self.array.tobytes() + str(self.array.shape).encode()
                                    ).hexdigest()

    def __hash__(self):
        return hash(self._digest)

    def __eq__(self, other):
        return isinstance(other, Frozen) and other._digest == self._digest
