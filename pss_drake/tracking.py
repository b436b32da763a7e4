"""Object tracking from RGB-D frames: per object of the inventory, where it is and how it moves.

Each frame's depth and segmentation give, per object, its visible pixels; back-projected
with ``K`` and ``X_WC`` they are points on the object's visible surface (world frame).
:func:`measure` reduces them to

- a **centroid**: the visible surface's centroid, each pixel weighted by its footprint
  (the area it covers on a plane across its ray, ``z^2 cos(alpha) / (f_x f_y)``), moved
  along the viewing ray to the object's centre (see below);
- an **extent** (3,): the spread of the visible points along each world axis between robust
  percentiles (:attr:`TrackerConfig.extent_percentiles`); it measures what is seen, a lower
  bound of the object's size (the inventory gives the full size);
- the **projected area** P, m^2: the sum of the footprints.

*From the visible surface to the centre.* A camera sees the front of an object, so the
surface centroid lies short of the centre. For a convex, centrally symmetric body (box,
sphere) seen along u, the front surface's mean depth (weighted by projected area) lies
exactly ``V / (2 P)`` in front of the centre, V its volume (the front and back surfaces are
mirror images, and the chords between them integrate to V over the shadow P). A sphere gives
2r/3, a box seen face-on half its depth. The tracker uses the inventory's shape and size for
V and clips the offset to what the shape allows in any orientation (:class:`ShapePrior`), so
a partly occluded or cut-off object (P too small) is not pushed too far. A sphere's centre
is then fitted to its visible points (:func:`fit_sphere_centre`, the inventory's radius):
for a ball partly hidden behind a box, the visible surface's centroid lies off its centre
toward the side that is seen.

:func:`update_tracks` appends detections to each object's recent history (Drake keeps it in
the Context: the :class:`~pss_drake.events.Tracks` value *is* the tracker's state) and fits
the velocity by least squares over the last :attr:`TrackerConfig.velocity_window`. A missed
detection is not an absent object: the object keeps its last track, with ``seen`` False.

*Partial views.* A silhouette cut off by the image border, or an object nearer the camera
than :attr:`TrackerConfig.close_range` gives a biased centroid (the visible part's centre,
and a projected area that no longer measures the object), yet a centroid that lies inside the
body. Such a detection moves a track only when it lies beyond the object's circumradius
(:attr:`Detections.reach`) from the latest sample, i.e. when the object has surely moved;
otherwise it is treated like a miss. Without this, the last biased view of a block passed at
1 m, or of a panel lying at the bottom of the image, would stay the object's belief for the
rest of the episode, tenths of a metre off.

When it does move the track, the sample is not the visible part's centroid either: the view
only says that the centre lies within ``reach`` of every visible point, a disk in the plane
about the visible centroid of radius ``reach`` less the visible points' planar half-spread.
The sample's planar centre is the point of that disk nearest the latest sample (the object
moved no farther than the view demands), its height the detection's
(:func:`_partial_sample`). A fixture falling past the top of the image shows a sliver of its
lower edge 0.5 m to the side of its centre; taken for the centre, the sliver would put the
fallen panel more than half a metre from where it lies.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pss_drake.camera import RgbdFrame, back_project
from pss_drake.events import ObjectTrack, Tracks
from pss_drake.scenarios.base import SceneObject


@dataclass(frozen=True)
class TrackerConfig:
    """Tracker settings (this implementation's choices; the paper gives none)."""

    history: float = 2.0
    """Detections kept per object, s before its latest one (the predictor's short tracks)."""
    velocity_window: float = 0.5
    """The velocity is the least-squares slope of the detections in this window ending at
    the latest one, s."""
    min_pixels: int = 6
    """An object covering fewer pixels is not seen (a sliver is not a measurement)."""
    extent_percentiles: tuple[float, float] = (2.0, 98.0)
    """Robust range of the visible points per axis, percent."""
    close_range: float = 1.2
    """A detection whose centroid is nearer the camera than this [m] is *partial* like a
    cut-off one (:attr:`Detections.partial`): seen from close by, the perspective view of
    the near faces biases the centroid by up to ~0.25 m (measured on the stack blocks)."""


@dataclass(frozen=True)
class ShapePrior:
    """What the inventory tells the tracker about one object's shape.

    ``volume`` m^3 (0: unknown, no correction); ``offset_range`` ``(lo, hi)`` m: the
    distance from the visible surface's centroid to the centre along the view, over all
    orientations (box: from ``V / (2 sqrt(sum A_i^2))``, seen along its largest shadow, to
    half its longest side, seen end-on; sphere: 2r/3).
    """

    volume: float = 0.0
    offset_range: tuple[float, float] = (0.0, 0.0)
    diameter: float = 0.0
    """The largest distance between two of the body's points, m (0: unknown)."""
    sphere_radius: float = 0.0
    """A sphere's radius, m (0: not a sphere): its centre is fitted to the visible points
    (:func:`fit_sphere_centre`)."""

    @staticmethod
    def from_object(obj: SceneObject) -> ShapePrior:
        """The prior of an inventory entry (``box`` with 3 extents, ``sphere`` with its
        radius); any other shape gets none (no correction)."""
        if obj.shape == "box" and len(obj.size) == 3:
            a, b, c = (float(s) for s in obj.size)
            volume = a * b * c
            largest_shadow = float(np.sqrt((b * c) ** 2 + (a * c) ** 2 + (a * b) ** 2))
            return ShapePrior(
                volume,
                (volume / (2.0 * largest_shadow), 0.5 * max(a, b, c)),
                float(np.sqrt(a * a + b * b + c * c)),
            )
        if obj.shape == "sphere" and len(obj.size) >= 1:
            r = float(obj.size[0])
            return ShapePrior(4.0 / 3.0 * np.pi * r**3, (2.0 * r / 3.0, 2.0 * r / 3.0), 2.0 * r, r)
        return ShapePrior()

    def offset(self, projected_area: float) -> float:
        """Distance from the visible surface's centroid to the centre, m."""
        if self.volume <= 0.0 or projected_area <= 0.0:
            return 0.0
        lo, hi = self.offset_range
        return float(np.clip(self.volume / (2.0 * projected_area), lo, hi))


def shape_priors(objects: Sequence[SceneObject]) -> tuple[ShapePrior, ...]:
    """:meth:`ShapePrior.from_object` of each inventory entry."""
    return tuple(ShapePrior.from_object(o) for o in objects)


@dataclass(frozen=True, eq=False)
class Detections:
    """What one frame shows of each object (index = inventory order).

    ``time`` s; ``seen`` (n,) bool; ``centroids`` (n, 3) m, world (centre-corrected);
    ``extents`` (n, 3) m; ``areas`` (n,) projected area m^2; ``pixels`` (n,) int. Rows of
    unseen objects are NaN (``pixels`` counts what there was). ``partial`` (n,) bool: the
    silhouette touches the image border (part of the object is out of view), or the
    object is within :attr:`TrackerConfig.close_range`; ``reach`` (n,) m:
    how far such a centroid may lie from the centre (the visible surface is part of the
    body: half its :attr:`ShapePrior.diameter`).
    """

    time: float
    seen: np.ndarray
    centroids: np.ndarray
    extents: np.ndarray
    areas: np.ndarray
    pixels: np.ndarray
    partial: np.ndarray | None = None
    reach: np.ndarray | None = None


def measure(
    frame: RgbdFrame,
    priors: Sequence[ShapePrior],
    config: TrackerConfig | None = None,
) -> Detections:
    """Detect each inventory object in ``frame`` (see the module docstring)."""
    config = config or TrackerConfig()
    n = len(priors)
    seg, depth, K, X_WC = frame.segmentation, frame.depth, frame.K, frame.X_WC
    rows, cols = np.nonzero((seg >= 0) & (seg < n) & np.isfinite(depth))
    labels = seg[rows, cols].astype(np.intp)
    pixels = np.bincount(labels, minlength=n)[:n]
    seen = pixels >= config.min_pixels
    h, w = seg.shape
    border = (rows == 0) | (rows == h - 1) | (cols == 0) | (cols == w - 1)
    truncated = np.bincount(labels, weights=border, minlength=n)[:n] > 0
    reach = np.array([0.5 * p.diameter for p in priors], dtype=float)
    centroids = np.full((n, 3), np.nan)
    extents = np.full((n, 3), np.nan)
    areas = np.zeros(n)
    if not seen.any():
        return Detections(frame.time, seen, centroids, extents, areas, pixels, truncated, reach)
    points = back_project(depth, K, X_WC, rows, cols)
    z = depth[rows, cols].astype(float)
    ray_x = (cols - K[0, 2]) / K[0, 0]
    ray_y = (rows - K[1, 2]) / K[1, 1]
    footprint = z**2 / np.sqrt(1.0 + ray_x**2 + ray_y**2) / (K[0, 0] * K[1, 1])
    areas = np.bincount(labels, weights=footprint, minlength=n)[:n]
    sums = np.stack(
        [np.bincount(labels, weights=footprint * points[:, k], minlength=n)[:n] for k in range(3)],
        axis=1,
    )
    order = np.argsort(labels, kind="stable")
    starts = np.concatenate([[0], np.cumsum(pixels)])
    p_WC = X_WC[:3, 3]
    lo, hi = config.extent_percentiles
    for i in np.flatnonzero(seen):
        surface = sums[i] / areas[i]
        group = points[order[starts[i] : starts[i + 1]]]
        spread = np.percentile(group, [lo, hi], axis=0)
        extents[i] = spread[1] - spread[0]
        ray = surface - p_WC
        # A cut-off silhouette's area says nothing of the depth behind it: the least offset
        # the shape allows, not V / (2P) of a sliver.
        offset = priors[i].offset_range[0] if truncated[i] else priors[i].offset(areas[i])
        surface = surface + offset * ray / np.linalg.norm(ray)
        if priors[i].sphere_radius > 0.0:
            surface = fit_sphere_centre(group, priors[i].sphere_radius, surface)
        centroids[i] = surface
    near = np.linalg.norm(centroids - p_WC, axis=1) < config.close_range  # NaN: False
    partial = truncated | near
    return Detections(frame.time, seen, centroids, extents, areas, pixels, partial, reach)


def fit_sphere_centre(
    points: np.ndarray, radius: float, start: np.ndarray, iterations: int = 8
) -> np.ndarray:
    """The centre (3,) of the sphere of known ``radius`` that best fits ``points`` (n, 3) on
    its visible surface (least squares of ``|p - c| - radius``, Gauss-Newton from ``start``).

    A ball partly hidden behind a box shows only the side the box leaves free: the visible
    surface's centroid, moved back along the view by 2r/3, then lies off the centre toward
    that side (9 cm for the stack's ball passing behind the stack). The fitted sphere does
    not. ``start`` is returned where the points cannot fix the centre (fewer than 4, a
    singular fit, or a centre more than ``radius`` from ``start``: a fit of a few pixels on
    one facet).
    """
    pts = np.asarray(points, dtype=float)
    start = np.asarray(start, dtype=float)
    if pts.shape[0] < 4 or not np.all(np.isfinite(start)):
        return start.copy()
    centre = start.copy()
    for _ in range(iterations):
        offsets = pts - centre
        dist = np.linalg.norm(offsets, axis=1)
        if np.any(dist < 1e-9):
            return start.copy()
        jac = -offsets / dist[:, None]  # d(|p - c|)/dc
        normal = jac.T @ jac
        if np.linalg.cond(normal) > 1e8:
            return start.copy()
        step = np.linalg.solve(normal, -jac.T @ (dist - radius))
        centre = centre + step
        if float(np.linalg.norm(step)) < 1e-6:
            break
    if not np.all(np.isfinite(centre)) or np.linalg.norm(centre - start) > radius:
        return start.copy()
    return centre


def fit_velocity(times: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Least-squares slope (3,) of ``positions`` (n, 3) against ``times`` (n,); zero with
    fewer than two distinct times."""
    if times.shape[0] < 2:
        return np.zeros(positions.shape[1])
    dt = times - times.mean()
    spread = float(dt @ dt)
    if spread <= 1e-12:
        return np.zeros(positions.shape[1])
    return dt @ (positions - positions.mean(axis=0)) / spread


def initial_tracks(object_ids: Sequence[str]) -> Tracks:
    """Tracks before the first frame: time NaN, every object never seen (no samples, NaN
    extent, zero velocity, ``last_seen`` NaN)."""
    return Tracks(
        t=np.nan,
        tracks=tuple(
            ObjectTrack(
                object_id=i,
                times=np.zeros(0),
                centroids=np.zeros((0, 3)),
                extent=np.full(3, np.nan),
                velocity=np.zeros(3),
                seen=False,
                last_seen=np.nan,
            )
            for i in object_ids
        ),
    )


def _partial_on_track(old: ObjectTrack, detections: Detections, i: int) -> bool:
    """Whether object ``i``'s detection is a partial view (:attr:`Detections.partial`) of an
    object its track has a sample of (a first view is taken as it is)."""
    return detections.partial is not None and bool(detections.partial[i]) and old.times.size > 0


def _partial_view_only(old: ObjectTrack, detections: Detections, i: int) -> bool:
    """Whether object ``i`` of ``detections`` gives no measurement for its track: not seen,
    or seen only partially (:attr:`Detections.partial`: cut off by the image border, or from
    close by) within its :attr:`Detections.reach` of the track's latest sample. Such a
    centroid is biased by up to about that much, so it only tells that the object is about
    where it was; beyond it, the object has moved and the detection is kept."""
    if not detections.seen[i]:
        return True
    if not _partial_on_track(old, detections, i):
        return False
    moved = float(np.linalg.norm(detections.centroids[i] - old.centroids[-1]))
    return moved <= float(detections.reach[i])


def _partial_sample(old: ObjectTrack, detections: Detections, i: int) -> np.ndarray:
    """The sample (3,) a partial view (:attr:`Detections.partial`) of object ``i`` gives its
    track: the centroid, except in the plane, where it is the point nearest the track's latest
    sample of the disk about the centroid of radius ``reach`` less the visible points' planar
    half-spread (the centres every visible point allows). A whole view, or a first one, gives
    its centroid."""
    centroid = np.asarray(detections.centroids[i], dtype=float)
    if not _partial_on_track(old, detections, i):
        return centroid.copy()
    extent = np.asarray(detections.extents[i], dtype=float)
    half_spread = (
        0.5 * float(np.hypot(extent[0], extent[1])) if np.all(np.isfinite(extent)) else 0.0
    )
    radius = max(float(detections.reach[i]) - half_spread, 0.0)
    offset = old.centroids[-1, :2] - centroid[:2]
    distance = float(np.linalg.norm(offset))
    sample = centroid.copy()
    if distance > radius:
        sample[:2] = centroid[:2] + offset * (radius / distance)
    else:
        sample[:2] = old.centroids[-1, :2]
    return sample


def update_tracks(
    tracks: Tracks, detections: Detections, config: TrackerConfig | None = None
) -> Tracks:
    """``tracks`` advanced by one frame's detections (same object order).

    A seen object gets the sample ``(time, centroid)`` appended (a partial view's sample is
    :func:`_partial_sample`), samples older than ``history`` before it dropped, its extent
    replaced and its velocity refitted; an unseen one, or one seen only cut off and not moved
    (:func:`_partial_view_only`), keeps everything but ``seen`` (False). A frame not newer
    than ``tracks.t`` (or with a NaN time) changes nothing.
    """
    config = config or TrackerConfig()
    t = float(detections.time)
    if not np.isfinite(t) or (np.isfinite(tracks.t) and t <= tracks.t):
        return tracks
    if len(tracks.tracks) != detections.seen.shape[0]:
        raise ValueError(
            f"update_tracks: {len(tracks.tracks)} tracks but detections of"
            f" {detections.seen.shape[0]} objects; build both from the same inventory"
        )
    updated = []
    for i, old in enumerate(tracks.tracks):
        if _partial_view_only(old, detections, i):
            updated.append(
                ObjectTrack(
                    old.object_id,
                    old.times,
                    old.centroids,
                    old.extent,
                    old.velocity,
                    seen=False,
                    last_seen=old.last_seen,
                )
            )
            continue
        times = np.append(old.times, t)
        centroids = np.vstack([old.centroids, _partial_sample(old, detections, i)])
        keep = times >= t - config.history - 1e-9
        times, centroids = times[keep], centroids[keep]
        recent = times >= t - config.velocity_window - 1e-9
        updated.append(
            ObjectTrack(
                old.object_id,
                times,
                centroids,
                extent=detections.extents[i].copy(),
                velocity=fit_velocity(times[recent], centroids[recent]),
                seen=True,
                last_seen=t,
            )
        )
    return Tracks(t=t, tracks=tuple(updated))


def track(
    tracks: Tracks,
    frame: RgbdFrame,
    priors: Sequence[ShapePrior],
    config: TrackerConfig | None = None,
) -> Tracks:
    """One tracker step: :func:`measure` the frame and :func:`update_tracks` (a frame not
    newer than ``tracks.t`` is skipped without measuring)."""
    if not np.isfinite(frame.time) or (np.isfinite(tracks.t) and frame.time <= tracks.t):
        return tracks
    return update_tracks(tracks, measure(frame, priors, config), config)
