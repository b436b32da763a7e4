"""Nominal goal-directed controller and the acceleration integrator.

The nominal input is a planar acceleration toward a velocity reference that points at the goal
at a set speed, slowing down near the goal:

    v_ref = v_set · min(1, ‖goal − p‖ / r_slow) · (goal − p)/‖goal − p‖,
    u_nom = clip(k_v (v_ref − v_cmd), ±u_max)        (k_v = 2.5 s⁻¹, u_max = 1.5 m/s², per axis).

The filtered acceleration is integrated into the velocity command given to the locomotion
policy at 50 Hz: ``v_cmd ← v_cmd + Δt·u``, the planar speed clipped to the policy's range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_GOAL_DISTANCE_FLOOR = 1e-9
"""Below this distance to the goal [m] the direction is undefined and ``v_ref = 0``."""


@dataclass(frozen=True)
class NominalConfig:
    """Goal-directed nominal controller."""

    speed: float = 0.6
    """Set speed v_set [m/s] (the authors' scenes: robot speeds 0.41–0.71 m/s; scenes override)."""
    gain: float = 2.5
    """Velocity-tracking gain k_v [1/s]."""
    accel_limit: float = 1.5
    """Nominal acceleration bound per axis u_max [m/s²]."""
    slow_radius: float = 0.5
    """Distance to the goal [m] inside which v_ref falls linearly to zero (the authors' goal
    radius is 0.25 m, so the robot is still moving when it enters the goal region)."""

    def __post_init__(self) -> None:
        for name in ("speed", "gain", "accel_limit", "slow_radius"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"NominalConfig.{name} must be positive and finite, got {value}")


@dataclass(frozen=True)
class IntegratorConfig:
    """The acceleration integrator feeding the locomotion policy."""

    period: float = 0.02
    """Update period Δt [s] (filter and locomotion at 50 Hz)."""
    speed_limit: float = 1.0
    """Largest commanded planar speed [m/s], within the range the Go2 velocity policy tracked
    (walked at 0.6 m/s, strafed at 0.4 m/s)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period) and self.period > 0.0):
            raise ValueError(f"IntegratorConfig.period must be positive, got {self.period}")
        if not (math.isfinite(self.speed_limit) and self.speed_limit > 0.0):
            raise ValueError(
                f"IntegratorConfig.speed_limit must be positive, got {self.speed_limit}"
            )


def _vec2(value: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.shape != (2,):
        raise ValueError(f"{name} must have shape (2,), got {a.shape}")
    return a


def velocity_reference(position: np.ndarray, goal: np.ndarray, config: NominalConfig) -> np.ndarray:
    """``v_ref`` (2,) [m/s] toward ``goal`` (2,) from ``position`` (2,), slowing near it."""
    delta = _vec2(goal, "goal") - _vec2(position, "position")
    distance = math.hypot(float(delta[0]), float(delta[1]))
    if distance < _GOAL_DISTANCE_FLOOR:
        return np.zeros(2)
    speed = config.speed * min(1.0, distance / config.slow_radius)
    return delta * (speed / distance)


def nominal_acceleration(
    position: np.ndarray,
    velocity_command: np.ndarray,
    goal: np.ndarray,
    config: NominalConfig,
) -> np.ndarray:
    """``u_nom = clip(k_v (v_ref − v_cmd), ±u_max)`` (2,) [m/s²].

    ``velocity_command`` (2,) is the integrated command ``v_cmd`` (what the filter integrates),
    not the measured velocity.
    """
    v_ref = velocity_reference(position, goal, config)
    v_cmd = _vec2(velocity_command, "velocity_command")
    return np.clip(config.gain * (v_ref - v_cmd), -config.accel_limit, config.accel_limit)


def integrate_acceleration(
    velocity_command: np.ndarray, u: np.ndarray, config: IntegratorConfig
) -> np.ndarray:
    """One integrator step: ``v_cmd + Δt·u`` (2,), planar speed clipped to the limit.

    A non-finite ``u`` raises ``ValueError`` (the filter never outputs one).
    """
    v = _vec2(velocity_command, "velocity_command")
    u = _vec2(u, "u")
    if not np.all(np.isfinite(u)) or not np.all(np.isfinite(v)):
        raise ValueError(f"integrate_acceleration: non-finite input u={u}, v_cmd={v}")
    v_next = v + config.period * u
    speed = math.hypot(float(v_next[0]), float(v_next[1]))
    if speed > config.speed_limit:
        v_next = v_next * (config.speed_limit / speed)
    return v_next
