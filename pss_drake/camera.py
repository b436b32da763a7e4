"""The robot's head camera: RGB, depth and object segmentation from MuJoCo's renderer.

The camera is a pinhole camera rigidly mounted on the Go1's trunk, in front of the head,
its optical axis pitched up so that a fixture overhead and objects beside the route stay in
view while they matter (see :class:`CameraMount` and :class:`CameraConfig` for the figures).
It renders with MuJoCo's offscreen renderer (``mujoco.Renderer``; headless through EGL, with
shadows and multisampling off) from the pose computed from the trunk's pose, so any compiled
scene works without a camera in its model: after ``mjv_updateScene`` the scene's OpenGL
camera is set to the mounted pose (position, forward and up vectors; the frustum follows
from ``fovy``).

Frames and conventions:

- ``C`` is the camera's *optical* frame (OpenCV): origin at the optical centre, ``+z`` along
  the optical axis, ``+x`` to the image's right, ``+y`` down the image.
- Pixel ``(row i, column j)`` has image coordinates ``(u, v) = (j, i)``, its centre at
  integer coordinates, so ``K = [[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]]`` with
  ``f = (h / 2) / tan(fovy / 2)`` (square pixels; MuJoCo's frustum is symmetric).
- ``depth`` is the distance along the optical axis (``z`` in ``C``), m; pixels where nothing
  was hit are ``+inf``.
- ``segmentation`` is the index of the inventory object (the order of the ``objects`` given)
  whose body subtree owns the visible geom, or ``-1`` (robot, room, floor, background).

A 3-D point ``p_W`` projects to ``K (R_WC^T (p_W - p_WC))``; :func:`back_project` inverts it
with the depth.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from pss_drake.immutable import SharedOnCopy, read_only
from pss_drake.mujoco_world import INTEGRATION, subtree_bodies
from pss_drake.scenarios.base import SceneObject

NO_OBJECT = -1
"""Segmentation label of pixels that show no object of the inventory."""
CAMERA_PERIOD = 0.05
"""RGB-D frame period, s (20 Hz)."""
_GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)
"""Object type of a geom in MuJoCo's segmentation (an int: comparing an array with the enum
falls back to Python, ~10 ms a frame)."""
PLANE_GRID = 1.0
"""Smallest grid cell of a plane in the camera's render model, m (render cost only)."""
HIDDEN_GROUP = 5
"""Geom group of the camera's render model that is not drawn (the hidden robot)."""
TRUNK = "go1/trunk"
"""The Go1's trunk body in an episode scene (``pss_drake.scenes.GO1_PREFIX`` + ``trunk``)."""


@dataclass(frozen=True)
class CameraMount:
    """Where the camera sits on the robot.

    ``body``: the body it is fixed to; ``p_BC`` (3,): the optical centre in that body's frame,
    m; ``pitch``: upward tilt of the optical axis from the body's +x (forward) axis, about
    the body's -y axis, rad. The image's horizontal axis stays the body's -y (no roll).

    Default: 0.30 m ahead of the trunk's origin and 0.05 m above it (the Go1's head geoms end
    at x = 0.28 m, so the robot does not see itself), pitched up 15 deg. With the default
    110 deg vertical field of view and the camera ~0.35 m up, the centre column sees from
    40 deg below the horizon (the floor from ~0.4 m ahead of the camera, ~0.7 m ahead of the
    trunk) to 70 deg above it: a panel 2 m up across the route stays in view until it is
    ~0.6 m ahead. The floor must be seen that close: a robot braked in front of a fallen
    fixture stops ~1 m from its centre, and a floor seen only from ~1 m ahead of the trunk
    leaves the debris in the blind spot, its track at a mid-fall sample.
    """

    body: str = TRUNK
    p_BC: tuple[float, float, float] = (0.30, 0.0, 0.05)
    pitch: float = float(np.radians(15.0))

    def X_BC(self) -> np.ndarray:
        """The optical frame in the body frame, (4, 4)."""
        c, s = np.cos(self.pitch), np.sin(self.pitch)
        z = np.array([c, 0.0, s])  # optical axis: forward, pitched up
        x = np.array([0.0, -1.0, 0.0])  # image right: the body's right
        y = np.cross(z, x)  # image down
        X = np.eye(4)
        X[:3, :3] = np.column_stack([x, y, z])
        X[:3, 3] = self.p_BC
        return X


