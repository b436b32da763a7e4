"""Conformal occupancy: split conformal calibration of position errors over a fixed index set.

The *index set* (:class:`IndexSet`) is every (object, observation time ``t_k``, future time
``s``) the guarantee covers, up to the episode's end (``t_k + s ≤ horizon``); the scenario
picks its grids (:func:`index_set_config`). The paper observes on a 0.05 s (ceiling) or
0.1 s (routes) grid; pss-drake's :class:`~pss_drake.systems.predictor.EventPredictor` asks
at 1 Hz from 1 s, so its index set holds those observation times, with the 80 future times
0.1 … 8 s for the ceiling fixture and the five knots 0.5 … 2.5 s for the routes (stack,
dominoes). A guarantee at observation times that never occur buys nothing and costs 20x the
predictor calls per calibration trajectory.

Errors are organised as ``errors[c, j, o, f]`` (trajectory c; object j, observation time o,
future time f, in index-set order), see :func:`position_errors` for what one entry is; +inf
marks a missing or failed prediction, NaN an entry this trajectory has no claim on (past its
horizon, or, in a class-split set, an answer of the other class); entries past the horizon
are ignored.

The paper's sigma depends on the index only. pss-drake's may also depend on what the answer
says of the object, still, moving, not measured yet, doubtful, grounded, lost from view or
away from the robot's workspace
(:func:`event_class`, :func:`answer_class`): the object ids of a class-split index set are
keys ``object@class`` (:func:`class_keys`, :func:`split_by_class`), and the occupancy looks
sigma up under the class of the answer it draws.

- ``sigma_j(s; t_k)``: the normaliser, the largest training error at that index (finite
  errors only), floored at :data:`SIGMA_FLOOR` (:func:`sigma_table`); past the horizon,
  the largest of the same object and future time (only looked up after an episode's end).
  With ``pooling="row"`` (what ``pss-drake calibrate`` ships) the largest over all entries
  of the row instead: the largest of 30 training errors at one entry is a noisy normaliser,
  and a later trajectory that errs where those 30 happened not to sets q_hat.
- ``R_c = max ‖p − p̂‖ / sigma`` over the index set, +∞ if any entry is missing
  (:func:`scores`).
- ``q_hat``: the ⌈(N+1)(1−δ)⌉-th smallest of ``{R_1 … R_N, +∞}`` (:func:`q_hat`); with
  exchangeable trajectories, a new one lies within ``ρ = q_hat·sigma`` of the mean prediction
  at every index jointly with probability ≥ 1 − δ.
- The occupancy of object j is the disk of radius ``r_j + d_j + ρ_j`` about the mean
  prediction (:func:`predicted_occupancy`); an invalid or missing prediction, or
  ``q_hat = ∞``, is the whole plane.

A :class:`CalibrationSet` calibrates several index sets (one per scenario): each trajectory
belongs to one part and scores on its part's index set. With ``quantile="joint"`` (what
``pss-drake calibrate`` ships) the scores of all parts give one quantile, and the guarantee
holds over the mixture of scenarios the trajectories were drawn from (a hard scenario then
spends the δ of the others); with ``"part"`` each part's scores give its own ``q_hat``, so
the guarantee holds scenario by scenario (split conformal within each scenario).
:meth:`CalibrationSet.part` is one scenario's :class:`Calibration`. A set is saved as a
versioned JSON file (:func:`save_calibration`, :func:`load_calibration`).
"""

from __future__ import annotations

import datetime
import json
import math
import platform
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from pss_drake import __version__
from pss_drake.events import DISPLACEMENT, DISPLACEMENT_DT, EventPrediction, ObjectEvent, Tracks
from pss_drake.motion import (
    TIME_DECIMALS,
    ForecastError,
    MotionConfig,
    disk_nodes,
    forecast,
    latest_sample,
    native_future_times,
    sample_age,
)
from pss_drake.occupancy import Occupancy, whole_plane
from pss_drake.scenarios.base import SceneObject

