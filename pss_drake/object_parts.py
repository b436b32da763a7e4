"""Parts of a perceived segmentation: candidate object masks, their 3-D shape, and which
inventory object each one is (the steps 3-5 of :mod:`pss_drake.segmentation`).

A *part* is a set of pixels of one material class with their back-projected points. Parts
come from depth-aware connected components (:func:`components`), are split into faces and
merged back into objects where one component holds several (:func:`split`), and are
assigned to the inventory's objects (:func:`assign`): to tracks by the Hungarian method on
the distance to the predicted position, the rest by size and shape.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.optimize import linear_sum_assignment

from pss_drake._opencv import cv2

if TYPE_CHECKING:
    from pss_drake.segmentation import ObjectModel, SegmentationConfig

_DIRECTIONS = np.array(
    [
        [1, 0, 0],
        [0, 1, 0],
        [0, 0, 1],
        [1, 1, 0],
        [1, -1, 0],
        [1, 0, 1],
        [1, 0, -1],
        [0, 1, 1],
        [0, 1, -1],
        [1, 1, 1],
        [1, 1, -1],
        [1, -1, 1],
        [-1, 1, 1],
    ],
    dtype=float,
)
_DIRECTIONS /= np.linalg.norm(_DIRECTIONS, axis=1, keepdims=True)
"""Directions along which a part's extreme points are kept: the diameter of a point set is
reached between two of them to within a few percent."""
_NO_MATCH = 1e9
"""Cost of a forbidden pair in an assignment (``linear_sum_assignment`` takes no inf)."""
OVERSHOOT_WEIGHT = 3.0
"""In :func:`misfit`, a visible extent beyond the object's counts this many times one short
of it (a part may be a partial view, never a larger one)."""


def extremes(points: np.ndarray) -> np.ndarray:
    """The points (<= 26, 3) of ``points`` (n, 3) extreme along :data:`_DIRECTIONS`."""
    proj = points @ _DIRECTIONS.T
    return points[np.unique(np.concatenate([proj.argmin(axis=0), proj.argmax(axis=0)]))]


def diameter(points: np.ndarray) -> float:
    """The largest distance between two of ``points`` (m, 3) (use on :func:`extremes`)."""
    diff = points[:, None, :] - points[None, :, :]
    return float(np.sqrt(np.max(np.einsum("ijk,ijk->ij", diff, diff))))


@dataclass
class Part:
    """Pixels (flat indices into the frame) and their world points (n, 3), with the points'
    extremes, span (``diameter``, m) and mean, the unit ``ray`` (3,) from the camera to that
    mean, and the pixels' mean :func:`~pss_drake.segmentation.chromaticity` ``chroma`` (2,)."""

    pixels: np.ndarray
    points: np.ndarray
    chroma: np.ndarray
    extremes: np.ndarray
    diameter: float
    centroid: np.ndarray
    ray: np.ndarray
    scatter: np.ndarray
    """(3, 3) sum of the outer products of the points' deviations from their mean."""
    _distances: np.ndarray | None = None

    @staticmethod
    def of(pixels: np.ndarray, points: np.ndarray, chroma: np.ndarray, p_WC: np.ndarray) -> Part:
        ends = extremes(points)
        centroid = points.mean(axis=0)
        ray = centroid - p_WC
        ray = ray / max(float(np.linalg.norm(ray)), 1e-9)
        deviation = points - centroid
        scatter = deviation.T @ deviation
        return Part(pixels, points, chroma, ends, diameter(ends), centroid, ray, scatter)

    @staticmethod
    def union(parts: Sequence[Part], p_WC: np.ndarray) -> Part:
        sizes = np.array([p.pixels.size for p in parts], dtype=float)
        chroma = np.stack([p.chroma for p in parts]).T @ sizes / sizes.sum()
        return Part.of(
            np.concatenate([p.pixels for p in parts]),
            np.concatenate([p.points for p in parts]),
            chroma,
            p_WC,
        )

    def normal(self, planar: float) -> np.ndarray | None:
        """The unit normal of the points' plane if they lie on one (smallest principal
        variance below ``planar`` times the middle one), else None."""
        if self.points.shape[0] < 6:
            return None
        variances, axes = np.linalg.eigh(np.cov(self.points.T))
        return axes[:, 0] if variances[0] <= planar * max(variances[1], 1e-12) else None


