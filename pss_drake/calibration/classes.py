"""Event classes: what an answer says of an object, and whether what it was made from
accounts for it.

The paper's sigma depends on the index only. pss-drake's also depends on the answer's class
(still, moving, not measured yet, doubtful, grounded, lost from view, away from the workspace,
unsettled): the index set keeps one row per object and class (:func:`split_by_class`), and the
occupancy looks sigma up under the class of the answer it draws. The class is a fixed function
of the answer and the tracks it was made from, so the score stays a fixed function of (input,
answer, truth) and split conformal's guarantee holds unchanged (normalised conformal
prediction with an input-dependent normaliser). It keeps the large errors of objects predicted
to move, or predicted from little evidence, from widening the disks of objects predicted to
stay. Why each class exists is told in ``docs/experiments.md``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from pss_drake.calibration.index_set import EVENT_CLASSES, CalibrationError, Region
from pss_drake.events import DISPLACEMENT, EventPrediction, ObjectEvent, Tracks
from pss_drake.motion import latest_sample, sample_age
from pss_drake.scenarios.base import SceneObject

STILL_DISTANCE = 0.05
"""A displacement forecast that keeps the object within this of where it is says "still" [m]."""
CLASS_RULES = 4
"""Version of the rules :func:`answer_class` files answers by. A saved calibration trajectory
records it with its classes, and a trajectory filed by other rules is refused (bump this when
the rules change)."""
LOST_AGE = 0.5
"""A displacement forecast of an object last seen moving more than this before ``t_k`` is
``"lost"`` [s] (the world model's carry-on, :attr:`~pss_drake.motion.MotionConfig.carry_on`)."""
LOST_SPEED = 0.1
"""... moving: tracked at least this fast [m/s] (the world model's rest speed)."""
CONFIDENT_STATES = ("secure", "grounded")
"""Attachment states of a "still" answer that is sure of it (others make it doubtful)."""
MEASURED_WINDOW = 0.5
"""A track's velocity is measured when it holds two samples or more within this of its latest
one by ``t_k`` [s] (the tracker's velocity window,
:attr:`~pss_drake.tracking.TrackerConfig.velocity_window`)."""


def event_class(event: ObjectEvent, measured: bool = True) -> str:
    """What the answer says of the object: ``"moving"``, ``"still"`` or ``"unseen"``.

    Unseen (``measured`` False): the object had no measured sample by ``t_k``, so the answer
    starts from where it was placed, and errs by however far the object went unobserved.
    Still: at rest, supported with no release (secure), or a displacement forecast that keeps
    it within :data:`STILL_DISTANCE` in the plane. Moving: a release interval, a free fall, or
    a displacement forecast beyond that.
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
    prediction was made from). In order:

    - ``"unseen"``: the object's track has no sample at or before ``t_k``.
    - ``"lost"``: a displacement forecast of an object last seen moving (at
      :data:`LOST_SPEED` or more) more than :data:`LOST_AGE` before ``t_k``, whatever it says
      (away from the workspace included): where it went since is only assumed.
    - ``"away"``: a displacement forecast that keeps the object out of the robot's workspace
      at every node (``away``, :func:`away_from`), of an object with a measured velocity (two
      samples or more) and not lost: its row holds the errors of such answers where the
      object truly came into the workspace.
    - ``"moving"``: a release, a fall, or a displacement beyond :data:`STILL_DISTANCE`.
    - A still answer is ``"doubtful"`` when it is not sure of it (an attachment state outside
      :data:`CONFIDENT_STATES`), when another object has fewer than two samples (no measured
      velocity: the answer cannot account for what that one may do), or, for a still
      *mechanism* answer, when the object's own velocity is not measured.
    - A still displacement forecast of an object whose velocity is not measured while its last
      two samples lie more than :data:`STILL_DISTANCE` apart in the plane is ``"unsettled"``:
      it was seen moving, and at rest is only assumed.
    - A sure still displacement forecast of an object answered ``grounded`` (debris on the
      floor, nothing left to fall) is ``"grounded"``; ``"still"`` otherwise.

    Raises ``KeyError`` for an object the prediction or the tracks lack."""
    t_k = float(prediction.t_k)
    event = prediction.event(object_id)
    track = tracks.get(object_id)
    latest = latest_sample(track, t_k)  # index of the latest sample by t_k, -1 for none
    label = event_class(event, latest >= 0)
    if label != "unseen" and event.mechanism == DISPLACEMENT:
        if _lost(track, t_k):
            return "lost"
        if away and latest >= 1:
            return "away"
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
    """Whether ``track``'s velocity is not measured at its sample ``latest`` while its last
    two samples by then lie more than :data:`STILL_DISTANCE` apart in the plane (in the
    plane, as a still forecast is judged: a partial view biases a centroid mostly upward)."""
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


def split_by_class(errors: np.ndarray, classes: np.ndarray) -> np.ndarray:
    """Error entries of a class-split index set
    (:func:`~pss_drake.calibration.index_set.class_keys` order).

    ``errors`` (N, n_obj, n_obs, n_fut) [m] and ``classes`` (N, n_obj, n_obs), the index into
    :data:`~pss_drake.calibration.index_set.EVENT_CLASSES` of each answer's class. Entry
    ``(c, j·n_cls + k, o, f)`` is the error where answer (c, j, o) had class k, and NaN (no
    claim: the answer was of another class) elsewhere.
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