DELTA = 0.05
"""Miscoverage level δ (paper)."""
N_CAL = 1000
"""Calibration trajectories N_cal (paper)."""
SIGMA_FLOOR = 0.05
"""Smallest normaliser sigma [m]. The paper floors at 1 mm; here many index entries have no
training error at all (an object a case lacks, a whole-plane answer, an object that never
moved), and a 1 mm normaliser turns a later 5 cm tracking error there into a score of 50
that sets q_hat for every entry. 5 cm is about the tracker's centroid noise."""
TIME_TOLERANCE = 1e-6
"""A time within this of a grid time is that grid time [s]."""
PARKED_CENTER = (1.0e4, 1.0e4)
"""Where a node without a disk (the object is above the robot) puts its centre [m], with radius
0. The filter's margin ``h_C = ‖p − c‖ − radius − r_R − ε`` is then ~14 km there: no constraint.
The nodes next to a disk node carry real disks (:func:`~pss_drake.motion.disk_nodes`), so an
interpolated disk only moves towards the parked centre while the object is high."""
CALIBRATION_SCHEMA = "pss-drake-calibration"
"""The ``schema`` field of a calibration file."""
CALIBRATION_VERSION = 7
"""The version of the calibration file layout this code reads and writes (3: the event
class ``doubtful``, and the ``quantile``: joint or per part; 4: the event class
``grounded``; 5: the event class ``lost``; 6: the event class ``away``; 7: the event class
``unsettled``)."""
_INF = "inf"
"""+∞ in a calibration file (JSON has no infinity)."""
SHIPPED_CALIBRATION = "calibration.json"
"""The calibration the ``pss`` method uses, package data of :mod:`pss_drake.models`, made by
``pss-drake calibrate --out models/calibration.json``."""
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
(:func:`event_class`, :func:`answer_class`); a class-split index set keeps one sigma row per
object and class (:func:`class_key`)."""
STILL_DISTANCE = 0.05
"""A displacement forecast that keeps the object within this of where it is says "still" [m]."""
CLASS_RULES = 3
"""Version of the rules :func:`answer_class` files answers by. Saved calibration
trajectories record it with the answers they were made from, so a change of the rules
(bump this) reclassifies them without running the episodes again
(``pss-drake calibrate --reclassify``). 2: the class ``unsettled``; 3: its distance in
the plane."""
LOST_AGE = 0.5
"""A displacement forecast of an object last seen moving more than this before ``t_k`` is
``"lost"`` [s] (the world model's carry-on, :attr:`~pss_drake.motion.MotionConfig.carry_on`)."""
LOST_SPEED = 0.1
"""... moving: tracked at least this fast [m/s] (the world model's rest speed)."""
CONFIDENT_STATES = ("secure", "grounded")
"""Attachment states of a "still" answer that is sure of it (others make it doubtful)."""
MEASURED_WINDOW = 0.5
"""A mechanism answer's object has a measured velocity when its track holds two samples or
more within this of its latest one by ``t_k`` [s] (the tracker's velocity window,
:attr:`~pss_drake.tracking.TrackerConfig.velocity_window`)."""
CLASS_SEPARATOR = "@"
QUANTILES = ("joint", "part")
"""One q_hat of all the parts' scores, or one per part (:class:`CalibrationSet`)."""
SIGMA_POOLINGS = ("index", "row", "observation", "lead")
"""How sigma pools training errors (:func:`sigma_table`): per index entry (the paper), per
row of the index set (object, or object and event class) over all its times, per row and
observation time over the future times, or per row and future time (lead) over the
observation times."""


class CalibrationError(ValueError):
    """A calibration (or its file) is inconsistent or cannot be used."""


# ----------------------------------------------------------------------------- index set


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
    """(object, observation time, future time) triples covered jointly by the guarantee.

    - ``object_ids``: n_obj objects.
    - ``observation_times``: (n_obs,) absolute observation times ``t_k`` [s].
    - ``future_times``: (n_fut,) times after the observation ``s = τ − t_k`` [s].

    Errors and the sigma table are laid out as ``(n_obj, n_obs, n_fut)`` (:attr:`shape`).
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
        """Whether the rows are per object and event class (keys ``object@class``,
        :func:`class_keys`) rather than per object."""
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
    """sigma (n_t,) for object ``object_id`` observed at ``t_k``, at future times ``s`` (n_t,).

    The lookup never gives less than a calibrated neighbour:

    - ``t_k`` on the observation grid (within 1 µs) uses that row; between two grid times,
      the larger of the two rows, entry by entry.
    - ``s`` on the future grid uses that entry; between two, the larger; before the first
      calibrated future time (the node at ``t_k`` itself), the first; after the last, the
      largest of the row (the guarantee does not reach there; the largest calibrated radius is
      the conservative extension).

    Raises :class:`CalibrationError` for an object that was not calibrated or ``t_k`` outside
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


# ----------------------------------------------------------------------------- classes


def event_class(event: ObjectEvent, measured: bool = True) -> str:
    """What the answer says of the object: ``"moving"``, ``"still"`` or ``"unseen"``.

    Unseen (``measured`` False): the object had no measured sample by ``t_k``, so the answer
    starts from where it was placed (a ball too far away to resolve yet, rolling in); such an
    answer errs by however far the object went unobserved, and keeping it in a row of its own
    keeps that from widening the disks of the objects that were measured. Still: at rest,
    supported with no release (secure), or a displacement forecast that keeps it within
    :data:`STILL_DISTANCE` in the plane. Moving: a release interval, a free fall, or a
    displacement forecast beyond that.

    sigma may depend on this (one row per object and class, :func:`class_key`): the class is
    a fixed function of the answer and the tracks it was made from, so the score stays a
    fixed function of (input, answer, truth) and split conformal's guarantee holds unchanged
    (normalised conformal prediction with an input-dependent normaliser). It keeps the large
    errors of objects predicted to move from widening the disks of objects predicted to stay.
    """
    if not measured:
        return "unseen"
    if event.mechanism == DISPLACEMENT:
        rows = np.asarray(event.displacements, dtype=float)
        moved = float(np.max(np.linalg.norm(rows[:, 1:3], axis=1))) if rows.size else 0.0
        return "moving" if moved > STILL_DISTANCE else "still"
    if event.mechanism == "rest":
        return "still"
    if event.mechanism == "supported" and event.release_interval is None:
        return "still"
    return "moving"


Region = tuple[float, float, float]
"""The planar region an occupancy must cover, ``(x_min, x_max, y_max)``: from ``x_min`` to
``x_max`` along the route line (the x axis), within ``y_max`` of it (the robot's workspace,
:func:`~pss_drake.calibration_runs.workspace`)."""


def within_reach(xy: np.ndarray, reach: np.ndarray | float, region: Region) -> np.ndarray:
    """Whether a footprint of radius ``reach`` about planar centres ``xy`` (..., 2) reaches
    into ``region`` (...) bool."""
    x_min, x_max, y_max = region
    xy = np.asarray(xy, dtype=float)
    return (
        (xy[..., 0] + reach >= x_min)
        & (xy[..., 0] - reach <= x_max)
        & (np.abs(xy[..., 1]) - reach <= y_max)
    )


def away_from(
    forecasts: Sequence, inventory: Sequence[SceneObject], region: Region | None
) -> np.ndarray:
    """Which objects (n,) bool the forecasts (:func:`~pss_drake.motion.forecast`, one per
    inventory object) keep out of ``region`` at every node: the disk ``r_j + spread`` about
    the mean never reaches into it. None as ``region``: none."""
    if region is None:
        return np.zeros(len(inventory), dtype=bool)
    return np.array(
        [
            not np.any(within_reach(f.mean_xy, o.radius + np.asarray(f.spread), region))
            for f, o in zip(forecasts, inventory, strict=True)
        ],
        dtype=bool,
    )


def answer_class(
    prediction: EventPrediction, tracks: Tracks, object_id: str, *, away: bool = False
) -> str:
    """The class of ``prediction``'s answer for ``object_id``, given ``tracks`` (what the
    prediction was made from): :func:`event_class` (unseen when the object's track has no
    sample at or before ``t_k``), and a still answer is ``"doubtful"`` when the answer is not
    sure of it (an attachment state outside :data:`CONFIDENT_STATES`: the world model says
    ``uncertain`` when something touched the object in a rollout) or when another object of
    ``tracks`` has fewer than two samples (no sample yet, or one: no measured velocity), so
    the answer cannot account for what that one may do (the stack's ball rolling in
    unresolved; the chain's ball seen in one frame, then out of view while it strikes the
    first slab); a sure still displacement forecast of an object ``grounded`` (debris lying
    on the floor, with nothing left to fall) is ``"grounded"``; ``"still"`` otherwise. A
    displacement forecast of an object last seen moving (at :data:`LOST_SPEED` or more) more
    than :data:`LOST_AGE` before ``t_k`` is ``"lost"``, whatever it says: where the object
    went since is only assumed (the world model takes a box to have come to rest where it
    landed, and a ball to roll on).

    The lost row keeps a domino that toppled across the route and was lost from view as it
    landed, answered lying where it landed, apart from the standing dominoes of its row that
    a strike toppled out of view while the answers kept them standing: in one row, the
    fallen slab lying across the corridor took the standing ones' 1 m radius, and the robot
    that had stepped aside for it stood inside its disk to the horizon.

    A displacement forecast that keeps the object out of the robot's workspace at every node
    (``away``, :func:`away_from`) is ``"away"``, before it is lost: the stack's target,
    knocked off and rolling out of view, was answered "moving" for the rest of the episode,
    and that row's 6 m radius, set by targets that bounced back across the route, covered the
    robot standing 3 m from where the target was last seen rolling away. Its row's sigma is
    the largest error of such answers where the object truly came into the workspace. An
    object with fewer than two samples by ``t_k`` (no measured velocity) is never away: the
    stack's ball, seen once beyond the goal as it rolled in, was answered at rest there and
    came 3 m into the workspace, which gave every later ball rolling away a 4 m disk.

    The grounded row keeps fallen slabs and blocks, which only tracking error can move,
    apart from standing ones, which a strike the rollouts missed topples by a metre: in one
    still row, every slab lying across the route got the standing slabs' 0.8-1.1 m radius.
    The ceiling's fallen panel (a ``rest`` answer, no displacement forecast) stays still
    when it was seen coming to rest; a still *mechanism* answer (rest, or supported with no
    release) of an object whose velocity the track does not measure (fewer than two samples
    within :data:`MEASURED_WINDOW` of its latest one) is doubtful: the panel last seen whole
    mid-fall, then only in a sliver from beside it, is answered lying where the fall was
    last seen, while it landed and slid 0.20-0.27 m on (7 of the 394 ceiling trajectories
    of one calibration run, among them the training trajectory that set the panel's still
    row to 0.21 m, four times the error of a panel seen lying there).

    A sure still (or grounded) displacement forecast of an object whose velocity the track
    does not measure, while its last two samples lie more than :data:`STILL_DISTANCE` apart
    in the plane, is ``"unsettled"``: it was seen moving, and how fast it moves now is
    unknown (the tracker reports no velocity), so "at rest" is only assumed. The stack's
    target, toppled and seen at 4.35 s and again at 4.90 s 0.16 m on, was answered secure
    and at rest at 5 s and then rolled 1.88 m: in the still row, that one answer gave every
    standing target a 2.4 m disk, and ``pss`` stopped short of every benign stack (candidate
    E of ``docs/experiments.md``; with the class, the target's still row is at the floor).

    A standing stack whose ball passes it answers still, a stack the ball strikes (in the
    rollout) doubtful. (A class for still answers of objects out of view was tried: with 30
    training trajectories per scenario it left the ceiling's fallen-panel row without
    entries, whose conservative extension then widened that disk from 0.06 to 0.6 m.) Raises
    ``KeyError`` for an object the prediction or the tracks lack."""
    t_k = float(prediction.t_k)
    event = prediction.event(object_id)
    track = tracks.get(object_id)
    latest = latest_sample(track, t_k)  # index of the latest sample by t_k, -1 for none
    label = event_class(event, latest >= 0)
    if label != "unseen" and event.mechanism == DISPLACEMENT:
        if away and latest >= 1:
            return "away"
        if _lost(track, t_k):
            return "lost"
    if label != "still":
        return label
    if event.attachment_state not in CONFIDENT_STATES or any(
        latest_sample(other, t_k) < 1  # fewer than two samples
        for other in tracks.tracks
        if other.object_id != object_id
    ):
        return "doubtful"
    if event.mechanism != DISPLACEMENT and not _velocity_measured(track, latest):
        return "doubtful"
    if event.mechanism == DISPLACEMENT and _seen_moving_unmeasured(track, latest):
        return "unsettled"
    if event.mechanism == DISPLACEMENT and event.attachment_state == "grounded":
        return "grounded"
    return "still"


def _velocity_measured(track, latest: int) -> bool:
    """Whether ``track`` holds another sample within :data:`MEASURED_WINDOW` before its
    sample ``latest`` (the latest by ``t_k``), so that its velocity is measured."""
    if latest < 1:
        return False
    times = np.asarray(track.times, dtype=float)
    return bool(times[latest] - times[latest - 1] <= MEASURED_WINDOW + 1e-9)


def _seen_moving_unmeasured(track, latest: int) -> bool:
    """Whether ``track``'s velocity is not measured at its sample ``latest``
    (:func:`_velocity_measured`) while its last two samples by then lie more than
    :data:`STILL_DISTANCE` apart in the plane: the object was seen moving, and how fast is
    unknown. In the plane, as a still forecast is judged: a partial view biases the centroid
    mostly upward (a standing target glimpsed after a gap sat 0.07 m from its previous sample
    in 3-D, 0.03 m in the plane)."""
    if latest < 1 or _velocity_measured(track, latest):
        return False
    planar = np.asarray(track.centroids, dtype=float)[:, :2]
    return bool(np.linalg.norm(planar[latest] - planar[latest - 1]) > STILL_DISTANCE)


def _lost(track, t_k: float) -> bool:
    """Whether ``track``'s latest sample by ``t_k`` is older than :data:`LOST_AGE` and was
    moving (:data:`LOST_SPEED`)."""
    velocity = np.asarray(track.velocity, dtype=float)
    moving = bool(np.all(np.isfinite(velocity))) and float(np.linalg.norm(velocity)) >= LOST_SPEED
    return moving and sample_age(track, t_k) > LOST_AGE + 1e-9


def class_key(object_id: str, event_class: str) -> str:
    """The index-set object key of ``object_id`` in ``event_class`` (``"ball@moving"``)."""
    if event_class not in EVENT_CLASSES:
        raise CalibrationError(f"unknown event class {event_class!r}; choose from {EVENT_CLASSES}")
    return f"{object_id}{CLASS_SEPARATOR}{event_class}"


def class_keys(object_ids: Sequence[str]) -> tuple[str, ...]:
    """Every :func:`class_key` of ``object_ids``, object by object, classes in
    :data:`EVENT_CLASSES` order."""
    return tuple(class_key(i, c) for i in object_ids for c in EVENT_CLASSES)


def split_by_class(errors: np.ndarray, classes: np.ndarray) -> np.ndarray:
    """Error entries of a class-split index set (:func:`class_keys` order).

    ``errors`` (N, n_obj, n_obs, n_fut) [m] and ``classes`` (N, n_obj, n_obs), the index into
    :data:`EVENT_CLASSES` of each answer's class (:func:`event_class`). Entry
    ``(c, j·n_cls + k, o, f)`` is the error where answer (c, j, o) had class k, and NaN (no
    claim: the answer was of the other class) elsewhere.
    """
    errors = np.asarray(errors, dtype=float)
    classes = np.asarray(classes)
    if errors.ndim != 4 or classes.shape != errors.shape[:3]:
        raise CalibrationError(
            f"errors (N, n_obj, n_obs, n_fut) and classes (N, n_obj, n_obs) do not fit: "
            f"{errors.shape}, {classes.shape}"
        )
    n, n_obj, n_obs, n_fut = errors.shape
    n_cls = len(EVENT_CLASSES)
    if classes.size and (classes.min() < 0 or classes.max() >= n_cls):
        raise CalibrationError(f"classes must index EVENT_CLASSES (0 … {n_cls - 1})")
    out = np.full((n, n_obj, n_cls, n_obs, n_fut), np.nan)
    for k in range(n_cls):
        out[:, :, k] = np.where((classes == k)[..., None], errors, np.nan)
    return out.reshape(n, n_obj * n_cls, n_obs, n_fut)


# ----------------------------------------------------------------------------- scores


def position_errors(
    predicted_xy: np.ndarray,
    has_disk: np.ndarray,
    true_xy: np.ndarray,
    true_low: np.ndarray,
) -> np.ndarray:
    """One trajectory's error entries ``‖p − p̂‖`` [m], elementwise over index entries.

    ``predicted_xy`` (…, 2) mean predictions (NaN: missing), ``has_disk`` (…) whether the
    occupancy puts a disk there (:func:`~pss_drake.motion.disk_nodes` of the forecast's low
    mask), ``true_xy`` (…, 2) and ``true_low`` (…) the object's true planar centre and whether
    its lowest point is in the robot's plane.

    Where the true object is above the robot nothing needs to be covered: 0. Where it is low
    but the prediction has no disk there (it said the object would still be up) or no
    prediction: +∞, since no radius covers it. Otherwise the planar distance.
    """
    predicted_xy = np.asarray(predicted_xy, dtype=float)
    true_xy = np.asarray(true_xy, dtype=float)
    distance = np.linalg.norm(true_xy - predicted_xy, axis=-1)
    missing = ~np.asarray(has_disk, dtype=bool) | ~np.isfinite(distance)
    errors = np.where(missing, np.inf, distance)
    return np.where(np.asarray(true_low, dtype=bool), errors, 0.0)


def _as_index_array(errors: np.ndarray, shape: tuple[int, ...], what: str) -> np.ndarray:
    errors = np.asarray(errors, dtype=float)
    if errors.ndim < 1 or errors.shape[1:] != tuple(shape):
        raise CalibrationError(f"{what} must have shape (N, *{tuple(shape)}), got {errors.shape}")
    if np.any(errors < 0.0):
        raise CalibrationError(f"{what} contains negative errors; errors are distances")
    return errors


def _in_set(mask: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray:
    """The (n_obj, n_obs, n_fut) membership of an index set's (n_obs, n_fut) ``mask``."""
    if mask is None:
        return np.ones(shape, dtype=bool)
    mask = np.asarray(mask, dtype=bool)
    if len(shape) != 3 or mask.shape != shape[1:]:
        raise CalibrationError(f"mask {mask.shape} does not fit an index shape {shape}")
    return np.broadcast_to(mask[None], shape)


def _stand_in_rows(
    empty: np.ndarray, groups: Sequence[str] | None, sparse: np.ndarray | None = None
) -> list[np.ndarray]:
    """For each row (n_rows,) the rows whose sigma an empty or ``sparse`` one takes: the
    well-supported rows (neither empty nor sparse) of its group, or with none (or no
    ``groups``) every well-supported row; with none at all, every non-empty row."""
    sparse = empty if sparse is None else (np.asarray(sparse, dtype=bool) | empty)
    labels = np.asarray(groups if groups is not None else [""] * empty.size)
    if labels.shape != empty.shape:
        raise CalibrationError(f"{labels.size} row groups for {empty.size} rows")
    donors = ~sparse if np.any(~sparse) else ~empty
    out = []
    for label in labels:
        same = np.flatnonzero((labels == label) & donors)
        out.append(same if same.size else np.flatnonzero(donors))
    return out


def _widen_rows(table: np.ndarray, rows: np.ndarray, stand_in: list[np.ndarray]) -> np.ndarray:
    """``table`` (n_rows, ...) with each of ``rows`` raised, entry by entry, to the largest of
    its stand-in rows (:func:`_stand_in_rows`); an empty row's own entries are -inf."""
    out = np.array(table, dtype=float, copy=True)
    for i in np.flatnonzero(rows):
        out[i] = np.maximum(table[i], table[stand_in[i]].max(axis=0))
    return out


def row_support(train_errors: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """How many training trajectories have a finite error in each row of the index set
    (n_rows,): the evidence behind the row's sigma."""
    errors = np.asarray(train_errors, dtype=float)
    finite = np.isfinite(errors)
    if mask is not None:
        finite = finite & _in_set(mask, errors.shape[1:])[None]
    return finite.reshape(errors.shape[0], errors.shape[1], -1).any(axis=2).sum(axis=0)


def row_groups(index_set: IndexSet) -> tuple[str, ...] | None:
    """The event class of each row of a class-split index set (None for one not split): an
    empty row takes the sigma of its class's other rows (:func:`sigma_table`)."""
    if not index_set.class_split:
        return None
    return tuple(key.split(CLASS_SEPARATOR, 1)[1] for key in index_set.object_ids)


def sigma_table(
    train_errors: np.ndarray,
    mask: np.ndarray | None = None,
    pooling: str = "index",
    groups: Sequence[str] | None = None,
    min_support: int = 0,
) -> np.ndarray:
    """sigma per index: the largest finite training error, floored at :data:`SIGMA_FLOOR`.

    ``pooling`` (:data:`SIGMA_POOLINGS`): ``"index"`` (the paper) takes the largest at each
    index entry; ``"row"`` the largest over all entries of the entry's row (an object, or an
    object and event class), the same for all its observation and future times (a row
    without any finite training entry gets the largest of the other rows);
    ``"observation"`` the largest over the future times of the entry's row and observation
    time (an observation time without any gets the row's largest, a row without any the
    largest of the other rows); ``"lead"`` the largest over the observation times of the
    entry's row and future time, made non-decreasing in the future time (a forecast further
    ahead is never given a smaller margin; a future time without any gets the one before it,
    one before the first with any the row's largest; a row without any the largest of the
    other rows).

    ``train_errors`` (N_train, *index_shape) [m]. Non-finite entries (missing predictions) are
    left out. ``mask`` (:attr:`IndexSet.mask`) marks the (t_k, s) in the set; an entry outside
    it, or inside it without any finite training error (every training trajectory left it
    uncovered), gets the largest sigma of the same object and future time (else of the
    object), a conservative extension; a row without any gets, entry by entry, the largest
    of the other rows. With ``groups`` (a label per row: :func:`row_groups`, the event class)
    an empty row takes the largest of the other rows *of its group* (any row where its group
    has none): no training answer filed a fallen block2 as grounded, and the largest of all
    rows gave it the moving target's 6.9 m where the other blocks' grounded rows say 0.3-0.4 m.
    With ``min_support`` a row that fewer training trajectories than that have an entry of
    (:func:`row_support`) takes the larger of its own sigma and its stand-in's, entry by
    entry (the stand-in drawn from the rows with enough support): the largest of a handful of
    errors underestimates the row's spread, and a calibration trajectory that errs there by
    more sets the scores' tail (0: only empty rows take a stand-in, the earlier rule). Any
    such rule is a fixed function of the training set, so the guarantee holds. Raises
    :class:`CalibrationError` if an index has no finite training error and there is no mask,
    or no row has one anywhere in the set.
    """
    if pooling not in SIGMA_POOLINGS:
        raise CalibrationError(f"unknown sigma pooling {pooling!r}; choose from {SIGMA_POOLINGS}")
    errors = np.asarray(train_errors, dtype=float)
    if errors.ndim < 2 or errors.shape[0] == 0:
        raise CalibrationError(
            f"train_errors must be (N_train >= 1, *index_shape), got {errors.shape}"
        )
    if min_support < 0:
        raise CalibrationError(f"min_support must be >= 0, got {min_support}")
    inside = _in_set(mask, errors.shape[1:]) if mask is not None else None
    errors = _as_index_array(errors, errors.shape[1:], "train_errors")
    finite = np.isfinite(errors)
    support = row_support(errors, mask)
    sparse = (support > 0) & (support < min_support)  # an empty row is not sparse
    seen = finite.any(axis=0)
    if inside is None and not np.all(seen):
        n_bad = int(np.count_nonzero(~seen))
        raise CalibrationError(
            f"{n_bad} index entries have no finite training error (every training trajectory "
            "missed them); add training trajectories or shrink the index set"
        )
    if pooling in ("row", "observation", "lead"):
        inside_row = inside if inside is not None else np.ones(errors.shape[1:], dtype=bool)
        rows = np.where(finite & inside_row[None], errors, -np.inf)
        largest = rows.reshape(errors.shape[0], errors.shape[1], -1).max(axis=(0, 2))
        if not np.any(np.isfinite(largest)):
            raise CalibrationError(
                "no index-set row has a finite training error; add training trajectories"
            )
        # A row no training trajectory has an entry of (an object never predicted to move):
        # the largest sigma of its group's rows (or of any row), a conservative extension.
        # A row only a few had an entry of: the larger of its own and that extension.
        empty_rows = ~np.isfinite(largest)
        stand_in = _stand_in_rows(empty_rows, groups, sparse)
        largest = _widen_rows(largest, empty_rows | sparse, stand_in)
        shape = (errors.shape[1],) + (1,) * (errors.ndim - 2)
        if pooling in ("observation", "lead") and errors.ndim != 4:
            raise CalibrationError(
                f"{pooling} pooling needs (N, object, observation, future) errors, got"
                f" {errors.shape}"
            )
        if pooling == "lead":
            # Per row and future time, then a running maximum along the future times; a
            # future time without any (before the first with one): the row's largest.
            per_lead = np.maximum.accumulate(rows.max(axis=(0, 2)), axis=1)
            per_lead = np.where(np.isfinite(per_lead), per_lead, largest[:, None])
            per_lead = np.maximum.accumulate(_widen_rows(per_lead, sparse, stand_in), axis=1)
            return np.broadcast_to(
                np.maximum(per_lead, SIGMA_FLOOR)[:, None, :], errors.shape[1:]
            ).copy()
        if pooling == "observation":
            # Per row and observation time; an observation time without any: the row's.
            per_obs = rows.max(axis=(0, 3))
            per_obs = _widen_rows(
                np.where(np.isfinite(per_obs), per_obs, largest[:, None]), sparse, stand_in
            )
            return np.broadcast_to(
                np.maximum(per_obs, SIGMA_FLOOR)[..., None], errors.shape[1:]
            ).copy()
        return np.broadcast_to(
            np.maximum(largest, SIGMA_FLOOR).reshape(shape), errors.shape[1:]
        ).copy()
    sigma = np.maximum(np.where(finite, errors, -np.inf).max(axis=0), SIGMA_FLOOR)
    if inside is None:
        return sigma
    known = inside & seen
    empty = ~known.any(axis=(1, 2))
    if np.all(empty):
        raise CalibrationError(
            "no index-set row has a finite training error anywhere in the index set; add "
            "training trajectories"
        )
    column = np.where(known, sigma, -np.inf).max(axis=1, keepdims=True)  # (n_obj, 1, n_fut)
    whole = np.where(known, sigma, -np.inf).max(axis=(1, 2), keepdims=True)
    extension = np.where(np.isfinite(column), column, whole)
    sigma = np.where(known, sigma, np.broadcast_to(extension, sigma.shape))
    # A row no training trajectory has an entry of (a class no answer of that object had):
    # at each entry the largest sigma of its group's rows (or of any row), a conservative
    # extension.
    # A row only a few had an entry of: entry by entry the larger of its own and that.
    stand_in = _stand_in_rows(empty, groups, sparse)
    sigma[empty] = -np.inf
    return _widen_rows(sigma, empty | sparse, stand_in)


def normalised_errors(
    cal_errors: np.ndarray, sigma: np.ndarray, mask: np.ndarray | None = None
) -> np.ndarray:
    """``error / sigma`` at every entry (N, *sigma.shape): 0 for no entry (NaN) and outside
    ``mask`` (:attr:`IndexSet.mask`), +∞ for a missing prediction (+inf). :func:`scores` is
    its largest per trajectory."""
    sigma = np.asarray(sigma, dtype=float)
    inside = _in_set(mask, sigma.shape)
    errors = _as_index_array(cal_errors, sigma.shape, "cal_errors")
    ratio = np.where(np.isnan(errors), 0.0, np.where(np.isinf(errors), np.inf, errors / sigma))
    return np.where(inside[None], ratio, 0.0)


def scores(cal_errors: np.ndarray, sigma: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """``R_c = max over the index set of error / sigma`` (N,); +∞ where any entry is missing.

    ``cal_errors`` (N, *sigma.shape) [m], +inf for a missing prediction, NaN for no entry;
    ``sigma`` (*index_shape) [m]; ``mask`` (:attr:`IndexSet.mask`): entries outside the set
    are ignored.
    """
    ratio = normalised_errors(cal_errors, sigma, mask)
    return ratio.reshape(ratio.shape[0], -1).max(axis=1, initial=0.0)


def _rank(n: int, delta: float) -> int:
    """⌈(n+1)(1−δ)⌉, with the product rounded to 1e-9 so exact integers stay exact."""
    return math.ceil(round((n + 1) * (1.0 - delta), 9))


def q_hat(scores: np.ndarray, delta: float = DELTA) -> float:
    """The ⌈(N+1)(1−δ)⌉-th smallest of ``{R_1 … R_N, +∞}``: +∞ when N < (1−δ)/δ."""
    if not 0.0 < delta < 1.0:
        raise CalibrationError(f"delta must be in (0, 1), got {delta}")
    values = np.asarray(scores, dtype=float).ravel()
    if np.any(np.isnan(values)):
        raise CalibrationError("scores contain NaN; a missing prediction scores +inf")
    augmented = np.sort(np.append(values, np.inf))
    return float(augmented[max(_rank(values.size, delta), 1) - 1])


@dataclass(frozen=True)
class Coverage:
    """Empirical joint coverage on held-out trajectories with a Clopper–Pearson interval."""

    n: int
    covered: int
    rate: float
    lower: float
    upper: float
    confidence: float


def clopper_pearson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact binomial interval for a rate from ``k`` successes in ``n`` trials."""
    alpha = 1.0 - confidence
    lower = 0.0 if k == 0 else float(stats.beta.ppf(alpha / 2, k, n - k + 1))
    upper = 1.0 if k == n else float(stats.beta.ppf(1 - alpha / 2, k + 1, n - k))
    return lower, upper


def empirical_coverage(
    test_errors: np.ndarray,
    sigma: np.ndarray,
    q_hat: float,
    confidence: float = 0.95,
    mask: np.ndarray | None = None,
) -> Coverage:
    """Fraction of test trajectories within ``q_hat·sigma`` at every index (score ≤ q_hat)."""
    return coverage_of_scores(scores(test_errors, sigma, mask), q_hat, confidence)


def coverage_of_counts(covered: int, n: int, confidence: float = 0.95) -> Coverage:
    """``covered`` of ``n`` test trajectories covered, with a Clopper–Pearson interval."""
    if n == 0:
        raise CalibrationError("empirical coverage needs at least one test trajectory")
    lower, upper = clopper_pearson(covered, n, confidence)
    return Coverage(int(n), int(covered), covered / n, lower, upper, confidence)


def coverage_of_scores(r: np.ndarray, q_hat: float, confidence: float = 0.95) -> Coverage:
    """Fraction of test scores ``r`` at most ``q_hat``, with a Clopper–Pearson interval."""
    r = np.asarray(r, dtype=float).ravel()
    return coverage_of_counts(int(np.count_nonzero(r <= q_hat)), r.size, confidence)


# ----------------------------------------------------------------------------- calibration


def _creation_info() -> dict[str, str]:
    return {
        "utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "pss_drake": __version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }


@dataclass(frozen=True, eq=False)
class Calibration:
    """A conformal calibration: sigma per index, the calibration scores and q_hat.

    - ``index_set``: the :class:`IndexSet`.
    - ``sigma``: (n_obj, n_obs, n_fut) normalisers [m], finite and ≥ :data:`SIGMA_FLOOR`.
    - ``scores``: (N_cal,) calibration scores ``R_c`` (+∞ allowed).
    - ``q_hat``: the conformal quantile (must match ``scores`` and ``delta``).
    - ``settings``: what produced it (scenario, predictor, seeds, …), JSON-serialisable.
    - ``created``: when and with which versions.
    """

    index_set: IndexSet
    sigma: np.ndarray
    scores: np.ndarray
    q_hat: float
    delta: float
    n_train: int
    settings: Mapping[str, Any] = field(default_factory=dict)
    created: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        sigma = np.asarray(self.sigma, dtype=float)
        if sigma.shape != self.index_set.shape:
            raise CalibrationError(
                f"sigma has shape {sigma.shape}, the index set {self.index_set.shape} "
                "(objects, observation times, future times)"
            )
        if not np.all(np.isfinite(sigma)) or np.any(sigma < SIGMA_FLOOR):
            raise CalibrationError(f"sigma must be finite and >= {SIGMA_FLOOR} m everywhere")
        r = np.asarray(self.scores, dtype=float)
        if r.ndim != 1 or np.any(np.isnan(r)) or np.any(r < 0.0):
            raise CalibrationError("scores must be a 1-D list of non-negative numbers or +inf")
        if self.n_train < 1:
            raise CalibrationError(f"n_train must be >= 1, got {self.n_train}")
        expected = q_hat(r, self.delta)
        if float(self.q_hat) != expected:
            raise CalibrationError(
                f"q_hat {self.q_hat} does not match the scores and delta={self.delta} "
                f"(the order statistic is {expected})"
            )
        for a in (sigma, r):
            a.setflags(write=False)
        object.__setattr__(self, "sigma", sigma)
        object.__setattr__(self, "scores", r)
        object.__setattr__(self, "q_hat", float(self.q_hat))
        object.__setattr__(self, "n_train", int(self.n_train))
        object.__setattr__(self, "settings", dict(self.settings))
        object.__setattr__(self, "created", dict(self.created))

    @property
    def n_cal(self) -> int:
        return self.scores.size

    def rho(
        self, object_id: str, t_k: float, s: np.ndarray, event_class: str | None = None
    ) -> np.ndarray:
        """Conformal radius ``ρ = q_hat·sigma`` (n_t,) [m] at future times ``s`` after ``t_k``
        (lookup as :func:`sigma_lookup`; raises :class:`CalibrationError` where none exists).
        A class-split calibration (:attr:`IndexSet.class_split`) needs the answer's
        ``event_class`` (:func:`event_class`); one that is not split ignores it."""
        if not math.isfinite(self.q_hat):
            raise CalibrationError("q_hat is +inf: no finite radius is calibrated")
        key = object_id
        if self.index_set.class_split:
            if event_class is None:
                raise CalibrationError(
                    "this calibration's sigma depends on the answer's event class; pass it"
                )
            key = class_key(object_id, event_class)
        return self.q_hat * sigma_lookup(self.index_set, self.sigma, key, t_k, s)


def calibrate(
    train_errors: np.ndarray,
    cal_errors: np.ndarray,
    index_set: IndexSet,
    *,
    delta: float = DELTA,
    settings: Mapping[str, Any] | None = None,
) -> Calibration:
    """sigma from the training errors, scores of the calibration errors, and q_hat.

    ``train_errors`` (N_train, *index_set.shape), ``cal_errors`` (N_cal, *index_set.shape) [m].
    """
    train = _as_index_array(train_errors, index_set.shape, "train_errors")
    sigma = sigma_table(train, index_set.mask, groups=row_groups(index_set))
    r = scores(cal_errors, sigma, index_set.mask)
    return Calibration(
        index_set=index_set,
        sigma=sigma,
        scores=r,
        q_hat=q_hat(r, delta),
        delta=delta,
        n_train=train.shape[0],
        settings=dict(settings or {}),
        created=_creation_info(),
    )


@dataclass(frozen=True, eq=False)
class CalibrationSet:
    """Several index sets (``parts``, e.g. one per scenario), calibrated with one joint q_hat
    or with a q_hat per part.

    - ``index_sets`` / ``sigma``: per part its :class:`IndexSet` and sigma table [m].
    - ``scores``: per part the scores of its calibration trajectories (each trajectory
      belongs to one part).
    - ``quantile`` (:data:`QUANTILES`): ``"joint"``, one q_hat of all the scores (coverage
      over the mixture of parts the trajectories were drawn from); ``"part"``, each part's
      q_hat from its own scores (split conformal within each part, Mondrian by part: the
      coverage holds part by part, so a hard part does not spend the others' δ).
    - ``q_hat``: the joint q_hat, or with ``quantile="part"`` the largest part's
      (:attr:`q_hats` has each part's).
    - ``n_train``: per part the training trajectories its sigma came from.
    """

    index_sets: Mapping[str, IndexSet]
    sigma: Mapping[str, np.ndarray]
    scores: Mapping[str, np.ndarray]
    q_hat: float
    delta: float
    n_train: Mapping[str, int]
    settings: Mapping[str, Any] = field(default_factory=dict)
    created: Mapping[str, Any] = field(default_factory=dict)
    quantile: str = "joint"

    def __post_init__(self) -> None:
        names = tuple(self.index_sets)
        if not names:
            raise CalibrationError("a calibration set needs at least one part")
        for what, table in (("sigma", self.sigma), ("scores", self.scores)):
            if tuple(table) != names:
                raise CalibrationError(f"{what} has parts {tuple(table)}, the index sets {names}")
        if set(self.n_train) != set(names):
            raise CalibrationError(f"n_train has parts {tuple(self.n_train)}, expected {names}")
        if self.quantile not in QUANTILES:
            raise CalibrationError(f"unknown quantile {self.quantile!r}; choose from {QUANTILES}")
        joint = self.quantile == "joint"
        parts = {}
        for name in names:
            # Validates each part's sigma, scores and q_hat (joint: against all the scores).
            r = self.all_scores() if joint else np.asarray(self.scores[name], dtype=float)
            parts[name] = Calibration(
                index_set=self.index_sets[name],
                sigma=self.sigma[name],
                scores=r,
                q_hat=self.q_hat if joint else q_hat(r, self.delta),
                delta=self.delta,
                n_train=int(self.n_train[name]),
                settings={**self.settings, "part": name},
                created=self.created,
            )
        largest = max(p.q_hat for p in parts.values())
        if not joint and float(self.q_hat) != largest:
            raise CalibrationError(
                f"q_hat {self.q_hat} is not the largest part q_hat ({largest}) of the scores"
            )
        object.__setattr__(self, "_parts", parts)
        object.__setattr__(self, "q_hat", float(self.q_hat))

    def all_scores(self) -> np.ndarray:
        """Every calibration score, part after part (N_cal,)."""
        return np.concatenate([np.asarray(self.scores[k], dtype=float) for k in self.index_sets])

    @property
    def parts(self) -> tuple[str, ...]:
        return tuple(self.index_sets)

    @property
    def n_cal(self) -> int:
        return self.all_scores().size

    @property
    def q_hats(self) -> dict[str, float]:
        """Each part's q_hat (all the same, ``q_hat``, for a joint calibration)."""
        return {name: self._parts[name].q_hat for name in self.parts}

    def part(self, name: str) -> Calibration:
        """One part's :class:`Calibration`: its sigma, and the joint scores and q_hat or, with
        ``quantile="part"``, its own."""
        if name not in self._parts:
            raise CalibrationError(f"no calibrated part {name!r}; the set has {self.parts}")
        return self._parts[name]


def calibrate_set(
    train_errors: Mapping[str, np.ndarray],
    cal_errors: Mapping[str, np.ndarray],
    index_sets: Mapping[str, IndexSet],
    *,
    delta: float = DELTA,
    settings: Mapping[str, Any] | None = None,
    pooling: str = "index",
    quantile: str = "joint",
    min_support: int = 0,
) -> CalibrationSet:
    """sigma per part from its training errors (:func:`sigma_table` with ``pooling`` and
    ``min_support``), the scores of each part's calibration trajectories on its own index
    set, and one q_hat of all the scores or, with ``quantile="part"``, one per part
    (:class:`CalibrationSet`).

    ``train_errors[name]`` (N_train_k, *index_sets[name].shape), ``cal_errors[name]``
    (N_cal_k, …) [m]; a part may have no calibration trajectories (an empty array)."""
    sigma, r, n_train = {}, {}, {}
    for name, index_set in index_sets.items():
        if name not in train_errors or name not in cal_errors:
            raise CalibrationError(f"part {name!r} has no training or calibration errors")
        train = _as_index_array(train_errors[name], index_set.shape, f"train_errors[{name!r}]")
        sigma[name] = sigma_table(
            train, index_set.mask, pooling, row_groups(index_set), min_support=min_support
        )
        cal = np.asarray(cal_errors[name], dtype=float).reshape(-1, *index_set.shape)
        r[name] = scores(cal, sigma[name], index_set.mask)
        n_train[name] = train.shape[0]
    # (CalibrationSet checks the quantile's name, and each part's q_hat against the scores.)
    if quantile == "joint":
        q = q_hat(np.concatenate(list(r.values())), delta)
    else:
        q = max(q_hat(part, delta) for part in r.values())
    return CalibrationSet(
        index_sets=dict(index_sets),
        sigma=sigma,
        scores=r,
        q_hat=q,
        delta=delta,
        n_train=n_train,
        settings={
            "sigma_pooling": pooling,
            "sigma_min_support": min_support,
            "quantile": quantile,
            **dict(settings or {}),
        },
        created=_creation_info(),
        quantile=quantile,
    )


def as_set(cal: Calibration | CalibrationSet, name: str = "default") -> CalibrationSet:
    """A single :class:`Calibration` as a one-part set named ``name``."""
    if isinstance(cal, CalibrationSet):
        return cal
    return CalibrationSet(
        index_sets={name: cal.index_set},
        sigma={name: cal.sigma},
        scores={name: cal.scores},
        q_hat=cal.q_hat,
        delta=cal.delta,
        n_train={name: cal.n_train},
        settings=dict(cal.settings),
        created=dict(cal.created),
        quantile="joint",
    )


def _encode(value: float) -> float | str:
    return _INF if value == np.inf else float(value)


def _decode(value: Any, what: str) -> float:
    if value == _INF:
        return math.inf
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise CalibrationError(f"{what}: expected a finite number or {_INF!r}, got {value!r}")
    return float(value)


def calibration_to_dict(cal: Calibration | CalibrationSet) -> dict[str, Any]:
    """The JSON document of a calibration set (see :func:`save_calibration`)."""
    cal = as_set(cal)
    return {
        "schema": CALIBRATION_SCHEMA,
        "version": CALIBRATION_VERSION,
        "created": dict(cal.created),
        "settings": dict(cal.settings),
        "delta": cal.delta,
        "n_cal": cal.n_cal,
        "quantile": cal.quantile,
        "q_hat": _encode(cal.q_hat),
        "parts": {
            name: {
                "n_train": int(cal.n_train[name]),
                "index_set": cal.index_sets[name].to_dict(),
                "sigma": np.asarray(cal.sigma[name]).tolist(),
                "scores": [_encode(r) for r in cal.scores[name]],
            }
            for name in cal.parts
        },
    }


def _read_part(name: str, raw: Any, source: str, redo: str) -> tuple[IndexSet, np.ndarray, Any]:
    where = f"{source}: part {name!r}"
    if not isinstance(raw, Mapping):
        raise CalibrationError(f"{where}: expected an object")
    missing = [k for k in ("n_train", "index_set", "sigma", "scores") if k not in raw]
    if missing:
        raise CalibrationError(f"{where}: missing fields {missing}; {redo}")
    try:
        index = raw["index_set"]
        index_set = IndexSet(
            tuple(index["object_ids"]),
            index["observation_times"],
            index["future_times"],
            index.get("horizon"),
        )
        sigma = np.asarray(raw["sigma"], dtype=float)
    except (KeyError, TypeError, ValueError) as error:
        raise CalibrationError(f"{where}: malformed index set or sigma ({error}); {redo}") from None
    if sigma.shape != index_set.shape:
        raise CalibrationError(
            f"{where}: sigma has shape {sigma.shape} but the index set is {index_set.shape}; {redo}"
        )
    if not np.all(np.isfinite(sigma)):
        raise CalibrationError(f"{where}: sigma contains non-finite values; {redo}")
    if not isinstance(raw["scores"], list):
        raise CalibrationError(f"{where}: scores must be a list")
    r = np.array([_decode(v, f"{where}: scores[{i}]") for i, v in enumerate(raw["scores"])])
    n_train = raw["n_train"]
    if isinstance(n_train, bool) or not isinstance(n_train, int):
        raise CalibrationError(f"{where}: n_train must be an integer, got {n_train!r}")
    return index_set, sigma, (r, n_train)


def calibration_from_dict(raw: Any, source: str = "calibration") -> CalibrationSet:
    """Validate a calibration document; raises :class:`CalibrationError` saying what is wrong."""
    redo = "recalibrate with `pss-drake calibrate`"
    if not isinstance(raw, Mapping):
        raise CalibrationError(f"{source}: expected a JSON object")
    if raw.get("schema") != CALIBRATION_SCHEMA:
        raise CalibrationError(
            f"{source}: not a calibration file (schema {raw.get('schema')!r}, "
            f"expected {CALIBRATION_SCHEMA!r})"
        )
    if raw.get("version") != CALIBRATION_VERSION:
        raise CalibrationError(
            f"{source}: calibration file version {raw.get('version')!r}, this code reads "
            f"version {CALIBRATION_VERSION}; {redo}"
        )
    required = ("created", "settings", "delta", "n_cal", "quantile", "q_hat", "parts")
    missing = [k for k in required if k not in raw]
    if missing:
        raise CalibrationError(f"{source}: missing fields {missing}; {redo}")
    if not isinstance(raw["parts"], Mapping) or not raw["parts"]:
        raise CalibrationError(f"{source}: parts must be a non-empty object; {redo}")
    index_sets, sigma, scores_, n_train = {}, {}, {}, {}
    for name, part in raw["parts"].items():
        index_sets[name], sigma[name], (scores_[name], n_train[name]) = _read_part(
            name, part, source, redo
        )
    n_cal = sum(r.size for r in scores_.values())
    if raw["n_cal"] != n_cal:
        raise CalibrationError(f"{source}: n_cal is {raw['n_cal']} but {n_cal} scores are stored")
    try:
        return CalibrationSet(
            index_sets=index_sets,
            sigma=sigma,
            scores=scores_,
            q_hat=_decode(raw["q_hat"], f"{source}: q_hat"),
            delta=_decode(raw["delta"], f"{source}: delta"),
            n_train=n_train,
            settings=raw["settings"],
            created=raw["created"],
            quantile=raw["quantile"],
        )
    except CalibrationError as error:
        raise CalibrationError(f"{source}: {error}; {redo}") from None


def save_calibration(path: str | Path, cal: Calibration | CalibrationSet) -> Path:
    """Write a calibration set (or one calibration, as a one-part set) as a versioned JSON
    file (+∞ written as ``"inf"``); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(calibration_to_dict(cal), allow_nan=False)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)
    return path


def load_calibration(path: str | Path) -> CalibrationSet:
    """Read and validate a calibration file (schema, version, shapes, finite sigma, q_hat)."""
    path = Path(path)
    return calibration_from_text(path.read_text(), str(path))


def calibration_from_text(text: str, source: str = "calibration") -> CalibrationSet:
    """Parse and validate a calibration document (see :func:`load_calibration`)."""
    try:
        raw = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as error:
        raise CalibrationError(f"{source}: not valid JSON ({error})") from None
    except _NonFinite as error:
        raise CalibrationError(f"{source}: {error}; non-finite numbers are not allowed") from None
    return calibration_from_dict(raw, source)


def shipped_calibration() -> CalibrationSet:
    """The calibration shipped with the package (:data:`SHIPPED_CALIBRATION`)."""
    from importlib.resources import files

    resource = files("pss_drake.models").joinpath(SHIPPED_CALIBRATION)
    if not resource.is_file():
        raise CalibrationError(
            f"no shipped calibration ({SHIPPED_CALIBRATION} in pss_drake.models); make one "
            "with `pss-drake calibrate --out models/calibration.json`"
        )
    return calibration_from_text(resource.read_text(), f"pss_drake.models/{SHIPPED_CALIBRATION}")


class _NonFinite(ValueError):
    pass


def _reject_constant(name: str) -> float:
    raise _NonFinite(f"the file contains {name}")


# ----------------------------------------------------------------------------- occupancy


def occupancy_nodes(
    prediction: EventPrediction, object_ids: Sequence[str], config: MotionConfig
) -> np.ndarray | None:
    """The future times after ``t_k`` the occupancy of ``prediction`` has nodes at (s, ``0``
    first): the union of the objects' native future times
    (:func:`~pss_drake.motion.native_future_times`); None when an object has no event."""
    grids = [native_future_times(e, config) for e in prediction.events if e.object_id in object_ids]
    if len(grids) < len(object_ids):
        return None
    if not grids:
        return np.zeros(1)
    return np.unique(np.round(np.concatenate(grids), TIME_DECIMALS))


def answer_classes(
    prediction: EventPrediction,
    tracks: Tracks,
    inventory: Sequence[SceneObject],
    forecasts: Sequence | None = None,
    region: Region | None = None,
    config: MotionConfig | None = None,
) -> list[str]:
    """:func:`answer_class` of every inventory object, ``away`` where the forecasts keep it
    out of ``region`` (:func:`away_from`). ``forecasts`` None: forecast at the occupancy's
    nodes (:func:`occupancy_nodes`; only needed with a ``region``). Raises ``KeyError``,
    :class:`~pss_drake.motion.ForecastError` as those do."""
    ids = tuple(o.object_id for o in inventory)
    if region is not None and forecasts is None:
        config = config if config is not None else MotionConfig()
        s = occupancy_nodes(prediction, ids, config)
        if s is None:
            raise KeyError(f"an object of {ids} has no event")
        forecasts = forecast(prediction, tracks, inventory, config, future_times=s)
    away = away_from(forecasts, inventory, region)
    return [
        answer_class(prediction, tracks, j, away=bool(a)) for j, a in zip(ids, away, strict=True)
    ]


def predicted_occupancy(
    prediction: EventPrediction,
    tracks: Tracks,
    inventory: Sequence[SceneObject],
    calibration: Calibration | None = None,
    config: MotionConfig | None = None,
    region: Region | None = None,
) -> Occupancy:
    """The predicted occupancy: per inventory object, disks ``r_j + d_j + ρ_j`` about the mean.

    Nodes: the union of the objects' native future times (:func:`native_future_times`) after
    ``t_k``, ``t_k`` itself first; ``config`` None is :class:`MotionConfig`'s defaults.
    ``calibration`` None gives no conformal margin (ρ = 0, the
    ``pss_no_conformal`` method). ``region`` is the workspace the calibration covers (an
    answer that keeps an object out of it is of class ``away``, :func:`answer_class`); None
    files no answer away. Nodes where the object is above the robot
    (:func:`~pss_drake.motion.disk_nodes` false) get radius 0 at :data:`PARKED_CENTER`.

    The whole plane when the prediction is invalid, an inventory object has no event, track or
    measured centre, q_hat is +∞, or the calibration has no sigma for an object or for ``t_k``
    (see :func:`sigma_lookup`).
    """
    config = config if config is not None else MotionConfig()
    ids = tuple(o.object_id for o in inventory)
    t_k = float(prediction.t_k)
    if not prediction.valid:
        return whole_plane(t_k, ids)
    if calibration is not None and not math.isfinite(calibration.q_hat):
        return whole_plane(t_k, ids)
    s = occupancy_nodes(prediction, ids, config)
    if s is None:
        return whole_plane(t_k, ids)
    if not ids:
        return Occupancy.empty(t_k)
    try:
        forecasts = forecast(prediction, tracks, inventory, config, future_times=s)
        rho = np.zeros((len(ids), s.size))
        # The classes are recorded without a calibration too (pss_no_conformal's occupancy
        # says which disks are of lost objects, for LookAtLost and the trace).
        classes = tuple(answer_classes(prediction, tracks, inventory, forecasts, region))
        if calibration is not None:
            rho = np.stack(
                [calibration.rho(j, t_k, s, c) for j, c in zip(ids, classes, strict=True)]
            )
    except (ForecastError, CalibrationError, KeyError):
        return whole_plane(t_k, ids)
    r_j = np.array([o.radius for o in inventory], dtype=float)
    mean = np.stack([f.mean_xy for f in forecasts])
    spread = np.stack([f.spread for f in forecasts])
    disk = disk_nodes(np.stack([f.low for f in forecasts]))
    centers = np.where(disk[..., None], mean, np.asarray(PARKED_CENTER))
    radii = np.where(disk, r_j[:, None] + spread + rho, 0.0)
    return Occupancy(centers, radii, t_k + s, t_k, object_ids=ids, classes=classes)
