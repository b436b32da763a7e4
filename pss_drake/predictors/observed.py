"""What a world-model request says about one object: its samples by ``t_k``, its centre and
velocity then, and its box; a request that cannot be answered raises
:class:`PredictionFailure` (an invalid prediction, never an exception out of ``predict``)."""

from __future__ import annotations

import numpy as np

from pss_drake.events import ObjectTrack
from pss_drake.predictors.base import PredictionRequest
from pss_drake.scenarios.base import SceneObject

SAME_TIME = 1e-9
"""Track samples up to this after ``t_k`` count as at ``t_k``, s."""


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


def observed(request: PredictionRequest, object_id: str) -> tuple[ObjectTrack, np.ndarray]:
    """The object's track and its centre at ``t_k``, or a failure saying why not. An object
    not seen yet with a placed centre in the inventory is there, at rest."""
    try:
        track = request.tracks.get(object_id)
    except KeyError:
        raise PredictionFailure(f"no track for {object_id}") from None
    times, centroids = samples(track, request.t_k)
    obj = next((o for o in request.inventory if o.object_id == object_id), None)
    if times.size == 0 and obj is not None and obj.placed is not None:
        placed = np.array(obj.placed, dtype=float)
        at_rest = ObjectTrack(
            object_id,
            np.array([request.t_k]),
            placed[None],
            half_extents(obj) * 2.0,
            np.zeros(3),
            False,
            track.last_seen,
        )
        return at_rest, placed
    if times.size == 0:
        raise PredictionFailure(f"{object_id} was never seen by t_k = {request.t_k}")
    centre = centroids[-1]
    if not np.all(np.isfinite(centre)):
        raise PredictionFailure(f"{object_id}: non-finite centroid {centre.tolist()}")
    velocity = np.asarray(track.velocity, dtype=float)
    if velocity.shape != (3,) or not np.all(np.isfinite(velocity)):
        raise PredictionFailure(f"{object_id}: non-finite velocity {velocity.tolist()}")
    return track, centre


def half_extents(obj: SceneObject) -> np.ndarray:
    """Half extents (3,) of an inventory object's bounding box upright at yaw 0, m."""
    if obj.shape == "box" and len(obj.size) == 3:
        return 0.5 * np.asarray(obj.size, dtype=float)
    if obj.shape == "sphere" and len(obj.size) >= 1:
        return np.full(3, float(obj.size[0]))
    raise PredictionFailure(
        f"{obj.object_id}: the world model rebuilds boxes (3 extents) and spheres (radius),"
        f" got {obj.shape!r} with size {obj.size}"
    )


def volume(obj: SceneObject) -> float:
    if obj.shape == "sphere":
        return 4.0 / 3.0 * np.pi * float(obj.size[0]) ** 3
    return float(np.prod(obj.size))
