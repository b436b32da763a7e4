"""The Go1 walking a command profile in a Drake Simulator (``pss-drake walk``)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import Demultiplexer, TrajectorySource, VectorLogSink
from pydrake.trajectories import PiecewisePolynomial

from pss_drake.command_profiles import CommandProfile
from pss_drake.scenes import Go1Scene, go1_scene

from .station import Go1Station

LOG_PERIOD = 0.02
"""Sampling period of the logged signals, s (the control rate)."""


@dataclass
class WalkDiagram:
    """A built walking diagram and the handles a caller needs."""

    diagram: Diagram
    station: Go1Station
    measured_log: VectorLogSink
    """Logs the plant's ``planar_state`` [x, y, vx, vy]."""
    pose_log: VectorLogSink
    """Logs the plant's ``base_pose``."""
    command_log: VectorLogSink
    """Logs the profile ``[vx, vy, heading]``."""
    visualizer: object | None = None


def profile_source(profile: CommandProfile) -> TrajectorySource:
    """A Drake source of ``[vx, vy, heading]`` that holds the profile's knots linearly."""
    values = np.column_stack([profile.velocity, profile.heading]).T
    return TrajectorySource(PiecewisePolynomial.FirstOrderHold(profile.times, values))


def build_walk_diagram(
    profile: CommandProfile,
    *,
    scene: Go1Scene | None = None,
    meshcat=None,
    policy=None,
) -> WalkDiagram:
    """The Go1 on flat ground (a :class:`~pss_drake.diagrams.station.Go1Station`) driven by
    ``profile``."""
    scene = scene or go1_scene()
    builder = DiagramBuilder()
    station = builder.AddNamedSystem("go1", Go1Station(scene, policy=policy))
    source = builder.AddNamedSystem("command_profile", profile_source(profile))
    split = builder.AddSystem(Demultiplexer([2, 1]))
    builder.Connect(source.get_output_port(), split.get_input_port())
    builder.Connect(split.get_output_port(0), station.GetInputPort("velocity_command"))
    builder.Connect(split.get_output_port(1), station.GetInputPort("heading_reference"))
    measured = _log(builder, station.GetOutputPort("planar_state"), "planar_state_log")
    pose = _log(builder, station.GetOutputPort("base_pose"), "base_pose_log")
    command = _log(builder, source.get_output_port(), "command_log")
    visualizer = None
    if meshcat is not None:
        from pss_drake.systems.meshcat_visualizer import MujocoMeshcatVisualizer

        visualizer = builder.AddNamedSystem(
            "meshcat_visualizer", MujocoMeshcatVisualizer(model=scene.model, meshcat=meshcat)
        )
        builder.Connect(station.GetOutputPort("state"), visualizer.GetInputPort("state"))
    return WalkDiagram(builder.Build(), station, measured, pose, command, visualizer)


def _log(builder: DiagramBuilder, port, name: str) -> VectorLogSink:
    sink = builder.AddNamedSystem(name, VectorLogSink(port.size(), LOG_PERIOD))
    builder.Connect(port, sink.get_input_port())
    return sink


@dataclass(frozen=True)
class WalkLog:
    """Signals of one walk, sampled at :data:`LOG_PERIOD`.

    ``times`` (n,); ``command`` (n, 3) ``[vx, vy, heading]``; ``planar_state`` (n, 4);
    ``base_pose`` (n, 7).
    """

    times: np.ndarray
    command: np.ndarray
    planar_state: np.ndarray
    base_pose: np.ndarray
    wall_time: float


def simulate_walk(walk: WalkDiagram, duration: float) -> WalkLog:
    """Run the diagram for ``duration`` s and return its logs."""
    simulator = Simulator(walk.diagram)
    context = simulator.get_mutable_context()
    simulator.Initialize()
    start = time.perf_counter()
    simulator.AdvanceTo(duration)
    wall = time.perf_counter() - start

    def read(sink: VectorLogSink) -> tuple[np.ndarray, np.ndarray]:
        log = sink.FindLog(context)
        return log.sample_times(), log.data().T

    t, command = read(walk.command_log)
    _, planar = read(walk.measured_log)
    _, pose = read(walk.pose_log)
    n = min(len(t), len(planar), len(pose))
    return WalkLog(t[:n], command[:n], planar[:n], pose[:n], wall)


def plot_walk(log: WalkLog, path: Path) -> Path:
    """PNG of commanded vs measured planar velocity (and heading)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pss_drake.locomotion import yaw_of

    yaw = np.unwrap([yaw_of(q) for q in log.base_pose[:, 3:7]])
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    labels = [("vx", 0, 2), ("vy", 1, 3)]
    for ax, (name, c, m) in zip(axes[:2], labels, strict=True):
        ax.plot(log.times, log.command[:, c], "k--", label=f"commanded {name}")
        ax.plot(log.times, log.planar_state[:, m], "C0", label=f"measured {name}")
        ax.set_ylabel(f"{name} [m/s]")
        ax.legend(loc="upper right")
        ax.grid(alpha=0.3)
    axes[2].plot(log.times, log.command[:, 2], "k--", label="heading reference")
    axes[2].plot(log.times, yaw, "C1", label="measured heading")
    axes[2].set_ylabel("heading [rad]")
    axes[2].set_xlabel("time [s]")
    axes[2].legend(loc="upper left")
    axes[2].grid(alpha=0.3)
    fig.suptitle("Go1 under the robot_lab velocity policy: world-frame velocity command")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
