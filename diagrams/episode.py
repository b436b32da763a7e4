"""One benchmark episode: its parts added to a DiagramBuilder, the built episode, its result row.

:func:`add_episode` adds a method's episode (:class:`~pss_drake.diagrams.methods.MethodSpec`)
to a user's builder and returns the parts before ``Build()``::

    Go1Station ──state──► occupancy source ──occupancy──► safety_filter ◄── u_nom ── Navigator
       ▲   │                (CurrentGeometry,                   │ u                   ▲   │
       │   │                 PssPerception)                     └─────────────────────┘   │
       │   └──planar_state──────────────────────────────────────────────────────────────►│
       └──────────────────────────── velocity_command ─────────────────────────────────────┘
    object_geometry (measured) ─► EpisodeMonitor ◄── contacts, planar_state, base_pose, diagnostics

Every arrow is a connection in the user's builder, so a system is replaced by removing it and
connecting another (``builder.RemoveSystem``, then ``Connect``;
:meth:`EpisodeParts.replace_filter` and :meth:`EpisodeParts.replace_occupancy` do both), or a
system inserted by disconnecting an arrow. :func:`build_episode` is the whole of it for a
method, and :func:`run_episode` simulates a built episode and returns its result row.
"""

from __future__ import annotations

import platform
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Context, Diagram, DiagramBuilder, EventStatus, System

from pss_drake.cbf import FilterConfig
from pss_drake.current_geometry import ObjectGeoms, fixed_obstacles
from pss_drake.monitor import GOAL_REACHED, MonitorGeoms
from pss_drake.obstacles import StaticObstacles
from pss_drake.scenarios import registry
from pss_drake.scenarios.base import N_POSES, POSE_DXY, POSE_YAW, CaseSpec, ScenarioScene
from pss_drake.scenes import Go1Scene, go1_scene_from_spec
from pss_drake.systems.episode import CurrentGeometry, EpisodeMonitor

from .methods import MethodSpec, backup_horizon, method, predictor_label
from .navigator import Navigator
from .station import Go1Station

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


def episode_scene(case: CaseSpec) -> tuple[ScenarioScene, Go1Scene]:
    """The case's scene with the Go1 attached: (ScenarioScene, Go1Scene)."""
    scene = registry.scenario(case.scenario).build_scene(case)
    return scene, go1_scene_from_spec(scene.spec)


@dataclass
class EpisodeParts:
    """The systems :func:`add_episode` added to a builder, and what they were made from.

    A method without a filter (OmniVLA) has ``navigator``, ``safety_filter`` and
    ``occupancy`` None and its body-command ``controller``.
    """

    case: CaseSpec
    method: MethodSpec
    pose: StartPose
    scene: ScenarioScene
    """The scenario's scene (objects, fixed obstacles, hidden process)."""
    go1_scene: Go1Scene
    station: Go1Station
    object_geometry: CurrentGeometry
    """The measured object geometry: the monitor's clearance, and the baselines' occupancy."""
    monitor: EpisodeMonitor
    filter_config: FilterConfig
    static_obstacles: StaticObstacles
    """The scene's fixed obstacles as the filters see them."""
    occupancy: System | None = None
    """The system whose ``occupancy`` output the filter and the navigator read."""
    navigator: Navigator | None = None
    safety_filter: System | None = None
    controller: System | None = None
    """A body-command controller (OmniVLA), when the method has no navigator."""
    extras: dict[str, System] = field(default_factory=dict)
    """Systems added beside these (the visualizer and its overlays, :func:`add_visualizer`)."""

    @property
    def perception(self) -> System | None:
        """The PSS perception block, if the occupancy is one (it has a predictor)."""
        return self.occupancy if hasattr(self.occupancy, "predictor") else None

    def connect_filter(self, builder: DiagramBuilder, safety_filter: System) -> None:
        """Wire ``safety_filter`` between the navigator and the occupancy: ``planar_state``,
        ``u_nom`` and ``occupancy`` in, ``u`` out, and its ``diagnostics`` (if it has them)
        to the monitor."""
        nav = self.navigator
        builder.Connect(
            nav.GetOutputPort("planar_state"), safety_filter.GetInputPort("planar_state")
        )
        builder.Connect(nav.GetOutputPort("u_nom"), safety_filter.GetInputPort("u_nom"))
        builder.Connect(
            self.occupancy.GetOutputPort("occupancy"), safety_filter.GetInputPort("occupancy")
        )
        builder.Connect(safety_filter.GetOutputPort("u"), nav.GetInputPort("u"))
        if safety_filter.HasOutputPort("diagnostics"):
            builder.Connect(
                safety_filter.GetOutputPort("diagnostics"), self.monitor.GetInputPort("diagnostics")
            )

    def replace_filter(self, builder: DiagramBuilder, safety_filter: System) -> System:
        """Remove the episode's filter from ``builder`` and wire ``safety_filter`` in its place
        (:meth:`connect_filter`); returns it. Call before :func:`add_visualizer`."""
        builder.RemoveSystem(self.safety_filter)
        if not builder.HasSubsystemNamed(safety_filter.get_name()):
            builder.AddSystem(safety_filter)
        self.safety_filter = safety_filter
        self.connect_filter(builder, safety_filter)
        return safety_filter

    def replace_occupancy(self, builder: DiagramBuilder, source: System) -> System:
        """Feed the filter and the navigator from ``source``'s ``occupancy`` output instead
        (its ``state`` and ``planar_state`` inputs, where it has them, are wired to the
        station and the navigator); the previous source is removed unless it is the measured
        ``object_geometry``, which the monitor keeps reading. Returns ``source``."""
        previous = self.occupancy
        if previous is self.object_geometry:
            for port in (
                self.safety_filter.GetInputPort("occupancy"),
                self.navigator.GetInputPort("occupancy"),
            ):
                builder.Disconnect(previous.GetOutputPort("occupancy"), port)
        else:
            builder.RemoveSystem(previous)
        if not builder.HasSubsystemNamed(source.get_name()):
            builder.AddSystem(source)
        if source.HasInputPort("state"):
            builder.Connect(self.station.GetOutputPort("state"), source.GetInputPort("state"))
        if source.HasInputPort("planar_state"):
            builder.Connect(
                self.navigator.GetOutputPort("planar_state"), source.GetInputPort("planar_state")
            )
        occupancy = source.GetOutputPort("occupancy")
        builder.Connect(occupancy, self.safety_filter.GetInputPort("occupancy"))
        builder.Connect(occupancy, self.navigator.GetInputPort("occupancy"))
        self.occupancy = source
        return source


