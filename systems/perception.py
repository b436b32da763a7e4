"""Perception systems: the robot's head RGB-D camera and the object tracker."""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import Context, LeafSystem, State

from pss_drake.camera import CAMERA_PERIOD, CameraConfig, MujocoRgbdRenderer, RgbdFrame
from pss_drake.events import ObjectTrack, Tracks
from pss_drake.mujoco_world import INTEGRATION
from pss_drake.scenarios.base import SceneObject
from pss_drake.segmentation import (
    Appearance,
    SegmentationConfig,
    StaticMap,
    object_models,
    perceive,
)
from pss_drake.tracking import TrackerConfig, initial_tracks, shape_priors, track


class RgbdCamera(LeafSystem):
    """The Go1's head camera: RGB, depth and inventory segmentation at 20 Hz.

    A periodic unrestricted update (``config.period``, 20 Hz by default; also at
    initialization and as a forced event) renders the plant's MuJoCo state with MuJoCo's
    offscreen renderer into abstract state: the :class:`~pss_drake.camera.RgbdFrame`
    that ``rgbd`` outputs. Mount, intrinsics and conventions: :mod:`pss_drake.camera`
    (default 160 x 120, 90 deg vertical field of view, on the trunk's front, pitched up
    20 deg). The renderer (OpenGL context, scratch data) is a cache, not state.

    .. pydrake_system::

        name: RgbdCamera
        input_ports:
        - state
        output_ports:
        - rgbd

    - ``state``: the plant's MuJoCo integration state.
    - ``rgbd``: the latest :class:`~pss_drake.camera.RgbdFrame` (before the first render:
      :meth:`RgbdFrame.empty`, time NaN).
    """

    def __init__(
        self,
        *,
        model: mujoco.MjModel,
        objects: Sequence[SceneObject],
        config: CameraConfig | None = None,
    ) -> None:
        super().__init__()
        self._config = config = config or CameraConfig()
        self._renderer = MujocoRgbdRenderer(model, objects, config)
        self._state = self.DeclareVectorInputPort("state", mujoco.mj_stateSize(model, INTEGRATION))
        self._frame = self.DeclareAbstractState(AbstractValue.Make(RgbdFrame.empty(config)))
        self.DeclareStateOutputPort("rgbd", self._frame)
        self.DeclarePeriodicUnrestrictedUpdateEvent(config.period, 0.0, self._render)
        self.DeclareInitializationUnrestrictedUpdateEvent(self._render)
        self.DeclareForcedUnrestrictedUpdateEvent(self._render)

    @property
    def config(self) -> CameraConfig:
        return self._config

    @property
    def renderer(self) -> MujocoRgbdRenderer:
        return self._renderer

    def _render(self, context: Context, state: State) -> None:
        frame = self._renderer.render(self._state.Eval(context), time=context.get_time())
        state.get_mutable_abstract_state(self._frame).set_value(frame)


PERCEIVED = "perceived"
"""Masks perceived from the frame's RGB and depth (:mod:`pss_drake.segmentation`)."""
SIMULATOR = "simulator"
"""The renderer's exact labels (the frame's ``segmentation``): for tests that measure the
tracker itself; no method sees them."""
LABELS = (PERCEIVED, SIMULATOR)


