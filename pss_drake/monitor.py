"""Episode outcome bookkeeping: collisions, clearance, goal, interventions, falls.

The monitor reads, once per control period, the contacts the plant saw at *every* physics
step of that period, so no collision between two reads is missed. Collision = any contact
between a robot geom and a hazard object's geom, or between a robot geom and a fixed obstacle
(anything but the floor and the hazards). Stopping counts as safe.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pss_drake.go1 import fallen
from pss_drake.mujoco_world import ContactRecord
from pss_drake.scenarios.base import ADMIT_HEIGHT, GOAL_RADIUS

ROBOT_RADIUS = 0.403
"""Planar radius of the Go1 used for clearance, m (the paper's r_R)."""

# Layout of the monitor's state vector.
HAZARD_CONTACT, FIXED_CONTACT, GOAL_REACHED, TIME_TO_GOAL, MIN_CLEARANCE = range(5)
FIRST_INTERVENTION, INFEASIBLE_TICKS, FELL, FIRST_HAZARD_CONTACT, TICKS = range(5, 10)
MAX_ROUTE_OFFSET = 10
MONITOR_STATE_SIZE = 11


def initial_monitor_state() -> np.ndarray:
    state = np.zeros(MONITOR_STATE_SIZE)
    state[[TIME_TO_GOAL, FIRST_INTERVENTION, FIRST_HAZARD_CONTACT]] = np.nan
    state[MIN_CLEARANCE] = np.inf
    return state


@dataclass(frozen=True)
class MonitorGeoms:
    """Geom id sets the monitor classifies contacts with."""

    robot: np.ndarray
    hazard: np.ndarray
    fixed: np.ndarray


def update_monitor(
    state: np.ndarray,
    *,
    t: float,
    contacts: ContactRecord,
    geoms: MonitorGeoms,
    planar_state: np.ndarray,
    base_pose: np.ndarray,
    goal: np.ndarray,
    object_centers: np.ndarray,
    object_radii: np.ndarray,
    object_lowest: np.ndarray,
    intervened: bool,
    infeasible: bool,
) -> np.ndarray:
    """The monitor state after one control period ending at ``t``.

    Clearance is planar: distance from the robot's centre to each object's current footprint
    disk (centre, radius), minus ``ROBOT_RADIUS``, over the objects low enough to touch the
    robot (lowest point <= ADMIT_HEIGHT); negative means overlapping footprints. The route
    offset is how far the robot's centre strays from the route line (the x axis), the
    largest over the episode: a detour's width, against the workspace the calibration covers
    (:func:`~pss_drake.calibration.index_set.workspace`).
    """
    s = np.array(state, dtype=float)
    if contacts.involving(geoms.robot, geoms.hazard).size:
        s[HAZARD_CONTACT] = 1.0
        if np.isnan(s[FIRST_HAZARD_CONTACT]):
            s[FIRST_HAZARD_CONTACT] = t
    if contacts.involving(geoms.robot, geoms.fixed).size:
        s[FIXED_CONTACT] = 1.0
    position = np.asarray(planar_state[:2])
    if not s[GOAL_REACHED] and np.linalg.norm(position - goal) <= GOAL_RADIUS:
        s[GOAL_REACHED] = 1.0
        s[TIME_TO_GOAL] = t
    low = np.asarray(object_lowest) <= ADMIT_HEIGHT
    if low.any():
        d = np.linalg.norm(np.asarray(object_centers)[low] - position, axis=1)
        clearance = float(np.min(d - ROBOT_RADIUS - np.asarray(object_radii)[low]))
        s[MIN_CLEARANCE] = min(s[MIN_CLEARANCE], clearance)
    if intervened and np.isnan(s[FIRST_INTERVENTION]):
        s[FIRST_INTERVENTION] = t
    s[INFEASIBLE_TICKS] += float(infeasible)
    if fallen(base_pose):
        s[FELL] = 1.0
    s[TICKS] += 1.0
    s[MAX_ROUTE_OFFSET] = max(s[MAX_ROUTE_OFFSET], abs(float(position[1])))
    return s


def outcome(state: np.ndarray) -> dict:
    """The monitor's part of a result row."""

    def optional(value: float) -> float | None:
        return None if not np.isfinite(value) else float(value)

    hazard = bool(state[HAZARD_CONTACT])
    fixed = bool(state[FIXED_CONTACT])
    return {
        "safe": not (hazard or fixed),
        "hazard_contact": hazard,
        "fixed_obstacle_contact": fixed,
        "goal_reached": bool(state[GOAL_REACHED]),
        "time_to_goal": optional(state[TIME_TO_GOAL]),
        "min_clearance": optional(state[MIN_CLEARANCE]),
        "first_intervention_time": optional(state[FIRST_INTERVENTION]),
        "first_hazard_contact_time": optional(state[FIRST_HAZARD_CONTACT]),
        "filter_infeasible_ticks": int(state[INFEASIBLE_TICKS]),
        "fell": bool(state[FELL]),
        "max_route_offset": float(state[MAX_ROUTE_OFFSET]),
    }