@dataclass(frozen=True)
class CameraConfig:
    """The head camera's image and optics.

    Default: 160 x 120 pixels, 110 deg vertical field of view (124 deg horizontal; focal
    length 42.0 px: an object 1 m ahead at the camera's height is in view out to
    |y| ~ 1.9 m), 20 Hz, clipping planes at 0.05 m and 20 m (the scenes are under 10 m
    across).

    Render-only economies (the copy of the model the camera draws, never the simulated one):
    ``hide_robot`` leaves out the geoms of the robot carrying the camera (from the default
    mount none of them is ever in view, and its ~200k-triangle meshes would cost software
    rendering ~20 ms a frame); infinite planes are drawn as squares of half-size ``far``
    with grid cells of at least :data:`PLANE_GRID` (MuJoCo draws an infinite plane as a
    dense grid, ~5 ms a pass in software).
    """

    width: int = 160
    height: int = 120
    fovy: float = 110.0
    """Vertical field of view, deg."""
    near: float = 0.05
    """Near clipping plane, m."""
    far: float = 20.0
    """Far clipping plane, m (nothing farther is drawn)."""
    period: float = CAMERA_PERIOD
    """Frame period, s."""
    mount: CameraMount = field(default_factory=CameraMount)
    hide_robot: bool = True
    """Leave out the geoms of the mount body's robot (its root body's subtree)."""

    @property
    def K(self) -> np.ndarray:
        """The intrinsic matrix (3, 3) (see the module docstring)."""
        return intrinsics(self.width, self.height, self.fovy)


def intrinsics(width: int, height: int, fovy: float) -> np.ndarray:
    """Pinhole intrinsics ``K`` (3, 3) of MuJoCo's symmetric frustum (``fovy`` in deg)."""
    f = 0.5 * height / np.tan(0.5 * np.radians(fovy))
    return np.array([[f, 0.0, 0.5 * (width - 1)], [0.0, f, 0.5 * (height - 1)], [0.0, 0.0, 1.0]])


@dataclass(frozen=True, eq=False)
class RgbdFrame(SharedOnCopy):
    """One RGB-D frame with its segmentation, intrinsics and pose.

    ``time`` s (NaN before the first frame); ``rgb`` (h, w, 3) uint8; ``depth`` (h, w)
    float32, m along the optical axis, ``+inf`` where nothing was hit; ``segmentation``
    (h, w) int16: index of the inventory object seen, or :data:`NO_OBJECT`; ``K`` (3, 3);
    ``X_WC`` (4, 4): the optical frame C in the world W (OpenCV axes, see the module
    docstring).

    The arrays are read-only, so a frame is immutable and copying it (Drake clones abstract
    values with ``copy.deepcopy``) returns the frame itself (:class:`SharedOnCopy`).
    """

    time: float
    rgb: np.ndarray
    depth: np.ndarray
    segmentation: np.ndarray
    K: np.ndarray
    X_WC: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "time", float(self.time))
        object.__setattr__(self, "rgb", read_only(self.rgb, np.uint8))
        object.__setattr__(self, "depth", read_only(self.depth, np.float32))
        object.__setattr__(self, "segmentation", read_only(self.segmentation, np.int16))
        object.__setattr__(self, "K", read_only(self.K, float))
        object.__setattr__(self, "X_WC", read_only(self.X_WC, float))
        h, w = self.depth.shape
        if self.rgb.shape != (h, w, 3) or self.segmentation.shape != (h, w):
            raise ValueError(
                f"RgbdFrame: rgb {self.rgb.shape}, depth {self.depth.shape} and segmentation"
                f" {self.segmentation.shape} must be (h, w, 3), (h, w), (h, w)"
            )

    @property
    def shape(self) -> tuple[int, int]:
        """``(h, w)``."""
        return self.depth.shape

    @staticmethod
    def empty(config: CameraConfig | None = None) -> RgbdFrame:
        """The frame before the first render: time NaN, black, nothing hit, no object."""
        config = config or CameraConfig()
        h, w = config.height, config.width
        return RgbdFrame(
            time=np.nan,
            rgb=np.zeros((h, w, 3), np.uint8),
            depth=np.full((h, w), np.inf, np.float32),
            segmentation=np.full((h, w), NO_OBJECT, np.int16),
            K=config.K,
            X_WC=np.eye(4),
        )


