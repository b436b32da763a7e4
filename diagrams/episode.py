"""One benchmark episode as a Drake diagram, and its result row.

``build_episode(case, method)`` wires, for the current-geometry baselines::

    plant ──state──► CurrentGeometry ──occupancy──► filter ◄── NominalController ◄─ WaypointPlanner
      ▲                                               │ u            ▲ v_cmd
      │                                               ▼              │
    LocomotionPolicy ◄── VelocityCommand ◄─v_cmd── AccelerationIntegrator
    EpisodeMonitor (contacts of every physics step, clearance, goal)

The filter's planar state is the measured position with the *commanded* velocity (the
double-integrator state the filter integrates). Other methods plug in by passing systems:
``occupancy_source`` (any system with an ``occupancy`` output and no inputs from the episode),
``perception`` (a function that adds a whole chain wired to the plant, e.g. the PSS camera,
tracker, predictor and conformal occupancy of :mod:`pss_drake.diagrams.pss`) and
``safety_filter`` (any system with ``planar_state``, ``u_nom`` and ``occupancy`` inputs and
``u``/``diagnostics`` outputs).
"""

from __future__ import annotations

import platform
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Context, Diagram, DiagramBuilder, EventStatus, LeafSystem
from pydrake.systems.primitives import ConstantVectorSource, Demultiplexer, Multiplexer

from pss_drake.cbf import FilterConfig
from pss_drake.current_geometry import ObjectGeoms, fixed_obstacles
from pss_drake.monitor import GOAL_REACHED, MonitorGeoms
from pss_drake.nominal import NominalConfig
from pss_drake.scenarios import registry
from pss_drake.scenarios.base import N_POSES, POSE_DXY, POSE_YAW, WARMUP, CaseSpec
from pss_drake.scenes import Go1Scene, go1_scene_from_spec
from pss_drake.systems.episode import CurrentGeometry, EpisodeMonitor
from pss_drake.systems.filters import BackupCbfFilter, PlainCbfFilter
from pss_drake.systems.nominal import AccelerationIntegrator, NominalController
from pss_drake.systems.waypoints import WaypointPlanner

from .go1 import Go1Systems, add_go1

BASELINES = ("plain_cbf", "backup_cbf")
"""Methods this builder wires by itself (current geometry + a filter)."""
BACKUP_HORIZON = {"ceiling": 8.0, "stack": 2.5, "dominoes": 2.5}
"""Backup / current-geometry horizon per scenario, s (the authors' 8 s ceiling, 2.5 s
routes)."""
DEFAULT_BACKUP_HORIZON = 2.5
"""Backup horizon of a user scenario, s (the authors' route scenes)."""


def backup_horizon(case: CaseSpec) -> float:
    """The backup and current-geometry horizon of ``case``'s scenario, s."""
    return BACKUP_HORIZON.get(case.scenario, DEFAULT_BACKUP_HORIZON)


def paper_filter_config(case: CaseSpec) -> FilterConfig:
    """The paper's Backup CBF settings for ``case``: the defaults with the scenario's backup
    horizon (:func:`backup_horizon`). An episode is filtered with them unless given others."""
    return FilterConfig(backup_horizon=backup_horizon(case))


GOAL_HOLD = 0.5
"""An episode ends this long after the robot reached its goal, s."""


@dataclass(frozen=True)
class StartPose:
    """The robot's start: ``xy`` (2,), ``yaw`` rad; variation ``index`` of the case."""

    index: int
    xy: tuple[float, float]
    yaw: float


def start_pose(case: CaseSpec, index: int) -> StartPose:
    """Pose variation ``index`` of a case: dx, dy ~ U(+-0.03 m), yaw ~ U(+-2 deg), seeded."""
    if not 0 <= index < N_POSES:
        raise ValueError(f"pose index must be in [0, {N_POSES}), got {index}")
    rng = np.random.default_rng([case.seed, index])
    dx, dy = rng.uniform(-POSE_DXY, POSE_DXY, 2)
    yaw = float(rng.uniform(-POSE_YAW, POSE_YAW))
    return StartPose(index, (case.start_x + float(dx), float(dy)), yaw)


@dataclass(frozen=True)
class PerceptionContext:
    """What a ``perception`` function of :func:`build_episode` may wire to."""

    builder: DiagramBuilder
    plant: LeafSystem
    planar_state: object
    """The filter's planar state port: measured position, commanded velocity."""
    case: CaseSpec
    scene: object
    """The case's :class:`~pss_drake.scenarios.base.ScenarioScene`."""
    model: mujoco.MjModel
    """The stepped model (the plant's)."""
    filter_config: FilterConfig
    heading_reference: object = None
    """The locomotion command's ``heading_reference`` input: a perception may drive it (the
    PSS chain's :class:`~pss_drake.systems.heading.LookAtLost`); left unconnected, the robot
    faces along the route (+x)."""