def add_episode(
    builder: DiagramBuilder,
    case: CaseSpec,
    method_spec: MethodSpec | str,
    *,
    pose_index: int = 0,
    policy=None,
) -> EpisodeParts:
    """Add the episode of ``method_spec`` (a spec, or a name of
    :data:`~pss_drake.diagrams.methods.METHODS`) on ``case`` at pose variation ``pose_index``
    to ``builder``, wired, and return its parts; ``policy`` replaces the fetched locomotion
    policy. Nothing is built: connect, replace or insert systems, then ``builder.Build()``
    (or :meth:`Episode.from_builder`)."""
    spec = method(method_spec)
    scene, go1_scene = episode_scene(case)
    pose = start_pose(case, pose_index)
    station = builder.AddNamedSystem(
        "go1",
        Go1Station(
            go1_scene,
            start_xy=pose.xy,
            start_yaw=pose.yaw,
            process=scene.process,
            initial_qvel=scene.initial_qvel,
            policy=policy,
            body_command=spec.controller.body_command,
        ),
    )
    model = station.world.model
    objects = ObjectGeoms.from_model(model, scene.objects)
    measured = builder.AddNamedSystem(
        "object_geometry",
        CurrentGeometry(model=model, objects=objects, horizon=backup_horizon(case)),
    )
    builder.Connect(station.GetOutputPort("state"), measured.GetInputPort("state"))
    monitor = builder.AddNamedSystem("monitor", _monitor(case, scene, go1_scene, objects))
    for name in ("contacts", "planar_state", "base_pose"):
        builder.Connect(station.GetOutputPort(name), monitor.GetInputPort(name))
    builder.Connect(
        measured.GetOutputPort("object_geometry"), monitor.GetInputPort("object_geometry")
    )
    parts = EpisodeParts(
        case=case,
        method=spec,
        pose=pose,
        scene=scene,
        go1_scene=go1_scene,
        station=station,
        object_geometry=measured,
        monitor=monitor,
        filter_config=spec.filter_config(case),
        static_obstacles=fixed_obstacles(model, scene.fixed_obstacles),
    )
    if spec.safety_filter is None:
        parts.controller = spec.controller.add(builder, parts)
        return parts
    parts.navigator = builder.AddNamedSystem(
        "navigator", Navigator(goal=case.goal, speed=case.robot_speed)
    )
    builder.Connect(
        station.GetOutputPort("planar_state"), parts.navigator.GetInputPort("measured_planar_state")
    )
    builder.Connect(
        parts.navigator.GetOutputPort("velocity_command"), station.GetInputPort("velocity_command")
    )
    parts.occupancy = spec.occupancy.add(builder, parts)
    if parts.occupancy.HasInputPort("planar_state"):
        builder.Connect(
            parts.navigator.GetOutputPort("planar_state"),
            parts.occupancy.GetInputPort("planar_state"),
        )
    builder.Connect(
        parts.occupancy.GetOutputPort("occupancy"), parts.navigator.GetInputPort("occupancy")
    )
    parts.safety_filter = builder.AddNamedSystem("safety_filter", spec.safety_filter.make(parts))
    parts.connect_filter(builder, parts.safety_filter)
    return parts


def _monitor(case: CaseSpec, scene: ScenarioScene, go1_scene: Go1Scene, objects) -> EpisodeMonitor:
    """The episode monitor: contacts with hazards and fixed obstacles, clearance, goal."""
    model = go1_scene.model
    floor = np.array([g for g in range(model.ngeom) if model.geom(g).name == "floor"])
    fixed = np.array([model.geom(n).id for n in scene.fixed_obstacles], dtype=int)
    return EpisodeMonitor(
        geoms=MonitorGeoms(
            robot=go1_scene.layout.robot_geoms,
            hazard=objects.hazard_geoms,
            fixed=np.setdiff1d(fixed, floor),
        ),
        goal=case.goal,
    )