def fit_limits(obj: ObjectModel, config: SegmentationConfig) -> tuple[float, float]:
    """The largest span and the largest width across it (m) of visible points that can be
    (part of) ``obj``: its diameter, and the diagonal of a box's cross-section across its
    longest side (a ball's diameter), each with the tolerance."""
    if len(obj.size) == 3:
        _, b, c = sorted(obj.size, reverse=True)
        across = float(np.hypot(b, c))
    else:
        across = obj.diameter
    grow = 1.0 + config.size_tolerance
    return grow * obj.diameter + config.size_slack, grow * across + config.size_slack


def spread(parts: Sequence[Part]) -> tuple[float, float]:
    """The span and the width across it (m) of the parts' points together: the largest
    distance between two of their extremes, and their extent along the principal axis of
    middle variance."""
    ends = np.concatenate([p.extremes for p in parts])
    if len(parts) == 1:
        scatter = parts[0].scatter
    else:
        sizes = np.array([p.points.shape[0] for p in parts], dtype=float)
        centroids = np.stack([p.centroid for p in parts])
        mean = sizes @ centroids / sizes.sum()
        deviation = centroids - mean
        scatter = sum(p.scatter for p in parts) + (deviation.T * sizes) @ deviation
    _, axes = np.linalg.eigh(scatter)
    return diameter(ends), float(np.ptp(ends @ axes[:, 1]))


def sphere_radius(points: np.ndarray) -> float:
    """Radius of the sphere fitted to ``points`` (n, 3) (algebraic least squares), NaN if
    they cannot fix one."""
    if points.shape[0] < 8:
        return float("nan")
    p = points - points.mean(axis=0)
    A = np.column_stack([2.0 * p, np.ones(p.shape[0])])
    solution, _, rank, _ = np.linalg.lstsq(A, np.einsum("ij,ij->i", p, p), rcond=None)
    r2 = solution[3] + solution[:3] @ solution[:3]
    return float(np.sqrt(r2)) if rank == 4 and r2 > 0.0 else float("nan")


def footprint(xy: np.ndarray) -> tuple[float, float]:
    """Sides ``(long, short)`` m of the least-perimeter rectangle about planar points
    (n, 2). (Not the least-area one: for the L that two faces of a box show, the rectangle
    along the L's hypotenuse has the area of the box's footprint; its perimeter is
    larger.)"""
    if xy.shape[0] < 3:
        return 0.0, 0.0
    hull = cv2.convexHull(xy.astype(np.float32)).reshape(-1, 2).astype(float)
    edges = np.roll(hull, -1, axis=0) - hull
    keep = np.linalg.norm(edges, axis=1) > 0.0
    if not np.any(keep):
        return 0.0, 0.0
    angles = np.arctan2(edges[keep, 1], edges[keep, 0])
    along = hull @ np.stack([np.cos(angles), np.sin(angles)])
    across = hull @ np.stack([-np.sin(angles), np.cos(angles)])
    sides = np.stack([np.ptp(along, axis=0), np.ptp(across, axis=0)], axis=1)
    best = sides[np.argmin(sides.sum(axis=1))]
    return float(best.max()), float(best.min())


def misfit(part: Part, obj: ObjectModel) -> float:
    """How badly a part's visible shape matches ``obj`` (0: as well as can be), from the
    inventory's size: a ball's fitted radius against its own, relative; a box's height and
    footprint (the points' vertical span and :func:`footprint`) against its extents in the
    orientation that fits best, relative to their sum, an overshoot counting
    :data:`OVERSHOOT_WEIGHT` times a shortfall."""
    if obj.sphere_radius > 0.0:
        radius = sphere_radius(part.points)
        if np.isfinite(radius):
            return abs(radius - obj.sphere_radius) / obj.sphere_radius
    if len(obj.size) != 3:
        return max(obj.diameter - part.diameter, 0.0) / obj.diameter
    seen = np.array([np.ptp(part.points[:, 2]), *footprint(part.points[:, :2])])
    best = np.inf
    for k in range(3):
        others = sorted((s for j, s in enumerate(obj.size) if j != k), reverse=True)
        size = np.array([obj.size[k], *others])
        miss = seen - size
        weighted = np.where(miss > 0.0, OVERSHOOT_WEIGHT * miss, -miss)
        best = min(best, float(np.sum(weighted) / size.sum()))
    return best


