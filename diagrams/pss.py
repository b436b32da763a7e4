"""The PSS perception chain, added to an episode by :func:`build_episode`'s ``perception``::

    plant ─state─► RgbdCamera ─rgbd─► ObjectTracker ─tracks─► EventPredictor ─prediction,─►
                                   └───────────────rgbd───────────┘          │ tracks
                                                          ConformalOccupancy ◄┘ ─► occupancy

(the occupancy reads the tracks the prediction in force was made from, as the calibration
scored it, not the tracker's latest).

Which backend answers is the caller's choice (``predictor``); ``calibration`` None means no
conformal margin.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

from pss_drake.calibration_runs import workspace
from pss_drake.cbf import FilterConfig
from pss_drake.conformal import Calibration, CalibrationSet, shipped_calibration
from pss_drake.predictors.base import Predictor
from pss_drake.predictors.oracle import OraclePredictor
from pss_drake.predictors.world_model import WorldModelPredictor
from pss_drake.scenarios.base import CaseSpec, SceneObject, placed_inventory
from pss_drake.systems.conformal import ConformalOccupancy
from pss_drake.systems.heading import LookAtLost
from pss_drake.systems.perception import ObjectTracker, PrivilegedTracks, RgbdCamera
from pss_drake.systems.predictor import EventPredictor

from .episode import Episode, PerceptionContext, build_episode, paper_filter_config


def pss_filter_config(case: CaseSpec) -> FilterConfig:
    """The Backup CBF settings of the PSS methods (``pss``, ``pss_no_conformal``,
    ``pss_oracle``): the paper's, with the scenario's backup horizon, and violated rows of
    still disks held (:attr:`~pss_drake.cbf.FilterConfig.hold_violated`): a prediction update
    that leaves the robot inside the disk of debris at rest does not pin it there to the
    horizon. The current-geometry baselines keep the paper's filter, and so do the calibration
    runs (:mod:`pss_drake.diagrams.calibration`): the shipped calibration's trajectories were
    run with it. The rule changes nothing until the robot stands inside such a disk; from
    then on an episode's views, and so its answers, differ from a calibration run's, as they
    already do wherever the conformal margin makes ``pss`` stop where ``pss_no_conformal``
    walks on."""
    return dataclasses.replace(paper_filter_config(case), hold_violated=True)


LOOK_FOR = ("rolling", "any")
"""Whose lost disks :class:`LookAtLost` may look into (:func:`pss_perception`'s
``look_for``): the objects that roll on once lost (the inventory's spheres), or any."""


def looked_for(objects: Sequence[SceneObject], look_for: str) -> list[str] | None:
    """The ids of ``objects`` that ``look_for`` (:data:`LOOK_FOR`) names; None: any."""
    if look_for == "any":
        return None
    if look_for == "rolling":
        return [o.object_id for o in objects if o.shape == "sphere"]
    raise ValueError(f"look_for must be one of {LOOK_FOR}, got {look_for!r}")


def pss_perception(
    make_predictor: Callable[[PerceptionContext], Predictor],
    *,
    calibration: Calibration | None = None,
    latency: float = 0.0,
    privileged_tracks: bool = False,
    look_at_lost: bool = False,
    look_for: str = "rolling",
) -> Callable[[PerceptionContext], ConformalOccupancy]:
    """A ``perception`` function for :func:`build_episode` with the given backend.

    ``privileged_tracks`` replaces the camera and tracker by exact simulator tracks (for
    the oracle upper bound only). ``look_at_lost`` lets :class:`LookAtLost` steer the heading
    (a robot standing still inside the *lost* disk of an object out of view turns to look for
    it); ``look_for`` (:data:`LOOK_FOR`) says whose disks: ``"rolling"`` the inventory's
    spheres, which the answers take to roll on once lost (:mod:`pss_drake.looking`), ``"any"``
    every object. Off by default, the robot facing along the route: the shipped calibration
    was made so, and with the one shipped until 2026-12-24 neither variant reaches the goal
    in the 84 hazardous configurations the target asks for (``docs/experiments.md``), before
    any recalibration."""
    looked_for((), look_for)  # an unknown choice is refused now, not when an episode is built

    def add(ctx: PerceptionContext) -> ConformalOccupancy:
        builder, objects = ctx.builder, ctx.scene.objects
        # The predictor and the occupancy are told where each object was placed: an object
        # not seen yet (a ball behind the dominoes it will strike) is taken to be there, at
        # rest, and the calibration scores it so. Without it, an object hidden for the
        # whole episode would make every occupancy the whole plane.
        inventory = placed_inventory(ctx.model, objects)
        # The workspace the calibration covers: an answer that keeps an object out of it is
        # of class "away" (conformal.answer_class).
        region = workspace(ctx.case)
        camera = None
        if privileged_tracks:
            tracker = builder.AddNamedSystem(
                "privileged_tracks", PrivilegedTracks(model=ctx.model, objects=objects)
            )
            builder.Connect(ctx.plant.GetOutputPort("state"), tracker.GetInputPort("state"))
        else:
            camera = builder.AddNamedSystem(
                "rgbd_camera", RgbdCamera(model=ctx.model, objects=objects)
            )
            tracker = builder.AddNamedSystem("object_tracker", ObjectTracker(objects=objects))
        predictor = builder.AddNamedSystem(
            "event_predictor",
            EventPredictor(
                predictor=make_predictor(ctx),
                scenario=ctx.case.scenario,
                inventory=inventory,
                latency=latency,
                calibration=calibration,
                filter_config=ctx.filter_config,
                region=region,
            ),
        )
        occupancy = builder.AddNamedSystem(
            "conformal_occupancy",
            ConformalOccupancy(inventory=inventory, calibration=calibration, region=region),
        )
        if camera is not None:
            builder.Connect(ctx.plant.GetOutputPort("state"), camera.GetInputPort("state"))
            builder.Connect(camera.GetOutputPort("rgbd"), tracker.GetInputPort("rgbd"))
            builder.Connect(camera.GetOutputPort("rgbd"), predictor.GetInputPort("rgbd"))
        builder.Connect(tracker.GetOutputPort("tracks"), predictor.GetInputPort("tracks"))
        builder.Connect(ctx.planar_state, predictor.GetInputPort("planar_state"))
        builder.Connect(predictor.GetOutputPort("prediction"), occupancy.GetInputPort("prediction"))
        # The occupancy reads the tracks the prediction in force was made from, as the
        # calibration scored it (EventPredictor's "tracks" output), not the tracker's latest.
        builder.Connect(predictor.GetOutputPort("tracks"), occupancy.GetInputPort("tracks"))
        if look_at_lost and ctx.heading_reference is not None:
            look = builder.AddNamedSystem(
                "look_at_lost", LookAtLost(look_for=looked_for(objects, look_for))
            )
            builder.Connect(ctx.planar_state, look.GetInputPort("planar_state"))
            builder.Connect(tracker.GetOutputPort("tracks"), look.GetInputPort("tracks"))
            builder.Connect(occupancy.GetOutputPort("occupancy"), look.GetInputPort("occupancy"))
            builder.Connect(look.GetOutputPort("heading_reference"), ctx.heading_reference)
        return occupancy

    return add


def oracle_predictor(ctx: PerceptionContext) -> OraclePredictor:
    """The privileged-future backend for this episode's case (upper bound only)."""
    return OraclePredictor.from_scene(ctx.scene, ctx.case.horizon, ctx.case.scenario)


def build_pss_oracle_episode(case: CaseSpec, *, pose_index: int = 0, meshcat=None) -> Episode:
    """``pss_oracle``: the PSS chain with privileged future positions and exact tracks (no
    camera), no conformal margin. An upper-bound ablation, never a PSS result."""
    return build_episode(
        case,
        "pss_oracle",
        pose_index=pose_index,
        meshcat=meshcat,
        perception=pss_perception(oracle_predictor, privileged_tracks=True),
        filter_config=pss_filter_config(case),
    )


def world_model_predictor(ctx: PerceptionContext) -> WorldModelPredictor:
    """The default backend: an executable world model (reads no hidden state)."""
    return WorldModelPredictor()


def build_pss_no_conformal_episode(case: CaseSpec, *, pose_index: int = 0, meshcat=None) -> Episode:
    """``pss_no_conformal``: camera, tracker, the world-model predictor at 1 Hz and the
    predicted occupancy without a conformal margin, filtered by the Backup CBF."""
    return build_episode(
        case,
        "pss_no_conformal",
        pose_index=pose_index,
        meshcat=meshcat,
        perception=pss_perception(world_model_predictor),
        filter_config=pss_filter_config(case),
    )


def build_pss_episode(
    case: CaseSpec,
    *,
    pose_index: int = 0,
    meshcat=None,
    calibration: CalibrationSet | None = None,
    latency: float = 0.0,
    look_at_lost: bool = False,
    look_for: str = "rolling",
) -> Episode:
    """``pss``: camera, tracker, the world-model predictor at 1 Hz and the conformal
    occupancy with the calibrated margin ``rho = q_hat sigma`` of the case's scenario
    (``calibration`` None: the shipped one, :func:`~pss_drake.conformal.shipped_calibration`),
    filtered by the Backup CBF. ``latency`` delays each answer (keeping its ``t_k``).
    ``look_at_lost``, ``look_for``: the heading rule of :func:`pss_perception`, off in the
    method."""
    calibration = calibration if calibration is not None else shipped_calibration()
    return build_episode(
        case,
        "pss",
        pose_index=pose_index,
        meshcat=meshcat,
        perception=pss_perception(
            world_model_predictor,
            calibration=calibration.part(case.scenario),
            latency=latency,
            look_at_lost=look_at_lost,
            look_for=look_for,
        ),
        filter_config=pss_filter_config(case),
    )
