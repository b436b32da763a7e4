"""Perceived segmentation: object masks from an RGB-D frame, without the simulator's labels.

:func:`segment` turns a frame's RGB and depth, with its intrinsics ``K`` and pose ``X_WC``,
into a label image of the form the renderer's segmentation has (per pixel, the index of an
inventory object, or :data:`~pss_drake.camera.NO_OBJECT`), from what a robot may know: the
inventory (per object its shape, size and material class, :mod:`pss_drake.knowledge`), the
floor it stands on, a map of the room's fixed structure (:class:`StaticMap`), its previous
tracks (:class:`~pss_drake.events.Tracks`) and what each object looked like so far
(:class:`Appearance`). The steps:

1. **Colour.** Each material class has a :class:`ColourModel`: ranges of hue and saturation
   (OpenCV's full-range HSV, 0-255 each) and the least value a camera resolves. A rendered
   colour is the material's albedo times its shading, so hue and saturation hold from a lit
   face to one in shadow; the ranges were read off rendered frames of the three scenes. Only
   the inventory's classes are looked for; each mask is closed (3 x 3) to fill highlights.
2. **Background.** A pixel is kept if it hit something (finite depth) higher than
   :attr:`SegmentationConfig.floor_margin` above the floor and outside the map's boxes: the
   floor has the ceiling panel's grey, the room's walls nearly its white.
3. **Components.** Connected components (4-neighbours) of each class's mask, cut where the
   depths of neighbouring pixels jump by more than a continuous surface seen at up to ~80 deg
   from face-on allows.
4. **Splitting.** A component that no object of its class fits (its visible points span more
   than the object's diameter, or more across) or that reaches into two tracked objects is
   split into faces
   where the shading steps (a flat face under directional light has one colour; two faces
   of a box, or two boxes of different shades, differ) and the faces are merged back,
   smallest union first, while the union fits an object of the class, holds no two parallel
   faces (a box shows at most one face per direction) and no two tracks' nearest pieces.
   What still fits no object is divided between the tracks it reaches, point by point.
5. **Association.** Per class, parts are assigned to the objects' tracks by the Hungarian
   method (:func:`scipy.optimize.linear_sum_assignment`) on the 3-D distance from the part's
   centre (its surface centroid moved along the view by the shape's least offset) to the
   track's predicted position, within a gate of about the object's size, and on its colour
   against the object's; a further part within a matched track's gate joins it while their
   union still fits. The parts left go to the objects left (never seen, or not matched) by
   size and shape (:func:`pss_drake.object_parts.misfit`), a part that fits no object to
   none.

The work is numpy, OpenCV and scipy over the 160 x 120 frame, a few milliseconds a frame
(``pss-drake bench tracking`` reports the time).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from pss_drake._opencv import cv2
from pss_drake.camera import NO_OBJECT, RgbdFrame, back_project
from pss_drake.events import Tracks
from pss_drake.immutable import SharedOnCopy, read_only
from pss_drake.mujoco_world import subtree_bodies
from pss_drake.object_parts import (
    ClassScene,
    Part,
    Prior,
    assign,
    component_pixels,
    needs_split,
    split,
)
from pss_drake.scenarios.base import SceneObject
from pss_drake.tracking import ShapePrior, TrackerConfig, track


@dataclass(frozen=True)
class ColourModel:
    """What an RGB camera sees of one material class, in OpenCV's full-range HSV.

    ``hue``: ranges ``(lo, hi)`` of the hue (0-255, inclusive), empty for any hue;
    ``saturation`` ``(lo, hi)``; ``min_value``: darker pixels are too dark to tell (their
    hue and saturation are a few quantisation steps).
    """

    hue: tuple[tuple[int, int], ...]
    saturation: tuple[int, int]
    min_value: int = 8

    def mask(self, hsv: np.ndarray) -> np.ndarray:
        """The pixels (h, w) bool of ``hsv`` (h, w, 3) uint8 that this model accepts."""
        lo_s, hi_s = self.saturation
        ranges = self.hue or ((0, 255),)
        out = np.zeros(hsv.shape[:2], dtype=bool)
        for lo_h, hi_h in ranges:
            out |= cv2.inRange(hsv, (lo_h, lo_s, self.min_value), (hi_h, hi_s, 255)) > 0
        return out


COLOUR_MODELS: Mapping[str, ColourModel] = {
    # Brown board, light and dark (rendered: hue 19-24, saturation 121-143).
    "cardboard_box": ColourModel(hue=((10, 34),), saturation=(95, 175)),
    # Plain wood, light and dark (rendered: hue 21-26, saturation 121-147).
    "wood": ColourModel(hue=((10, 36),), saturation=(95, 175)),
    # An inflated ball: a strongly saturated colour of any hue (rendered: red 1-3 / 177-223,
    # blue 157-159 / 175-214); brown board and wood stay below 150.
    "hollow_ball": ColourModel(hue=(), saturation=(160, 255)),
    # Bluish grey stone (rendered: hue 149-171, saturation 21-40); the floor's grey has
    # saturation 5-7, the walls' 14-18 at hue 26-32.
    "stone": ColourModel(hue=((130, 195),), saturation=(15, 80)),
    # A white panel, grey where shaded (rendered: saturation 0-11): the floor's colour too,
    # which the floor test removes; metal (saturation ~20) stays out.
    "ceiling_tile": ColourModel(hue=(), saturation=(0, 13)),
}
"""The colour model of each material class of :data:`pss_drake.knowledge.MATERIALS`."""
ANY_COLOUR = ColourModel(hue=(), saturation=(0, 255), min_value=0)
"""The model of an object of unknown material: every pixel the background test keeps."""


@dataclass(frozen=True)
class SegmentationConfig:
    """Segmentation settings (this implementation's choices; the paper gives none)."""

    floor_height: float = 0.0
    """Height of the floor the robot stands on, m."""
    floor_margin: float = 0.01
    """Points less than this above the floor are floor, m (the thinnest object, the ceiling
    panel lying flat, is 0.076 m thick; the rendered depth is exact, a real sensor's is
    not)."""
    map_margin: float = 0.03
    """Points within this of a box of the :class:`StaticMap` are the room, m."""
    depth_jump: float = 0.05
    """Neighbouring pixels whose depths differ by more than this, m, ..."""
    depth_jump_slope: float = 0.1
    """... and more than this times the nearer depth are on different surfaces (a surface
    seen 78 deg from face-on steps ~0.11 z a pixel at the camera's 42 px focal length) ..."""
    depth_smooth: float = 0.3
    """... unless the step is within this fraction of the next one along the line (a
    surface at a grazing angle)."""
    shade_jump: float = 0.06
    """When a component is split, neighbouring pixels whose values (HSV V) differ by more
    than this fraction of the larger ..."""
    shade_jump_min: int = 2
    """... and more than this many levels are on different faces."""
    parallel_faces: float = float(np.cos(np.radians(25.0)))
    """Two planar faces whose normals' cosine exceeds this are parallel (two objects)."""
    planar: float = 0.02
    """A face is planar if its smallest principal variance is below this fraction of its
    middle one."""
    size_tolerance: float = 0.12
    """A part fits an object if its visible points span at most (1 + this) times the
    object's diameter ..."""
    size_slack: float = 0.03
    """... plus this, m (about a pixel's footprint at 1.5 m)."""
    gate_margin: float = 0.15
    """A track's gate: half the object's diameter plus this, m, ..."""
    gate_speed: float = 1.5
    """... plus this times the age of its latest sample, m/s (what it may have moved beyond
    its fitted velocity) ..."""
    max_gate_growth: float = 0.75
    """... at most this much, m."""
    recent: float = 0.3
    """Tracks whose latest sample is at most this old, s, are matched first."""
    max_prediction: float = 0.2
    """A track's predicted position extrapolates its velocity at most this long, s (the
    tracker keeps a track's velocity while it sees the object only cut off, at rest or
    not; the gate's growth covers the rest)."""
    reacquire_distance: float = 2.5
    """An object with a track that no part matched takes a part at most this far beyond its
    gate, m (a part farther is another object, or none)."""
    distance_weight: float = 0.5
    """Weight (per m) of that distance against the shape misfit when the parts left are
    given to the objects left."""
    appearance_gate: float = 0.3
    """A part whose mean chromaticity is farther than this from an object's is not it
    (red and blue balls are ~1.6 apart, light and dark board ~0.02)."""
    appearance_weight: float = 0.5
    """Weight (m per unit of chromaticity distance) of colour in the assignments."""
    appearance_rate: float = 0.2
    """Each frame moves an object's mean chromaticity this fraction toward what it shows."""
    small_part: int = 30
    """Parts of fewer pixels are matched to tracks after the larger ones
    (:func:`pss_drake.object_parts.assign`)."""
    min_pixels: int = 6
    """Smaller parts are no object (:attr:`pss_drake.tracking.TrackerConfig.min_pixels`)."""


# -- the room's fixed structure -----------------------------------------------------------
@dataclass(frozen=True, eq=False)
class StaticMap(SharedOnCopy):
    """The room's fixed structure as oriented boxes: what the robot's map knows of walls and
    furniture (the fixed obstacles the filters are given, in 3-D).

    ``centres`` (n, 3) m, ``rotations`` (n, 3, 3) (box axes in the world), ``half_sizes``
    (n, 3) m.
    """

    centres: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    rotations: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    half_sizes: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def __post_init__(self) -> None:
        for name in ("centres", "rotations", "half_sizes"):
            object.__setattr__(self, name, read_only(getattr(self, name), float))

    @staticmethod
    def from_model(model: mujoco.MjModel, objects: Sequence[SceneObject] = ()) -> StaticMap:
        """The bounding boxes of the geoms welded to the world (walls, furniture, fixtures'
        mounts), except planes (the floor) and the inventory's bodies."""
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        excluded = np.zeros(model.nbody, dtype=bool)
        for obj in objects:
            body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, obj.body)
            if body >= 0:
                excluded[subtree_bodies(model, body)] = True
        keep = model.body_weldid[model.geom_bodyid] == 0
        keep &= ~excluded[model.geom_bodyid]
        keep &= model.geom_type != mujoco.mjtGeom.mjGEOM_PLANE
        geoms = np.flatnonzero(keep)
        R = data.geom_xmat[geoms].reshape(-1, 3, 3)
        aabb = model.geom_aabb[geoms]  # centre and half sizes in the geom's frame
        centres = data.geom_xpos[geoms] + np.einsum("nij,nj->ni", R, aabb[:, :3])
        return StaticMap(centres, R, aabb[:, 3:])

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether each of ``points`` (n, 3) lies within ``margin`` of a box (n,) bool."""
        inside = np.zeros(points.shape[0], dtype=bool)
        for c, R, half in zip(self.centres, self.rotations, self.half_sizes, strict=True):
            inside |= np.all(np.abs((points - c) @ R) <= half + margin, axis=1)
        return inside


# -- what the inventory says of each object, and what it looked like -----------------------
@dataclass(frozen=True)
class ObjectModel:
    """What the segmentation uses of one inventory object: its ``material`` class (a key of
    :data:`COLOUR_MODELS`, or ``""``), ``diameter`` (the largest distance between two of its
    points, m), ``sphere_radius`` (0 for a box), ``offset`` (the least distance from its
    visible surface's centroid to its centre, m; :class:`~pss_drake.tracking.ShapePrior`)
    and a box's full extents ``size`` (empty for another shape)."""

    object_id: str
    material: str
    diameter: float
    sphere_radius: float
    offset: float
    size: tuple[float, ...] = ()

    @staticmethod
    def from_object(obj: SceneObject) -> ObjectModel:
        prior = ShapePrior.from_object(obj)
        diameter = prior.diameter if prior.diameter > 0.0 else 2.0 * float(obj.radius)
        material = obj.material if obj.material in COLOUR_MODELS else ""
        size = tuple(float(s) for s in obj.size) if obj.shape == "box" else ()
        return ObjectModel(
            obj.object_id, material, diameter, prior.sphere_radius, prior.offset_range[0], size
        )


def object_models(objects: Sequence[SceneObject]) -> tuple[ObjectModel, ...]:
    """:meth:`ObjectModel.from_object` of each inventory entry."""
    return tuple(ObjectModel.from_object(o) for o in objects)


_HUE_CIRCLE = np.stack(
    [np.cos(np.arange(256) * 2.0 * np.pi / 256.0), np.sin(np.arange(256) * 2.0 * np.pi / 256.0)],
    axis=1,
)
"""The unit vector (256, 2) at each hue's angle (OpenCV full range)."""


def chromaticity(hsv: np.ndarray) -> np.ndarray:
    """Per pixel of ``hsv`` (..., 3) uint8 (OpenCV full range) the point (..., 2) of the
    colour disk: saturation (0-1) times the unit vector at the hue's angle."""
    return _HUE_CIRCLE[hsv[..., 0]] * (hsv[..., 1:2] / 255.0)


@dataclass(frozen=True, eq=False)
class Appearance(SharedOnCopy):
    """What each object (inventory order) looked like so far: ``chroma`` (n, 2), the
    running mean of its pixels' :func:`chromaticity`, and ``frames`` (n,), how many frames
    it was seen in (0: never, its chroma NaN)."""

    chroma: np.ndarray
    frames: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "chroma", read_only(self.chroma, float))
        object.__setattr__(self, "frames", read_only(self.frames, np.int64))

    @staticmethod
    def initial(n: int) -> Appearance:
        return Appearance(np.full((n, 2), np.nan), np.zeros(n, dtype=np.int64))