# -- components ---------------------------------------------------------------------------
def components(
    mask: np.ndarray,
    depth: np.ndarray,
    config: SegmentationConfig,
    value: np.ndarray | None = None,
) -> np.ndarray:
    """Connected components (4-neighbours) of ``mask`` (h, w) bool, neighbours joined
    unless their depths jump or, with ``value`` (h, w) (HSV V), the shading steps: labels
    (h, w) int32, 0 off the mask, 1... on it.

    Two neighbours' depths jump if they differ by more than
    :attr:`SegmentationConfig.depth_jump` and :attr:`~SegmentationConfig.depth_jump_slope`
    times the nearer, and the step is no continuation of the step of the next link along
    the same row or column (within :attr:`~SegmentationConfig.depth_smooth` of it): a
    surface seen at a grazing angle steps far in depth from pixel to pixel, but steadily.

    The links are cells of a grid of twice the resolution (pixel (i, j) at (2i, 2j), its
    link to the right at (2i, 2j + 1), down at (2i + 1, 2j)), so OpenCV's connected
    components on that grid cut exactly the links, no pixel."""
    h, w = mask.shape
    z = np.where(mask, depth, 0.0)  # links need both ends on the mask
    v = value.astype(np.int32) if value is not None else None
    grid = np.zeros((2 * h - 1, 2 * w - 1), dtype=np.uint8)
    grid[::2, ::2] = mask
    for axis, cells in ((1, np.s_[::2, 1::2]), (0, np.s_[1::2, ::2])):
        a = np.s_[:, :-1] if axis == 1 else np.s_[:-1, :]
        b = np.s_[:, 1:] if axis == 1 else np.s_[1:, :]
        step = z[b] - z[a]
        both = mask[a] & mask[b]
        limit = np.maximum(config.depth_jump, config.depth_jump_slope * np.minimum(z[a], z[b]))
        smooth = np.zeros_like(both)
        change = np.abs(np.diff(step, axis=axis))  # step of link k + 1 less step of link k
        valid = both[a] & both[b] if axis == 1 else both[:-1, :] & both[1:, :]
        steady = valid & (change <= config.depth_smooth * np.abs(step[b]))
        steady_back = valid & (change <= config.depth_smooth * np.abs(step[a]))
        smooth[b] |= steady  # link k + 1 continues link k
        smooth[a] |= steady_back  # link k continues link k + 1
        joined = both & ((np.abs(step) <= limit) | smooth)
        if v is not None:
            va, vb = v[a], v[b]
            jump = np.maximum(config.shade_jump_min, config.shade_jump * np.maximum(va, vb))
            joined &= np.abs(va - vb) <= jump
        grid[cells] = joined
    _, labels = cv2.connectedComponents(grid, connectivity=4, ltype=cv2.CV_32S)
    return np.ascontiguousarray(labels[::2, ::2])


