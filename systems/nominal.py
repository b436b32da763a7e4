"""The nominal controller, the acceleration integrator and the small systems around them."""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, Context, DiscreteValues, LeafSystem

from pss_drake.nominal import (
    IntegratorConfig,
    NominalConfig,
    integrate_acceleration,
    nominal_acceleration,
)

PLANAR_STATE_SIZE = 4
"""``[px, py, vx, vy]`` [m, m/s], world frame."""
PLANAR_SIZE = 2
"""Planar vectors (goal, velocity command, acceleration), world frame."""


def _require(system: LeafSystem, port, context: Context) -> np.ndarray:
    if not port.HasValue(context):
        raise RuntimeError(
            f"{system.get_name()}: input port '{port.get_name()}' is not connected; connect it "
            "or fix its value"
        )
    return port.Eval(context)


class NominalController(LeafSystem):
    """Goal-directed nominal acceleration ``clip(2.5 (v_ref − v_cmd), ±1.5)``.

    .. pydrake_system::

        name: NominalController
        input_ports:
        - planar_state
        - velocity_command
        - goal
        output_ports:
        - u_nom

    - ``planar_state`` (4,): ``[px, py, vx, vy]``; only the position is used [m].
    - ``velocity_command`` (2,): the integrated velocity command ``v_cmd`` [m/s].
    - ``goal`` (2,): goal position [m]; the port exists only when no ``goal`` is given to the
      constructor.
    - ``u_nom`` (2,): nominal acceleration [m/s²], a direct function of the inputs.
    """

    def __init__(
        self, *, config: NominalConfig | None = None, goal: np.ndarray | None = None
    ) -> None:
        super().__init__()
        self.set_name("NominalController")
        self._config = config if config is not None else NominalConfig()
        self._planar_state = self.DeclareVectorInputPort("planar_state", PLANAR_STATE_SIZE)
        self._velocity_command = self.DeclareVectorInputPort("velocity_command", PLANAR_SIZE)
        prerequisites = {
            self.input_port_ticket(self._planar_state.get_index()),
            self.input_port_ticket(self._velocity_command.get_index()),
        }
        if goal is None:
            self._goal = None
            self._goal_port = self.DeclareVectorInputPort("goal", PLANAR_SIZE)
            prerequisites.add(self.input_port_ticket(self._goal_port.get_index()))
        else:
            goal = np.asarray(goal, dtype=float)
            if goal.shape != (PLANAR_SIZE,) or not np.all(np.isfinite(goal)):
                raise ValueError(f"NominalController: goal must be a finite (2,) point, got {goal}")
            self._goal, self._goal_port = goal.copy(), None
        self.DeclareVectorOutputPort(
            "u_nom", PLANAR_SIZE, self._calc_u_nom, prerequisites_of_calc=prerequisites
        )

    def _calc_u_nom(self, context: Context, output: BasicVector) -> None:
        x = _require(self, self._planar_state, context)
        v_cmd = _require(self, self._velocity_command, context)
        goal = self._goal if self._goal_port is None else _require(self, self._goal_port, context)
        output.SetFromVector(nominal_acceleration(x[:2], v_cmd, goal, self._config))


class AccelerationIntegrator(LeafSystem):
    """Integrates the filtered acceleration into the velocity command, at 50 Hz.

    .. pydrake_system::

        name: AccelerationIntegrator
        input_ports:
        - u
        output_ports:
        - velocity_command

    - ``u`` (2,): planar acceleration [m/s²] (the filter's output).
    - ``velocity_command`` (2,): ``v_cmd`` [m/s], discrete state: ``v_cmd ← v_cmd + Δt·u``
      every period, planar speed clipped to ``config.speed_limit``. Set the initial value with
      the constructor or :meth:`set_velocity_command`.
    """

    def __init__(
        self,
        *,
        config: IntegratorConfig | None = None,
        initial_velocity_command: np.ndarray = (0.0, 0.0),
    ) -> None:
        super().__init__()
        self.set_name("AccelerationIntegrator")
        self._config = config if config is not None else IntegratorConfig()
        v0 = np.asarray(initial_velocity_command, dtype=float)
        if v0.shape != (PLANAR_SIZE,) or not np.all(np.isfinite(v0)):
            raise ValueError(
                f"AccelerationIntegrator: initial_velocity_command must be finite (2,), got {v0}"
            )
        self._u = self.DeclareVectorInputPort("u", PLANAR_SIZE)
        self._state = self.DeclareDiscreteState(v0)
        self.DeclarePeriodicDiscreteUpdateEvent(self._config.period, 0.0, self._update)
        self.DeclareForcedDiscreteUpdateEvent(self._update)
        self.DeclareStateOutputPort("velocity_command", self._state)

    def set_velocity_command(self, context: Context, velocity_command: np.ndarray) -> None:
        """Set ``v_cmd`` (2,) in ``context`` (e.g. the initial command)."""
        v = np.asarray(velocity_command, dtype=float)
        if v.shape != (PLANAR_SIZE,) or not np.all(np.isfinite(v)):
            raise ValueError(f"velocity_command must be finite (2,), got {v}")
        context.SetDiscreteState(self._state, v)

    def _update(self, context: Context, discrete_state: DiscreteValues) -> None:
        v = context.get_discrete_state(self._state).get_value()
        u = _require(self, self._u, context)
        discrete_state.set_value(self._state, integrate_acceleration(v, u, self._config))


class WarmupGate(LeafSystem):
    """Passes ``u_in`` through after ``start`` seconds; zero before (the robot settles on its
    feet with a zero command).

    .. pydrake_system::

        name: WarmupGate
        input_ports:
        - u_in
        output_ports:
        - u_out
    """

    def __init__(self, *, start: float, size: int = PLANAR_SIZE) -> None:
        super().__init__()
        self.set_name("WarmupGate")
        self._start = start
        self._u = self.DeclareVectorInputPort("u_in", size)
        self.DeclareVectorOutputPort(
            "u_out",
            size,
            lambda c, o: o.SetFromVector(
                self._u.Eval(c) if c.get_time() >= self._start else np.zeros(size)
            ),
        )


class CommandedPlanarState(LeafSystem):
    """The planar double-integrator state a safety filter works on: the measured position with
    the *commanded* velocity (the velocity the filter's acceleration integrates into).

    .. pydrake_system::

        name: CommandedPlanarState
        input_ports:
        - measured_planar_state
        - velocity_command
        output_ports:
        - planar_state

    - ``measured_planar_state`` (4,): the robot's measured ``[px, py, vx, vy]`` [m, m/s].
    - ``velocity_command`` (2,): ``v_cmd`` [m/s] (:class:`AccelerationIntegrator`'s output).
    - ``planar_state`` (4,): ``[px, py, v_cmd_x, v_cmd_y]``, a direct function of the inputs.
    """

    def __init__(self) -> None:
        super().__init__()
        self.set_name("CommandedPlanarState")
        self._measured = self.DeclareVectorInputPort("measured_planar_state", PLANAR_STATE_SIZE)
        self._velocity = self.DeclareVectorInputPort("velocity_command", PLANAR_SIZE)
        self.DeclareVectorOutputPort("planar_state", PLANAR_STATE_SIZE, self._calc)

    def _calc(self, context: Context, output: BasicVector) -> None:
        measured = _require(self, self._measured, context)
        output.SetFromVector(
            np.concatenate([measured[:2], _require(self, self._velocity, context)])
        )