@dataclass
class Episode:
    """A built episode diagram and the handles a runner needs."""

    case: CaseSpec
    method: str
    pose: StartPose
    diagram: Diagram
    go1: Go1Systems
    monitor: EpisodeMonitor
    safety_filter: LeafSystem | None
    occupancy_source: LeafSystem | None
    scene: Go1Scene
    systems: dict[str, LeafSystem] = field(default_factory=dict)


def episode_scene(case: CaseSpec):
    """The case's scene with the Go1 attached: (ScenarioScene, Go1Scene)."""
    scenario = registry.scenario(case.scenario)
    scene = scenario.build_scene(case)
    return scene, go1_scene_from_spec(scene.spec)


def build_episode(
    case: CaseSpec,
    method: str,
    *,
    pose_index: int = 0,
    meshcat=None,
    policy=None,
    occupancy_source: LeafSystem | None = None,
    perception: Callable[[PerceptionContext], LeafSystem] | None = None,
    safety_filter: LeafSystem | None = None,
    filter_config: FilterConfig | None = None,
) -> Episode:
    """Wire one episode. ``method`` names the row; for the baselines the builder makes the
    occupancy source and filter itself unless given.

    ``occupancy_source``: a system with an ``occupancy`` output that needs no inputs from the
    episode; ``perception``: a function that adds a whole chain (camera, tracker, predictor,
    occupancy) to the builder, wired to the plant, and returns the system whose ``occupancy``
    output the filter reads (see :mod:`pss_drake.diagrams.pss`)."""
    scene, go1_scene = episode_scene(case)
    model = go1_scene.model
    pose = start_pose(case, pose_index)
    builder = DiagramBuilder()
    go1 = add_episode_go1(builder, scene, go1_scene, pose, policy=policy)
    plant = go1.plant
    objects, measured = add_object_geometry(builder, case, scene, plant)
    config = filter_config or paper_filter_config(case)
    static = fixed_obstacles(model, scene.fixed_obstacles)

    # Filter state: measured position, commanded velocity.
    integrator = builder.AddNamedSystem("acceleration_integrator", AccelerationIntegrator())
    split = builder.AddSystem(Demultiplexer([2, 2]))
    join = builder.AddSystem(Multiplexer([2, 2]))
    builder.Connect(plant.GetOutputPort("planar_state"), split.get_input_port())
    builder.Connect(split.get_output_port(0), join.get_input_port(0))
    builder.Connect(integrator.GetOutputPort("velocity_command"), join.get_input_port(1))
    planar = join.get_output_port()

    if perception is not None:
        occupancy_source = perception(
            PerceptionContext(
                builder=builder,
                plant=plant,
                planar_state=planar,
                case=case,
                scene=scene,
                model=plant.world.model,
                filter_config=config,
                heading_reference=go1.command.GetInputPort("heading_reference"),
            )
        )
    elif occupancy_source is not None:
        builder.AddSystem(occupancy_source)
    else:
        if method not in BASELINES:
            raise ValueError(
                f"method {method!r} needs an occupancy source or perception; this builder"
                f" wires {BASELINES} by itself"
            )
        occupancy_source = measured
    if safety_filter is None:
        if method == "plain_cbf":
            safety_filter = PlainCbfFilter(config=config, static_obstacles=static)
        else:
            safety_filter = BackupCbfFilter(config=config, static_obstacles=static)
    builder.AddNamedSystem("safety_filter", safety_filter)

    waypoints = builder.AddNamedSystem("waypoints", WaypointPlanner(goal=case.goal))
    nominal = builder.AddNamedSystem(
        "nominal", NominalController(config=NominalConfig(speed=case.robot_speed))
    )
    warmup = builder.AddNamedSystem("warmup_gate", WarmupGate(start=WARMUP))
    builder.Connect(planar, waypoints.GetInputPort("planar_state"))
    builder.Connect(
        occupancy_source.GetOutputPort("occupancy"), waypoints.GetInputPort("occupancy")
    )
    builder.Connect(waypoints.GetOutputPort("goal"), nominal.GetInputPort("goal"))
    builder.Connect(planar, nominal.GetInputPort("planar_state"))
    builder.Connect(
        integrator.GetOutputPort("velocity_command"), nominal.GetInputPort("velocity_command")
    )
    builder.Connect(nominal.GetOutputPort("u_nom"), warmup.GetInputPort("u_in"))
    builder.Connect(planar, safety_filter.GetInputPort("planar_state"))
    builder.Connect(warmup.GetOutputPort("u_out"), safety_filter.GetInputPort("u_nom"))
    builder.Connect(
        occupancy_source.GetOutputPort("occupancy"), safety_filter.GetInputPort("occupancy")
    )
    builder.Connect(safety_filter.GetOutputPort("u"), integrator.GetInputPort("u"))
    builder.Connect(
        integrator.GetOutputPort("velocity_command"), go1.command.GetInputPort("velocity_command")
    )
    if not builder.IsConnectedOrExported(go1.command.GetInputPort("heading_reference")):
        heading = builder.AddNamedSystem("heading_reference", ConstantVectorSource(np.zeros(1)))
        builder.Connect(heading.get_output_port(), go1.command.GetInputPort("heading_reference"))

    monitor = add_monitor(builder, case, scene, go1_scene, plant, objects, measured)
    builder.Connect(safety_filter.GetOutputPort("diagnostics"), monitor.GetInputPort("diagnostics"))
    systems = {
        "integrator": integrator,
        "nominal": nominal,
        "waypoints": waypoints,
        "object_geometry": measured,
    }
    if meshcat is not None:
        _add_meshcat(builder, meshcat, plant, occupancy_source, safety_filter, config, systems)
    return Episode(
        case,
        method,
        pose,
        builder.Build(),
        go1,
        monitor,
        safety_filter,
        occupancy_source,
        go1_scene,
        systems,
    )


