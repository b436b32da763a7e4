"""The index set: which (object, observation time, future time) the guarantee covers jointly.

The scenario picks the grids (:func:`index_set_config`). The paper observes on a 0.05 s
(ceiling) or 0.1 s (routes) grid; pss-drake's
:class:`~pss_drake.systems.predictor.EventPredictor` asks at 1 Hz from 1 s, so its index set
holds those observation times, with the 80 future times 0.1 … 8 s for the ceiling fixture and
the five knots 0.5 … 2.5 s for the routes (stack, dominoes), up to the episode's end
(``t_k + s ≤ horizon``). Each row is one object in one event class (keys ``object@class``,
:mod:`pss_drake.calibration.classes`), and the guarantee covers the robot's workspace
(:func:`workspace`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pss_drake.events import DISPLACEMENT_DT
from pss_drake.motion import TIME_DECIMALS

TIME_TOLERANCE = 1e-6
"""A time within this of a grid time is that grid time [s]."""
CLASS_SEPARATOR = "@"
"""Joins an object id and an event class into an index-set row key (``ball@moving``)."""
WORKSPACE_MARGIN = 1.0
"""The workspace reaches this far behind the start and past the goal, m."""
WORKSPACE_HALF_WIDTH = 3.0
"""... and this far either side of the route line, m (see :func:`workspace`): as wide as the
detours ``pss`` measurably makes. Fixed before the calibration from ``make benchmark`` at
``63dd813``: ``pss``'s base strayed up to 3.0 m from the line (dominoes; p95 2.26 m over
150 episodes), so a 3.0 m band leaves its body (radius 0.403 m) outside in 2 % of them,
where the 1.0 m band of before left it outside in 89 % (docs/experiments.md)."""
CALIBRATED_OBJECTS = {
    "ceiling": ("panel",),
    "stack": ("block0", "block1", "block2", "block3", "target", "ball"),
    "dominoes": ("slab0", "slab1", "slab2", "slab3", "ball"),
}
"""Every object id a scenario's case generator can produce (a case holds a subset: 2-4
blocks or slabs); an object a case lacks has nothing to cover, error 0."""

EVENT_CLASSES = (
    "still",
    "moving",
    "unseen",
    "doubtful",
    "grounded",
    "lost",
    "away",
    "unsettled",
)
"""What an answer says of an object, and whether what it was made from accounts for it
(:func:`~pss_drake.calibration.classes.answer_class`); the index set keeps one sigma row per
object and class (:func:`class_key`). Saved trajectories index into this order."""

Region = tuple[float, float, float]
"""The planar region an occupancy must cover, ``(x_min, x_max, y_max)``: from ``x_min`` to
``x_max`` along the route line (the x axis), within ``y_max`` of it (:func:`workspace`)."""


class CalibrationError(ValueError):
    """A calibration (or its file) is inconsistent or cannot be used."""


@dataclass(frozen=True)
class IndexSetConfig:
    """The grids of an index set [s]. Observation times ``start, start + step, …, stop``."""

    observation_start: float
    observation_stop: float
    observation_step: float
    future_times: tuple[float, ...]
    horizon: float | None = None
    """Entries with ``t_k + s`` past this are not in the index set [s] (None: all are)."""

    def observation_times(self) -> np.ndarray:
        n = int(round((self.observation_stop - self.observation_start) / self.observation_step))
        times = self.observation_start + np.arange(n + 1) * self.observation_step
        return np.round(times, TIME_DECIMALS)


CEILING_INDEX = IndexSetConfig(
    observation_start=1.0,
    observation_stop=19.0,
    observation_step=1.0,
    future_times=tuple(round(0.1 * k, TIME_DECIMALS) for k in range(1, 81)),
    horizon=20.0,
)
"""Ceiling fixture: the predictor's observations 1 … 19 s (1 Hz from 1 s), the paper's 80
future times 0.1 … 8 s, within the 20 s episode."""
ROUTE_INDEX = IndexSetConfig(
    observation_start=1.0,
    observation_stop=13.0,
    observation_step=1.0,
    future_times=DISPLACEMENT_DT,
    horizon=14.0,
)
"""Stack and dominoes: the predictor's observations 1 … 13 s, the five knots 0.5 … 2.5 s,
within the 14 s episode."""


def index_set_config(scenario: str) -> IndexSetConfig:
    """The index-set grids for a scenario kind: ``ceiling`` or a route (``stack``,
    ``dominoes``)."""
    if scenario == "ceiling":
        return CEILING_INDEX
    if scenario in ("stack", "dominoes"):
        return ROUTE_INDEX
    raise ValueError(
        f"no conformal index set for scenario {scenario!r}; use ceiling/stack/dominoes"
    )


def _strictly_increasing(values: Any, what: str) -> np.ndarray:
    array = np.asarray(values, dtype=float)
    if array.ndim != 1 or array.size == 0:
        raise CalibrationError(f"{what} must be a non-empty 1-D list, got shape {array.shape}")
    if not (np.all(np.isfinite(array)) and np.all(np.diff(array) > 0.0)):
        raise CalibrationError(f"{what} must be finite and strictly increasing")
    return array


@dataclass(frozen=True, eq=False)
class IndexSet:
    """(row, observation time, future time) triples covered jointly by the guarantee.

    - ``object_ids``: n_rows row keys, objects (``ball``) or objects in an event class
      (``ball@moving``, :attr:`class_split`), never a mix.
    - ``observation_times``: (n_obs,) absolute observation times ``t_k`` [s].
    - ``future_times``: (n_fut,) times after the observation ``s = τ − t_k`` [s].

    Errors and the sigma table are laid out as ``(n_rows, n_obs, n_fut)`` (:attr:`shape`).
    """

    object_ids: tuple[str, ...]
    observation_times: np.ndarray
    future_times: np.ndarray
    horizon: float | None = None
    """Entries with ``t_k + s`` past this [s] are not in the set (None: every entry is)."""

    def __post_init__(self) -> None:
        ids = tuple(str(i) for i in self.object_ids)
        if not ids or len(set(ids)) != len(ids):
            raise CalibrationError(f"IndexSet.object_ids must be distinct and non-empty: {ids}")
        obs = _strictly_increasing(self.observation_times, "IndexSet.observation_times")
        fut = _strictly_increasing(self.future_times, "IndexSet.future_times")
        if fut[0] <= 0.0:
            raise CalibrationError("IndexSet.future_times must be positive")
        if self.horizon is not None:
            horizon = float(self.horizon)
            if not (math.isfinite(horizon) and horizon >= obs[0] + fut[0]):
                raise CalibrationError(
                    f"IndexSet.horizon {self.horizon} must be finite and leave at least one "
                    f"entry (the first is at {obs[0] + fut[0]} s)"
                )
            object.__setattr__(self, "horizon", horizon)
        split = [CLASS_SEPARATOR in i for i in ids]
        if any(split) and not all(split):
            raise CalibrationError(
                f"IndexSet.object_ids mixes object@class keys and plain objects: {ids}"
            )
        for a in (obs, fut):
            a.setflags(write=False)
        object.__setattr__(self, "object_ids", ids)
        object.__setattr__(self, "observation_times", obs)
        object.__setattr__(self, "future_times", fut)

    @staticmethod
    def from_config(config: IndexSetConfig, object_ids: Sequence[str]) -> IndexSet:
        return IndexSet(
            tuple(object_ids),
            config.observation_times(),
            np.array(config.future_times),
            config.horizon,
        )

    @property
    def mask(self) -> np.ndarray:
        """(n_obs, n_fut) bool: which (t_k, s) are in the set (``t_k + s ≤ horizon``)."""
        grid = self.observation_times[:, None] + self.future_times[None, :]
        if self.horizon is None:
            return np.ones(grid.shape, dtype=bool)
        return grid <= self.horizon + TIME_TOLERANCE

    @property
    def shape(self) -> tuple[int, int, int]:
        return (len(self.object_ids), self.observation_times.size, self.future_times.size)

    @property
    def class_split(self) -> bool:
        """Whether the rows are objects in event classes (keys ``object@class``)."""
        return all(CLASS_SEPARATOR in i for i in self.object_ids)

    @property
    def size(self) -> int:
        return math.prod(self.shape)

    def to_dict(self) -> dict[str, Any]:
        return {
            "object_ids": list(self.object_ids),
            "observation_times": self.observation_times.tolist(),
            "future_times": self.future_times.tolist(),
            "horizon": self.horizon,
        }


def _bracket(grid: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices (lo, hi) of the grid times bracketing ``x``: both the grid time when ``x`` is
    within :data:`TIME_TOLERANCE` of one, else its neighbours; clamped at the ends."""
    x = np.asarray(x, dtype=float)
    hi = np.clip(np.searchsorted(grid, x), 0, grid.size - 1)
    lo = np.clip(hi - 1, 0, grid.size - 1)
    near_lo = np.abs(grid[lo] - x) <= TIME_TOLERANCE
    near_hi = np.abs(grid[hi] - x) <= TIME_TOLERANCE
    lo = np.where(near_hi & ~near_lo, hi, lo)
    hi = np.where(near_lo, lo, hi)
    lo = np.where(x < grid[0], 0, lo)
    return lo, hi


