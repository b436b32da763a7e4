"""OmniVLA's interface without the model: the goal encoding and the official action decoder.

OmniVLA (the learned navigation baseline) predicts 8 waypoints ``(x, y, cos θ, sin θ)`` in
the robot's frame, x forward, y left, scaled by :data:`WAYPOINT_SCALE` (0.1 m). The decoder
(REFERENCE.md) turns them into a body velocity command:

1. take the fifth waypoint (:data:`WAYPOINT_INDEX`) and undo the scaling: ``dx, dy`` [m];
2. over ``DT = 1/3 s``: ``v = dx / DT``, ``ω = atan(dy / dx) / DT``; if ``dx ≈ dy ≈ 0``:
   ``v = 0``, ``ω = atan2(sin θ, cos θ) / DT``; if only ``dx ≈ 0``: ``v = 0``,
   ``ω = sign(dy) π / (2 DT)``;
3. clip ``v`` to ``[0, 0.5]`` m/s and ``ω`` to ``[-1, 1]`` rad/s;
4. rescale so ``v ≤ 0.3`` m/s and ``|ω| ≤ 0.3`` rad/s, keeping ``v / ω`` (the turning
   radius).

The goal is given relative to the robot as ``[Δy / 0.1, -Δx / 0.1, cos Δψ, sin Δψ]`` in the
model's convention, its radius clipped to :data:`GOAL_CLIP` (30 m).
"""

from __future__ import annotations

import math

import numpy as np

INSTRUCTION = "move toward the specified goal while avoiding obstacles"
"""The language prompt of the benchmark (REFERENCE.md)."""
N_WAYPOINTS = 8
WAYPOINT_SCALE = 0.1
"""Waypoints are predicted in units of 0.1 m."""
WAYPOINT_INDEX = 4
"""The decoder acts on the fifth waypoint."""
DT = 1.0 / 3.0
"""The decoder's time step, s (inference at 3 Hz)."""
V_CLIP = (0.0, 0.5)
W_CLIP = (-1.0, 1.0)
V_MAX = 0.3
"""Forward speed limit after rescaling, m/s."""
W_MAX = 0.3
"""Yaw rate limit after rescaling, rad/s."""
GOAL_CLIP = 30.0
"""The goal's distance is clipped to this, m."""
ZERO = 1e-6
"""A waypoint coordinate this small (m) counts as zero."""


def decode(waypoints: np.ndarray) -> tuple[float, float]:
    """The body command ``(v m/s, ω rad/s)`` of one prediction ``(8, 4)`` (see the module
    docstring). Raises ValueError for a wrong shape or non-finite values."""
    wp = np.asarray(waypoints, dtype=float)
    if wp.shape != (N_WAYPOINTS, 4):
        raise ValueError(f"OmniVLA waypoints must be ({N_WAYPOINTS}, 4), got {wp.shape}")
    if not np.all(np.isfinite(wp)):
        raise ValueError("OmniVLA waypoints contain non-finite values")
    dx, dy, cos_t, sin_t = wp[WAYPOINT_INDEX]
    dx, dy = dx * WAYPOINT_SCALE, dy * WAYPOINT_SCALE
    if abs(dx) < ZERO and abs(dy) < ZERO:
        v, w = 0.0, math.atan2(sin_t, cos_t) / DT
    elif abs(dx) < ZERO:
        v, w = 0.0, math.copysign(math.pi / (2.0 * DT), dy)
    else:
        v, w = dx / DT, math.atan(dy / dx) / DT
    v = float(np.clip(v, *V_CLIP))
    w = float(np.clip(w, *W_CLIP))
    scale = max(1.0, v / V_MAX, abs(w) / W_MAX)
    return v / scale, w / scale


def goal_features(robot_xy, robot_yaw: float, goal_xy, goal_yaw: float = 0.0) -> np.ndarray:
    """The goal input ``[Δy/0.1, -Δx/0.1, cos Δψ, sin Δψ]`` (4,) of a goal pose seen from the
    robot (world-frame positions [m], yaws [rad]); ``Δx`` forward, ``Δy`` left in the robot's
    frame, the distance clipped to :data:`GOAL_CLIP`."""
    d = np.asarray(goal_xy, dtype=float) - np.asarray(robot_xy, dtype=float)
    c, s = math.cos(robot_yaw), math.sin(robot_yaw)
    dx, dy = c * d[0] + s * d[1], -s * d[0] + c * d[1]
    r = math.hypot(dx, dy)
    if r > GOAL_CLIP:
        dx, dy = dx * GOAL_CLIP / r, dy * GOAL_CLIP / r
    dpsi = goal_yaw - robot_yaw
    return np.array(
        [dy / WAYPOINT_SCALE, -dx / WAYPOINT_SCALE, math.cos(dpsi), math.sin(dpsi)], dtype=float
    )
