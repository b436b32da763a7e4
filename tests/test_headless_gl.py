"""use_headless_gl picks MuJoCo's headless OpenGL backend only where the default cannot work."""

import pytest

from pss_drake import HEADLESS_GL, use_headless_gl


def test_linux_without_a_display_gets_egl():
    environ = {"HOME": "/root"}
    assert use_headless_gl(environ, "linux") == HEADLESS_GL == "egl"
    assert environ["MUJOCO_GL"] == "egl"


@pytest.mark.parametrize(
    "environ, platform",
    [
        ({"MUJOCO_GL": "osmesa"}, "linux"),  # the user's choice is kept
        ({"MUJOCO_GL": ""}, "linux"),
        ({"DISPLAY": ":0"}, "linux"),  # a desktop: GLFW works
        ({"WAYLAND_DISPLAY": "wayland-0"}, "linux"),
        ({}, "darwin"),  # macOS and Windows have their own defaults
        ({}, "win32"),
    ],
)
def test_a_chosen_backend_a_display_or_another_platform_is_left_alone(environ, platform):
    before = dict(environ)
    assert use_headless_gl(environ, platform) is None
    assert environ == before
