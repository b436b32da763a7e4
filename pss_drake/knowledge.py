"""What a predictor may know about a scene: the information contract.

:class:`SceneKnowledge` is everything any predictor backend (world model, VLM, replay) is given
about the scene besides the perceived frames and tracks: the scenario's name and, per object of
the inventory, an :class:`ObjectKnowledge` — its id, shape class, size, planar extent radius
``r_j`` (the paper's Assumption 1) and material class. Nothing comes from the simulator's model
or state: no mass, friction, pose (not even where an object was placed when the scene began),
support strength or timing. The scenario supplies it as data (:meth:`SceneKnowledge.of`); only
the oracle, labelled privileged, reads the simulator.

Physical parameters a rollout needs come from :data:`MATERIALS`, a table of class-level ranges
(:class:`MaterialClass`): the density of a solid, or the areal density of a hollow object's
walls, and the sliding friction, each a range a backend samples across its hypotheses. The
ranges are published figures for the class of object, not the values the scenarios were built
with; the sources are named per class.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

SHAPES = {"box": 3, "sphere": 1, "cylinder": 2}
"""Shape classes of the scenarios and how many sizes each takes: a box's full extents
(x, y, z), a sphere's radius, a cylinder's radius and length. A backend that cannot use an
object's shape or size (another class, sizes missing) answers an invalid prediction."""


@dataclass(frozen=True)
class MaterialClass:
    """Class-level physical priors of one kind of object.

    ``mass_model``: ``"solid"`` (mass = density x volume) or ``"shell"`` (a hollow object: mass
    = areal density of its walls x surface area); ``density`` the range of that density
    (kg/m^3 for a solid, kg/m^2 for a shell); ``friction`` the range of the sliding friction
    coefficient against a floor or another object; ``restitution`` the published range of the
    coefficient of restitution (documented; the rollouts model contact as MuJoCo's default,
    inelastic soft contact, and do not sample it); ``looks`` what it looks like (a colour or
    material a camera or a VLM can tell); ``sources``.
    """

    name: str
    mass_model: str
    density: tuple[float, float]
    friction: tuple[float, float]
    restitution: tuple[float, float]
    looks: str
    sources: str

    def __post_init__(self) -> None:
        if self.mass_model not in ("solid", "shell"):
            raise ValueError(f"{self.name}: mass_model must be solid or shell")
        for what, (lo, hi) in (("density", self.density), ("friction", self.friction)):
            if not 0.0 < lo <= hi:
                raise ValueError(f"{self.name}: {what} range must satisfy 0 < lo <= hi")

    def mass_range(self, shape: str, size: Sequence[float]) -> tuple[float, float]:
        """The range of masses (kg) of an object of this class with ``shape`` and ``size``."""
        if self.mass_model == "solid":
            amount = volume(shape, size)
        else:
            amount = surface_area(shape, size)
        return (self.density[0] * amount, self.density[1] * amount)

    def nominal_mass(self, shape: str, size: Sequence[float]) -> float:
        """The geometric mean of :meth:`mass_range` (the middle of a log-uniform draw), kg."""
        lo, hi = self.mass_range(shape, size)
        return math.sqrt(lo * hi)


MATERIALS: Mapping[str, MaterialClass] = {
    m.name: m
    for m in (
        MaterialClass(
            "cardboard_box",
            "shell",
            (0.4, 2.0),
            (0.3, 0.6),
            (0.0, 0.3),
            "brown corrugated cardboard, an empty box",
            "Corrugated board grammages of single- to triple-wall board, ~0.4-1.5 kg/m^2"
            " (FEFCO/ESBO board grades), plus flaps and tape; paper on wood or concrete"
            " friction 0.3-0.6 (engineering friction tables).",
        ),
        MaterialClass(
            "hollow_ball",
            "shell",
            (0.5, 10.0),
            (0.2, 0.8),
            (0.5, 0.85),
            "an inflated rubber or plastic ball (play, gym, sports or slam ball)",
            "Shell mass over surface area of inflated balls: gym ball ~0.9 kg/m^2,"
            " basketball ~3.4 kg/m^2 (FIBA: 0.57-0.65 kg, 0.75 m circumference), slam balls"
            " up to ~10 kg/m^2; rubber on floors 0.2 (smooth, polished) to 0.8 (rough).",
        ),
        MaterialClass(
            "wood",
            "solid",
            (350.0, 900.0),
            (0.25, 0.6),
            (0.3, 0.6),
            "a plain wooden block or plank",
            "Densities of common timbers at 12 % moisture, ~350 (spruce, pine) to ~900 kg/m^3"
            " (oak, beech) (USDA Wood Handbook, FPL-GTR-282, ch. 4); wood on wood 0.25-0.5,"
            " wood on concrete ~0.6.",
        ),
        MaterialClass(
            "stone",
            "solid",
            (2000.0, 3100.0),
            (0.4, 0.7),
            (0.2, 0.5),
            "a grey stone or concrete ball",
            "Bulk densities of building stones, sandstone ~2000-2600, granite ~2600-2800,"
            " basalt ~2800-3100 kg/m^3 (engineering rock tables); stone on stone or"
            " concrete 0.4-0.7.",
        ),
        MaterialClass(
            "ceiling_tile",
            "shell",
            (1.5, 8.0),
            (0.4, 0.7),
            (0.0, 0.2),
            "a white ceiling panel or tile",
            "Mineral-fibre and gypsum ceiling tiles, 15-25 mm, ~3-8 kg/m^2 of face area"
            " (manufacturers' data sheets), counted here over the panel's whole surface.",
        ),
    )
}
"""The class-level priors, by :attr:`MaterialClass.name`."""