def update_appearance(
    appearance: Appearance,
    frame: RgbdFrame,
    labels: np.ndarray,
    config: SegmentationConfig | None = None,
) -> Appearance:
    """``appearance`` moved toward the mean chromaticity of each object's pixels in
    ``labels`` (objects with fewer than ``min_pixels`` keep theirs)."""
    config = config or SegmentationConfig()
    n = appearance.frames.shape[0]
    flat = np.asarray(labels).ravel().astype(np.intp)
    seen = (flat >= 0) & (flat < n)
    counts = np.bincount(flat[seen], minlength=n)[:n]
    chroma = chromaticity(cv2.cvtColor(np.asarray(frame.rgb), cv2.COLOR_RGB2HSV_FULL))
    chroma = chroma.reshape(-1, 2)[seen]
    sums = np.stack([np.bincount(flat[seen], chroma[:, k], minlength=n)[:n] for k in (0, 1)], 1)
    shown = counts >= config.min_pixels
    mean = sums / np.maximum(counts, 1)[:, None]
    first = shown & (appearance.frames == 0)
    rate = config.appearance_rate
    new = np.where(first[:, None], mean, appearance.chroma)
    later = shown & ~first
    new[later] = (1.0 - rate) * appearance.chroma[later] + rate * mean[later]
    return Appearance(new, appearance.frames + shown)