def add_episode_go1(builder, scene, go1_scene, pose: StartPose, **kwargs) -> Go1Systems:
    """The Go1 of an episode (:func:`~pss_drake.diagrams.go1.add_go1`) at its start pose, with
    the scene's hidden process and initial object velocities; ``kwargs`` go to ``add_go1``."""
    return add_go1(
        builder,
        go1_scene,
        start_xy=pose.xy,
        start_yaw=pose.yaw,
        process=scene.process,
        initial_qvel=scene.initial_qvel,
        **kwargs,
    )


def add_object_geometry(builder, case, scene, plant) -> tuple[ObjectGeoms, CurrentGeometry]:
    """The objects' geoms and the measured-geometry system (the baselines' occupancy and the
    monitor's clearance), wired to the plant's state."""
    objects = ObjectGeoms.from_model(plant.world.model, scene.objects)
    measured = builder.AddNamedSystem(
        "object_geometry",
        CurrentGeometry(model=plant.world.model, objects=objects, horizon=backup_horizon(case)),
    )
    builder.Connect(plant.GetOutputPort("state"), measured.GetInputPort("state"))
    return objects, measured


def add_monitor(builder, case, scene, go1_scene, plant, objects, measured) -> EpisodeMonitor:
    """The episode monitor (contacts with hazards and fixed obstacles, clearance, goal),
    wired to the plant and the measured object geometry; its ``diagnostics`` input (the
    filter's) is left to the caller, unconnected when there is no filter."""
    model = go1_scene.model
    floor = np.array([g for g in range(model.ngeom) if model.geom(g).name == "floor"])
    fixed = np.array([model.geom(n).id for n in scene.fixed_obstacles], dtype=int)
    monitor = builder.AddNamedSystem(
        "monitor",
        EpisodeMonitor(
            geoms=MonitorGeoms(
                robot=go1_scene.layout.robot_geoms,
                hazard=objects.hazard_geoms,
                fixed=np.setdiff1d(fixed, floor),
            ),
            goal=case.goal,
        ),
    )
    builder.Connect(plant.GetOutputPort("contacts"), monitor.GetInputPort("contacts"))
    builder.Connect(plant.GetOutputPort("planar_state"), monitor.GetInputPort("planar_state"))
    builder.Connect(plant.GetOutputPort("base_pose"), monitor.GetInputPort("base_pose"))
    builder.Connect(
        measured.GetOutputPort("object_geometry"), monitor.GetInputPort("object_geometry")
    )
    return monitor


