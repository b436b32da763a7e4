"""The Go1 station: the MuJoCo world with the walking Go1 in it, as one Diagram with named
ports (the MuJoCo plant, the learned locomotion policy and the world-to-body velocity
command)::

    velocity_command ─► VelocityCommand ─body command─► LocomotionPolicy ─► MujocoPlant ─► state, …
    heading_reference ┘        ▲ base_pose, base_twist        ▲ qpos, qvel      │
                               └──────────────────────────────┴─────────────────┘
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import Diagram, DiagramBuilder

from pss_drake.go1 import OnnxVelocityPolicy
from pss_drake.locomotion import VelocityCommandConfig
from pss_drake.scenes import Go1Scene
from pss_drake.systems.locomotion import LocomotionPolicy, VelocityCommand
from pss_drake.systems.mujoco_plant import MujocoPlant

PLANT_OUTPUTS = ("state", "qpos", "qvel", "base_pose", "base_twist", "planar_state", "contacts")
"""The plant's output ports the station exports, under the same names."""


class Go1Station(Diagram):
    """The Go1 walking in a MuJoCo world: plant, locomotion policy and velocity command.

    .. pydrake_system::

        name: Go1Station
        input_ports:
        - velocity_command
        - heading_reference (optional)
        output_ports:
        - state
        - qpos
        - qvel
        - base_pose
        - base_twist
        - planar_state
        - contacts

    - ``velocity_command`` (2,): the planar velocity to walk at, world frame, m/s.
    - ``heading_reference`` (1,): the yaw to face, rad; unconnected, the robot faces +x.
    - ``state``: the MuJoCo integration state (what cameras and monitors read).
    - ``planar_state`` (4,): the measured ``[x, y, vx, vy]`` of the trunk, m and m/s.
    - ``base_pose`` (7,) ``[x, y, z, qw, qx, qy, qz]``; ``base_twist`` (6,) ``[v_W, w_B]``.
    - ``contacts``: :class:`~pss_drake.mujoco_world.ContactRecord` of the last control period.

    With ``body_command`` True the station has no velocity command: its one input is the
    policy's ``body_velocity_command`` ``(vx, vy, wz)`` in the heading frame (a controller that
    commands the body directly, such as OmniVLA).

    Args:
        scene: the world with the Go1 attached (:func:`~pss_drake.scenes.go1_scene_from_spec`).
        start_xy, start_yaw: where the robot stands at t = 0, m and rad.
        process: the scene's hidden process (:class:`~pss_drake.mujoco_world.WorldProcess`),
            stepped with the world: support damage, say.
        initial_qvel: ``initial_qvel(model, qvel) -> qvel`` sets other bodies' initial
            velocities (a ball rolling in).
        policy: the locomotion policy (default: the fetched ONNX policy).
        command_config: the velocity command's settings.
    """

    def __init__(
        self,
        scene: Go1Scene,
        *,
        start_xy: tuple[float, float] = (0.0, 0.0),
        start_yaw: float = 0.0,
        process=None,
        initial_qvel=None,
        policy: OnnxVelocityPolicy | None = None,
        command_config: VelocityCommandConfig | None = None,
        body_command: bool = False,
    ) -> None:
        super().__init__()
        builder = DiagramBuilder()
        world = scene.world(process=process)
        qvel = np.zeros(scene.model.nv)
        if initial_qvel is not None:
            qvel = initial_qvel(scene.model, qvel)
        initial = world.initial_state(scene.standing_qpos(start_xy, start_yaw), qvel)
        layout = scene.layout
        self.plant = builder.AddNamedSystem(
            "plant",
            MujocoPlant(
                world=world,
                initial_state=initial,
                base_qpos=layout.base_qpos,
                base_dof=layout.base_dof,
            ),
        )
        self.policy = builder.AddNamedSystem(
            "locomotion_policy",
            LocomotionPolicy(
                policy=policy or OnnxVelocityPolicy(config=scene.policy_config),
                layout=layout,
                nq=scene.model.nq,
                nv=scene.model.nv,
            ),
        )
        builder.Connect(self.plant.GetOutputPort("qpos"), self.policy.GetInputPort("qpos"))
        builder.Connect(self.plant.GetOutputPort("qvel"), self.policy.GetInputPort("qvel"))
        builder.Connect(
            self.policy.GetOutputPort("joint_targets"), self.plant.GetInputPort("joint_targets")
        )
        if body_command:
            self.command = None
            builder.ExportInput(
                self.policy.GetInputPort("body_velocity_command"), "body_velocity_command"
            )
        else:
            self.command = builder.AddNamedSystem(
                "velocity_command", VelocityCommand(config=command_config)
            )
            for name in ("base_pose", "base_twist"):
                builder.Connect(self.plant.GetOutputPort(name), self.command.GetInputPort(name))
            builder.Connect(
                self.command.GetOutputPort("body_velocity_command"),
                self.policy.GetInputPort("body_velocity_command"),
            )
            builder.ExportInput(self.command.GetInputPort("velocity_command"), "velocity_command")
            builder.ExportInput(self.command.GetInputPort("heading_reference"), "heading_reference")
        for name in PLANT_OUTPUTS:
            builder.ExportOutput(self.plant.GetOutputPort(name), name)
        builder.BuildInto(self)
        self.scene = scene
        self.set_name("go1_station")

    @property
    def world(self):
        """The stepped :class:`~pss_drake.mujoco_world.MujocoWorld` (its model is the scene's)."""
        return self.plant.world
