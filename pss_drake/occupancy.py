"""Occupancy values: per object, disks over absolute time.

The predicted occupancy of object ``j`` at absolute time ``τ`` is the disk of radius
``r_j + d_j(τ) + ρ_j(τ)`` (object radius, hypothesis spread, conformal radius ``ρ = q̂·σ``) about
the mean prediction. The filter adds the robot radius ``r_R`` and the margin ``ε``.

An invalid or missing prediction is the whole plane (:func:`whole_plane`), never an absent
obstacle. :func:`constant_occupancy` holds the current geometry fixed over a horizon, which is the
Backup CBF baseline. Between time nodes, centres and radii are interpolated linearly; before the
first node and after the last they are held (clamped).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, eq=False)
class Occupancy:
    """Disks per object over absolute time.

    - ``centers``: (n_obj, n_t, 2) disk centres [m], world frame.
    - ``radii``: (n_obj, n_t) disk radii ``r_j + d_j + ρ_j`` [m] (without robot radius or ε).
    - ``times``: (n_t,) absolute times [s], strictly increasing.
    - ``t_k``: observation time the prediction was made from [s].
    - ``valid``: ``False`` means the whole plane is occupied (invalid or missing prediction).
    - ``object_ids``: n_obj names, for diagnostics.
    - ``classes``: per object, the event class of its answer
      (:func:`~pss_drake.calibration.classes.answer_class`: ``"still"``, ``"lost"``, ...),
      under which a calibration looks its conformal radius up; a predicted occupancy has them
      with or without a calibration, others (current geometry, the whole plane) none.

    Construction validates shapes and values and raises ``ValueError`` saying what to fix.
    """

    centers: np.ndarray
    radii: np.ndarray
    times: np.ndarray
    t_k: float
    valid: bool = True
    object_ids: tuple[str, ...] = field(default=())
    classes: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        centers = np.asarray(self.centers, dtype=float)
        radii = np.asarray(self.radii, dtype=float)
        times = np.asarray(self.times, dtype=float)
        if times.ndim != 1:
            raise ValueError(f"Occupancy.times must be 1-D (n_t,), got shape {times.shape}")
        n_t = times.size
        if centers.ndim != 3 or centers.shape[1:] != (n_t, 2):
            raise ValueError(
                f"Occupancy.centers must have shape (n_obj, n_t={n_t}, 2), got {centers.shape}"
            )
        n_obj = centers.shape[0]
        if radii.shape != (n_obj, n_t):
            raise ValueError(
                f"Occupancy.radii must have shape (n_obj={n_obj}, n_t={n_t}), got {radii.shape}"
            )
        if not np.isfinite(self.t_k):
            raise ValueError(f"Occupancy.t_k must be finite, got {self.t_k}")
        ids = tuple(str(i) for i in self.object_ids) if self.object_ids else ()
        if ids and len(ids) != n_obj:
            raise ValueError(f"Occupancy.object_ids has {len(ids)} names for {n_obj} objects")
        if not ids:
            ids = tuple(f"object_{j}" for j in range(n_obj))
        classes = tuple(str(c) for c in self.classes)
        if classes and len(classes) != n_obj:
            raise ValueError(f"Occupancy.classes has {len(classes)} entries for {n_obj} objects")
        if bool(self.valid):
            if n_obj > 0 and n_t == 0:
                raise ValueError(
                    "Occupancy has objects but no time nodes; give at least one time, or use "
                    "whole_plane() when there is no usable prediction"
                )
            if not (np.all(np.isfinite(times)) and np.all(np.diff(times) > 0.0)):
                raise ValueError("Occupancy.times must be finite and strictly increasing")
            if not (np.all(np.isfinite(centers)) and np.all(np.isfinite(radii))):
                raise ValueError(
                    "Occupancy centres/radii contain NaN or inf; a prediction that failed must be "
                    "passed as whole_plane(), not as non-finite disks"
                )
            if np.any(radii < 0.0):
                raise ValueError("Occupancy.radii must be ≥ 0")
        for name, value in (("centers", centers), ("radii", radii), ("times", times)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "t_k", float(self.t_k))
        object.__setattr__(self, "valid", bool(self.valid))
        object.__setattr__(self, "object_ids", ids)
        object.__setattr__(self, "classes", classes)

    @property
    def n_objects(self) -> int:
        return self.centers.shape[0]

    @property
    def n_times(self) -> int:
        return self.times.size

    @property
    def is_whole_plane(self) -> bool:
        """True when the occupancy is the whole plane (nothing can be certified)."""
        return not self.valid

    @classmethod
    def empty(cls, t_k: float) -> Occupancy:
        """No objects and no time nodes: nothing occupies the plane, ever."""
        return cls(np.zeros((0, 0, 2)), np.zeros((0, 0)), np.zeros(0), t_k)


def whole_plane(t_k: float, object_ids: tuple[str, ...] = ()) -> Occupancy:
    """The occupancy of an invalid or missing prediction: the whole plane.

    ``object_ids`` may name the objects whose prediction failed (diagnostics only).
    """
    n = len(object_ids)
    return Occupancy(
        np.zeros((n, 0, 2)),
        np.zeros((n, 0)),
        np.zeros(0),
        t_k,
        valid=False,
        object_ids=tuple(object_ids),
    )


def constant_occupancy(
    centers: np.ndarray,
    radii: np.ndarray,
    t_k: float,
    horizon: float,
    object_ids: tuple[str, ...] = (),
) -> Occupancy:
    """Current geometry held fixed from ``t_k`` to ``t_k + horizon`` (Backup CBF baseline).

    ``centers`` (n_obj, 2) [m], ``radii`` (n_obj,) [m]. The horizon is the backup horizon
    (the authors': 8 s for the ceiling fixture, 2.5 s for the routes). Refresh it every tick (with
    ``t_k`` the current time) so the horizon does not run out.
    """
    centers = np.asarray(centers, dtype=float)
    radii = np.asarray(radii, dtype=float)
    if centers.ndim != 2 or centers.shape[1] != 2:
        raise ValueError(f"constant_occupancy: centers must be (n_obj, 2), got {centers.shape}")
    if radii.shape != (centers.shape[0],):
        raise ValueError(
            f"constant_occupancy: radii must be ({centers.shape[0]},) to match centers, "
            f"got {radii.shape}"
        )
    if not (np.isfinite(horizon) and horizon > 0.0):
        raise ValueError(f"constant_occupancy: horizon must be positive, got {horizon}")
    times = np.array([t_k, t_k + horizon], dtype=float)
    return Occupancy(
        np.repeat(centers[:, None, :], 2, axis=1),
        np.repeat(radii[:, None], 2, axis=1),
        times,
        t_k,
        object_ids=tuple(object_ids),
    )


def interpolate(occupancy: Occupancy, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres (n_obj, n_tau, 2) and radii (n_obj, n_tau) at absolute times ``tau`` (n_tau,).

    Linear between nodes, held constant before the first and after the last node.
    """
    if not occupancy.valid:
        raise ValueError("interpolate: the occupancy is the whole plane (valid=False); brake")
    tau = np.asarray(tau, dtype=float)
    if tau.ndim != 1:
        raise ValueError(f"interpolate: tau must be 1-D, got shape {tau.shape}")
    n_obj, n_t = occupancy.n_objects, occupancy.n_times
    if n_t == 0:
        return np.zeros((n_obj, tau.size, 2)), np.zeros((n_obj, tau.size))
    if n_t == 1:
        c = np.repeat(occupancy.centers, tau.size, axis=1)
        return c, np.repeat(occupancy.radii, tau.size, axis=1)
    times = occupancy.times
    i = np.clip(np.searchsorted(times, tau, side="right") - 1, 0, n_t - 2)
    w = np.clip((tau - times[i]) / (times[i + 1] - times[i]), 0.0, 1.0)
    c = (
        occupancy.centers[:, i] * (1.0 - w)[None, :, None]
        + occupancy.centers[:, i + 1] * (w[None, :, None])
    )
    r = occupancy.radii[:, i] * (1.0 - w)[None, :] + occupancy.radii[:, i + 1] * w[None, :]
    return c, r


def disks_now(
    occupancy: Occupancy, t: float, position: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The disks at time ``t`` and how far a planar ``position`` (2,) is from each: centres
    (n_obj, 2), radii (n_obj,) and clearances (n_obj,) [m], the distance from ``position`` to
    the disk's edge (negative inside it; no robot radius). The occupancy must be valid."""
    centres, radii = interpolate(occupancy, np.array([float(t)]))
    centres, radii = centres[:, 0], radii[:, 0]
    clearance = np.linalg.norm(centres - np.asarray(position, dtype=float), axis=1) - radii
    return centres, radii, clearance