def _add_meshcat(builder, meshcat, plant, occupancy_source, safety_filter, config, systems):
    """The world, the occupancy the filter sees and its backup rollout, in Meshcat."""
    from pss_drake.systems.episode import FilterOverlays
    from pss_drake.systems.meshcat_visualizer import MujocoMeshcatVisualizer, OverlayPublisher

    visualizer = builder.AddNamedSystem(
        "meshcat_visualizer", MujocoMeshcatVisualizer(model=plant.world.model, meshcat=meshcat)
    )
    builder.Connect(plant.GetOutputPort("state"), visualizer.GetInputPort("state"))
    overlays = builder.AddNamedSystem("filter_overlays", FilterOverlays(clearance=config.clearance))
    builder.Connect(occupancy_source.GetOutputPort("occupancy"), overlays.GetInputPort("occupancy"))
    builder.Connect(
        safety_filter.GetOutputPort("diagnostics"), overlays.GetInputPort("diagnostics")
    )
    publisher = builder.AddNamedSystem("overlay_publisher", OverlayPublisher(meshcat=meshcat))
    builder.Connect(overlays.GetOutputPort("overlays"), publisher.GetInputPort("overlays"))
    systems.update(visualizer=visualizer, overlays=overlays, overlay_publisher=publisher)


class WarmupGate(LeafSystem):
    """Passes ``u_in`` through after ``start`` seconds; zero acceleration before (the robot
    settles on its feet with a zero command).

    .. pydrake_system::

        name: WarmupGate
        input_ports:
        - u_in
        output_ports:
        - u_out
    """

    def __init__(self, *, start: float, size: int = 2) -> None:
        super().__init__()
        self._start = start
        self._u = self.DeclareVectorInputPort("u_in", size)
        self.DeclareVectorOutputPort(
            "u_out",
            size,
            lambda c, o: o.SetFromVector(
                self._u.Eval(c) if c.get_time() >= self._start else np.zeros(size)
            ),
        )


def software_versions() -> dict[str, str]:
    """Versions that a result row depends on (installed distributions)."""
    from importlib.metadata import version

    names = {
        "pss_drake": "pss-drake",
        "drake": "drake",
        "mujoco": "mujoco",
        "numpy": "numpy",
        "onnxruntime": "onnxruntime",
        "osqp": "osqp",
    }
    versions = {key: version(dist) for key, dist in names.items()}
    versions["python"] = platform.python_version()
    return versions


def release_renderers(diagram: Diagram) -> None:
    """Free the OpenGL contexts of the diagram's cameras (a later render makes new ones).
    Each holds tens of MB that the garbage collector does not see, so a worker running
    hundreds of episodes would otherwise run out of memory."""
    for system in diagram.GetSystems():
        renderer = getattr(system, "renderer", None)
        if renderer is not None and hasattr(renderer, "close"):
            renderer.close()


def run_episode(
    episode: Episode,
    *,
    horizon: float | None = None,
    stop_at_goal: bool = True,
    on_step: Callable[[Context], None] | None = None,
    on_finish: Callable[[Context], None] | None = None,
) -> dict:
    """Simulate an episode and return its result row. ``on_step`` is called with the root
    context after every simulator step (to sample signals), ``on_finish`` at the end (to read
    loggers or final states)."""
    case = episode.case
    horizon = case.horizon if horizon is None else horizon
    simulator = Simulator(episode.diagram)
    root = simulator.get_mutable_context()
    monitor_context = episode.monitor.GetMyContextFromRoot(root)
    reached_at: list[float] = []

    def monitor(context) -> EventStatus:
        if on_step is not None:
            on_step(context)
        if stop_at_goal:
            state = episode.monitor.GetOutputPort("monitor_state").Eval(monitor_context)
            if state[GOAL_REACHED]:
                if not reached_at:
                    reached_at.append(context.get_time())
                elif context.get_time() >= reached_at[0] + GOAL_HOLD:
                    return EventStatus.ReachedTermination(episode.monitor, "goal reached")
        return EventStatus.DidNothing()

    if stop_at_goal or on_step is not None:
        simulator.set_monitor(monitor)
    start = time.perf_counter()
    simulator.Initialize()
    simulator.AdvanceTo(horizon)
    wall = time.perf_counter() - start
    if on_finish is not None:
        on_finish(root)
    release_renderers(episode.diagram)
    sim_time = root.get_time()
    row = {
        "case_id": f"{case.case_id}_p{episode.pose.index}",
        "base_case": case.case_id,
        "scenario": case.scenario,
        "hazardous": case.hazardous,
        "pose_index": episode.pose.index,
        "method": episode.method,
        "seed": case.seed,
        **episode.monitor.outcome(monitor_context),
        "sim_time": float(sim_time),
        "wall_time": float(wall),
        "realtime_factor": float(sim_time / wall) if wall > 0 else None,
        "error": None,
        "versions": software_versions(),
    }
    return row
