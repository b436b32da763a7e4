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
    """Reads attributes of ``cv2``, imported by :func:`load` on first use."""

    def __getattr__(self, name: str) -> Any:
        return getattr(load(), name)


cv2 = _OpenCv()
"""The ``cv2`` module, imported on first use."""