def back_project(
    depth: np.ndarray,
    K: np.ndarray,
    X_WC: np.ndarray,
    rows: np.ndarray | None = None,
    cols: np.ndarray | None = None,
) -> np.ndarray:
    """World points (n, 3) of pixels ``(rows, cols)`` (default: every pixel, row-major).

    ``depth`` (h, w) m along the optical axis; ``K`` (3, 3); ``X_WC`` (4, 4). The camera-frame
    point of pixel (u, v) = (col, row) at depth z is ``z K^-1 [u, v, 1]``.
    """
    if rows is None or cols is None:
        h, w = depth.shape
        rows, cols = np.divmod(np.arange(h * w), w)
    z = depth[rows, cols].astype(float)
    x = (cols - K[0, 2]) / K[0, 0] * z
    y = (rows - K[1, 2]) / K[1, 1] * z
    p_C = np.column_stack([x, y, z])
    return p_C @ X_WC[:3, :3].T + X_WC[:3, 3]


def project(points_W: np.ndarray, K: np.ndarray, X_WC: np.ndarray) -> np.ndarray:
    """Image coordinates ``[u, v, z]`` (n, 3) of world points (n, 3): ``(u, v)`` pixel
    coordinates (u = column, v = row), ``z`` the depth along the optical axis, m."""
    p_C = (np.atleast_2d(points_W) - X_WC[:3, 3]) @ X_WC[:3, :3]
    z = p_C[:, 2]
    uv = p_C @ K.T
    return np.column_stack([uv[:, 0] / z, uv[:, 1] / z, z])


def geom_labels(model: mujoco.MjModel, objects: Sequence[SceneObject]) -> np.ndarray:
    """Per geom of ``model``, the index of the object whose body subtree owns it, or
    :data:`NO_OBJECT` (ngeom,) int16. Every geom counts, visual and collision."""
    labels = np.full(model.ngeom, NO_OBJECT, dtype=np.int16)
    for index, obj in enumerate(objects):
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, obj.body)
        if body < 0:
            raise ValueError(f"object {obj.object_id!r}: no body {obj.body!r} in the model")
        labels[np.isin(model.geom_bodyid, subtree_bodies(model, body))] = index
    return labels


