"""What a world-model request says about one object: its samples by ``t_k``, its centre and
velocity then, and its box; a request that cannot be answered raises
:class:`PredictionFailure` (an invalid prediction, never an exception out of ``predict``)."""

from __future__ import annotations

import numpy as np

from pss_drake.events import DISPLACEMENT_DT, SAME_TIME, ObjectTrack
from pss_drake.knowledge import ObjectKnowledge
from pss_drake.predictors.base import PredictionRequest


class PredictionFailure(ValueError):
    """Why a request cannot be answered (becomes an invalid prediction)."""


def samples(track: ObjectTrack, t_k: float) -> tuple[np.ndarray, np.ndarray]:
    """The track's samples at or before ``t_k``: times (n,), centroids (n, 3)."""
    times = np.asarray(track.times, dtype=float).ravel()
    centroids = np.asarray(track.centroids, dtype=float)
    if centroids.shape != (times.size, 3):
        raise PredictionFailure(f"{track.object_id}: malformed track {centroids.shape}")
    keep = times <= t_k + SAME_TIME
    return times[keep], centroids[keep]


class Unseen(PredictionFailure):
    """The object was never seen by ``t_k``: it has no pose (the contract gives none)."""


UNSEEN_MOTION = "never seen: no pose, no disk until it is seen"


def unseen_answer(object_id: str) -> dict:
    """The answer for an object never seen by ``t_k``: ``uncertain``, no motion. The occupancy
    draws no disk for an object without a measured centre and the calibration claims nothing
    for it: where it is, nothing observed says (the scene's layout is not in the contract)."""
    return {
        "id": object_id,
        "attachment_state": "uncertain",
        "displacements": [[dt, 0.0, 0.0, 0.0] for dt in DISPLACEMENT_DT],
        "motion": UNSEEN_MOTION,
    }


def observed(request: PredictionRequest, object_id: str) -> tuple[ObjectTrack, np.ndarray]:
    """The object's track and its centre at ``t_k``, or a failure saying why not
    (:class:`Unseen` for an object never seen by then)."""
    try:
        track = request.tracks.get(object_id)
    except KeyError:
        raise PredictionFailure(f"no track for {object_id}") from None
    times, centroids = samples(track, request.t_k)
    if times.size == 0:
        raise Unseen(f"{object_id} was never seen by t_k = {request.t_k}")
    centre = centroids[-1]
    if not np.all(np.isfinite(centre)):
        raise PredictionFailure(f"{object_id}: non-finite centroid {centre.tolist()}")
    velocity = np.asarray(track.velocity, dtype=float)
    if velocity.shape != (3,) or not np.all(np.isfinite(velocity)):
        raise PredictionFailure(f"{object_id}: non-finite velocity {velocity.tolist()}")
    return track, centre


def half_extents(obj: ObjectKnowledge) -> np.ndarray:
    """Half extents (3,) of an inventory object's bounding box upright at yaw 0, m."""
    if obj.shape == "box" and len(obj.size) == 3:
        return 0.5 * np.asarray(obj.size, dtype=float)
    if obj.shape == "sphere" and len(obj.size) >= 1:
        return np.full(3, float(obj.size[0]))
    raise PredictionFailure(
        f"{obj.object_id}: the world model rebuilds boxes (3 extents) and spheres (radius),"
        f" got {obj.shape!r} with size {obj.size}"
    )