def sigma_lookup(
    index_set: IndexSet, sigma: np.ndarray, object_id: str, t_k: float, s: np.ndarray
) -> np.ndarray:
    """sigma (n_t,) for row ``object_id`` observed at ``t_k``, at future times ``s`` (n_t,).

    The lookup never gives less than a calibrated neighbour:

    - ``t_k`` on the observation grid (within 1 µs) uses that row; between two grid times,
      the larger of the two rows, entry by entry.
    - ``s`` on the future grid uses that entry; between two, the larger; before the first
      calibrated future time (the node at ``t_k`` itself), the first; after the last, the
      largest of the row (the guarantee does not reach there; the largest calibrated radius is
      the conservative extension).

    Raises :class:`CalibrationError` for a row that was not calibrated or ``t_k`` outside
    the calibrated observation window: no guarantee exists there, so the caller must treat it
    as the whole plane.
    """
    if object_id not in index_set.object_ids:
        raise CalibrationError(
            f"object {object_id!r} is not in the calibration (objects {index_set.object_ids})"
        )
    obs = index_set.observation_times
    if not (obs[0] - TIME_TOLERANCE <= t_k <= obs[-1] + TIME_TOLERANCE):
        raise CalibrationError(
            f"observation time {t_k} s lies outside the calibrated window [{obs[0]}, {obs[-1]}] s"
        )
    j = index_set.object_ids.index(object_id)
    o_lo, o_hi = _bracket(obs, np.array([t_k]))
    row = np.maximum(sigma[j, o_lo[0]], sigma[j, o_hi[0]])  # (n_fut,)
    fut = index_set.future_times
    s = np.asarray(s, dtype=float)
    f_lo, f_hi = _bracket(fut, s)
    out = np.maximum(row[f_lo], row[f_hi])
    return np.where(s > fut[-1] + TIME_TOLERANCE, row.max(), out)