def depth_and_ids(renderer: mujoco.Renderer) -> tuple[np.ndarray, np.ndarray]:
    """Metric depth (h, w) float32 and (object id, object type) per pixel (h, w, 2) int32
    from one pass of ``renderer`` over its current scene.

    ``mujoco.Renderer`` makes its depth and its segmentation images in two passes with the
    same render flags (segmentation and id colours on), reading the depth buffer of one and
    the colour buffer of the other. This renders once and reads both, with the same
    conversions (the depth buffer's reversed-Z values to metres, in float64 then float32;
    the id colours to geom ids, background ``(-1, -1)``), so it returns what the two calls
    of ``enable_depth_rendering`` / ``enable_segmentation_rendering`` + ``render`` return
    (a test holds it to that), at two thirds of their cost. It uses the renderer's OpenGL and
    MuJoCo contexts (``mujoco~=4.0``'s ``Renderer`` attributes).
    """
    scene = renderer.scene
    flags = scene.flags.copy()
    try:
        scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        if renderer._gl_context:
            renderer._gl_context.make_current()
        rect, context = renderer._rect, renderer._mjr_context
        mujoco.mjr_render(rect, scene, context)
        h, w = renderer.height, renderer.width
        colour = np.empty((h, w, 3), dtype=np.uint8)
        raw = np.empty((h, w), dtype=np.float32)
        mujoco.mjr_readPixels(colour, raw, rect, context)
    finally:
        np.copyto(scene.flags, flags)
    model = renderer.model
    extent = model.stat.extent
    zfar = np.float32(model.vis.map.zfar * extent)
    znear = np.float32(model.vis.map.znear * extent)
    if scene.camera[0].orthographic:
        metric = zfar - raw.astype(np.float64) * (zfar - znear)
    else:
        c_coef = -(zfar + znear) / (zfar - znear)
        d_coef = -(np.float32(2) * zfar * znear) / (zfar - znear)
        c_coef = np.float32(-0.5) * c_coef - np.float32(0.5)
        d_coef = np.float32(-0.5) * d_coef
        metric = d_coef / (raw.astype(np.float64) + c_coef)
    depth = metric.astype(np.float32)
    code = colour.astype(np.uint32)
    segid = code[:, :, 0] + code[:, :, 1] * (2**8) + code[:, :, 2] * (2**16)
    lookup = np.full((scene.ngeom + 1, 2), -1, dtype=np.int32)
    for geom in scene.geoms[: scene.ngeom]:
        if geom.segid != -1:
            lookup[geom.segid + 1] = (geom.objid, geom.objtype)
    ids = lookup[segid]
    if renderer._gl_context:  # EGL, OSMesa and GLFW read the image bottom row first
        depth, ids = np.flipud(depth), np.flipud(ids)
    return np.ascontiguousarray(depth), np.ascontiguousarray(ids)