def volume(shape: str, size: Sequence[float]) -> float:
    """Volume of a box (full extents) or a sphere (radius), m^3."""
    if shape == "sphere":
        return 4.0 / 3.0 * math.pi * float(size[0]) ** 3
    a, b, c = (float(s) for s in size)
    return a * b * c


def surface_area(shape: str, size: Sequence[float]) -> float:
    """Surface area of a box (full extents) or a sphere (radius), m^2."""
    if shape == "sphere":
        return 4.0 * math.pi * float(size[0]) ** 2
    a, b, c = (float(s) for s in size)
    return 2.0 * (a * b + b * c + a * c)


@dataclass(frozen=True)
class ObjectKnowledge:
    """What a predictor is told about one object: ``object_id``, ``shape`` (e.g. one of
    :data:`SHAPES`), ``size`` (box: full extents x, y, z; sphere: (radius,)), ``radius``
    ``r_j`` (m: the smallest disk about its centre containing its footprint in any
    orientation), ``material`` (a key of :data:`MATERIALS`, or ``""`` for unknown) and
    ``hazard`` (whether it counts as an obstacle)."""

    object_id: str
    shape: str
    size: tuple[float, ...]
    radius: float
    material: str = ""
    hazard: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "size", tuple(float(s) for s in self.size))
        if not self.object_id:
            raise ValueError("an object needs an id")
        if not self.shape:
            raise ValueError(f"{self.object_id}: a shape class is needed")
        if not all(math.isfinite(s) and s > 0 for s in self.size):
            raise ValueError(f"{self.object_id}: sizes must be positive, got {self.size}")
        if not (math.isfinite(self.radius) and self.radius >= 0):
            raise ValueError(f"{self.object_id}: radius must be finite and >= 0")
        if self.material and self.material not in MATERIALS:
            raise ValueError(
                f"{self.object_id}: material must be one of {sorted(MATERIALS)} or empty,"
                f" got {self.material!r}"
            )

    @staticmethod
    def of(obj: Any) -> ObjectKnowledge:
        """The public fields of an inventory entry (a ``SceneObject`` or an
        ``ObjectKnowledge``)."""
        return ObjectKnowledge(
            obj.object_id, obj.shape, tuple(obj.size), obj.radius, obj.material, obj.hazard
        )

    @property
    def material_class(self) -> MaterialClass | None:
        return MATERIALS.get(self.material)

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.object_id,
            "shape": self.shape,
            "size": list(self.size),
            "radius": self.radius,
            "material": self.material,
            "hazard": self.hazard,
        }

    @staticmethod
    def from_dict(raw: Mapping[str, Any]) -> ObjectKnowledge:
        return ObjectKnowledge(
            object_id=str(raw["id"]),
            shape=str(raw["shape"]),
            size=tuple(raw["size"]),
            radius=float(raw["radius"]),
            material=str(raw.get("material", "")),
            hazard=bool(raw.get("hazard", True)),
        )


@dataclass(frozen=True)
class SceneKnowledge:
    """Everything a predictor is given about a scene (module docstring): the ``scenario``'s
    name and the inventory ``objects``, ids unique."""

    scenario: str
    objects: tuple[ObjectKnowledge, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "objects", tuple(self.objects))
        ids = [o.object_id for o in self.objects]
        if len(set(ids)) != len(ids):
            raise ValueError(f"inventory ids must be unique, got {ids}")

    @property
    def object_ids(self) -> tuple[str, ...]:
        return tuple(o.object_id for o in self.objects)

    def object(self, object_id: str) -> ObjectKnowledge:
        for o in self.objects:
            if o.object_id == object_id:
                return o
        raise KeyError(object_id)

    @staticmethod
    def of(scenario: str, objects: Sequence[Any]) -> SceneKnowledge:
        """The knowledge of a scene's inventory (``SceneObject``s or ``ObjectKnowledge``s):
        each object's public fields only."""
        return SceneKnowledge(
            scenario,
            tuple(
                ObjectKnowledge(o.object_id, o.shape, tuple(o.size), o.radius, o.material, o.hazard)
                for o in objects
            ),
        )

    def interchangeable(self) -> tuple[tuple[str, ...], ...]:
        """The groups of two or more objects the contract cannot tell apart: the same shape
        class, size (to 1 µm), radius, material class and hazard. Nothing a predictor is told
        says which of them is which (four wooden dominoes of one size), so a perceiving tracker
        names them in the order it first sees them, and the calibration scores such a group
        without regard to which id went with which object
        (:func:`~pss_drake.calibration.records.trajectory_errors`)."""
        groups: dict[tuple, list[str]] = {}
        for o in self.objects:
            key = (o.shape, tuple(round(v, 6) for v in o.size), round(o.radius, 6))
            groups.setdefault((*key, o.material, o.hazard), []).append(o.object_id)
        return tuple(tuple(ids) for ids in groups.values() if len(ids) > 1)

    def to_dict(self) -> dict[str, Any]:
        return {"scenario": self.scenario, "objects": [o.to_dict() for o in self.objects]}

    @staticmethod
    def from_dict(raw: Mapping[str, Any]) -> SceneKnowledge:
        return SceneKnowledge(
            str(raw["scenario"]), tuple(ObjectKnowledge.from_dict(o) for o in raw["objects"])
        )
