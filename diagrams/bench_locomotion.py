"""How well the Go1 diagram walks, brakes and how fast it runs.

Over random 20 s command sequences (|v| <= 0.6 m/s, forward half-plane relative to the
heading, heading changes, hard brakes from 0.5-0.6 m/s) the benchmark measures:

* ``falls``: episodes where the trunk went below 0.18 m or tilted past 60 deg;
* ``tracking_rmse``: RMSE between the commanded and the measured world-frame planar
  velocity wherever the command has been constant for at least 1 s, the measurement averaged
  over a 0.2 s window (about one gait cycle, so the trot's own sway is not counted as a
  tracking error); ``tracking_rmse_raw`` is the same without the averaging;
* ``brake_time_*``: from the start of each hard-brake command until the measured planar speed
  is first below 0.05 m/s (median and 95th percentile over all brakes);
* ``realtime_factor``: simulated over wall-clock time of the diagram (plant, policy, velocity
  command, command source and loggers; no camera, no Meshcat), one process, one thread.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from pss_drake.command_profiles import CommandProfile, RandomProfileConfig, random_profile
from pss_drake.diagrams.walk import LOG_PERIOD, WalkLog, build_walk_diagram, simulate_walk
from pss_drake.go1 import OnnxVelocityPolicy, fallen
from pss_drake.scenes import go1_scene

STEADY_SETTLE = 1.0
"""The command must have been constant this long for a sample to count as steady state, s."""
SMOOTHING_WINDOW = 0.2
"""Averaging window of the measured velocity for ``tracking_rmse``, s (about a gait cycle)."""
STOPPED_SPEED = 0.05
"""Below this planar speed, m/s, the robot counts as stopped."""


@dataclass(frozen=True)
class EpisodeMetrics:
    fell: bool
    squared_errors: np.ndarray
    squared_errors_raw: np.ndarray
    brake_times: np.ndarray
    sim_time: float
    wall_time: float


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average along axis 0 (edges use the samples available)."""
    kernel = np.ones(window)
    counts = np.convolve(np.ones(x.shape[0]), kernel, mode="same")
    return np.stack(
        [np.convolve(x[:, k], kernel, mode="same") / counts for k in range(x.shape[1])], axis=1
    )


def episode_metrics(log: WalkLog, profile: CommandProfile) -> EpisodeMetrics:
    """Falls, steady-state errors and brake times of one logged walk."""
    t = log.times
    measured = log.planar_state[:, 2:4]
    command = log.command[:, :2]
    steady = profile.steady_mask(t, STEADY_SETTLE)
    smoothed = moving_average(measured, max(1, round(SMOOTHING_WINDOW / LOG_PERIOD)))
    errors = np.sum((smoothed - command) ** 2, axis=1)[steady]
    errors_raw = np.sum((measured - command) ** 2, axis=1)[steady]
    speed = np.linalg.norm(measured, axis=1)
    brakes = []
    for start in profile.brakes:
        after = np.flatnonzero((t >= start) & (speed < STOPPED_SPEED))
        brakes.append(t[after[0]] - start if after.size else np.inf)
    fell = any(fallen(pose) for pose in log.base_pose)
    return EpisodeMetrics(fell, errors, errors_raw, np.array(brakes), float(t[-1]), log.wall_time)


def run(episodes: int, duration: float, seed: int, progress: bool = True) -> dict:
    """The figures of ``episodes`` random command sequences of ``duration`` s (``pss-drake
    bench locomotion``)."""
    scene = go1_scene()
    policy = OnnxVelocityPolicy(config=scene.policy_config)
    rng = np.random.default_rng(seed)
    config = RandomProfileConfig(duration=duration)
    results = []
    for _ in tqdm(range(episodes), desc="locomotion", disable=not progress):
        profile = random_profile(rng, config)
        walk = build_walk_diagram(profile, scene=scene, policy=policy)
        results.append(episode_metrics(simulate_walk(walk, duration), profile))
    errors = np.concatenate([r.squared_errors for r in results])
    errors_raw = np.concatenate([r.squared_errors_raw for r in results])
    brakes = np.concatenate([r.brake_times for r in results])
    return {
        "episodes": episodes,
        "duration_s": duration,
        "seed": seed,
        "falls": int(sum(r.fell for r in results)),
        "tracking_rmse": float(np.sqrt(errors.mean())),
        "tracking_rmse_raw": float(np.sqrt(errors_raw.mean())),
        "steady_samples": int(errors.size),
        "brakes": int(brakes.size),
        "brake_time_median": float(np.median(brakes)) if brakes.size else None,
        "brake_time_p95": float(np.percentile(brakes, 95)) if brakes.size else None,
        "brake_time_max": float(np.max(brakes)) if brakes.size else None,
        "realtime_factor": float(
            sum(r.sim_time for r in results) / sum(r.wall_time for r in results)
        ),
    }
