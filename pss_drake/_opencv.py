"""OpenCV, imported on first use, with the process environment left as it was.

``import cv2`` sets ``LD_LIBRARY_PATH`` for its bundled libraries; importing pss-drake must not
change ``os.environ`` (a library a notebook imports leaves the environment alone). :data:`cv2`
stands for the module and imports it the first time an attribute is read, restoring the
environment afterwards (the libraries are loaded by then).
"""

from __future__ import annotations

import os
from types import ModuleType
from typing import Any


def load() -> ModuleType:
    """The ``cv2`` module, imported with ``os.environ`` restored afterwards."""
    saved = dict(os.environ)
    try:
        import cv2 as module
    finally:
        if dict(os.environ) != saved:
            os.environ.clear()
            os.environ.update(saved)
    return module


class _OpenCv:
    """Reads attributes of ``cv2``, imported by :func:`load` on first use and kept (copying
    and comparing the environment on every read cost 15 % of an episode's time)."""

    _module: ModuleType | None = None

    def __getattr__(self, name: str) -> Any:
        if _OpenCv._module is None:
            _OpenCv._module = load()
        return getattr(_OpenCv._module, name)


cv2 = _OpenCv()
"""The ``cv2`` module, imported on first use."""