def add_visualizer(builder: DiagramBuilder, parts: EpisodeParts, meshcat) -> None:
    """Draw the episode in ``meshcat``: the world, and where there is a filter the occupancy
    it reads (disks, inflated as the filter treats them) and its backup rollout. Add it last,
    after any rewiring. The systems go to ``parts.extras``."""
    from pss_drake.systems.episode import FilterOverlays
    from pss_drake.systems.meshcat_visualizer import MujocoMeshcatVisualizer, OverlayPublisher

    visualizer = builder.AddNamedSystem(
        "meshcat_visualizer",
        MujocoMeshcatVisualizer(model=parts.station.world.model, meshcat=meshcat),
    )
    builder.Connect(parts.station.GetOutputPort("state"), visualizer.GetInputPort("state"))
    parts.extras["visualizer"] = visualizer
    if parts.safety_filter is None or not parts.safety_filter.HasOutputPort("diagnostics"):
        return
    overlays = builder.AddNamedSystem(
        "filter_overlays", FilterOverlays(clearance=parts.filter_config.clearance)
    )
    builder.Connect(parts.occupancy.GetOutputPort("occupancy"), overlays.GetInputPort("occupancy"))
    builder.Connect(
        parts.safety_filter.GetOutputPort("diagnostics"), overlays.GetInputPort("diagnostics")
    )
    publisher = builder.AddNamedSystem("overlay_publisher", OverlayPublisher(meshcat=meshcat))
    builder.Connect(overlays.GetOutputPort("overlays"), publisher.GetInputPort("overlays"))
    parts.extras.update(overlays=overlays, overlay_publisher=publisher)


@dataclass
class Episode:
    """A built episode diagram and its parts."""

    diagram: Diagram
    parts: EpisodeParts

    @staticmethod
    def from_builder(builder: DiagramBuilder, parts: EpisodeParts) -> Episode:
        """Build ``builder`` (which :func:`add_episode` added ``parts`` to)."""
        return Episode(builder.Build(), parts)

    @property
    def case(self) -> CaseSpec:
        return self.parts.case

    @property
    def method(self) -> str:
        """The method's name (the rows' ``method``)."""
        return self.parts.method.name

    @property
    def pose(self) -> StartPose:
        return self.parts.pose

    @property
    def monitor(self) -> EpisodeMonitor:
        return self.parts.monitor

    @property
    def visualizer(self):
        """The Meshcat visualizer (None unless built with one)."""
        return self.parts.extras.get("visualizer")


def build_episode(
    case: CaseSpec,
    method_spec: MethodSpec | str,
    *,
    pose_index: int = 0,
    meshcat=None,
    policy=None,
) -> Episode:
    """The built episode of ``method_spec`` on ``case`` (:func:`add_episode`, with the
    visualizer when ``meshcat`` is given)."""
    builder = DiagramBuilder()
    parts = add_episode(builder, case, method_spec, pose_index=pose_index, policy=policy)
    if meshcat is not None:
        add_visualizer(builder, parts, meshcat)
    return Episode.from_builder(builder, parts)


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
    """Free the OpenGL contexts of the diagram's cameras, subdiagrams included (a later render
    makes new ones). Each holds tens of MB that the garbage collector does not see, so a
    worker running hundreds of episodes would otherwise run out of memory."""
    for system in diagram.GetSystems():
        if isinstance(system, Diagram):
            release_renderers(system)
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
    """Simulate an episode and return its result row. ``horizon`` None is the case's;
    ``stop_at_goal`` ends the episode :data:`GOAL_HOLD` after the goal is reached;
    ``on_step`` is called with the root context after every simulator step (to sample
    signals), ``on_finish`` at the end (to read loggers or final states)."""
    case = episode.case
    horizon = case.horizon if horizon is None else horizon
    if not (np.isfinite(horizon) and horizon > 0):
        raise ValueError(f"the horizon must be a finite positive time, got {horizon}")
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
    perception = episode.parts.perception
    if perception is not None:
        memory = perception.predictor.memory(perception.predictor.GetMyContextFromRoot(root))
        row["predictions"] = {
            "requested": memory.requests,
            "accepted": memory.accepted,
            "rejected": memory.rejected,
            "overtime": memory.overtime,
            "busy": memory.busy,
        }
        row["predictor"] = predictor_label(
            getattr(episode.parts.method.occupancy, "predictor", None)
        )
        row["latency"] = float(perception.predictor.latency)
    label = episode.parts.method.calibration_label()
    return row if label is None else {**row, "calibration": label}


__all__ = [
    "Episode",
    "EpisodeParts",
    "StartPose",
    "add_episode",
    "add_visualizer",
    "build_episode",
    "episode_scene",
    "run_episode",
    "start_pose",
]
