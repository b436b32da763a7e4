"""Adding a walking Go1 (plant, policy, velocity command) to a DiagramBuilder."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.systems.framework import DiagramBuilder

from pss_drake.go1 import OnnxVelocityPolicy
from pss_drake.locomotion import VelocityCommandConfig
from pss_drake.scenes import Go1Scene
from pss_drake.systems.locomotion import LocomotionPolicy, VelocityCommand
from pss_drake.systems.mujoco_plant import MujocoPlant


@dataclass(frozen=True)
class Go1Systems:
    """The systems :func:`add_go1` added. The caller connects ``command``'s
    ``velocity_command`` and ``heading_reference`` inputs."""

    plant: MujocoPlant
    policy: LocomotionPolicy
    command: VelocityCommand | None


def add_go1(
    builder: DiagramBuilder,
    scene: Go1Scene,
    *,
    start_xy: tuple[float, float] = (0.0, 0.0),
    start_yaw: float = 0.0,
    policy: OnnxVelocityPolicy | None = None,
    command_config: VelocityCommandConfig | None = None,
    process=None,
    initial_qvel=None,
    velocity_command: bool = True,
) -> Go1Systems:
    """Add the Go1 plant, its locomotion policy and the velocity command, wired together.

    ``process`` is an optional :class:`~pss_drake.mujoco_world.WorldProcess` of the scene;
    ``initial_qvel(model, qvel) -> qvel`` optionally sets initial velocities of other bodies
    (a ball rolling in). ``velocity_command`` False leaves the policy's
    ``body_velocity_command`` input to the caller (a controller that commands the body
    directly) and ``command`` None.
    """
    world = scene.world(process=process)
    qvel = np.zeros(scene.model.nv)
    if initial_qvel is not None:
        qvel = initial_qvel(scene.model, qvel)
    initial = world.initial_state(scene.standing_qpos(start_xy, start_yaw), qvel)
    lay = scene.layout
    plant = builder.AddNamedSystem(
        "plant",
        MujocoPlant(
            world=world, initial_state=initial, base_qpos=lay.base_qpos, base_dof=lay.base_dof
        ),
    )
    policy_system = builder.AddNamedSystem(
        "locomotion_policy",
        LocomotionPolicy(
            policy=policy or OnnxVelocityPolicy(config=scene.policy_config),
            layout=lay,
            nq=scene.model.nq,
            nv=scene.model.nv,
        ),
    )
    builder.Connect(plant.GetOutputPort("qpos"), policy_system.GetInputPort("qpos"))
    builder.Connect(plant.GetOutputPort("qvel"), policy_system.GetInputPort("qvel"))
    builder.Connect(
        policy_system.GetOutputPort("joint_targets"), plant.GetInputPort("joint_targets")
    )
    if not velocity_command:
        return Go1Systems(plant=plant, policy=policy_system, command=None)
    command = builder.AddNamedSystem("velocity_command", VelocityCommand(config=command_config))
    builder.Connect(plant.GetOutputPort("base_pose"), command.GetInputPort("base_pose"))
    builder.Connect(plant.GetOutputPort("base_twist"), command.GetInputPort("base_twist"))
    builder.Connect(
        command.GetOutputPort("body_velocity_command"),
        policy_system.GetInputPort("body_velocity_command"),
    )
    return Go1Systems(plant=plant, policy=policy_system, command=command)