# -- the steps -----------------------------------------------------------------------------
class _Frame:
    """One frame's per-pixel data the steps share: depth, value (HSV V), world points and
    chromaticity of the kept pixels (flat, row-major)."""

    def __init__(
        self, frame: RgbdFrame, hsv: np.ndarray, keep: np.ndarray, config: SegmentationConfig
    ) -> None:
        self.config = config
        self.depth = np.asarray(frame.depth, dtype=float)
        self.shape = self.depth.shape
        self.value = hsv[:, :, 2]
        self.p_WC = np.asarray(frame.X_WC)[:3, 3]
        h, w = self.shape
        rows, cols = np.nonzero(keep)
        self.points = np.full((h * w, 3), np.nan)
        self.points[rows * w + cols] = back_project(frame.depth, frame.K, frame.X_WC, rows, cols)
        self.chroma = np.zeros((h * w, 2))
        self.chroma[rows * w + cols] = chromaticity(hsv[rows, cols])

    def part(self, pixels: np.ndarray) -> Part:
        return Part.of(pixels, self.points[pixels], self.chroma[pixels].mean(axis=0), self.p_WC)


def _priors(
    tracks: Tracks | None,
    appearance: Appearance | None,
    n: int,
    time: float,
    config: SegmentationConfig,
) -> list[Prior]:
    """Per object what the tracks predict (its latest centroid moved by its velocity for at
    most ``max_prediction``, not below the floor) and what it looked like."""
    priors = []
    for i in range(n):
        chroma = None
        if appearance is not None and appearance.frames[i] > 0:
            chroma = np.asarray(appearance.chroma[i])
        track = tracks.tracks[i] if tracks is not None else None
        if track is None or track.times.size == 0:
            priors.append(Prior(None, np.inf, chroma))
            continue
        age = max(float(time) - float(track.times[-1]), 0.0) if np.isfinite(time) else 0.0
        ahead = min(age, config.max_prediction)
        centre = np.asarray(track.centroids[-1]) + np.asarray(track.velocity) * ahead
        centre[2] = max(centre[2], config.floor_height)  # nothing falls through the floor
        priors.append(Prior(centre, age, chroma))
    return priors