def workspace(case) -> Region:
    """The planar region the calibration covers in an episode of ``case``: ``(x_min, x_max,
    y_max)``, from :data:`WORKSPACE_MARGIN` behind the start to as far past the goal, within
    :data:`WORKSPACE_HALF_WIDTH` of the route line.

    It is meant as where the robot can reach, an assumption about the closed loop: each result
    row's ``max_route_offset`` measures it (``pss-drake summarize`` reports the share of
    episodes whose body left it). Objects met out there are not covered by the guarantee."""
    return (
        float(case.start_x) - WORKSPACE_MARGIN,
        float(case.goal[0]) + WORKSPACE_MARGIN,
        WORKSPACE_HALF_WIDTH,
    )


def left_workspace(max_route_offsets) -> np.ndarray:
    """Which episodes (bool, one per entry) took the robot's body out of the workspace's
    band: its base strayed farther than :data:`WORKSPACE_HALF_WIDTH` less the body's radius
    from the route line (``max_route_offset``, the largest ``|y|`` of the base, m)."""
    from pss_drake.monitor import ROBOT_RADIUS

    return np.asarray(max_route_offsets, dtype=float) + ROBOT_RADIUS > WORKSPACE_HALF_WIDTH


def class_key(object_id: str, event_class: str) -> str:
    """The index-set row key of ``object_id`` in ``event_class`` (``"ball@moving"``)."""
    if event_class not in EVENT_CLASSES:
        raise CalibrationError(f"unknown event class {event_class!r}; choose from {EVENT_CLASSES}")
    return f"{object_id}{CLASS_SEPARATOR}{event_class}"


def class_keys(object_ids: Sequence[str]) -> tuple[str, ...]:
    """Every :func:`class_key` of ``object_ids``, object by object, classes in
    :data:`EVENT_CLASSES` order."""
    return tuple(class_key(i, c) for i in object_ids for c in EVENT_CLASSES)


def row_classes(index_set: IndexSet) -> tuple[str, ...]:
    """The event class of each row of a class-split index set: an empty row takes the sigma
    of its class's other rows (:func:`~pss_drake.calibration.conformal.sigma_table`)."""
    if not index_set.class_split:
        raise CalibrationError("the rows of this index set are objects, not object@class keys")
    return tuple(key.split(CLASS_SEPARATOR, 1)[1] for key in index_set.object_ids)


def _scenario_objects(scenario: str) -> tuple[str, ...]:
    if scenario not in CALIBRATED_OBJECTS:
        raise ValueError(
            f"no calibrated objects for scenario {scenario!r}; choose from "
            f"{tuple(CALIBRATED_OBJECTS)}"
        )
    return CALIBRATED_OBJECTS[scenario]


def object_index_set(scenario: str) -> IndexSet:
    """A benchmark scenario's index set with one row per object of
    :data:`CALIBRATED_OBJECTS`: the layout of one trajectory's errors, before they are filed
    by event class (:func:`~pss_drake.calibration.classes.split_by_class`)."""
    objects = _scenario_objects(scenario)
    return IndexSet.from_config(index_set_config(scenario), objects)


def scenario_index_set(scenario: str) -> IndexSet:
    """A benchmark scenario's calibrated index set: one row per object of
    :data:`CALIBRATED_OBJECTS` and event class (:func:`class_keys`), on the scenario's grids
    (:func:`index_set_config`)."""
    keys = class_keys(_scenario_objects(scenario))
    return IndexSet.from_config(index_set_config(scenario), keys)
