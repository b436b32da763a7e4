"""The learned locomotion policy and the world-to-body velocity command as Drake systems."""

from __future__ import annotations

from pydrake.systems.framework import BasicVector, Context, DiscreteValues, LeafSystem

from pss_drake.go1 import N_JOINTS, Go1Layout, OnnxVelocityPolicy, policy_observation
from pss_drake.locomotion import (
    TRACKING_STATE_SIZE,
    VelocityCommandConfig,
    body_velocity_command,
    update_tracking,
)

BODY_COMMAND_SIZE = 3


class LocomotionPolicy(LeafSystem):
    """The ONNX velocity policy: body command + proprioception to PD joint targets, 50 Hz.

    The joint targets are computed from the current inputs and the last action (discrete
    state, updated at the policy period), so the plant stepping at the same tick uses the
    action of the observation at that tick, with no extra period of delay.

    .. pydrake_system::

        name: LocomotionPolicy
        input_ports:
        - qpos
        - qvel
        - body_velocity_command
        output_ports:
        - joint_targets
        - action

    - ``qpos`` (nq,), ``qvel`` (nv,): the plant's generalized state.
    - ``body_velocity_command``: ``(vx, vy, wz)`` in the heading frame, m/s and rad/s.
    - ``joint_targets`` (12,): PD targets in policy order (FR, FL, RR, RL).
    - ``action`` (12,): the raw policy action behind those targets.
    """

    def __init__(self, *, policy: OnnxVelocityPolicy, layout: Go1Layout, nq: int, nv: int) -> None:
        super().__init__()
        self._policy = policy
        self._layout = layout
        self._qpos = self.DeclareVectorInputPort("qpos", nq)
        self._qvel = self.DeclareVectorInputPort("qvel", nv)
        self._command = self.DeclareVectorInputPort("body_velocity_command", BODY_COMMAND_SIZE)
        self._last_action = self.DeclareDiscreteState(N_JOINTS)
        # The output is cached per context; the update reads the same cached action.
        self._actions = self.DeclareVectorOutputPort("action", N_JOINTS, self._calc_action)
        self.DeclareVectorOutputPort("joint_targets", N_JOINTS, self._calc_targets)
        self.DeclarePeriodicDiscreteUpdateEvent(policy.config.control_period, 0.0, self._update)

    def _calc_action(self, context: Context, output: BasicVector) -> None:
        q = self._qpos.Eval(context)
        v = self._qvel.Eval(context)
        lay = self._layout
        obs = policy_observation(
            base_quat=q[lay.base_qpos + 3 : lay.base_qpos + 7],
            base_angular_velocity_B=v[lay.base_dof + 3 : lay.base_dof + 6],
            joint_positions=q[lay.qpos_indices],
            joint_velocities=v[lay.dof_indices],
            command=self._command.Eval(context),
            last_action=context.get_discrete_state(self._last_action).get_value(),
            config=self._policy.config,
        )
        output.SetFromVector(self._policy.action(obs))

    def _calc_targets(self, context: Context, output: BasicVector) -> None:
        output.SetFromVector(self._policy.joint_targets(self._actions.Eval(context)))

    def _update(self, context: Context, discrete_state: DiscreteValues) -> None:
        discrete_state.set_value(self._last_action, self._actions.Eval(context))


class VelocityCommand(LeafSystem):
    """World-frame planar velocity command + heading reference to the policy's body command.

    Rotates the command into the heading frame, steers the heading with a proportional-integral
    law and corrects the policy's tracking error (dead-band compensation and an integral trim
    that is released whenever no motion is commanded, so brakes pass through at once); see
    :mod:`pss_drake.locomotion`. The tracking state is discrete state, updated at 50 Hz.

    .. pydrake_system::

        name: VelocityCommand
        input_ports:
        - velocity_command
        - heading_reference
        - base_pose
        - base_twist
        output_ports:
        - body_velocity_command

    - ``velocity_command``: planar ``(vx, vy)`` in the world frame, m/s.
    - ``heading_reference``: desired yaw, rad (optional: unconnected, the robot faces +x,
      along the benchmark's routes).
    - ``base_pose``: ``[x, y, z, qw, qx, qy, qz]``; ``base_twist``: ``[v_W (3), w_B (3)]``.
    - ``body_velocity_command``: ``(vx, vy, wz)`` for :class:`LocomotionPolicy`.
    """

    def __init__(self, *, config: VelocityCommandConfig | None = None) -> None:
        super().__init__()
        self._config = config or VelocityCommandConfig()
        self._v = self.DeclareVectorInputPort("velocity_command", 2)
        self._heading = self.DeclareVectorInputPort("heading_reference", 1)
        self._pose = self.DeclareVectorInputPort("base_pose", 7)
        self._twist = self.DeclareVectorInputPort("base_twist", 6)
        self._tracking = self.DeclareDiscreteState(TRACKING_STATE_SIZE)
        self.DeclareVectorOutputPort("body_velocity_command", BODY_COMMAND_SIZE, self._calc_command)
        self.DeclarePeriodicDiscreteUpdateEvent(self._config.period, 0.0, self._update)

    @property
    def config(self) -> VelocityCommandConfig:
        return self._config

    def _calc_command(self, context: Context, output: BasicVector) -> None:
        output.SetFromVector(
            body_velocity_command(
                velocity_command_W=self._v.Eval(context),
                heading_reference=self._heading_reference(context),
                base_quat=self._pose.Eval(context)[3:7],
                tracking_state=context.get_discrete_state(self._tracking).get_value(),
                config=self._config,
            )
        )

    def _heading_reference(self, context: Context) -> float:
        if not self._heading.HasValue(context):
            return 0.0
        return float(self._heading.Eval(context)[0])

    def _update(self, context: Context, discrete_state: DiscreteValues) -> None:
        discrete_state.set_value(
            self._tracking,
            update_tracking(
                velocity_command_W=self._v.Eval(context),
                heading_reference=self._heading_reference(context),
                base_quat=self._pose.Eval(context)[3:7],
                base_twist=self._twist.Eval(context),
                tracking_state=context.get_discrete_state(self._tracking).get_value(),
                config=self._config,
            ),
        )