def segment(
    frame: RgbdFrame,
    objects: Sequence[ObjectModel],
    tracks: Tracks | None = None,
    appearance: Appearance | None = None,
    static_map: StaticMap | None = None,
    config: SegmentationConfig | None = None,
) -> np.ndarray:
    """The perceived label image (h, w) int16 of ``frame``: per pixel the index of the object
    of ``objects`` (:func:`object_models` of the inventory) seen there, or
    :data:`~pss_drake.camera.NO_OBJECT` (see the module docstring).

    Args:
        frame: the RGB-D frame (its ``segmentation`` is not read).
        objects: the inventory's :class:`ObjectModel` s.
        tracks: the tracker's previous tracks, same object order (None: parts are assigned
            by size and shape).
        appearance: what the objects looked like so far (:func:`update_appearance`).
        static_map: the room's fixed structure (None: no map).
        config: the settings.
    """
    config = config or SegmentationConfig()
    h, w = frame.shape
    out = np.full(h * w, NO_OBJECT, dtype=np.int16)
    if not objects:
        return out.reshape(h, w)
    hsv = cv2.cvtColor(np.asarray(frame.rgb), cv2.COLOR_RGB2HSV_FULL)
    finite = np.isfinite(frame.depth)
    # Known classes first: an object of unknown material takes what they leave.
    materials = sorted({o.material for o in objects}, key=lambda m: (m == "", m))
    colour = {m: (COLOUR_MODELS[m] if m else ANY_COLOUR).mask(hsv) & finite for m in materials}
    candidate = np.logical_or.reduce([colour[m] for m in materials])
    rows, cols = np.nonzero(candidate)
    points = back_project(frame.depth, frame.K, frame.X_WC, rows, cols)
    solid = points[:, 2] > config.floor_height + config.floor_margin
    if static_map is not None and static_map.centres.shape[0]:
        solid[solid] = ~static_map.contains(points[solid], config.map_margin)
    keep = np.zeros((h, w), dtype=bool)
    keep[rows[solid], cols[solid]] = True
    data = _Frame(frame, hsv, keep, config)
    priors = _priors(tracks, appearance, len(objects), frame.time, config)
    kernel = np.ones((3, 3), np.uint8)
    claimed = np.zeros((h, w), dtype=bool)
    for material in materials:
        members = [i for i, o in enumerate(objects) if o.material == material]
        scene = ClassScene(data, members, objects, priors, config)
        raw = colour[material] & keep & ~claimed
        closed = cv2.morphologyEx(raw.astype(np.uint8), cv2.MORPH_CLOSE, kernel) > 0
        mask = (raw | closed) & keep & ~claimed
        claimed |= mask
        parts: list[Part] = []
        for pixels in component_pixels(mask, data.depth, config):
            if pixels.size < config.min_pixels:
                continue
            part = data.part(pixels)
            parts.extend(split(part, scene) if needs_split(part, scene) else [part])
        parts = [p for p in parts if p.pixels.size >= config.min_pixels]
        for i, assigned in assign(parts, scene).items():
            for part in assigned:
                out[part.pixels] = i
    return out.reshape(h, w)


