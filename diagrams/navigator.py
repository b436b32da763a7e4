"""The navigator: the control loop a safety filter sits in, as one Diagram with named ports::

    measured_planar_state ─► CommandedPlanarState ─► planar_state ────────────────────────────►
                                   ▲ v_cmd      └─► WaypointPlanner ─goal─► NominalController
    occupancy ─────────────────────┼───────────────────┘                          │
                                   │                                   WarmupGate ─► u_nom ──►
    u ─────────────────────► AccelerationIntegrator ─► velocity_command ───────────────────────►

The filter itself stays outside: an episode connects the navigator's ``u_nom`` and
``planar_state`` to a filter and the filter's ``u`` back (:mod:`pss_drake.diagrams.episode`),
so that swapping the filter, or putting something between the nominal input and the filter,
is rewiring ports.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem

from pss_drake.nominal import NominalConfig
from pss_drake.scenarios.base import WARMUP
from pss_drake.systems.nominal import (
    AccelerationIntegrator,
    CommandedPlanarState,
    NominalController,
    WarmupGate,
)
from pss_drake.systems.waypoints import WaypointPlanner


class Navigator(Diagram):
    """Drives the robot to its goal: a via-point planner, the nominal controller, a warm-up
    gate and the acceleration integrator.

    .. pydrake_system::

        name: Navigator
        input_ports:
        - measured_planar_state
        - occupancy
        - u
        output_ports:
        - planar_state
        - u_nom
        - velocity_command
        - goal

    - ``measured_planar_state`` (4,): the robot's measured ``[x, y, vx, vy]`` (the station's
      ``planar_state``).
    - ``occupancy``: the :class:`~pss_drake.occupancy.Occupancy` the filter sees; the planner
      aims around it.
    - ``u`` (2,): the filtered acceleration, m/s².
    - ``planar_state`` (4,): the filter's double-integrator state, measured position and
      commanded velocity.
    - ``u_nom`` (2,): the nominal acceleration, zero during the warm-up, m/s².
    - ``velocity_command`` (2,): the integrated command for the station, m/s.
    - ``goal`` (2,): the point the nominal controller aims at now (goal or via point), m.

    Args:
        goal: the goal position (2,), m.
        speed: the nominal cruise speed, m/s.
        planner: a system with ``planar_state`` and ``occupancy`` inputs and a ``goal`` output
            (default :class:`~pss_drake.systems.waypoints.WaypointPlanner`).
        nominal: a system with ``planar_state``, ``velocity_command`` and ``goal`` inputs and a
            ``u_nom`` output (default :class:`~pss_drake.systems.nominal.NominalController`).
        warmup: how long ``u_nom`` is held at zero, s.
    """

    def __init__(
        self,
        *,
        goal: np.ndarray,
        speed: float,
        planner: LeafSystem | None = None,
        nominal: LeafSystem | None = None,
        warmup: float = WARMUP,
    ) -> None:
        super().__init__()
        builder = DiagramBuilder()
        self.integrator = builder.AddNamedSystem(
            "acceleration_integrator", AccelerationIntegrator()
        )
        state = builder.AddNamedSystem("commanded_planar_state", CommandedPlanarState())
        self.planner = builder.AddNamedSystem(
            "waypoints", planner if planner is not None else WaypointPlanner(goal=goal)
        )
        self.nominal = builder.AddNamedSystem(
            "nominal",
            nominal
            if nominal is not None
            else NominalController(config=NominalConfig(speed=speed)),
        )
        gate = builder.AddNamedSystem("warmup_gate", WarmupGate(start=warmup))
        velocity = self.integrator.GetOutputPort("velocity_command")
        planar = state.GetOutputPort("planar_state")
        builder.Connect(velocity, state.GetInputPort("velocity_command"))
        builder.Connect(planar, self.planner.GetInputPort("planar_state"))
        builder.Connect(self.planner.GetOutputPort("goal"), self.nominal.GetInputPort("goal"))
        builder.Connect(planar, self.nominal.GetInputPort("planar_state"))
        builder.Connect(velocity, self.nominal.GetInputPort("velocity_command"))
        builder.Connect(self.nominal.GetOutputPort("u_nom"), gate.GetInputPort("u_in"))
        builder.ExportInput(state.GetInputPort("measured_planar_state"), "measured_planar_state")
        builder.ExportInput(self.planner.GetInputPort("occupancy"), "occupancy")
        builder.ExportInput(self.integrator.GetInputPort("u"), "u")
        builder.ExportOutput(planar, "planar_state")
        builder.ExportOutput(gate.GetOutputPort("u_out"), "u_nom")
        builder.ExportOutput(velocity, "velocity_command")
        builder.ExportOutput(self.planner.GetOutputPort("goal"), "goal")
        builder.BuildInto(self)
        self.set_name("navigator")
