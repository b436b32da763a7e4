"""The predicted (conformal) occupancy: per object, disks of radius ``r_j + d_j + ρ_j`` about
the mean of the event-conditioned motion hypotheses, with ``ρ_j = q_hat·sigma_j`` looked up
under the answer's event class. An invalid or missing prediction, or ``q_hat = ∞``, is the
whole plane, never an absent obstacle.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from pss_drake.calibration.classes import answer_class, away_from
from pss_drake.calibration.files import Calibration
from pss_drake.calibration.index_set import CalibrationError, Region
from pss_drake.events import EventPrediction, Tracks
from pss_drake.motion import (
    TIME_DECIMALS,
    ForecastError,
    MotionConfig,
    disk_nodes,
    forecast,
    native_future_times,
)
from pss_drake.occupancy import Occupancy, whole_plane
from pss_drake.scenarios.base import SceneObject

PARKED_CENTER = (1.0e4, 1.0e4)
"""Where a node without a disk (the object is above the robot) puts its centre [m], with radius
0. The filter's margin ``h_C = ‖p − c‖ − radius − r_R − ε`` is then ~14 km there: no constraint.
The nodes next to a disk node carry real disks (:func:`~pss_drake.motion.disk_nodes`), so an
interpolated disk only moves towards the parked centre while the object is high."""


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
    """:func:`~pss_drake.calibration.classes.answer_class` of every inventory object,
    ``away`` where the forecasts keep it out of ``region``. ``forecasts`` None: forecast at
    the occupancy's nodes (:func:`occupancy_nodes`; only needed with a ``region``). Raises
    ``KeyError``, :class:`~pss_drake.motion.ForecastError` as those do."""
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

    Nodes: the union of the objects' native future times after ``t_k``, ``t_k`` itself first;
    ``config`` None is :class:`~pss_drake.motion.MotionConfig`'s defaults. ``calibration``
    None gives no conformal margin (ρ = 0). ``region`` is the workspace the calibration covers
    (:func:`~pss_drake.calibration.index_set.workspace`: an answer that keeps an object out of
    it is of class ``away``); None files no answer away. Nodes where the object is above the
    robot (:func:`~pss_drake.motion.disk_nodes` false) get radius 0 at :data:`PARKED_CENTER`.

    The whole plane when the prediction is invalid, an inventory object has no event, track or
    measured centre, q_hat is +∞, or the calibration has no sigma for an object or for ``t_k``.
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
        # The classes are recorded without a calibration too (the trace shows them).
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
