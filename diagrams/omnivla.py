"""The ``omnivla`` baseline episode: the head camera and OmniVLA command the Go1's body
velocity directly, with no safety filter::

    plant ─state─► RgbdCamera ─rgbd─► OmniVlaController ─body command─► LocomotionPolicy
      └──────────────base_pose───────────────┘
    CurrentGeometry ─► EpisodeMonitor (contacts, clearance, goal)

Without a usable checkpoint (:func:`~pss_drake.omnivla.load_omnivla`) building raises
:class:`~pss_drake.omnivla.OmniVlaUnavailable`, and a benchmark records the method as
unavailable (never a stand-in policy under its name).
"""

from __future__ import annotations

from pss_drake.omnivla import WaypointModel, load_omnivla
from pss_drake.scenarios.base import WARMUP, CaseSpec
from pss_drake.systems.omnivla import OmniVlaController
from pss_drake.systems.perception import RgbdCamera

from .episode import (
    Episode,
    add_episode_go1,
    add_monitor,
    add_object_geometry,
    episode_scene,
    start_pose,
)


def build_omnivla_episode(
    case: CaseSpec, *, pose_index: int = 0, meshcat=None, model: WaypointModel | None = None
) -> Episode:
    """``omnivla`` on ``case``; ``model`` None loads the local checkpoint."""
    from pydrake.systems.framework import DiagramBuilder

    model = model if model is not None else load_omnivla()
    scene, go1_scene = episode_scene(case)
    pose = start_pose(case, pose_index)
    builder = DiagramBuilder()
    go1 = add_episode_go1(builder, scene, go1_scene, pose, velocity_command=False)
    plant = go1.plant
    world_model = plant.world.model
    camera = builder.AddNamedSystem(
        "rgbd_camera", RgbdCamera(model=world_model, objects=scene.objects)
    )
    controller = builder.AddNamedSystem(
        "omnivla", OmniVlaController(model=model, goal_xy=case.goal, start=WARMUP)
    )
    builder.Connect(plant.GetOutputPort("state"), camera.GetInputPort("state"))
    builder.Connect(camera.GetOutputPort("rgbd"), controller.GetInputPort("rgbd"))
    builder.Connect(plant.GetOutputPort("base_pose"), controller.GetInputPort("base_pose"))
    builder.Connect(
        controller.GetOutputPort("body_velocity_command"),
        go1.policy.GetInputPort("body_velocity_command"),
    )
    objects, measured = add_object_geometry(builder, case, scene, plant)
    monitor = add_monitor(builder, case, scene, go1_scene, plant, objects, measured)
    systems = {"camera": camera, "controller": controller, "object_geometry": measured}
    if meshcat is not None:
        from pss_drake.systems.meshcat_visualizer import MujocoMeshcatVisualizer

        visualizer = builder.AddNamedSystem(
            "meshcat_visualizer", MujocoMeshcatVisualizer(model=world_model, meshcat=meshcat)
        )
        builder.Connect(plant.GetOutputPort("state"), visualizer.GetInputPort("state"))
        systems["visualizer"] = visualizer
    return Episode(
        case, "omnivla", pose, builder.Build(), go1, monitor, None, None, go1_scene, systems
    )
