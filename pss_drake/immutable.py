"""Immutable values that need no copying.

Drake clones an abstract state or output value with ``copy.deepcopy`` on every update that
touches it. A value whose arrays are read-only and whose fields are frozen can be shared
instead: :class:`SharedOnCopy` makes ``copy.copy`` and ``copy.deepcopy`` return the object
itself, and :func:`read_only` gives the read-only array copies such a value holds.
"""

from __future__ import annotations

import numpy as np


class SharedOnCopy:
    """Mixin for an immutable value: copying it returns the value itself."""

    __slots__ = ()

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self


def read_only(array, dtype=None) -> np.ndarray:
    """A read-only copy of ``array`` (as ``dtype``, if given): the caller's array stays
    writable, and no one can change the copy."""
    out = np.array(array, dtype=dtype)
    out.setflags(write=False)
    return out
