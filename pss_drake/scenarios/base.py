"""What every scenario provides: cases, a scene without the robot, and its object inventory.

A *case* (:class:`CaseSpec`) is one physical configuration: the scenario's parameters, a seed,
whether it is hazardous or a benign control, the robot's nominal speed, where it starts and
where the hazard is. A scenario module (``ceiling``, ``stack``, ``dominoes``) exposes

* ``generate_cases(seed: int) -> list[CaseSpec]`` — the scenario's 10 base cases
  (8 hazardous, 2 benign), deterministic in ``seed``;
* ``build_scene(case: CaseSpec) -> ScenarioScene`` — the MJCF scene *without* the robot (the
  episode builder attaches the Go1), its object inventory, its fixed obstacles and the hidden
  physics process (e.g. support damage) if any.

Coordinates: the route runs along +x at y = 0; the robot starts at ``(start_x, 0)`` heading +x;
the goal is ``(hazard_x + GOAL_OFFSET, 0)``.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from typing import Any

import mujoco
import numpy as np

from pss_drake.mujoco_world import WorldProcess

GOAL_OFFSET = 2.0
"""The goal lies this far past the hazard on the route, m (the authors' benchmark)."""
GOAL_RADIUS = 0.25
"""The goal counts as reached within this distance, m."""
WARMUP = 0.8
"""Zero command at the start of an episode while the robot settles, s."""
POSE_DXY = 0.03
"""Start-pose variations: dx, dy ~ U(+-0.03 m)."""
POSE_YAW = np.radians(2.0)
"""Start-pose variations: yaw ~ U(+-2 deg)."""
N_POSES = 5
"""Start-pose variations per base case."""
ROUTE_HALF_WIDTH = 0.45
"""Half width of the route band used by the construction probe, m (robot radius ~0.4 m)."""
ADMIT_HEIGHT = 0.55
"""Current-geometry baselines admit an object into the map once its lowest point is at or
below this height, m (the authors' baselines)."""


class CaseError(ValueError):
    """A case description that cannot be used (says what is wrong and where)."""


_CASE_FIELDS = {
    "case_id": str,
    "scenario": str,
    "seed": int,
    "hazardous": bool,
    "horizon": float,
    "physics_dt": float,
    "robot_speed": float,
    "start_x": float,
    "hazard_x": float,
}
"""Required fields of a case and their types (``params`` is an optional object)."""
_KIND_NAMES = {str: "text", int: "a whole number", bool: "true or false", float: "a number"}


@dataclass(frozen=True)
class CaseSpec:
    """One physical case of a scenario (JSON-serialisable)."""

    case_id: str
    scenario: str
    seed: int
    hazardous: bool
    horizon: float
    physics_dt: float
    robot_speed: float
    start_x: float
    hazard_x: float
    params: dict[str, Any] = field(default_factory=dict)
    """Scenario-specific parameters (numbers and lists of numbers), including hidden ones
    (support lifetimes) that only the simulator may read."""

    @property
    def goal(self) -> np.ndarray:
        return np.array([self.hazard_x + GOAL_OFFSET, 0.0])

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @staticmethod
    def from_dict(raw: dict[str, Any], where: str = "case") -> CaseSpec:
        """A case from its JSON object; :class:`CaseError` naming ``where`` and the field for a
        missing, unknown or wrongly typed one (a bool is no number, a number must be finite,
        times and the physics step positive)."""
        if not isinstance(raw, dict):
            raise CaseError(f"{where}: expected an object, got {type(raw).__name__}")
        unknown = sorted(set(raw) - set(_CASE_FIELDS) - {"params"})
        missing = sorted(set(_CASE_FIELDS) - set(raw))
        if unknown or missing:
            raise CaseError(f"{where}: missing fields {missing}, unknown fields {unknown}")
        values = {}
        for name, kind in _CASE_FIELDS.items():
            value = raw[name]
            if kind is float:
                ok = isinstance(value, int | float) and not isinstance(value, bool)
                ok = ok and math.isfinite(value)
                value = float(value) if ok else value
            else:
                ok = isinstance(value, kind) and not (kind is int and isinstance(value, bool))
            if not ok:
                raise CaseError(f"{where}: {name} must be {_KIND_NAMES[kind]}, got {value!r}")
            values[name] = value
        for name in ("horizon", "physics_dt"):
            if values[name] <= 0:
                raise CaseError(f"{where}: {name} must be positive, got {values[name]}")
        params = raw.get("params", {})
        if not isinstance(params, dict):
            raise CaseError(f"{where}: params must be an object, got {type(params).__name__}")
        return CaseSpec(**values, params=params)


@dataclass(frozen=True)
class SceneObject:
    """An object of the inventory: a body of the scene and what a predictor may be told of it
    (:meth:`pss_drake.knowledge.SceneKnowledge.of` keeps all but ``body``).

    ``radius`` is its planar bounding radius ``r_j`` (m): the radius of the smallest disk
    about the body's origin that contains its footprint in any orientation.
    """

    object_id: str
    body: str
    radius: float
    hazard: bool = True
    shape: str = "box"
    """``box``, ``sphere`` or ``cylinder`` (what a predictor may be told)."""
    size: tuple[float, ...] = ()
    """Full extents (box: x, y, z), or (radius,) for a sphere."""
    material: str = ""
    """Material class (a key of :data:`pss_drake.knowledge.MATERIALS`, or empty): what a camera
    can tell of what it is made of. Masses, frictions and poses are the simulator's, never the
    predictor's (:class:`pss_drake.knowledge.SceneKnowledge`)."""


@dataclass
class ScenarioScene:
    """A scene without the robot.

    ``spec``: the editable MJCF (timestep set to the case's physics dt); ``objects``: the
    inventory; ``fixed_obstacles``: geom names of furniture and walls (robot contact with them
    is a collision); ``process``: hidden physics stepped with the world, or None;
    ``initial_velocities``: body name -> (6,) initial velocity of that body's free joint
    (linear, world frame; angular, body frame), e.g. a ball rolling in.
    """

    spec: mujoco.MjSpec
    objects: tuple[SceneObject, ...]
    fixed_obstacles: tuple[str, ...] = ()
    process: WorldProcess | None = None
    initial_velocities: dict[str, np.ndarray] = field(default_factory=dict)

    def initial_qvel(self, model: mujoco.MjModel, qvel: np.ndarray) -> np.ndarray:
        """``qvel`` with the free joints of :attr:`initial_velocities` set (a copy)."""
        qvel = np.array(qvel, dtype=float)
        for body, velocity in self.initial_velocities.items():
            b = model.body(body).id
            joints = [
                j
                for j in range(model.njnt)
                if model.jnt_bodyid[j] == b and model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE
            ]
            if len(joints) != 1:
                raise ValueError(f"initial velocity for {body}: it has no single free joint")
            adr = model.jnt_dofadr[joints[0]]
            qvel[adr : adr + 6] = velocity
        return qvel