class ObjectTracker(LeafSystem):
    """Per object of the inventory: measured centroid, extent and velocity from RGB-D frames.

    A periodic unrestricted update (20 Hz by default, also a forced event) measures the
    latest ``rgbd`` frame (skipped if not newer than the last one measured) and updates the
    tracks, which are this system's abstract state (their history window included); see
    :mod:`pss_drake.tracking`. With the camera's update at the same instants, each update
    measures the frame rendered one period earlier (tracks lag by one frame, their times
    say which).

    The object masks are perceived from the frame's RGB and depth by default
    (:func:`pss_drake.segmentation.perceive`, given the previous tracks and what each object
    looked like, a second abstract state); ``labels="simulator"`` measures the renderer's
    exact labels instead, for tests that measure the tracker.

    .. pydrake_system::

        name: ObjectTracker
        input_ports:
        - rgbd
        output_ports:
        - tracks

    - ``rgbd``: :class:`~pss_drake.camera.RgbdFrame` of the camera seeing ``objects``.
    - ``tracks``: :class:`~pss_drake.events.Tracks`, one track per object in inventory
      order (a missed detection keeps the last track with ``seen`` False).

    Args:
        objects: the inventory.
        labels: ``"perceived"`` (:data:`PERCEIVED`) or ``"simulator"`` (:data:`SIMULATOR`).
        static_map: the room's fixed structure the perceived segmentation leaves out
            (:meth:`~pss_drake.segmentation.StaticMap.from_model`); None: no map.
        config: the tracker's settings.
        segmentation_config: the perceived segmentation's settings.
        period, offset: the update's period and phase, s.
    """

    def __init__(
        self,
        *,
        objects: Sequence[SceneObject],
        labels: str = PERCEIVED,
        static_map: StaticMap | None = None,
        config: TrackerConfig | None = None,
        segmentation_config: SegmentationConfig | None = None,
        period: float = CAMERA_PERIOD,
        offset: float = 0.0,
    ) -> None:
        super().__init__()
        if labels not in LABELS:
            raise ValueError(f"ObjectTracker: labels must be one of {LABELS}, got {labels!r}")
        self._labels = labels
        self._config = config or TrackerConfig()
        self._segmentation_config = segmentation_config or SegmentationConfig()
        self._static_map = static_map
        self._priors = shape_priors(objects)
        self._models = object_models(objects)
        self._rgbd = self.DeclareAbstractInputPort("rgbd", AbstractValue.Make(RgbdFrame.empty()))
        self._tracks = self.DeclareAbstractState(
            AbstractValue.Make(initial_tracks([o.object_id for o in objects]))
        )
        self._appearance = self.DeclareAbstractState(
            AbstractValue.Make(Appearance.initial(len(self._models)))
        )
        self.DeclareStateOutputPort("tracks", self._tracks)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, offset, self._update)
        self.DeclareForcedUnrestrictedUpdateEvent(self._update)

    @property
    def labels(self) -> str:
        """Which masks the tracker measures (:data:`LABELS`)."""
        return self._labels

    def _update(self, context: Context, state: State) -> None:
        tracks = context.get_abstract_state(self._tracks).get_value()
        frame: RgbdFrame = self._rgbd.Eval(context)
        if self._labels == SIMULATOR:
            tracks = track(tracks, frame, self._priors, self._config)
        else:
            appearance = context.get_abstract_state(self._appearance).get_value()
            tracks, appearance, _ = perceive(
                tracks,
                appearance,
                frame,
                self._models,
                self._priors,
                self._static_map,
                self._segmentation_config,
                self._config,
            )
            state.get_mutable_abstract_state(self._appearance).set_value(appearance)
        state.get_mutable_abstract_state(self._tracks).set_value(tracks)


class PrivilegedTracks(LeafSystem):
    """Exact object tracks read from the simulator: for the oracle upper bound only.

    At 20 Hz (a periodic unrestricted update, like :class:`ObjectTracker`) each object's body
    position and velocity are appended to its track, keeping ``history`` seconds; always
    seen, extent from the inventory size; no camera, no occlusion, no blind spot.

    .. pydrake_system::

        name: PrivilegedTracks
        input_ports:
        - state
        output_ports:
        - tracks
    """

    def __init__(
        self,
        *,
        model: mujoco.MjModel,
        objects: Sequence[SceneObject],
        period: float = CAMERA_PERIOD,
        history: float = 2.0,
    ) -> None:
        super().__init__()
        self._model = model
        self._data = mujoco.MjData(model)
        self._objects = tuple(objects)
        self._bodies = [model.body(o.body).id for o in self._objects]
        self._history = history
        self._state = self.DeclareVectorInputPort("state", mujoco.mj_stateSize(model, INTEGRATION))
        self._tracks = self.DeclareAbstractState(
            AbstractValue.Make(initial_tracks([o.object_id for o in self._objects]))
        )
        self.DeclareStateOutputPort("tracks", self._tracks)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)
        self.DeclareInitializationUnrestrictedUpdateEvent(self._update)

    def _update(self, context: Context, state: State) -> None:
        model, data = self._model, self._data
        mujoco.mj_setState(model, data, self._state.Eval(context), INTEGRATION)
        mujoco.mj_forward(model, data)
        t = context.get_time()
        old: Tracks = context.get_abstract_state(self._tracks).get_value()
        velocity = np.zeros(6)
        tracks = []
        for obj, body, previous in zip(self._objects, self._bodies, old.tracks, strict=True):
            mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, body, velocity, 0)
            keep = previous.times >= t - self._history
            times = np.append(previous.times[keep], t)
            centroids = np.vstack([previous.centroids[keep], data.xpos[body]])
            size = np.asarray(obj.size, dtype=float)
            extent = size if size.shape == (3,) else np.full(3, 2.0 * obj.radius)
            tracks.append(
                ObjectTrack(obj.object_id, times, centroids, extent, velocity[3:].copy(), True, t)
            )
        state.get_mutable_abstract_state(self._tracks).set_value(Tracks(t, tuple(tracks)))
