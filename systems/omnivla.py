"""The OmniVLA navigation baseline as a Drake system (no safety filter behind it)."""

from __future__ import annotations

import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, Context, DiscreteValues, LeafSystem

from pss_drake.camera import RgbdFrame
from pss_drake.locomotion import yaw_of
from pss_drake.omnivla import DT, INSTRUCTION, WaypointModel, decode, goal_features


class OmniVlaController(LeafSystem):
    """Asks a :class:`~pss_drake.omnivla.WaypointModel` for waypoints at 3 Hz (simulation
    time) from the latest RGB frame and the goal seen from the robot, decodes them
    (:func:`~pss_drake.omnivla.decode`) and holds the body command between updates.

    .. pydrake_system::

        name: OmniVlaController
        input_ports:
        - rgbd
        - base_pose
        output_ports:
        - body_velocity_command

    - ``rgbd`` (abstract :class:`~pss_drake.camera.RgbdFrame`): the head camera.
    - ``base_pose`` (7,): ``[x, y, z, qw, qx, qy, qz]``.
    - ``body_velocity_command`` (3,): ``(v, 0, ω)`` for the locomotion policy; zero until the
      first frame. State: ``[v, ω, updates, failures]``; a model that raises or answers
      garbage stops the robot (zero command) and counts a failure.
    """

    def __init__(
        self,
        *,
        model: WaypointModel,
        goal_xy,
        goal_yaw: float = 0.0,
        period: float = DT,
        start: float = 0.0,
        instruction: str = INSTRUCTION,
    ) -> None:
        super().__init__()
        self.set_name("OmniVlaController")
        self._model = model
        self._goal = np.asarray(goal_xy, dtype=float)
        self._goal_yaw = float(goal_yaw)
        self._instruction = instruction
        self._rgbd = self.DeclareAbstractInputPort("rgbd", AbstractValue.Make(RgbdFrame.empty()))
        self._pose = self.DeclareVectorInputPort("base_pose", 7)
        self._state = self.DeclareDiscreteState(4)
        self.DeclareVectorOutputPort(
            "body_velocity_command",
            3,
            self._calc_command,
            prerequisites_of_calc={self.xd_ticket()},
        )
        self.DeclarePeriodicDiscreteUpdateEvent(period, start, self._update)

    @property
    def model(self) -> WaypointModel:
        return self._model

    def _calc_command(self, context: Context, output: BasicVector) -> None:
        v, w = context.get_discrete_state(self._state).get_value()[:2]
        output.SetFromVector([v, 0.0, w])

    def _update(self, context: Context, discrete_state: DiscreteValues) -> None:
        old = context.get_discrete_state(self._state).get_value()
        updates, failures = old[2] + 1, old[3]
        frame: RgbdFrame = self._rgbd.Eval(context)
        pose = self._pose.Eval(context)
        if not math.isfinite(frame.time):
            discrete_state.set_value(self._state, [0.0, 0.0, updates, failures])
            return
        goal = goal_features(pose[:2], yaw_of(pose[3:7]), self._goal, self._goal_yaw)
        try:
            v, w = decode(self._model.predict(frame.rgb, goal, self._instruction))
        except Exception:  # noqa: BLE001 - a failing model stops the robot, counted
            v, w, failures = 0.0, 0.0, failures + 1
        discrete_state.set_value(self._state, [v, w, updates, failures])