def component_pixels(
    mask: np.ndarray,
    depth: np.ndarray,
    config: SegmentationConfig,
    value: np.ndarray | None = None,
) -> list[np.ndarray]:
    """The flat pixel indices (into ``mask``) of each of :func:`components`, computed on
    the mask's bounding box."""
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        return []
    r0, c0, r1, c1 = rows.min(), cols.min(), rows.max() + 1, cols.max() + 1
    window = np.s_[r0:r1, c0:c1]
    shade = value[window] if value is not None else None
    local = groups(components(mask[window], depth[window], config, shade))
    width = c1 - c0
    return [(g // width + r0) * mask.shape[1] + g % width + c0 for g in local]


def groups(labels: np.ndarray) -> list[np.ndarray]:
    """Flat indices (into ``labels``) of the pixels of each label > 0, by label."""
    flat = labels.ravel()
    index = np.flatnonzero(flat)
    index = index[np.argsort(flat[index], kind="stable")]
    counts = np.bincount(flat[index])[1:]
    return [g for g in np.split(index, np.cumsum(counts)[:-1]) if g.size]


# -- tracks --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Prior:
    """What the tracks and the appearance say of one object before a frame: its predicted
    centre (3,) and the ``age`` of its latest sample (s), or None and inf without one; its
    mean chromaticity (2,), or None before it was seen."""

    centre: np.ndarray | None
    age: float
    chroma: np.ndarray | None


def gate(obj: ObjectModel, prior: Prior, config: SegmentationConfig) -> float:
    """How far (m) from its predicted centre a part of ``obj`` may be."""
    growth = min(config.gate_speed * prior.age, config.max_gate_growth)
    return 0.5 * obj.diameter + config.gate_margin + growth


def _colour_distance(part: Part, prior: Prior, config: SegmentationConfig) -> float:
    """The distance of the part's mean chromaticity to the object's, inf beyond
    :attr:`SegmentationConfig.appearance_gate` (0 before the object was seen)."""
    if prior.chroma is None:
        return 0.0
    d = float(np.linalg.norm(part.chroma - prior.chroma))
    return d if d <= config.appearance_gate else np.inf


class ClassScene:
    """What the splitting and the assignment of one class read: the class's objects
    ``members`` (indices into ``objects``), their ``priors``, the ``config``, and the
    per-frame data ``frame`` (``shape``, ``depth``, ``value``, ``p_WC``, ``part(pixels)``)."""

    def __init__(
        self,
        frame,
        members: Sequence[int],
        objects: Sequence[ObjectModel],
        priors: Sequence[Prior],
        config: SegmentationConfig,
    ) -> None:
        self.frame, self.members, self.objects = frame, list(members), objects
        self.priors, self.config = priors, config
        self.gates = np.array(
            [
                gate(o, p, config) if p.centre is not None else -np.inf
                for o, p in zip(objects, priors, strict=True)
            ]
        )
        self.limits = np.array([fit_limits(o, config) for o in objects])
        self.offsets = np.array([o.offset for o in objects])
        self.tracked = np.array([p.centre is not None for p in priors])
        self.centres = np.array([p.centre if p.centre is not None else np.zeros(3) for p in priors])

    def distances(self, part: Part) -> np.ndarray:
        """Per object (n,) the distance, m, from its predicted centre to the part's centre as
        that object (the centroid moved away from the camera by the object's least offset);
        inf without a track. Computed once per part (one frame's objects and priors)."""
        if part._distances is None:
            centres = part.centroid + self.offsets[:, None] * part.ray
            part._distances = np.where(
                self.tracked, np.linalg.norm(centres - self.centres, axis=1), np.inf
            )
        return part._distances

    def fits(self, parts: Sequence[Part], i: int) -> bool:
        """Whether the parts together can be (part of) object ``i``
        (:func:`fit_limits`, :func:`spread`)."""
        span, width = spread(parts)
        return span <= self.limits[i, 0] and width <= self.limits[i, 1]

    def fits_any(self, parts: Sequence[Part]) -> bool:
        """Whether the parts together can be (part of) one of the members."""
        span, width = spread(parts)
        limits = self.limits[self.members]
        return bool(np.any((span <= limits[:, 0]) & (width <= limits[:, 1])))

    def gated(self, part: Part) -> list[int]:
        """The members whose gates hold the part's centre."""
        d = self.distances(part)
        return [i for i in self.members if d[i] <= self.gates[i]]


# -- splitting -----------------------------------------------------------------------------
def needs_split(part: Part, scene: ClassScene) -> bool:
    """Whether a component could hold several objects: no object of its class fits it, or
    it reaches into two tracked objects (some of its points within half an object's
    diameter of its predicted centre, for two of the tracks whose gates hold it)."""
    if not scene.fits_any([part]):
        return True
    gated = scene.gated(part)
    if len(gated) < 2:
        return False
    reached = 0
    for i in gated:
        nearest = np.min(np.linalg.norm(part.points - scene.centres[i], axis=1))
        reached += nearest <= 0.5 * scene.objects[i].diameter
    return reached >= 2


def split(part: Part, scene: ClassScene) -> list[Part]:
    """A component split into faces where the shading steps, the faces merged back into
    objects (:mod:`pss_drake.segmentation`, step 4), and what still spans more than an
    object divided between the tracks (:func:`split_by_tracks`)."""
    frame, config = scene.frame, scene.config
    h, w = frame.shape
    rows, cols = np.divmod(part.pixels, w)
    r0, c0 = rows.min(), cols.min()
    r1, c1 = rows.max() + 1, cols.max() + 1
    window = np.s_[r0:r1, c0:c1]
    mask = np.zeros((r1 - r0, c1 - c0), dtype=bool)
    mask[rows - r0, cols - c0] = True
    labels = components(mask, frame.depth[window], config, frame.value[window])
    local = groups(labels)
    if len(local) <= 1:
        return split_by_tracks(part, scene)
    width = c1 - c0
    current = {k: frame.part((g // width + r0) * w + g % width + c0) for k, g in enumerate(local)}

    def owner(piece: Part) -> int | None:
        """The track nearest the piece (in units of the object's diameter) among those whose
        gates hold it."""
        d = scene.distances(piece)
        near = [(d[i] / scene.objects[i].diameter, i) for i in scene.gated(piece)]
        return min(near)[1] if near else None

    # Which pieces touch: label pairs of right and down neighbours, with the pixels shared.
    pairs = np.concatenate(
        [
            np.column_stack([labels[:, :-1].ravel(), labels[:, 1:].ravel()]),
            np.column_stack([labels[:-1, :].ravel(), labels[1:, :].ravel()]),
        ]
    )
    pairs = pairs[(pairs[:, 0] > 0) & (pairs[:, 1] > 0) & (pairs[:, 0] != pairs[:, 1])]
    keys, shared = np.unique(np.sort(pairs, axis=1) - 1, axis=0, return_counts=True)
    normals = {
        k: [n] if (n := p.normal(config.planar)) is not None else [] for k, p in current.items()
    }
    owners = {k: owner(p) for k, p in current.items()}
    touching: dict[int, dict[int, int]] = {k: {} for k in current}
    for (a, b), count in zip(keys.tolist(), shared.tolist(), strict=True):
        touching[a][b] = touching[a].get(b, 0) + count
        touching[b][a] = touching[b].get(a, 0) + count

    def merge(a: int, b: int) -> None:
        current[a] = Part.union([current[a], current.pop(b)], frame.p_WC)
        normals[a] += normals.pop(b)
        taken = owners.pop(b)
        owners[a] = owners[a] if owners[a] is not None else taken
        for k, count in touching.pop(b).items():
            touching[k].pop(b, None)
            if k != a:
                touching[a][k] = touching[a].get(k, 0) + count
                touching[k][a] = touching[a][k]

    # Slivers (fewer pixels than an object needs) join the neighbour they share most with.
    for k in sorted(current, key=lambda k: (current[k].pixels.size, k)):
        if k in current and current[k].pixels.size < config.min_pixels and touching[k]:
            other = max(touching[k], key=lambda j: (touching[k][j], -j))
            merge(min(k, other), max(k, other))

    def union_span(a: int, b: int) -> float:
        if owners[a] is not None and owners[b] is not None and owners[a] != owners[b]:
            return np.inf
        if any(abs(float(u @ v)) > config.parallel_faces for u in normals[a] for v in normals[b]):
            return np.inf
        pair = [current[a], current[b]]
        who = owners[a] if owners[a] is not None else owners[b]
        if not (scene.fits(pair, who) if who is not None else scene.fits_any(pair)):
            return np.inf
        return diameter(np.concatenate([current[a].extremes, current[b].extremes]))

    spans: dict[tuple[int, int], float] = {}
    while True:
        best, pair = np.inf, None
        for a in sorted(current):
            for b in sorted(touching[a]):
                if a < b:
                    if (a, b) not in spans:
                        spans[a, b] = union_span(a, b)
                    if spans[a, b] < best:
                        best, pair = spans[a, b], (a, b)
        if pair is None:
            break
        merge(*pair)
        spans = {key: span for key, span in spans.items() if not set(key) & set(pair)}
    out = []
    for k in sorted(current):
        if not scene.fits_any([current[k]]):
            out.extend(split_by_tracks(current[k], scene))
        else:
            out.append(current[k])
    return out


def split_by_tracks(part: Part, scene: ClassScene) -> list[Part]:
    """A part divided between the tracks whose gates hold some of its points, each point to
    the nearest predicted centre (in units of the object's diameter); the part itself if
    fewer than two tracks reach it."""
    near = []
    for i in scene.members:
        prior = scene.priors[i]
        if prior.centre is None:
            continue
        d = np.linalg.norm(part.points - prior.centre, axis=1)
        if np.any(d <= scene.gates[i]):
            near.append(d / scene.objects[i].diameter)
    if len(near) < 2:
        return [part]
    nearest = np.argmin(np.stack(near), axis=0)
    return [
        scene.frame.part(part.pixels[nearest == k])
        for k in range(len(near))
        if np.any(nearest == k)
    ]


# -- assignment ----------------------------------------------------------------------------
def _match(
    parts: Sequence[Part], free: list[int], candidates: list[int], scene: ClassScene
) -> dict[int, int]:
    """Hungarian assignment of the ``free`` parts to the tracks of ``candidates``: cost the
    distance from the part's centre to the predicted one (within the gate), plus how far
    the part's span exceeds what fits the object (a part with a sliver of a neighbour in it
    is still nearest its own track), plus the weighted chromaticity distance (within its
    gate): object index -> part index."""
    if not free or not candidates:
        return {}
    config = scene.config
    cost = np.full((len(free), len(candidates)), np.inf)
    for a, k in enumerate(free):
        d = scene.distances(parts[k])
        for b, i in enumerate(candidates):
            if d[i] <= scene.gates[i]:
                overshoot = max(parts[k].diameter - scene.limits[i, 0], 0.0)
                colour = _colour_distance(parts[k], scene.priors[i], config)
                cost[a, b] = d[i] + overshoot + config.appearance_weight * colour
    rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, _NO_MATCH))
    return {candidates[b]: free[a] for a, b in zip(rows, cols, strict=True) if cost[a, b] < np.inf}


def _join(
    parts: Sequence[Part],
    free: list[int],
    out: dict[int, list[Part]],
    rivals: Sequence[int],
    scene: ClassScene,
) -> None:
    """Each ``free`` part within the gate of a matched track, and alike in colour, joins the
    nearest such track whose parts it still fits with (one object seen in pieces, e.g. on
    both sides of another), unless a track of ``rivals`` (not matched yet) is nearer and
    holds it in its gate; the joined parts leave ``free``."""
    for k in list(free):
        d = scene.distances(parts[k])
        best, who = np.inf, None
        for i in rivals:
            if d[i] <= scene.gates[i]:
                best = min(best, d[i])
        for i, assigned in out.items():
            if d[i] > scene.gates[i] or d[i] >= best:
                continue
            if not np.isfinite(_colour_distance(parts[k], scene.priors[i], scene.config)):
                continue
            if scene.fits([*assigned, parts[k]], i):
                best, who = d[i], i
        if who is not None:
            out[who].append(parts[k])
            free.remove(k)


def assign(parts: Sequence[Part], scene: ClassScene) -> dict[int, list[Part]]:
    """The parts of one class assigned to its objects: object index -> its parts
    (:mod:`pss_drake.segmentation`, step 5).

    Tracks seen within :attr:`SegmentationConfig.recent` are matched first, then older ones
    (a stale track's wide gate must not take a piece of an object seen just now); in each
    round parts of at least :attr:`SegmentationConfig.small_part` pixels first, then the
    smaller ones, each followed by :func:`_join`. The parts left go to the objects left by
    :func:`misfit`, plus, for an object with a track, its distance beyond the gate
    (:attr:`SegmentationConfig.distance_weight`; at most
    :attr:`SegmentationConfig.reacquire_distance`), plus the weighted chromaticity
    distance."""
    config, priors = scene.config, scene.priors
    out: dict[int, list[Part]] = {}
    free = list(range(len(parts)))
    tracked = [i for i in scene.members if priors[i].centre is not None]
    recent = [i for i in tracked if priors[i].age <= config.recent]
    older = [i for i in tracked if priors[i].age > config.recent]
    for candidates in (recent, older):
        # Parts of at least ``small_part`` pixels first: a sliver's centre says little.
        for large in (True, False):
            chosen = [k for k in free if (parts[k].pixels.size >= config.small_part) == large]
            left = [i for i in candidates if i not in out]
            for i, k in _match(parts, chosen, left, scene).items():
                out[i] = [parts[k]]
                free.remove(k)
            _join(parts, free, out, [i for i in tracked if i not in out], scene)
    left = [i for i in scene.members if i not in out]
    if not free or not left:
        return out
    cost = np.full((len(free), len(left)), np.inf)
    for a, k in enumerate(free):
        d = scene.distances(parts[k])
        for b, i in enumerate(left):
            if not scene.fits([parts[k]], i):
                continue
            value = misfit(parts[k], scene.objects[i])
            value += config.appearance_weight * _colour_distance(parts[k], priors[i], config)
            if priors[i].centre is not None:
                beyond = max(d[i] - scene.gates[i], 0.0)
                if beyond > config.reacquire_distance:
                    continue
                value += config.distance_weight * beyond
            cost[a, b] = value
    rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, _NO_MATCH))
    for a, b in zip(rows, cols, strict=True):
        if cost[a, b] < np.inf:
            out[left[b]] = [parts[free[a]]]
    return out
