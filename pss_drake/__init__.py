"""pss-drake: Predictive Semantic Safety for a legged robot.

The package root holds the method itself, framework-free (numpy, and mujoco where a world model
needs it). Drake systems live in :mod:`pss_drake.systems`, diagram builders in
:mod:`pss_drake.diagrams` and the command line in :mod:`pss_drake.diagrams.cli`. Nothing under
this package root imports pydrake, and importing it changes nothing outside it.
"""

import os
import sys

__version__ = "0.1.0"

HEADLESS_GL = "egl"
"""The OpenGL backend MuJoCo's renderer gets on a Linux machine without a display (see
:func:`use_headless_gl`)."""


def use_headless_gl(environ=os.environ, platform: str = sys.platform) -> str | None:
    """Choose MuJoCo's headless OpenGL backend where the default one cannot work.

    MuJoCo reads ``MUJOCO_GL`` once, when it is first imported; unset, it uses GLFW, which needs
    a display, and the camera's first frame then fails. On Linux with neither ``DISPLAY`` nor
    ``WAYLAND_DISPLAY`` set this sets ``MUJOCO_GL`` to :data:`HEADLESS_GL` and returns it; a
    backend the user chose (``MUJOCO_GL`` set, even to another value) is kept, and elsewhere
    nothing changes (None). Call it before anything imports mujoco: the ``pss-drake`` command
    does so first thing, and a notebook on a headless machine does it in its first cell.
    """
    if "MUJOCO_GL" in environ or not platform.startswith("linux"):
        return None
    if environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY"):
        return None
    environ["MUJOCO_GL"] = HEADLESS_GL
    return HEADLESS_GL