def perceived_frame(frame: RgbdFrame, labels: np.ndarray) -> RgbdFrame:
    """``frame`` with its segmentation replaced by ``labels`` (what the tracker measures)."""
    return RgbdFrame(frame.time, frame.rgb, frame.depth, labels, frame.K, frame.X_WC)


def perceive(
    tracks: Tracks,
    appearance: Appearance,
    frame: RgbdFrame,
    objects: Sequence[ObjectModel],
    priors: Sequence[ShapePrior],
    static_map: StaticMap | None = None,
    config: SegmentationConfig | None = None,
    tracker_config: TrackerConfig | None = None,
) -> tuple[Tracks, Appearance, np.ndarray | None]:
    """One tracker step on perceived masks: :func:`segment` the frame with the previous
    ``tracks`` and ``appearance``, :func:`update_appearance`, and
    :func:`~pss_drake.tracking.track` the frame with its segmentation replaced by the
    perceived one. Returns the new tracks, appearance and the perceived labels; a frame not
    newer than ``tracks.t`` changes nothing (labels None)."""
    if not np.isfinite(frame.time) or (np.isfinite(tracks.t) and frame.time <= tracks.t):
        return tracks, appearance, None
    labels = segment(frame, objects, tracks, appearance, static_map, config)
    appearance = update_appearance(appearance, frame, labels, config)
    tracks = track(tracks, perceived_frame(frame, labels), priors, tracker_config)
    return tracks, appearance, labels
