"""The PSS perception block: camera → tracker → event predictor → conformal occupancy, as one
Diagram with named ports::

    state ─► RgbdCamera ─rgbd─► ObjectTracker ─tracks─► EventPredictor ─prediction, tracks─►
                  └──────────────────rgbd───────────────────┘   ▲              │
    planar_state ───────────────────────────────────────────────┘   ConformalOccupancy ─► occupancy

The occupancy reads the tracks the prediction in force was made from (the predictor's
``tracks`` output), as the calibration scored each answer, not the tracker's latest.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
from pydrake.systems.framework import Diagram, DiagramBuilder

from pss_drake.calibration import Calibration, Region
from pss_drake.cbf import FilterConfig
from pss_drake.prediction_updates import DECLARED_LATENCY, TIME_LIMIT
from pss_drake.predictors.base import Predictor
from pss_drake.scenarios.base import SceneObject
from pss_drake.segmentation import StaticMap
from pss_drake.systems.conformal import ConformalOccupancy
from pss_drake.systems.perception import ObjectTracker, PrivilegedTracks, RgbdCamera
from pss_drake.systems.predictor import EventPredictor


class PssPerception(Diagram):
    """Predicted occupancy from what the robot's head camera sees.

    .. pydrake_system::

        name: PssPerception
        input_ports:
        - state
        - planar_state
        output_ports:
        - occupancy
        - prediction
        - tracks

    - ``state``: the world's MuJoCo integration state (the station's ``state``), which the
      camera renders.
    - ``planar_state`` (4,): the filter's state, for the predictor's recoverability check.
    - ``occupancy``: the :class:`~pss_drake.occupancy.Occupancy` of the prediction in force,
      disks ``r_j + d_j + ρ_j`` (the whole plane while there is none).
    - ``prediction``: that :class:`~pss_drake.events.EventPrediction`.
    - ``tracks``: the :class:`~pss_drake.events.Tracks` it was made from.

    Args:
        model: the world's MuJoCo model (what the camera renders).
        inventory: the objects the predictor is told of, in order.
        scenario: the scenario kind the predictor answers for (``ceiling``, ``stack``, …).
        predictor: the backend (:class:`~pss_drake.predictors.base.Predictor`).
        calibration: the scenario's conformal calibration; None gives no margin.
        region: the workspace the calibration covers
            (:func:`~pss_drake.calibration.index_set.workspace`).
        filter_config: the filter's settings, for the recoverability check.
        latency: how long after its request an answer comes into force, s (default
            :data:`~pss_drake.prediction_updates.DECLARED_LATENCY`).
        privileged_tracks: replace the camera and tracker by exact simulator tracks (the
            oracle upper bound only). Otherwise the tracker measures object masks perceived
            from the camera's RGB and depth (:mod:`pss_drake.segmentation`, the room's
            fixed structure from ``model`` as its map), never the renderer's labels.
        time_limit: wall time the backend may take for one answer, s; a slower answer is
            invalid and counted (:class:`~pss_drake.systems.predictor.EventPredictor`).
    """

    def __init__(
        self,
        *,
        model: mujoco.MjModel,
        inventory: Sequence[SceneObject],
        scenario: str,
        predictor: Predictor,
        calibration: Calibration | None = None,
        region: Region | None = None,
        filter_config: FilterConfig | None = None,
        latency: float = DECLARED_LATENCY,
        privileged_tracks: bool = False,
        time_limit: float = TIME_LIMIT,
    ) -> None:
        super().__init__()
        builder = DiagramBuilder()
        inventory = tuple(inventory)
        self.camera = None
        if privileged_tracks:
            self.tracker = builder.AddNamedSystem(
                "privileged_tracks", PrivilegedTracks(model=model, objects=inventory)
            )
            builder.ExportInput(self.tracker.GetInputPort("state"), "state")
        else:
            self.camera = builder.AddNamedSystem(
                "rgbd_camera", RgbdCamera(model=model, objects=inventory)
            )
            self.tracker = builder.AddNamedSystem(
                "object_tracker",
                ObjectTracker(objects=inventory, static_map=StaticMap.from_model(model, inventory)),
            )
            builder.ExportInput(self.camera.GetInputPort("state"), "state")
        self.predictor = builder.AddNamedSystem(
            "event_predictor",
            EventPredictor(
                predictor=predictor,
                scenario=scenario,
                inventory=inventory,
                latency=latency,
                calibration=calibration,
                filter_config=filter_config,
                region=region,
                time_limit=time_limit,
            ),
        )
        self.occupancy = builder.AddNamedSystem(
            "conformal_occupancy",
            ConformalOccupancy(inventory=inventory, calibration=calibration, region=region),
        )
        if self.camera is not None:
            rgbd = self.camera.GetOutputPort("rgbd")
            builder.Connect(rgbd, self.tracker.GetInputPort("rgbd"))
            builder.Connect(rgbd, self.predictor.GetInputPort("rgbd"))
        builder.Connect(self.tracker.GetOutputPort("tracks"), self.predictor.GetInputPort("tracks"))
        builder.Connect(
            self.predictor.GetOutputPort("prediction"), self.occupancy.GetInputPort("prediction")
        )
        builder.Connect(
            self.predictor.GetOutputPort("tracks"), self.occupancy.GetInputPort("tracks")
        )
        builder.ExportInput(self.predictor.GetInputPort("planar_state"), "planar_state")
        builder.ExportOutput(self.occupancy.GetOutputPort("occupancy"), "occupancy")
        builder.ExportOutput(self.predictor.GetOutputPort("prediction"), "prediction")
        builder.ExportOutput(self.predictor.GetOutputPort("tracks"), "tracks")
        builder.BuildInto(self)
        self.set_name("pss_perception")
