"""Meshcat drawing of a MuJoCo world and of overlays (occupancy disks, backup rollouts).

The drawable geometry and the overlay values come from :mod:`pss_drake.visual_geometry`; this
module only turns them into Meshcat calls. Every pose and overlay update is sent with the
context time as ``time_in_recording``, so a Meshcat recording (``StartRecording`` …
``PublishRecording``) replays the whole episode, and :meth:`MujocoMeshcatVisualizer.write_html`
saves it as one self-contained HTML file.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    Box,
    Capsule,
    Cylinder,
    Ellipsoid,
    Meshcat,
    MeshcatParams,
    Rgba,
    Sphere,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import (
    Context,
    DiagramBuilder,
    EventStatus,
    LeafSystem,
    OutputPort,
)

from pss_drake.visual_geometry import (
    DISK_Z_M,
    KIND_BOX,
    KIND_CAPSULE,
    KIND_CYLINDER,
    KIND_ELLIPSOID,
    KIND_MESH,
    KIND_SPHERE,
    DiskSet,
    OverlayFrame,
    Polyline,
    VisualGeom,
    display_radii,
    extract_visual_geoms,
    geom_poses,
    segment_frames,
)

DEFAULT_PUBLISH_PERIOD_S = 1.0 / 30.0
"""Viewer update period: 30 Hz is smooth to the eye and cheap next to 50 Hz control."""

DISK_THICKNESS_M = 0.004
"""Thickness of the flat cylinders that draw occupancy disks."""

MESHCAT_HOST = "localhost"
"""The Meshcat server binds to the loopback interface only (never every interface)."""

_UNIT_SEGMENT = np.asfortranarray(np.array([[0.0, 1.0], [0.0, 0.0], [0.0, 0.0]]))
"""(3, 2): a unit line from the origin along x; each polyline segment is a scaled copy."""


def start_meshcat(port: int | None = None) -> Meshcat:
    """Starts a Meshcat server bound to localhost. ``port`` None picks the first free port
    from 7000 up; open ``meshcat.web_url()`` in a browser on the same machine (or forward the
    port over ssh)."""
    return Meshcat(MeshcatParams(host=MESHCAT_HOST, port=port))


def _rigid_transform(X: NDArray[np.float64]) -> RigidTransform:
    return RigidTransform(RotationMatrix(X[:3, :3]), X[:3, 3])


def _rgba(c: ArrayLike) -> Rgba:
    r, g, b, a = (float(x) for x in np.asarray(c, dtype=np.float64).ravel()[:4])
    return Rgba(r, g, b, a)


def _set_geom_object(meshcat: Meshcat, path: str, geom: VisualGeom) -> None:
    rgba = _rgba(geom.rgba)
    if geom.kind == KIND_MESH:
        assert geom.vertices is not None and geom.faces is not None
        meshcat.SetTriangleMesh(
            path,
            np.asfortranarray(geom.vertices.T),
            np.asfortranarray(geom.faces.T, dtype=np.int32),
            rgba,
        )
        return
    shapes = {
        KIND_BOX: Box,
        KIND_SPHERE: Sphere,
        KIND_CAPSULE: Capsule,
        KIND_CYLINDER: Cylinder,
        KIND_ELLIPSOID: Ellipsoid,
    }
    meshcat.SetObject(path, shapes[geom.kind](*geom.dims), rgba)


class MujocoMeshcatVisualizer(LeafSystem):
    """Draws a MuJoCo world in Meshcat: one Meshcat path per drawn geom, poses updated from the
    MuJoCo integration state.

    .. pydrake_system::

        name: MujocoMeshcatVisualizer
        input_ports:
        - state

    ``state`` is the MuJoCo integration state, size
    ``mj_stateSize(model, mjSTATE_INTEGRATION)``, as ``mj_getState(model, data, out,
    mjSTATE_INTEGRATION)`` writes it. On each periodic publish (and on initialization and
    ForcedPublish) the state is set into a scratch ``MjData``, ``mj_kinematics`` runs, and the
    pose X_WG of every moving geom is sent to ``{prefix}/geom_{id}_{name}``. Geometry is sent
    once, at construction (and again on initialization if the paths were deleted); geoms welded
    to the world get their pose then and never again.

    Which geoms are drawn: see :func:`pss_drake.visual_geometry.select_geoms` (by default the
    visual-only geoms plus the collision geoms of bodies that have no visual geom;
    ``geom_groups`` picks MuJoCo groups instead; ``draw_collision`` adds every collision geom,
    semi-transparent). Colours are the geom's rgba or its material's.
    """

    def __init__(
        self,
        *,
        model: mujoco.MjModel,
        meshcat: Meshcat,
        publish_period: float = DEFAULT_PUBLISH_PERIOD_S,
        prefix: str = "mujoco",
        geom_groups: tuple[int, ...] | None = None,
        draw_collision: bool = False,
    ) -> None:
        super().__init__()
        if not publish_period > 0:
            raise ValueError(f"publish_period must be > 0 s, got {publish_period}")
        self._model = model
        self._data = mujoco.MjData(model)  # scratch: overwritten from the input on every publish
        self._meshcat = meshcat
        self._prefix = prefix.rstrip("/")
        self._publish_period = float(publish_period)
        self._geoms = extract_visual_geoms(
            model, geom_groups=geom_groups, draw_collision=draw_collision
        )
        self._paths = tuple(f"{self._prefix}/{g.path_name}" for g in self._geoms)
        self._geom_ids = np.array([g.geom_id for g in self._geoms], dtype=int)
        self._moving = np.array(
            [i for i, g in enumerate(self._geoms) if not g.is_static], dtype=int
        )
        self._state_signature = int(mujoco.mjtState.mjSTATE_INTEGRATION)
        self._state_port = self.DeclareVectorInputPort(
            "state", mujoco.mj_stateSize(model, self._state_signature)
        )
        self.DeclarePeriodicPublishEvent(self._publish_period, 0.0, self._publish)
        self.DeclareForcedPublishEvent(self._publish)
        self.DeclareInitializationPublishEvent(self._initialize)

        mujoco.mj_kinematics(model, self._data)  # poses of the default state (qpos0)
        self._last_poses = geom_poses(self._data, self._geom_ids)
        self._last_time: float | None = None
        self._draw_geometry()

    @staticmethod
    def AddToBuilder(
        builder: DiagramBuilder,
        state_port: OutputPort,
        *,
        model: mujoco.MjModel,
        meshcat: Meshcat,
        **kwargs: object,
    ) -> MujocoMeshcatVisualizer:
        """Adds a visualiser to ``builder`` and connects ``state_port`` to its ``state``."""
        visualizer = builder.AddSystem(
            MujocoMeshcatVisualizer(model=model, meshcat=meshcat, **kwargs)  # type: ignore[arg-type]
        )
        visualizer.set_name("mujoco_meshcat_visualizer")
        builder.Connect(state_port, visualizer.get_input_port())
        return visualizer

    # --- read-only views --------------------------------------------------------------------

    @property
    def meshcat(self) -> Meshcat:
        return self._meshcat

    @property
    def geoms(self) -> tuple[VisualGeom, ...]:
        """The drawn geoms, in the order of :attr:`geom_paths`."""
        return self._geoms

    @property
    def geom_paths(self) -> tuple[str, ...]:
        """Meshcat path of each drawn geom (relative to Meshcat's ``/drake`` root)."""
        return self._paths

    @property
    def last_poses(self) -> NDArray[np.float64]:
        """(n_drawn, 4, 4) X_WG last sent for each drawn geom: a record of what Meshcat was
        told (the side effect), not system state."""
        poses = self._last_poses.copy()
        poses.setflags(write=False)
        return poses

    @property
    def last_publish_time(self) -> float | None:
        """Context time of the last publish, None before the first."""
        return self._last_time

    # --- drawing ----------------------------------------------------------------------------

    def _draw_geometry(self) -> None:
        for geom, path, X in zip(self._geoms, self._paths, self._last_poses, strict=True):
            _set_geom_object(self._meshcat, path, geom)
            self._meshcat.SetTransform(path, _rigid_transform(X))

    def _initialize(self, context: Context) -> EventStatus:
        if not all(self._meshcat.HasPath(p) for p in self._paths):
            self._draw_geometry()
        return self._publish(context)

    def _publish(self, context: Context) -> EventStatus:
        state = np.asarray(self._state_port.Eval(context), dtype=np.float64)
        mujoco.mj_setState(self._model, self._data, state, self._state_signature)
        mujoco.mj_kinematics(self._model, self._data)
        time = context.get_time()
        poses = geom_poses(self._data, self._geom_ids[self._moving])
        for i, X in zip(self._moving, poses, strict=True):
            self._meshcat.SetTransform(self._paths[i], _rigid_transform(X), time)
        self._last_poses[self._moving] = poses
        self._last_time = time
        self._meshcat.SetSimulationTime(time)
        return EventStatus.Succeeded()

    # --- recording --------------------------------------------------------------------------

    def start_recording(
        self,
        *,
        set_visualizations_while_recording: bool = True,
        frames_per_second: float | None = None,
    ) -> None:
        """Starts recording every later pose (and overlay) update into Meshcat's animation.
        ``frames_per_second`` defaults to the publish rate."""
        fps = 1.0 / self._publish_period if frames_per_second is None else frames_per_second
        self._meshcat.StartRecording(
            frames_per_second=fps,
            set_visualizations_while_recording=set_visualizations_while_recording,
        )

    def stop_recording(self) -> None:
        """Stops adding frames; the frames recorded so far are kept."""
        self._meshcat.StopRecording()

    def write_html(self, path: str | os.PathLike[str]) -> Path:
        """Publishes the recording as Meshcat's animation and writes a self-contained HTML
        replay (scene, geometry and animation, no server needed) to ``path``."""
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        self._meshcat.PublishRecording()
        out.write_text(self._meshcat.StaticHtml(), encoding="utf-8")
        return out


# --- Overlays -------------------------------------------------------------------------------


@dataclass
class _Pool:
    """Meshcat-side bookkeeping of one overlay name: items 0..n_visible-1 are shown, items
    n_visible..n_created-1 exist but are hidden (kept so a recording can hide them)."""

    kind: str
    rgba: tuple[float, ...]
    line_width: float
    n_created: int = 0
    n_visible: int = 0


_KIND_DISKS = "disks"
_KIND_POLYLINE = "polyline"


class MeshcatOverlays:
    """Draws named overlays under ``{prefix}/{name}/{i}``: disks (occupancy) and polylines
    (backup rollouts), reusing Meshcat paths as the counts change.

    Each item is a unit shape (a flat cylinder of radius 1, or a unit segment along x) under
    ``.../{i}/shape``, placed by ``SetTransform`` and sized by the ``scale`` property, so
    every update can be recorded into a Meshcat animation.

    Passing ``time`` (what :class:`OverlayPublisher` does) time-stamps the updates for a
    recording; items no longer needed are then *hidden* at that time and kept for reuse,
    because a Meshcat animation cannot record a deletion (a deleted path vanishes from the
    whole replay). Without ``time``, items no longer needed are deleted. Colour and line-width
    changes re-send the objects and are not part of a recording.
    """

    def __init__(self, meshcat: Meshcat, *, prefix: str = "overlays") -> None:
        self._meshcat = meshcat
        self._prefix = prefix.rstrip("/")
        self._pools: dict[str, _Pool] = {}

    @property
    def meshcat(self) -> Meshcat:
        return self._meshcat

    @property
    def names(self) -> tuple[str, ...]:
        """Overlay names that currently have Meshcat paths."""
        return tuple(self._pools)

    def path(self, name: str) -> str:
        """The Meshcat path under which overlay ``name`` is drawn."""
        if not name or "/" in name:
            raise ValueError(f"overlay name must be non-empty and contain no '/', got {name!r}")
        return f"{self._prefix}/{name}"

    def item_paths(self, name: str) -> tuple[str, ...]:
        """Paths of the items of ``name`` that are currently shown."""
        pool = self._pools.get(name)
        n = 0 if pool is None else pool.n_visible
        return tuple(self._item(name, i) for i in range(n))

    def set_disks(
        self,
        name: str,
        centers: ArrayLike,
        radii: ArrayLike,
        rgba: ArrayLike,
        z: float = DISK_Z_M,
        *,
        time: float | None = None,
    ) -> None:
        """Draws disks ``centers`` (n, 2), ``radii`` (n,) in m at height ``z``, colour ``rgba``
        (4,). A non-finite radius draws a disk of radius ``MAX_DISK_RADIUS_M``."""
        self.draw_disks(name, DiskSet(centers=centers, radii=radii, rgba=rgba, z=z), time=time)

    def set_polyline(
        self,
        name: str,
        points: ArrayLike,
        rgba: ArrayLike,
        line_width: float = 2.0,
        *,
        time: float | None = None,
    ) -> None:
        """Draws a polyline through ``points`` (n, 3), or (n, 2) lifted to ``POLYLINE_Z_M``."""
        self.draw_polyline(
            name, Polyline(points=points, rgba=rgba, line_width=line_width), time=time
        )

    def draw_disks(self, name: str, disks: DiskSet, *, time: float | None = None) -> None:
        """Draws a :class:`DiskSet` under ``name``."""
        n = int(disks.radii.shape[0])

        def make(shape: str, pool: _Pool) -> None:
            self._meshcat.SetObject(shape, Cylinder(1.0, DISK_THICKNESS_M), _rgba(pool.rgba))

        self._resize(name, _KIND_DISKS, disks.rgba, 0.0, n, time, make)
        radii = display_radii(disks.radii)
        for i in range(n):
            item = self._item(name, i)
            cx, cy = disks.centers[i]
            self._meshcat.SetTransform(item, RigidTransform([cx, cy, disks.z]), time)
            r = float(radii[i])
            self._meshcat.SetProperty(f"{item}/shape", "scale", [r, r, 1.0], time)

    def draw_polyline(self, name: str, polyline: Polyline, *, time: float | None = None) -> None:
        """Draws a :class:`Polyline` under ``name``, one unit segment per pair of points."""
        points = polyline.points
        n = max(points.shape[0] - 1, 0)

        def make(shape: str, pool: _Pool) -> None:
            self._meshcat.SetLine(shape, _UNIT_SEGMENT, pool.line_width, _rgba(pool.rgba))

        self._resize(name, _KIND_POLYLINE, polyline.rgba, polyline.line_width, n, time, make)
        rotations, lengths = segment_frames(points)
        for i in range(n):
            item = self._item(name, i)
            X = RigidTransform(RotationMatrix(rotations[i]), points[i])
            self._meshcat.SetTransform(item, X, time)
            self._meshcat.SetProperty(f"{item}/shape", "scale", [float(lengths[i]), 1, 1], time)

    def draw(self, frame: OverlayFrame, *, time: float | None = None) -> None:
        """Draws every overlay of ``frame``; overlays drawn before but absent from ``frame``
        are hidden (with ``time``) or deleted (without)."""
        both = set(frame.disks) & set(frame.polylines)
        if both:
            raise ValueError(
                f"OverlayFrame: names {sorted(both)} are both disks and polylines; "
                "give each overlay its own name"
            )
        for name, disks in frame.disks.items():
            self.draw_disks(name, disks, time=time)
        for name, polyline in frame.polylines.items():
            self.draw_polyline(name, polyline, time=time)
        for name in [n for n in self._pools if n not in frame.disks and n not in frame.polylines]:
            if time is None:
                self.clear(name)
            else:
                self.hide(name, time=time)

    def hide(self, name: str, *, time: float | None = None) -> None:
        """Hides every item of ``name`` (recordable), keeping the paths for reuse."""
        pool = self._pools.get(name)
        if pool is None:
            return
        for i in range(pool.n_visible):
            self._meshcat.SetProperty(self._item(name, i), "visible", False, time)
        pool.n_visible = 0

    def clear(self, name: str) -> None:
        """Deletes every Meshcat path of overlay ``name``."""
        self._meshcat.Delete(self.path(name))
        self._pools.pop(name, None)

    def clear_all(self) -> None:
        """Deletes every overlay drawn through this object."""
        self._meshcat.Delete(self._prefix)
        self._pools.clear()

    def _item(self, name: str, i: int) -> str:
        return f"{self.path(name)}/{i}"

    def _resize(
        self,
        name: str,
        kind: str,
        rgba: NDArray[np.float64],
        line_width: float,
        n: int,
        time: float | None,
        make: Callable[[str, _Pool], None],  # sends the unit object to a shape path
    ) -> None:
        """Makes items 0..n-1 of ``name`` exist and be visible; hides or deletes the rest."""
        pool = self._pools.get(name)
        if pool is not None and pool.kind != kind:
            self.clear(name)
            pool = None
        rgba_key = tuple(float(c) for c in rgba)
        if pool is None:
            pool = self._pools[name] = _Pool(kind=kind, rgba=rgba_key, line_width=line_width)
        elif pool.rgba != rgba_key or pool.line_width != line_width:
            pool.rgba, pool.line_width = rgba_key, line_width
            for i in range(pool.n_created):
                make(f"{self._item(name, i)}/shape", pool)
        mc = self._meshcat
        for i in range(pool.n_created, n):
            make(f"{self._item(name, i)}/shape", pool)
            if time is not None and time > 0:
                # Created mid-recording: absent from the replay before it first appears.
                mc.SetProperty(self._item(name, i), "visible", False, 0.0)
                mc.SetProperty(self._item(name, i), "visible", True, time)
        for i in range(pool.n_visible, min(n, pool.n_created)):
            mc.SetProperty(self._item(name, i), "visible", True, time)
        if n < pool.n_created:
            if time is None:
                for i in range(n, pool.n_created):
                    mc.Delete(self._item(name, i))
                pool.n_created = n
            else:
                for i in range(n, pool.n_visible):
                    mc.SetProperty(self._item(name, i), "visible", False, time)
        pool.n_created = max(pool.n_created, n)
        pool.n_visible = n


class OverlayPublisher(LeafSystem):
    """Draws the :class:`~pss_drake.visual_geometry.OverlayFrame` on its input in Meshcat
    (occupancy disks, backup rollouts, any named disks and polylines).

    .. pydrake_system::

        name: OverlayPublisher
        input_ports:
        - overlays

    ``overlays`` is an abstract port carrying an ``OverlayFrame``. On each periodic publish
    (and on initialization and ForcedPublish) the frame is drawn under ``{prefix}/{name}``
    with the context time, so a Meshcat recording replays it; names that disappear from the
    frame are hidden. An unconnected port draws nothing. Several publishers with different
    prefixes can share one Meshcat.
    """

    def __init__(
        self,
        *,
        meshcat: Meshcat,
        publish_period: float = DEFAULT_PUBLISH_PERIOD_S,
        prefix: str = "overlays",
    ) -> None:
        super().__init__()
        if not publish_period > 0:
            raise ValueError(f"publish_period must be > 0 s, got {publish_period}")
        self._overlays = MeshcatOverlays(meshcat, prefix=prefix)
        self._port = self.DeclareAbstractInputPort("overlays", AbstractValue.Make(OverlayFrame()))
        self.DeclarePeriodicPublishEvent(float(publish_period), 0.0, self._publish)
        self.DeclareForcedPublishEvent(self._publish)
        self.DeclareInitializationPublishEvent(self._publish)

    @staticmethod
    def AddToBuilder(
        builder: DiagramBuilder,
        overlays_port: OutputPort,
        *,
        meshcat: Meshcat,
        **kwargs: object,
    ) -> OverlayPublisher:
        """Adds a publisher to ``builder`` and connects ``overlays_port`` to its ``overlays``."""
        publisher = builder.AddSystem(OverlayPublisher(meshcat=meshcat, **kwargs))  # type: ignore[arg-type]
        builder.Connect(overlays_port, publisher.get_input_port())
        return publisher

    @property
    def overlays(self) -> MeshcatOverlays:
        """The drawing object (for inspection, or to clear overlays between episodes)."""
        return self._overlays

    def _publish(self, context: Context) -> EventStatus:
        if not self._port.HasValue(context):
            return EventStatus.DidNothing()
        frame = self._port.Eval(context)
        if not isinstance(frame, OverlayFrame):
            raise TypeError(
                f"OverlayPublisher: input 'overlays' must carry an OverlayFrame, got "
                f"{type(frame).__name__}"
            )
        self._overlays.draw(frame, time=context.get_time())
        return EventStatus.Succeeded()


__all__: Sequence[str] = (
    "DEFAULT_PUBLISH_PERIOD_S",
    "DISK_THICKNESS_M",
    "MeshcatOverlays",
    "MujocoMeshcatVisualizer",
    "OverlayPublisher",
    "start_meshcat",
)
