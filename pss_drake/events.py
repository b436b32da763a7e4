"""The event schema: what a predictor says about each object, strictly validated.

Every predictor backend (world model, VLM, replay, oracle) returns an :class:`EventPrediction`:
per object of the inventory, its attachment state and either a *mechanism* with timing, in the
authors' convention: ``supported`` (a secure object that stays up), ``free_fall`` (falling now,
or with ``release_interval_s`` ``[a, b]`` a release at some time between a and b s after the
observation, then a fall) or ``rest`` (on the floor) or a *displacement forecast* (five ``[dt,
dx, dy, dz]`` rows at dt = 0.5 ... 2.5 s, displacements from the object's current centre).

Validation is strict: required fields, finite numbers, ranges, the dt grid, known object
ids, physically possible speeds. Anything invalid makes the whole prediction invalid, which
the occupancy turns into the whole plane, so the robot brakes. Raw model output goes
through :func:`parse_object_event`, which raises :class:`SchemaError` saying what was wrong.

Measured object motion flows as :class:`Tracks` (from the tracker to the predictor).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pss_drake.immutable import SharedOnCopy, read_only

ATTACHMENT_STATES = ("secure", "loose", "detached", "grounded", "uncertain")
"""Attachment states of an object (the paper's ceiling query)."""
MECHANISMS = ("supported", "free_fall", "rest")
"""Mechanisms with a motion model; ``displacement`` marks a direct forecast instead."""
DISPLACEMENT = "displacement"

RELEASE_WINDOW = 8.0
"""Release intervals lie in [0, 8] s after the observation (the forecast horizon)."""
DISPLACEMENT_DT = (0.5, 1.0, 1.5, 2.0, 2.5)
"""The dt grid of a displacement forecast, s after the observation."""
SAME_TIME = 1e-6
"""A track sample within this of ``t_k`` counts as taken at ``t_k`` [s] (frame times are
multiples of the camera's 0.05 s period up to rounding; a later sample is 0.05 s later)."""
MAX_SPEED = 8.0
"""A displacement forecast implying a faster move between knots is rejected, m/s."""
DT_TOLERANCE = 1e-6
"""Tolerance on the dt grid, s."""
MAX_DESCRIPTION = 500
"""Longest motion description kept, characters."""
MAX_HYPOTHESES = 32
"""Most displacement hypotheses one object's answer may give."""
MEAN_TOLERANCE = 0.01
"""The displacements of an answer with hypotheses must be their mean within this, m."""


class SchemaError(ValueError):
    """A predictor's answer does not fit the event schema."""


@dataclass(frozen=True, eq=False)
class ObjectEvent:
    """One object's predicted event.

    ``mechanism`` is one of :data:`MECHANISMS` or ``"displacement"``.
    ``release_interval`` ``(a, b)`` s after ``t_k`` (support loss) or None.
    ``displacements`` (5, 4) ``[dt, dx, dy, dz]`` rows for a displacement forecast, else None.
    ``hypotheses`` (H, 5, 4): the displacement hypotheses whose mean ``displacements`` is, if
    the predictor gave them (the occupancy then keeps their spread, as it keeps that of a
    mechanism's release times), else None.
    """

    object_id: str
    attachment_state: str
    mechanism: str
    release_interval: tuple[float, float] | None = None
    displacements: np.ndarray | None = None
    description: str = ""
    hypotheses: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class EventPrediction:
    """A predictor's answer at observation time ``t_k`` (s).

    ``valid`` False means the answer could not be used (``reason`` says why): the occupancy
    is then the whole plane. ``source`` names the backend (``world_model``, ``vlm``,
    ``replay``, ``oracle``).
    """

    t_k: float
    events: tuple[ObjectEvent, ...]
    valid: bool = True
    reason: str = ""
    source: str = ""

    @staticmethod
    def invalid(t_k: float, reason: str, source: str = "") -> EventPrediction:
        return EventPrediction(float(t_k), (), valid=False, reason=reason, source=source)

    def event(self, object_id: str) -> ObjectEvent:
        for e in self.events:
            if e.object_id == object_id:
                return e
        raise KeyError(object_id)


@dataclass(frozen=True, eq=False)
class ObjectTrack(SharedOnCopy):
    """Measured motion of one object.

    ``times`` (n,) s and ``centroids`` (n, 3) m: the recent samples (world frame);
    ``extent`` (3,) m: measured size; ``velocity`` (3,) m/s: least-squares fit over the
    window; ``seen``: whether the object was detected in the latest frame; ``last_seen``:
    time of the latest detection (NaN if never). A missed detection is not an absent object.
    The arrays are read-only copies, so a track is immutable and copying it returns it.
    """

    object_id: str
    times: np.ndarray
    centroids: np.ndarray
    extent: np.ndarray
    velocity: np.ndarray
    seen: bool
    last_seen: float

    def __post_init__(self) -> None:
        for name in ("times", "centroids", "extent", "velocity"):
            object.__setattr__(self, name, read_only(getattr(self, name), float))

    @property
    def centroid(self) -> np.ndarray:
        """The latest measured centroid (3,), NaN if never seen."""
        return self.centroids[-1] if self.centroids.shape[0] else np.full(3, np.nan)


@dataclass(frozen=True, eq=False)
class Tracks(SharedOnCopy):
    """All objects' tracks at time ``t`` (s)."""

    t: float
    tracks: tuple[ObjectTrack, ...] = field(default=())

    def __post_init__(self) -> None:
        object.__setattr__(self, "tracks", tuple(self.tracks))

    def get(self, object_id: str) -> ObjectTrack:
        for track in self.tracks:
            if track.object_id == object_id:
                return track
        raise KeyError(object_id)


def _finite(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise SchemaError(f"{what} must be a number, got {value!r}")
    number = float(value)
    if not math.isfinite(number):
        raise SchemaError(f"{what} must be finite, got {value!r}")
    return number


def _choice(raw: Mapping[str, Any], key: str, choices: Sequence[str], what: str) -> str:
    if key not in raw:
        raise SchemaError(f"{what}: missing field {key!r}")
    value = raw[key]
    if value not in choices:
        raise SchemaError(f"{what}: {key} must be one of {list(choices)}, got {value!r}")
    return str(value)


def parse_release_interval(value: Any, what: str) -> tuple[float, float] | None:
    """``[a, b]`` with 0 <= a <= b <= 8, or None."""
    if value is None:
        return None
    if not isinstance(value, list | tuple) or len(value) != 2:
        raise SchemaError(f"{what}: release_interval_s must be [a, b] or null, got {value!r}")
    a = _finite(value[0], f"{what}: release_interval_s[0]")
    b = _finite(value[1], f"{what}: release_interval_s[1]")
    if not 0.0 <= a <= b <= RELEASE_WINDOW:
        raise SchemaError(
            f"{what}: release_interval_s must satisfy 0 <= a <= b <= {RELEASE_WINDOW},"
            f" got [{a}, {b}]"
        )
    return (a, b)


def parse_displacements(value: Any, what: str) -> np.ndarray:
    """Five ``[dt, dx, dy, dz]`` rows on the dt grid, speeds at most :data:`MAX_SPEED`."""
    if not isinstance(value, list | tuple) or len(value) != len(DISPLACEMENT_DT):
        raise SchemaError(f"{what}: expected {len(DISPLACEMENT_DT)} [dt, dx, dy, dz] rows")
    rows = []
    for k, row in enumerate(value):
        if not isinstance(row, list | tuple) or len(row) != 4:
            raise SchemaError(f"{what}: row {k} must be [dt, dx, dy, dz], got {row!r}")
        rows.append([_finite(x, f"{what}: row {k}") for x in row])
    table = np.array(rows)
    if np.any(np.abs(table[:, 0] - np.array(DISPLACEMENT_DT)) > DT_TOLERANCE):
        raise SchemaError(f"{what}: dt must be {list(DISPLACEMENT_DT)}, got {table[:, 0].tolist()}")
    knots = np.vstack([np.zeros(3), table[:, 1:]])
    steps = np.diff(np.concatenate([[0.0], table[:, 0]]))
    speeds = np.linalg.norm(np.diff(knots, axis=0), axis=1) / steps
    if np.any(speeds > MAX_SPEED):
        raise SchemaError(f"{what}: implied speed {speeds.max():.1f} m/s exceeds {MAX_SPEED} m/s")
    table.setflags(write=False)
    return table


def parse_hypotheses(value: Any, mean: np.ndarray, what: str) -> np.ndarray:
    """1 … :data:`MAX_HYPOTHESES` displacement tables (each as :func:`parse_displacements`)
    whose mean is ``mean`` (the answer's displacements) within :data:`MEAN_TOLERANCE`."""
    if not isinstance(value, list | tuple) or not 1 <= len(value) <= MAX_HYPOTHESES:
        raise SchemaError(f"{what}: hypotheses must be a list of 1 to {MAX_HYPOTHESES} tables")
    tables = np.stack(
        [parse_displacements(t, f"{what}: hypothesis {h}") for h, t in enumerate(value)]
    )
    gap = np.abs(tables.mean(axis=0)[:, 1:] - mean[:, 1:]).max()
    if gap > MEAN_TOLERANCE:
        raise SchemaError(f"{what}: displacements are {gap:.3f} m off the hypotheses' mean")
    tables.setflags(write=False)
    return tables


def parse_object_event(raw: Any, *, known_ids: Sequence[str]) -> ObjectEvent:
    """Validate one object's answer (a decoded JSON object) into an :class:`ObjectEvent`.

    Accepted fields: ``id``, ``attachment_state``, and either ``evolution`` (a mechanism,
    with ``release_interval_s``) or ``displacements`` (five rows, optionally with the
    ``hypotheses`` they are the mean of); optional ``motion`` (description). Unknown fields
    are errors, so a malformed answer is never half-read.
    """
    if not isinstance(raw, Mapping):
        raise SchemaError(f"an object event must be a JSON object, got {type(raw).__name__}")
    object_id = raw.get("id")
    if not isinstance(object_id, str) or object_id not in known_ids:
        raise SchemaError(f"unknown object id {object_id!r}; known: {list(known_ids)}")
    what = f"object {object_id}"
    allowed = {
        "id",
        "attachment_state",
        "evolution",
        "release_interval_s",
        "displacements",
        "hypotheses",
        "motion",
    }
    extra = set(raw) - allowed
    if extra:
        raise SchemaError(f"{what}: unknown fields {sorted(extra)}")
    attachment = _choice(raw, "attachment_state", ATTACHMENT_STATES, what)
    description = raw.get("motion", "")
    if not isinstance(description, str):
        raise SchemaError(f"{what}: motion must be a string")
    description = description[:MAX_DESCRIPTION]
    has_evolution = "evolution" in raw
    has_displacements = "displacements" in raw
    if has_evolution == has_displacements:
        raise SchemaError(f"{what}: give exactly one of 'evolution' or 'displacements'")
    if has_displacements:
        if "release_interval_s" in raw:
            raise SchemaError(f"{what}: a displacement forecast takes no release interval")
        table = parse_displacements(raw["displacements"], what)
        hypotheses = None
        if "hypotheses" in raw:
            hypotheses = parse_hypotheses(raw["hypotheses"], table, what)
        return ObjectEvent(
            object_id, attachment, DISPLACEMENT, None, table, description, hypotheses
        )
    if "hypotheses" in raw:
        raise SchemaError(f"{what}: only a displacement forecast takes hypotheses")
    mechanism = _choice(raw, "evolution", MECHANISMS, what)
    if "release_interval_s" not in raw:
        raise SchemaError(f"{what}: missing field 'release_interval_s' (null if none)")
    interval = parse_release_interval(raw["release_interval_s"], what)
    if mechanism == "supported" and (attachment != "secure" or interval is not None):
        raise SchemaError(
            f"{what}: 'supported' means it stays up: only a secure object, with no release"
            " interval (a future release is 'free_fall' with its interval)"
        )
    if mechanism == "rest" and interval is not None:
        raise SchemaError(f"{what}: an object at rest takes no release interval")
    return ObjectEvent(object_id, attachment, mechanism, interval, None, description)


def parse_prediction(
    raw_events: Sequence[Any],
    *,
    t_k: float,
    known_ids: Sequence[str],
    source: str,
    required_ids: Sequence[str] | None = None,
) -> EventPrediction:
    """Validate every object's answer; any error makes the whole prediction invalid (never
    raises).

    ``required_ids`` (default: ``known_ids``) must each be answered exactly once.
    """
    required = list(known_ids if required_ids is None else required_ids)
    try:
        if not isinstance(raw_events, list | tuple):
            raise SchemaError("a prediction must be a list of object events")
        events = tuple(parse_object_event(e, known_ids=known_ids) for e in raw_events)
        ids = [e.object_id for e in events]
        duplicates = sorted({i for i in ids if ids.count(i) > 1})
        if duplicates:
            raise SchemaError(f"objects answered more than once: {duplicates}")
        missing = sorted(set(required) - set(ids))
        if missing:
            raise SchemaError(f"no answer for objects {missing}")
    except SchemaError as error:
        return EventPrediction.invalid(t_k, str(error), source)
    except (ValueError, TypeError, OverflowError) as error:  # numbers no float can hold, …
        return EventPrediction.invalid(t_k, f"{type(error).__name__}: {error}", source)
    return EventPrediction(float(t_k), events, valid=True, source=source)
