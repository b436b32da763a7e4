"""Event-conditioned motion: from an event prediction to metric object trajectories.

Each object's event becomes one or more *hypotheses* (3-D trajectories over future time
``s = τ − t_k``):

- ``supported`` (a secure object): it stays at its current centre; it never releases within
  the horizon.
- ``free_fall`` with a release interval ``[a, b]`` (the authors' convention: a future
  release): it stays at its current centre until its release, at one of
  :attr:`MotionConfig.n_release` (17) release times evenly spaced in ``[a, b]`` (one if
  ``a == b``); without an interval it is released now (``s = 0``).
- *released out of view*: an interval that starts now (``a = 0``) or a free fall, on a track
  whose latest sample is ``A`` s older than ``t_k``, also gets :attr:`MotionConfig.n_release`
  release times evenly spaced in ``[−A, 0)``: nothing seen since rules out that the object
  let go while out of view (or behind a cut-off, unaccepted view), and such a hypothesis is
  already down, or on its way, at ``s = 0``. An answer that the object is about to fall is
  then never one that it is still up.
- after a release: ballistic flight from the current centre with the measured velocity,
  ``p(s) = c₀ + v₀ (s − s_r) − ½ g (s − s_r)² e_z``, until the centre reaches the floor at
  its half height; then at rest where it landed.
- ``rest``: stays at its current centre.
- ``displacement``: piecewise linear through the current centre at ``s = 0`` and the five
  forecast knots (``s = 0.5 … 2.5``), held after the last knot; one hypothesis, or each of
  the answer's ``hypotheses`` where it gives them (their mean is its displacements).

Mechanism forecasts are evaluated at ``s = 0, 0.1, …, 8.0`` and displacement forecasts at
``s = 0, 0.5, …, 2.5`` (:func:`native_future_times`); :func:`forecast` also evaluates any
common grid of future times (the occupancy builder uses the union of the objects' grids).

Per object an :class:`ObjectForecast` keeps the planar mean over hypotheses, the spread
``d_j(τ) = max_h ‖p_h,xy(τ) − mean(τ)‖`` and the hypotheses themselves. Mean and spread
enclose every hypothesis at the nodes, and linear interpolation between nodes keeps the
linearly interpolated hypotheses enclosed
(``‖(1−w)(a_h − m_a) + w(b_h − m_b)‖ ≤ (1−w) d_a + w d_b``).

*High objects.* An object whose lowest point (centre height − half height) is above
:attr:`MotionConfig.low_height` (0.55 m, the height below which the authors' baselines admit
an object) does not occupy the robot's plane. :attr:`ObjectForecast.low` marks, per node,
whether any hypothesis is low there, with :attr:`MotionConfig.low_margin` added for
mechanism forecasts (the measured centre lags a frame or two and a tilted panel's corner
leads its centre down); :func:`disk_nodes` turns that into the nodes that carry a disk (see
there for why neighbours are included). A displacement forecast carries no reliable height
(the mean of rollouts understates a fall that only some of them show), so its object is in
the plane at every node.

*Where the object is at t_k* (:func:`reference_centre`): its latest tracked centre, which may
be older than ``t_k`` (the camera-tracker pipeline lags a frame or two; an object out of view
keeps its last sample), carried on at the measured planar velocity for up to
:attr:`MotionConfig.carry_on` s, or until it lands if it was seen falling
(:attr:`MotionConfig.land_speed`). An object never seen by ``t_k`` has no centre (the
information contract gives no pose): its forecast is :func:`unseen_forecast`, with no node in
the plane, so the occupancy has no disk for it until it is seen. Every backend's answer is
relative to this centre.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pss_drake.events import (
    DISPLACEMENT,
    DISPLACEMENT_DT,
    SAME_TIME,
    EventPrediction,
    ObjectEvent,
    ObjectTrack,
    Tracks,
)
from pss_drake.scenarios.base import ADMIT_HEIGHT, SceneObject

GRAVITY = 9.81
"""Gravitational acceleration [m/s²] (the paper's ballistic model)."""
FORECAST_HORIZON = 8.0
"""Mechanism forecasts run 0 … 8 s after the observation (the authors' ceiling query)."""
FORECAST_DT = 0.1
"""Node spacing of mechanism forecasts [s] (authors)."""
N_RELEASE = 17
"""Release-time hypotheses evenly spaced in a release interval (authors)."""
TIME_DECIMALS = 9
"""Future times are rounded to this many decimals when grids are merged (1 ns)."""


class ForecastError(ValueError):
    """A forecast cannot be made (invalid prediction, missing object or measurement)."""


@dataclass(frozen=True)
class MotionConfig:
    """Motion-model settings; defaults are the paper's values."""

    horizon: float = FORECAST_HORIZON
    """Mechanism forecast horizon [s]."""
    dt: float = FORECAST_DT
    """Mechanism forecast node spacing [s]."""
    n_release: int = N_RELEASE
    """Release-time hypotheses for a release interval ``[a, b]`` with ``a < b``."""
    gravity: float = GRAVITY
    """g [m/s²]."""
    floor_height: float = 0.0
    """Height of the floor [m]; a fallen object's centre rests at floor + half height."""
    low_height: float = ADMIT_HEIGHT
    """An object occupies the robot's plane where its lowest point is at or below this [m]
    (the robot's height; the authors' baselines use 0.55 m)."""
    max_track_age: float | None = None
    """A forecast needs a track sample at most this old at ``t_k`` [s]; None: any age (a fixture
    overhead leaves the camera's view as the robot comes close, yet it is still there)."""
    low_margin: float = 0.5
    """Mechanism forecasts count an object as low from ``low_height`` plus this [m]: a
    falling panel reaches the plane ~0.1 s sooner than its lagging measured centre says."""
    carry_on: float = 0.5
    """A stale centre is carried on at its planar velocity for up to this long [s]."""
    land_speed: float = 0.5
    """... but a box or sphere last seen falling faster than this [m/s] is carried on only
    until it would reach the floor, at its lowest resting height, under gravity
    (:func:`landing_time`): its planar velocity is that of a topple or a fall, which ends
    when it lands (carried on the whole time, a fallen block would be put well past where it
    came to rest)."""

    def __post_init__(self) -> None:
        if not (self.dt > 0.0 and self.horizon >= self.dt):
            raise ValueError(
                f"MotionConfig: need dt > 0 and horizon >= dt, got {self.dt}, {self.horizon}"
            )
        if self.n_release < 1:
            raise ValueError(f"MotionConfig.n_release must be >= 1, got {self.n_release}")
        if not self.gravity > 0.0:
            raise ValueError(f"MotionConfig.gravity must be positive, got {self.gravity}")


@dataclass(frozen=True, eq=False)
class ObjectForecast:
    """One object's forecast over absolute time.

    - ``times``: (n_t,) absolute times [s]; the first is ``t_k``.
    - ``mean_xy``: (n_t, 2) planar mean over hypotheses [m].
    - ``spread``: (n_t,) ``d_j(τ)``, the largest planar distance of a hypothesis from the mean [m].
    - ``trajectories``: (n_h, n_t, 3) hypothesis centres [m].
    - ``low``: (n_t,) whether any hypothesis's lowest point is at or below the low height.
    - ``release_times``: (n_h,) release time of each hypothesis, s after ``t_k``
      (``inf``: it never releases; ``0``: falling from now; NaN for a displacement forecast).
    - ``half_height``: the half height used for the floor and the low test [m].
    """

    object_id: str
    times: np.ndarray
    mean_xy: np.ndarray
    spread: np.ndarray
    trajectories: np.ndarray
    low: np.ndarray
    release_times: np.ndarray
    half_height: float

    @property
    def n_hypotheses(self) -> int:
        return self.trajectories.shape[0]


def mechanism_future_times(config: MotionConfig = MotionConfig()) -> np.ndarray:
    """``0, dt, …, horizon`` (81 nodes by default), s after the observation."""
    n = int(round(config.horizon / config.dt))
    return np.round(np.arange(n + 1) * config.dt, TIME_DECIMALS)


def native_future_times(event: ObjectEvent, config: MotionConfig = MotionConfig()) -> np.ndarray:
    """The nodes an event is forecast on: the knots ``0, 0.5 … 2.5`` of a displacement
    forecast, else :func:`mechanism_future_times`."""
    if event.mechanism == DISPLACEMENT:
        return np.array([0.0, *DISPLACEMENT_DT])
    return mechanism_future_times(config)


def release_times(
    event: ObjectEvent, config: MotionConfig = MotionConfig(), age: float = 0.0
) -> np.ndarray:
    """Release-time hypotheses (n_h,), s after ``t_k``; ``inf`` where it never releases.
    ``age``: how much older than ``t_k`` the track's latest sample is [s]; a release that
    may be happening now may also have happened since (module docstring): negative times."""
    past = np.zeros(0)
    if age > 0.0:
        past = np.linspace(-float(age), 0.0, config.n_release, endpoint=False)
    if event.mechanism == "free_fall" and event.release_interval is not None:
        a, b = (float(x) for x in event.release_interval)
        now = np.linspace(a, b, config.n_release) if b > a else np.array([a])
        return np.concatenate([past, now]) if a == 0.0 else now
    if event.mechanism == "free_fall":
        return np.concatenate([past, np.zeros(1)])
    if event.mechanism in ("supported", "rest"):
        return np.array([np.inf])
    raise ForecastError(f"object {event.object_id}: no motion model for {event.mechanism!r}")


def ballistic_trajectories(
    center: np.ndarray,
    velocity: np.ndarray,
    release: np.ndarray,
    s: np.ndarray,
    *,
    rest_height: float,
    gravity: float = GRAVITY,
) -> np.ndarray:
    """Supported → free fall → rest, per release time: (n_h, n_t, 3).

    ``center`` (3,) and ``velocity`` (3,) at ``t_k``; ``release`` (n_h,) s (``inf`` = never;
    negative: released that long before ``t_k``); ``s`` (n_t,) future times. Before its
    release a hypothesis stays at ``center``; it then flies ballistically with ``velocity``
    until its centre reaches ``rest_height`` (at once if it is already at or below it) and
    rests there.
    """
    center = np.asarray(center, dtype=float)
    velocity = np.asarray(velocity, dtype=float)
    z0, vz = center[2], velocity[2]
    z_rest = min(z0, rest_height)
    # Time of flight to z_rest: z0 + vz t − g t²/2 = z_rest, the non-negative root.
    t_land = (vz + np.sqrt(vz * vz + 2.0 * gravity * (z0 - z_rest))) / gravity
    since = np.asarray(s, dtype=float)[None, :] - np.asarray(release, dtype=float)[:, None]
    flight = np.clip(since, 0.0, t_land)  # (n_h, n_t); 0 before release, t_land after landing
    out = np.empty((*flight.shape, 3))
    out[..., :2] = center[:2] + flight[..., None] * velocity[:2]
    out[..., 2] = z0 + vz * flight - 0.5 * gravity * flight**2
    out[..., 2] = np.where(since >= t_land, z_rest, out[..., 2])
    return out


def displacement_trajectory(
    center: np.ndarray, displacements: np.ndarray, s: np.ndarray
) -> np.ndarray:
    """Piecewise linear through ``center`` at 0 and ``center + [dx, dy, dz]`` at each knot
    ``dt`` of ``displacements`` (5, 4), held after the last knot: (1, n_t, 3)."""
    table = np.asarray(displacements, dtype=float)
    knots_t = np.concatenate([[0.0], table[:, 0]])
    knots = np.asarray(center, dtype=float) + np.vstack([np.zeros(3), table[:, 1:]])
    s = np.asarray(s, dtype=float)
    return np.stack([np.interp(s, knots_t, knots[:, i]) for i in range(3)], axis=-1)[None]


def half_height(obj: SceneObject | None, extent: np.ndarray | None = None) -> float:
    """Half height of an object [m]: from the inventory size (box ``z / 2``, sphere radius),
    else from the measured extent (``extent[2] / 2``)."""
    if obj is not None and obj.size:
        if obj.shape == "sphere":
            return float(obj.size[0])
        if len(obj.size) >= 3:
            return 0.5 * float(obj.size[2])
    if extent is not None and np.isfinite(extent[2]) and extent[2] >= 0.0:
        return 0.5 * float(extent[2])
    name = obj.object_id if obj is not None else "object"
    raise ForecastError(
        f"{name}: no half height (inventory size {obj.size if obj else ()!r}, no usable extent);"
        " give the inventory a size (box: x, y, z; sphere: radius)"
    )


def enclose(trajectories: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Planar mean (n_t, 2) over hypotheses and spread (n_t,): the largest planar distance of a
    hypothesis from it. ``trajectories`` (n_h, n_t, ≥2)."""
    xy = np.asarray(trajectories, dtype=float)[..., :2]
    mean = xy.mean(axis=0)
    spread = np.linalg.norm(xy - mean[None], axis=-1).max(axis=0)
    return mean, spread


def disk_nodes(low: np.ndarray) -> np.ndarray:
    """The nodes that carry a disk: a node that is low or has a low neighbour, (…, n_t) bool.

    Between nodes an occupancy is interpolated linearly, so an interval must have a real disk
    at both ends whenever the object may be low inside it. For every motion model here the
    lowest point over an interval is at one of its ends (a flat stretch followed by a concave
    flight and a flat rest, or piecewise linear), so "low at either end" is exactly "low
    somewhere in the interval"; marking both ends of such intervals is this dilation.
    """
    low = np.asarray(low, dtype=bool)
    out = low.copy()
    out[..., 1:] |= low[..., :-1]
    out[..., :-1] |= low[..., 1:]
    return out


def latest_sample(track: ObjectTrack, t_k: float) -> int:
    """Index of the track's latest sample at or before ``t_k`` (samples later than a
    prediction are not what it saw); -1 without one."""
    times = np.asarray(track.times, dtype=float)
    return int(np.searchsorted(times, t_k + SAME_TIME, side="right")) - 1


def centre_at(track: ObjectTrack, t_k: float, max_age: float | None = None) -> np.ndarray | None:
    """The centre the predictor saw at ``t_k``: the track's latest sample at or before ``t_k``
    (3,). Tracks newer than the prediction are read back to ``t_k`` (their later samples are
    ignored); None if the track has no sample by ``t_k``, or its latest one is older than
    ``max_age`` s (None: any age; a missed detection is not an absent object)."""
    times = np.asarray(track.times, dtype=float)
    centroids = np.asarray(track.centroids, dtype=float)
    if times.size == 0 or centroids.shape != (times.size, 3):
        return None
    i = latest_sample(track, t_k)
    if i < 0 or (max_age is not None and t_k - times[i] > max_age):
        return None
    centre = centroids[i]
    return centre.copy() if np.all(np.isfinite(centre)) else None


def sample_age(track: ObjectTrack, t_k: float) -> float:
    """How much older than ``t_k`` the track's latest sample at or before it is [s]; 0
    without one."""
    i = latest_sample(track, t_k)
    return max(0.0, float(t_k - float(np.asarray(track.times)[i]))) if i >= 0 else 0.0


def resting_height(obj: SceneObject) -> float | None:
    """The lowest height of ``obj``'s centre above the floor when it rests there [m]: half a
    box's smallest extent (lying on its largest face), a sphere's radius; None for a shape
    without known extents."""
    size = np.asarray(obj.size, dtype=float)
    if obj.shape == "sphere" and size.size >= 1:
        return float(size[0])
    if obj.shape == "box" and size.size == 3:
        return 0.5 * float(size.min())
    return None


def landing_time(height: float, v_z: float, obj: SceneObject, config: MotionConfig) -> float:
    """How long a body of ``obj``'s shape with its centre at ``height`` [m], moving up at
    ``v_z`` [m/s], falls before its centre reaches its :func:`resting_height` above the floor
    [s]: 0 if it is there already; +inf for a shape without known extents."""
    rest = resting_height(obj)
    if rest is None:
        return float("inf")
    drop = height - config.floor_height - rest
    if drop <= 0.0:
        return 0.0
    g = config.gravity
    return float((v_z + np.sqrt(v_z * v_z + 2.0 * g * drop)) / g)


def reference_centre(
    track: ObjectTrack,
    t_k: float,
    obj: SceneObject | None = None,
    config: MotionConfig = MotionConfig(),
) -> np.ndarray | None:
    """Where the object is taken to be at ``t_k`` (3,): :func:`centre_at` carried on at the
    track's planar velocity for ``min(age, carry_on)`` s, less for one seen falling (see the
    module docstring). None as :func:`centre_at` (an object never seen has no centre)."""
    center = centre_at(track, t_k, config.max_track_age)
    if center is None:
        return None
    age = sample_age(track, t_k)
    velocity = np.asarray(track.velocity, dtype=float)
    if age == 0.0 or velocity.shape != (3,) or not np.all(np.isfinite(velocity)):
        return center
    carried = min(age, config.carry_on)
    if obj is not None and velocity[2] < -config.land_speed:
        carried = min(carried, landing_time(center[2], velocity[2], obj, config))
    center[:2] += velocity[:2] * carried
    return center


def forecast_object(
    event: ObjectEvent,
    center: np.ndarray,
    velocity: np.ndarray,
    half: float,
    t_k: float,
    s: np.ndarray,
    config: MotionConfig = MotionConfig(),
    age: float = 0.0,
) -> ObjectForecast:
    """One object's :class:`ObjectForecast` at future times ``s`` (n_t,) after ``t_k``;
    ``age``: how much older than ``t_k`` the measurement behind ``center`` is [s]
    (:func:`sample_age`, for the releases out of view)."""
    center = np.asarray(center, dtype=float)
    s = np.asarray(s, dtype=float)
    if event.mechanism == DISPLACEMENT:
        if event.displacements is None:
            raise ForecastError(f"object {event.object_id}: displacement forecast has no rows")
        tables = [event.displacements] if event.hypotheses is None else event.hypotheses
        trajectories = np.concatenate([displacement_trajectory(center, t, s) for t in tables])
        release = np.full(len(tables), np.nan)
    else:
        release = release_times(event, config, age)
        falls = bool(np.any(np.isfinite(release)))
        velocity = np.asarray(velocity, dtype=float)
        if falls and not np.all(np.isfinite(velocity)):
            raise ForecastError(f"object {event.object_id}: no measured velocity for its fall")
        trajectories = ballistic_trajectories(
            center,
            velocity if falls else np.zeros(3),
            release,
            s,
            rest_height=config.floor_height + half,
            gravity=config.gravity,
        )
    mean, spread = enclose(trajectories)
    if event.mechanism == DISPLACEMENT:
        low = np.ones(s.shape, dtype=bool)
    else:
        threshold = config.low_height + config.low_margin
        low = np.any(trajectories[..., 2] - half <= threshold, axis=0)
    arrays = (t_k + s, mean, spread, trajectories, low, release)
    for a in arrays:
        a.setflags(write=False)
    return ObjectForecast(event.object_id, *arrays, half_height=float(half))


def never_seen(track: ObjectTrack, t_k: float) -> bool:
    """Whether ``track`` has no sample at or before ``t_k``: the object has no pose yet."""
    return latest_sample(track, t_k) < 0


def unseen_forecast(object_id: str, t_k: float, s: np.ndarray) -> ObjectForecast:
    """The forecast of an object never seen by ``t_k`` at future times ``s``: no hypothesis,
    a NaN mean and no node in the plane (``low`` false: no disk; the occupancy parks it)."""
    s = np.asarray(s, dtype=float)
    arrays = (
        t_k + s,
        np.full((s.size, 2), np.nan),
        np.zeros(s.size),
        np.zeros((0, s.size, 3)),
        np.zeros(s.size, dtype=bool),
        np.zeros(0),
    )
    for a in arrays:
        a.setflags(write=False)
    return ObjectForecast(object_id, *arrays, half_height=0.0)


def forecast(
    prediction: EventPrediction,
    tracks: Tracks,
    inventory: Sequence[SceneObject],
    config: MotionConfig = MotionConfig(),
    future_times: np.ndarray | None = None,
) -> list[ObjectForecast]:
    """Forecasts of every inventory object, in inventory order.

    ``tracks`` give each object's centre at ``t_k`` (see :func:`centre_at`) and its measured
    velocity (the latest fit, used as the velocity at a release). ``future_times`` (n_t,) s
    after ``t_k`` (strictly increasing, from 0) puts all objects on one grid; None uses each
    event's :func:`native_future_times`.
    Raises :class:`ForecastError` for an invalid prediction or a missing event or track.
    """
    if not prediction.valid:
        raise ForecastError(f"invalid prediction at t_k={prediction.t_k}: {prediction.reason}")
    t_k = float(prediction.t_k)
    if future_times is not None:
        future_times = np.asarray(future_times, dtype=float)
        if future_times.ndim != 1 or not np.all(np.diff(future_times) > 0.0):
            raise ValueError("forecast: future_times must be 1-D and strictly increasing")
    out = []
    for obj in inventory:
        try:
            event = prediction.event(obj.object_id)
            track = tracks.get(obj.object_id)
        except KeyError as missing:
            raise ForecastError(f"no event or track for object {missing}") from None
        s = native_future_times(event, config) if future_times is None else future_times
        if never_seen(track, t_k):
            out.append(unseen_forecast(obj.object_id, t_k, s))
            continue
        center = reference_centre(track, t_k, obj, config)
        if center is None:
            times = np.asarray(track.times, dtype=float)
            span = f"[{times[0]}, {times[-1]}] s" if times.size else "no samples"
            raise ForecastError(
                f"object {obj.object_id}: no measured centre at t_k={t_k} (track samples "
                f"{span}, max age {config.max_track_age})"
            )
        half = half_height(obj, np.asarray(track.extent, dtype=float))
        velocity = np.asarray(track.velocity)
        age = sample_age(track, t_k)
        out.append(forecast_object(event, center, velocity, half, t_k, s, config, age))
    return out