class MujocoRgbdRenderer:
    """Renders :class:`RgbdFrame` s of a compiled model from the mounted camera.

    Keeps a private copy of the model (its visual options set for the camera: field of
    view, clipping planes, no shadows, no multisampling), one scratch ``MjData`` and the
    ``mujoco.Renderer`` (its OpenGL context is made on the first render). The caller owns
    the state; this object keeps none of it between renders.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        objects: Sequence[SceneObject],
        config: CameraConfig | None = None,
    ) -> None:
        self.config = config = config or CameraConfig()
        render_model = copy.deepcopy(model)
        extent = float(render_model.stat.extent)
        render_model.vis.global_.fovy = config.fovy
        render_model.vis.global_.offwidth = max(render_model.vis.global_.offwidth, config.width)
        render_model.vis.global_.offheight = max(render_model.vis.global_.offheight, config.height)
        render_model.vis.map.znear = config.near / extent
        render_model.vis.map.zfar = config.far / extent
        render_model.vis.quality.shadowsize = 0
        render_model.vis.quality.offsamples = 0  # no multisampling: exact ids at edges
        render_model.light_castshadow[:] = 0
        planes = render_model.geom_type == mujoco.mjtGeom.mjGEOM_PLANE
        infinite = planes & np.any(render_model.geom_size[:, :2] <= 0.0, axis=1)
        render_model.geom_size[infinite, :2] = config.far
        render_model.geom_size[planes, 2] = np.maximum(
            render_model.geom_size[planes, 2], PLANE_GRID
        )
        self._body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, config.mount.body)
        if self._body < 0:
            raise ValueError(
                f"camera mount: no body {config.mount.body!r} in the model; the camera rides"
                " on the Go1's trunk of an episode scene (pss_drake.scenes.go1_scene_from_spec)"
            )
        self._option = mujoco.MjvOption()
        root = int(model.body_rootid[self._body])
        if config.hide_robot and root != 0:  # a camera on a static body hides nothing
            robot = subtree_bodies(model, root)
            render_model.geom_group[np.isin(model.geom_bodyid, robot)] = HIDDEN_GROUP
            self._option.geomgroup[HIDDEN_GROUP] = 0
        self._render_model = render_model
        self._data = mujoco.MjData(render_model)
        self._X_BC = config.mount.X_BC()
        self._labels = geom_labels(model, objects)
        self._K = config.K
        self._renderer: mujoco.Renderer | None = None
        self._camera = mujoco.MjvCamera()
        mujoco.mjv_defaultFreeCamera(render_model, self._camera)

    @property
    def K(self) -> np.ndarray:
        return self._K

    @property
    def labels(self) -> np.ndarray:
        """(ngeom,) object index per geom (see :func:`geom_labels`)."""
        return self._labels

    def _ensure_renderer(self) -> mujoco.Renderer:
        if self._renderer is None:
            try:
                self._renderer = mujoco.Renderer(
                    self._render_model, height=self.config.height, width=self.config.width
                )
            except mujoco.FatalError as error:
                raise RuntimeError(
                    "MuJoCo could not make an OpenGL context for the camera "
                    f"(MUJOCO_GL={os.environ.get('MUJOCO_GL', 'unset')}): {error}. On a "
                    "machine without a display set MUJOCO_GL=egl before mujoco is first "
                    "imported (importing pss_drake first does that when MUJOCO_GL is unset)"
                ) from error
        return self._renderer

    def close(self) -> None:
        """Free the OpenGL context (a later render makes a new one)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def camera_pose(self, data: mujoco.MjData) -> np.ndarray:
        """``X_WC`` (4, 4) from the mount body's pose in ``data`` (after kinematics)."""
        X_WB = np.eye(4)
        X_WB[:3, :3] = data.xmat[self._body].reshape(3, 3)
        X_WB[:3, 3] = data.xpos[self._body]
        return X_WB @ self._X_BC

    def set_state(self, state: np.ndarray) -> mujoco.MjData:
        """Load a MuJoCo integration state into the scratch data and run the kinematics
        the renderer needs (poses, cameras and lights); returns the scratch data."""
        model, data = self._render_model, self._data
        mujoco.mj_setState(model, data, np.asarray(state, dtype=float), INTEGRATION)
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_camlight(model, data)
        return data

    def render(
        self, state: np.ndarray, *, time: float | None = None, rgb: bool = True
    ) -> RgbdFrame:
        """The frame of a MuJoCo integration state, stamped ``time`` (default: the
        state's own time).

        ``rgb`` False skips the colour pass (the image is black): depth and segmentation
        are what tracking needs.
        """
        data = self.set_state(state)
        X_WC = self.camera_pose(data)
        renderer = self._ensure_renderer()
        renderer.update_scene(data, camera=self._camera, scene_option=self._option)
        self._place_camera(renderer.scene, X_WC)
        h, w = self.config.height, self.config.width
        if rgb:
            renderer.disable_depth_rendering()
            renderer.disable_segmentation_rendering()
            image = renderer.render()
        else:
            image = np.zeros((h, w, 3), np.uint8)
        depth, ids = depth_and_ids(renderer)
        depth = np.where(depth < self.config.far * (1.0 - 1e-4), depth, np.inf)
        is_geom = ids[:, :, 1] == _GEOM
        seg = np.where(is_geom, self._labels[np.where(is_geom, ids[:, :, 0], 0)], NO_OBJECT)
        return RgbdFrame(
            time=float(data.time if time is None else time),
            rgb=image,
            depth=depth,
            segmentation=seg,
            K=self._K,
            X_WC=X_WC,
        )

    def _place_camera(self, scene: mujoco.MjvScene, X_WC: np.ndarray) -> None:
        """Point the scene's OpenGL cameras (both eyes) along the optical frame."""
        forward = X_WC[:3, 2]
        up = -X_WC[:3, 1]
        near = self.config.near
        top = near * np.tan(0.5 * np.radians(self.config.fovy))
        for eye in (scene.camera[0], scene.camera[1]):
            eye.pos[:] = X_WC[:3, 3]
            eye.forward[:] = forward
            eye.up[:] = up
            eye.frustum_center = 0.0
            eye.frustum_width = 0.0
            eye.frustum_near = near
            eye.frustum_far = self.config.far
            eye.frustum_bottom = -top
            eye.frustum_top = top
            eye.orthographic = 0
