"""The ``world_model`` backend: an executable MuJoCo world rebuilt from what is observed.

The predictor is built from configuration and an optional fitted prior only; it never sees a
case, a scene or a simulator, so it cannot read hidden state (support damage, lifetimes,
future states). Everything it answers comes from the request: the tracks (centroid history,
measured extent, fitted velocity) and the inventory (ids, shapes, sizes). RGB frames are not
used.

*Ceiling* (one fixture per object of the inventory), from its track at ``t_k``:

- falling fast (``v_z < -fall_speed``) -> ``detached`` / ``free_fall``;
- low (centre below ``rest_height``) and slow -> ``grounded`` / ``rest``;
- off the floor but lower than any support can hold it (more than half its longest side
  below where it hung) -> ``detached`` / ``free_fall`` (seen last mid-fall);
- high, hanging tilted from one support (vertical extent well beyond the panel's thickness,
  or a drop of the centroid seen in the track history) -> ``loose`` / ``supported`` with a
  release interval: the fitted prior ``[a, b]`` of the time from the first release to the
  second (:class:`ReleasePrior`), minus the time since the tilt was first seen, clipped at 0
  (the history must show the panel level before the drop; a panel tilted over its whole
  history, at least its span ``T`` ago, gets ``[0, b - T]``; a single sample, ``[a, b]``);
- high, level and not falling, while the episode is inside the prior's *level window*
  (:attr:`ReleasePrior.level_interval`: the fitted range of the absolute time of the fall,
  ``[A, B]``) -> ``uncertain`` / ``supported`` with the release interval
  ``[max(0, A - t_k), B - t_k]``;
- high, level and not falling after that window (or with a prior that has none) ->
  ``secure`` / ``supported``, no release.

*Limitation*: a benign and a hazardous fixture look the same until the first support lets
go (a softened support sags 5 mm, below what the tracker resolves). The level window is the
only answer the observations allow that still covers the fall: in the case distribution the
supports are loaded from the start of the scene, and every hazardous fixture fell inside
``[A, B]``. So a level panel is treated as possibly falling until ``B`` has passed; a benign
fixture then delays the robot until then, and a fixture loaded for a different time (a user
scene) would need its own prior.

*Stack / dominoes*: a MuJoCo model is rebuilt from the inventory (boxes and spheres with
their sizes and the inventory's nominal masses, or the volume times a nominal density per
shape where it gives none). An object at rest within ``placed_tolerance`` of where the
inventory placed it has not moved and starts in its placed pose (centre and orientation: the
scene's layout, like its shapes). Any other starts at its tracked centroid, upright with yaw
0 (the measured extent is a partial, world-axis spread, which cannot give the sign of a yaw,
so none is estimated; a box too low to stand lies in the resting orientation that fits its
centre's height). Objects that rest within ``snap_tolerance`` of the floor or of an object
below are set onto it (tracking noise would otherwise start them interpenetrating or
dropping). Objects at rest (tracked slower than ``rest_speed``, or not seen yet) start
asleep, by touching group (in contact, or one above the other within ``stack_gap``), and a
group keeps its pose until something awake touches it, then wakes as a whole (one MuJoCo
sleep cycle): the rebuilt stack only approximates the real one, and left awake it sways by
itself, which would make every standing stack "moving"; an object no rollout woke is answered
``secure`` (``grounded`` if it lies on the floor with nothing left to fall, like a fallen
slab: :attr:`RolloutConfig.grounded_height`), any other ``uncertain``. A box last seen
moving more than ``motion.carry_on`` s before ``t_k`` is *lost*: its velocity is long past,
so it is taken to have come to rest where the carry-on left it (which stops where a falling
box lands: :attr:`~pss_drake.motion.MotionConfig.land_speed`), dropped onto the support
below, and answered ``uncertain`` (:func:`_lost`; a sphere rolls on); so is a box seen
falling at ``t_k``, where it lands (:func:`_landing`). Rebuilt objects that start inside
each other are pushed apart (:func:`_separate`). The world is rolled out to ``t_k`` + 2.5 s
from the tracked velocities (a sphere on the floor rolls without slipping) under
``n_hypotheses`` hypotheses: the first unperturbed (the inventory's masses, the middle of
the friction range, the measured speeds and headings), the others sampled (per-object mass
factors, one friction coefficient, per-object speed and heading perturbations; the generator
is seeded from ``t_k``, so the same request gets the same answer). Each object's answer is
the mean displacement of its body at dt = 0.5 ... 2.5 s from where the forecast takes it to
be at ``t_k`` (:func:`~pss_drake.motion.reference_centre`: a stale sample carried on at its
measured planar velocity; the placed centre for an object rebuilt there), with the
displacements of each hypothesis (``hypotheses``): the occupancy keeps their spread, which a
mean alone does not carry (a strike that only some hypotheses show averages out). A moving
object whose latest sample is older than ``t_k`` (pipeline lag, or out of view) is not
started there: the rollout begins up to ``motion.carry_on`` s before ``t_k`` with it where
it was seen, so that what it strikes in that time is struck (:func:`_lagged_start`).

Anything unusable (an object without a track, never seen, a NaN centroid or velocity, an
unsupported shape, a simulation that diverges) gives an invalid prediction with a reason;
``predict`` never raises.

The prior is package data (``models/world_model_prior.json``), fitted by
:func:`fit_release_prior` on ceiling cases generated with fresh seeds (never the committed
benchmark cases) and written by :func:`write_prior`.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from importlib.resources import files
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from pss_drake.events import (
    DISPLACEMENT_DT,
    RELEASE_WINDOW,
    EventPrediction,
    ObjectTrack,
    parse_prediction,
)
from pss_drake.motion import (
    MotionConfig,
    landing_time,
    reference_centre,
    resting_height,
    sample_age,
)
from pss_drake.predictors.base import PredictionRequest
from pss_drake.scenarios.base import SceneObject

PRIOR_RESOURCE = "world_model_prior.json"
"""The fitted release prior, package data of :mod:`pss_drake.models`."""
PRIOR_SEEDS = (1, 2, 3)
"""Seeds of the ceiling cases the committed prior was fitted on (the committed benchmark
cases use :data:`pss_drake.scenarios.registry.CASE_SEED`, never these)."""
PRIOR_MARGIN = 0.25
"""The fitted range of release gaps is widened by this on each side, s: the tilt is seen
~0.1 s after the first release, and the training cases do not show the extremes."""
FIT_COMMAND = (
    "python -c 'from pss_drake.predictors.world_model import fit_release_prior, write_prior;"
    ' write_prior(fit_release_prior(), "models/world_model_prior.json")\''
)
"""How the committed prior was made."""
SOURCE = "world_model"
SAME_TIME = 1e-9
"""Track samples up to this after ``t_k`` count as at ``t_k``, s."""


@dataclass(frozen=True)
class ReleasePrior:
    """When the second support lets go: ``interval`` ``(a, b)`` s after the first, the
    fitted range of ``gaps`` widened by ``margin``; ``level_interval`` ``(A, B)`` s after the
    scene began, the fitted range of the absolute ``fall_times`` widened by ``margin`` (None:
    a level panel is answered secure); ``seeds`` and ``command`` say how it was fitted."""

    interval: tuple[float, float]
    gaps: tuple[float, ...] = ()
    margin: float = 0.0
    seeds: tuple[int, ...] = ()
    command: str = ""
    level_interval: tuple[float, float] | None = None
    fall_times: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        a, b = self.interval
        if not 0.0 <= a <= b <= RELEASE_WINDOW:
            raise ValueError(
                f"ReleasePrior: interval must satisfy 0 <= a <= b <= {RELEASE_WINDOW},"
                f" got {self.interval}"
            )
        if self.level_interval is not None:
            lo, hi = self.level_interval
            if not 0.0 <= lo <= hi:
                raise ValueError(
                    f"ReleasePrior: level_interval must satisfy 0 <= A <= B, got "
                    f"{self.level_interval}"
                )

    def to_dict(self) -> dict[str, Any]:
        raw = asdict(self)
        raw["interval"] = list(self.interval)
        raw["gaps"] = list(self.gaps)
        raw["seeds"] = list(self.seeds)
        raw["level_interval"] = None if self.level_interval is None else list(self.level_interval)
        raw["fall_times"] = list(self.fall_times)
        return raw

    @staticmethod
    def from_dict(raw: dict[str, Any]) -> ReleasePrior:
        return ReleasePrior(
            interval=(float(raw["interval"][0]), float(raw["interval"][1])),
            gaps=tuple(float(g) for g in raw.get("gaps", ())),
            margin=float(raw.get("margin", 0.0)),
            seeds=tuple(int(s) for s in raw.get("seeds", ())),
            command=str(raw.get("command", "")),
            level_interval=(
                None
                if raw.get("level_interval") is None
                else (float(raw["level_interval"][0]), float(raw["level_interval"][1]))
            ),
            fall_times=tuple(float(t) for t in raw.get("fall_times", ())),
        )


def load_prior() -> ReleasePrior:
    """The committed prior (package data)."""
    text = files("pss_drake.models").joinpath(PRIOR_RESOURCE).read_text()
    return ReleasePrior.from_dict(json.loads(text))


def write_prior(prior: ReleasePrior, path: Path | str) -> Path:
    """Write a prior as JSON (the committed one lives in ``models/``)."""
    path = Path(path)
    path.write_text(json.dumps(prior.to_dict(), indent=2, sort_keys=True) + "\n")
    return path


def fit_release_prior(
    seeds: Sequence[int] = PRIOR_SEEDS, margin: float = PRIOR_MARGIN
) -> ReleasePrior:
    """Fit the release prior on training trajectories: the ceiling cases of ``seeds``
    (``ceiling.generate_cases(seed)``), simulated by the scenario's timeline; of every
    hazardous case the gap from the first release to the second and the time of the second
    (the fall). Training only: it simulates the cases; the predictor never does."""
    from pss_drake.scenarios import ceiling

    gaps, falls = [], []
    for seed in seeds:
        for case in ceiling.generate_cases(seed):
            first, second = ceiling.release_times(case)
            if case.hazardous and first is not None and second is not None:
                gaps.append(round(second - first, 4))
                falls.append(round(second, 4))
    if not gaps:
        raise ValueError(f"no hazardous ceiling case with two releases for seeds {seeds}")
    a = max(0.0, min(gaps) - margin)
    b = min(RELEASE_WINDOW, max(gaps) + margin)
    return ReleasePrior(
        interval=(round(a, 4), round(b, 4)),
        gaps=tuple(gaps),
        margin=margin,
        seeds=tuple(seeds),
        command=FIT_COMMAND,
        level_interval=(round(max(0.0, min(falls) - margin), 4), round(max(falls) + margin, 4)),
        fall_times=tuple(falls),
    )


@dataclass(frozen=True)
class CeilingRules:
    """Thresholds of the ceiling classification (this backend's choices)."""

    fall_speed: float = 0.8
    """Falling when the fitted ``v_z`` is below minus this, m/s. Above 0.5 m/s: the
    panel drooping after its first release reaches ~0.5 m/s over the tracker's 0.5 s window
    and must not read as a fall."""
    rest_height: float = 0.5
    """A centre below this is on the floor (the panel hangs ~2 m up), m."""
    rest_speed: float = 0.3
    """... and at rest when slower than this, m/s."""
    tilt_extent: float = 0.12
    """Tilted when the measured vertical extent exceeds the panel's thickness by this, m (a
    level panel is 0.076 m thick; one drooping ~20 deg from one support spans ~0.4 m)."""
    onset_drop: float = 0.04
    """The history shows the tilt's onset when the centre drops this far below its first
    sample, m (it drops ~0.2 m as the panel droops), ..."""
    plateau: float = 0.3
    """... after holding level for at least this long, s, ..."""
    hang_margin: float = 0.1
    """A centre more than half the panel's longest side plus this below where it hung (its
    placed centre, else the highest sample of its track) is below any pose a support can
    hold it in: it is falling, m."""
    plateau_band: float = 0.02
    """... within this band, m; the onset is the first sample below the band. A panel
    swinging from one support (about +-0.06 m, period ~1.2 s) holds no such plateau, so its
    swing is not taken for the onset."""


@dataclass(frozen=True)
class RolloutConfig:
    """The route-scene world model (this backend's choices; how the separation and the
    hypotheses were chosen: see docs/experiments.md)."""

    n_hypotheses: int = 6
    timestep: float = 0.004
    """Physics step, s (the route scenes' own)."""
    box_density: float = 300.0
    sphere_density: float = 1500.0
    """Nominal densities, kg/m^3, for an object the inventory gives no mass of: light boxes
    and slabs, denser balls. A poor guess where a light sphere rests on light boxes (the
    stack's target is 1/50 of this), which is why the inventory's masses are used when given."""
    mass_log_sigma: float = 0.4
    """Per-object mass factor ``exp(N(0, this))`` about the nominal mass."""
    friction: tuple[float, float] = (0.3, 0.9)
    """Sliding friction of every geom ~ U(range), per hypothesis."""
    speed_sigma: float = 0.1
    """Per-object speed factor ``1 + N(0, this)``."""
    heading_sigma: float = np.radians(5.0)
    """Per-object rotation of the planar velocity ~ N(0, this), rad."""
    snap_tolerance: float = 0.05
    """An object whose bottom is within this of a support below is set onto it, m."""
    snap_speed: float = 0.2
    """... if it moves vertically slower than this, m/s."""
    rest_speed: float = 0.1
    """An object tracked slower than this (or not seen yet, at its placed centre) is at rest:
    it starts asleep (MuJoCo sleeping) and stays where it is until something awake touches
    it, m/s. The rebuilt world only approximates the real one (upright at yaw 0 at partial-view
    centroids), so a standing stack left awake in it may sway or topple by itself."""
    placed_tolerance: float = 0.1
    """An object at rest whose tracked centre at ``t_k`` is within this of where the inventory
    placed it (:attr:`~pss_drake.scenarios.base.SceneObject.placed`, with ``placed_quat``) has
    not moved: it is rebuilt at its placed pose, m. Its tracked centroid is biased by what the
    camera sees of it (up to ~8 cm up, for the top box of a stack seen from below its top), and
    its yaw cannot be measured from a world-axis extent (rebuilt upright at yaw 0, a stack
    turned toward a ball would take the strike on its narrow end and not tip)."""
    grounded_height: float = 0.1
    """An object at rest on the floor whose centre is within this of its lowest resting
    height (a box on its largest face, or near it; a sphere on the floor) has nothing left
    to fall: asleep through every rollout it is answered ``grounded``, not ``secure``, m. A
    standing domino or a block on a stack still holds its fall; debris does not."""
    separation_tolerance: float = 0.005
    """Penetration left to the contact solver, m (its soft contacts resolve this much gently)."""
    separation_passes: int = 20
    """Most pushes per rebuild; each moves every pair still overlapping apart once."""
    stack_gap: float = 0.1
    """Objects at rest one above the other (footprints overlapping) with a vertical gap up to
    this belong to one touching group even where they do not touch in the rebuild, m. A partial
    view biases an upper box's centroid upward, so it may start a few cm above the box that
    holds it (more than ``snap_tolerance``); in a group of its own, it would stay asleep in
    mid-air when the box below is struck away, and be answered ``secure``."""
    seed: int = 0x5EED
    """Mixed with ``t_k`` to seed the hypotheses."""
    motion: MotionConfig = field(default_factory=MotionConfig)
    """How a stale track is carried on to ``t_k`` (:func:`~pss_drake.motion.reference_centre`):
    the rollout starts there, and the answer is relative to it, as the forecast reads it."""


@dataclass(frozen=True)
class WorldModelConfig:
    ceiling: CeilingRules = field(default_factory=CeilingRules)
    rollout: RolloutConfig = field(default_factory=RolloutConfig)


class PredictionFailure(ValueError):
    """Why a request cannot be answered (becomes an invalid prediction)."""


def _samples(track: ObjectTrack, t_k: float) -> tuple[np.ndarray, np.ndarray]:
    """The track's samples at or before ``t_k``: times (n,), centroids (n, 3)."""
    times = np.asarray(track.times, dtype=float).ravel()
    centroids = np.asarray(track.centroids, dtype=float)
    if centroids.shape != (times.size, 3):
        raise PredictionFailure(f"{track.object_id}: malformed track {centroids.shape}")
    keep = times <= t_k + SAME_TIME
    return times[keep], centroids[keep]


def _observed(request: PredictionRequest, object_id: str) -> tuple[ObjectTrack, np.ndarray]:
    """The object's track and its centre at ``t_k``, or a failure saying why not. An object
    not seen yet with a placed centre in the inventory is there, at rest."""
    try:
        track = request.tracks.get(object_id)
    except KeyError:
        raise PredictionFailure(f"no track for {object_id}") from None
    times, centroids = _samples(track, request.t_k)
    obj = next((o for o in request.inventory if o.object_id == object_id), None)
    if times.size == 0 and obj is not None and obj.placed is not None:
        placed = np.array(obj.placed, dtype=float)
        at_rest = ObjectTrack(
            object_id,
            np.array([request.t_k]),
            placed[None],
            _half_extents(obj) * 2.0,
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


class WorldModelPredictor:
    """The ``world_model`` backend (see the module docstring).

    ``config``: thresholds and rollout settings; ``prior``: the release prior (default: the
    committed one, :func:`load_prior`). Nothing else: it knows no case or scene.
    """

    name = SOURCE

    def __init__(
        self, *, config: WorldModelConfig | None = None, prior: ReleasePrior | None = None
    ) -> None:
        self.config = config or WorldModelConfig()
        self.prior = prior if prior is not None else load_prior()

    def predict(self, request: PredictionRequest) -> EventPrediction:
        try:
            if request.scenario == "ceiling":
                answers = [self._ceiling_answer(request, obj) for obj in request.inventory]
            else:
                answers = _rollout_answers(request, self.config.rollout)
        except PredictionFailure as failure:
            return EventPrediction.invalid(request.t_k, str(failure), SOURCE)
        except Exception as error:  # noqa: BLE001 - the protocol: never raise
            return EventPrediction.invalid(
                request.t_k, f"world model failed: {type(error).__name__}: {error}", SOURCE
            )
        return parse_prediction(
            answers, t_k=request.t_k, known_ids=request.object_ids, source=SOURCE
        )

    # -- ceiling --------------------------------------------------------------------------
    def _ceiling_answer(self, request: PredictionRequest, obj: SceneObject) -> dict:
        rules = self.config.ceiling
        track, centre = _observed(request, obj.object_id)
        vz = float(track.velocity[2])
        speed = float(np.linalg.norm(track.velocity))
        answer = {"id": obj.object_id}
        if vz < -rules.fall_speed:
            return answer | {
                "attachment_state": "detached",
                "evolution": "free_fall",
                "release_interval_s": None,
                "motion": f"falling at {-vz:.2f} m/s",
            }
        if centre[2] < rules.rest_height:
            if speed < rules.rest_speed:
                return answer | {
                    "attachment_state": "grounded",
                    "evolution": "rest",
                    "release_interval_s": None,
                    "motion": "lying on the floor",
                }
            return answer | {
                "attachment_state": "detached",
                "evolution": "free_fall",
                "release_interval_s": None,
                "motion": "low and moving: settling on the floor",
            }
        if _below_any_hang(obj, track, centre, request.t_k, rules):
            return answer | {
                "attachment_state": "detached",
                "evolution": "free_fall",
                "release_interval_s": None,
                "motion": "below where any support could hold it: falling",
            }
        thickness = min(obj.size) if obj.shape == "box" and len(obj.size) == 3 else 0.0
        extent_z = float(np.asarray(track.extent, dtype=float)[2])
        tilted = np.isfinite(extent_z) and extent_z > thickness + rules.tilt_extent
        times, centroids = _samples(track, request.t_k)
        onset = _tilt_onset(times, centroids[:, 2], rules)
        if not tilted and onset is None:
            level = self.prior.level_interval
            if level is not None and request.t_k < level[1]:
                lo, hi = level
                return answer | {
                    "attachment_state": "uncertain",
                    "evolution": "supported",
                    "release_interval_s": [max(0.0, lo - request.t_k), hi - request.t_k],
                    "motion": "level; a fixture like it falls within the fitted window",
                }
            return answer | {
                "attachment_state": "secure",
                "evolution": "supported",
                "release_interval_s": None,
                "motion": "level and still: no sign of failure",
            }
        a, b = self.prior.interval
        if onset is not None:  # the tilt began inside the history: that long ago
            elapsed = request.t_k - onset
            interval = [max(0.0, a - elapsed), max(0.0, b - elapsed)]
            motion = f"hanging from one support, tilted {elapsed:.2f} s ago"
        elif times.size > 1:  # tilted over the whole history: at least that long ago
            elapsed = request.t_k - float(times[0])
            interval = [0.0, max(0.0, b - elapsed)]
            motion = f"hanging from one support for over {elapsed:.2f} s"
        else:
            interval = [a, b]
            motion = "hanging from one support, onset unknown"
        return answer | {
            "attachment_state": "loose",
            "evolution": "supported",
            "release_interval_s": interval,
            "motion": motion,
        }


def _below_any_hang(
    obj: SceneObject, track: ObjectTrack, centre: np.ndarray, t_k: float, rules: CeilingRules
) -> bool:
    """Whether the fixture's centre is lower than any support can hold it: more than half its
    longest side plus :attr:`CeilingRules.hang_margin` below where it hung (the placed
    centre, else the highest sample of the track). Hanging from one edge drops the centre by
    at most half the longest side; a centre below that, off the floor, is in the air (a
    fixture seen last mid-fall, out of view since)."""
    if obj.placed is not None:
        hung = float(obj.placed[2])
    else:
        _, centroids = _samples(track, t_k)
        hung = float(np.max(centroids[:, 2]))
    longest = max(obj.size) if obj.shape == "box" and len(obj.size) == 3 else 0.0
    return float(centre[2]) < hung - 0.5 * longest - rules.hang_margin


def _tilt_onset(times: np.ndarray, z: np.ndarray, rules: CeilingRules) -> float | None:
    """When the panel began to droop, if the track history shows it: the first sample that
    leaves the level band of the history's first one, downward, after a level plateau, the
    drop later exceeding ``onset_drop`` (:class:`CeilingRules`)."""
    if z.size < 2 or z[0] - z.min() <= rules.onset_drop:
        return None
    i = int(np.argmax(np.abs(z - z[0]) > rules.plateau_band))
    if z[i] > z[0] or times[i - 1] - times[0] < rules.plateau:
        return None
    return float(times[i])


# -- route scenes ---------------------------------------------------------------------------
def _half_extents(obj: SceneObject) -> np.ndarray:
    """Half extents (3,) of an inventory object's bounding box upright at yaw 0, m."""
    if obj.shape == "box" and len(obj.size) == 3:
        return 0.5 * np.asarray(obj.size, dtype=float)
    if obj.shape == "sphere" and len(obj.size) >= 1:
        return np.full(3, float(obj.size[0]))
    raise PredictionFailure(
        f"{obj.object_id}: the world model rebuilds boxes (3 extents) and spheres (radius),"
        f" got {obj.shape!r} with size {obj.size}"
    )


def _volume(obj: SceneObject) -> float:
    if obj.shape == "sphere":
        return 4.0 / 3.0 * np.pi * float(obj.size[0]) ** 3
    return float(np.prod(obj.size))


LYING_QUATS = (
    np.array([1.0, 0.0, 0.0, 0.0]),
    np.array([np.sqrt(0.5), np.sqrt(0.5), 0.0, 0.0]),
    np.array([np.sqrt(0.5), 0.0, np.sqrt(0.5), 0.0]),
)
"""Orientations a box may rest in, (w, x, y, z): upright, on its side (local y vertical),
on its end (local x vertical)."""
LYING_AXES = ((0, 1, 2), (0, 2, 1), (2, 1, 0))
"""World (x, y, z) half extents of each orientation, as indices into the local ones."""


def _at_rest(velocities: np.ndarray, cfg: RolloutConfig) -> np.ndarray:
    """Which objects (n,) bool are tracked slower than :attr:`RolloutConfig.rest_speed`."""
    return np.linalg.norm(velocities, axis=1) < cfg.rest_speed


def _unmoved(
    inventory: Sequence[SceneObject],
    centres: np.ndarray,
    velocities: np.ndarray,
    cfg: RolloutConfig,
) -> np.ndarray:
    """Which objects are where the inventory placed them, at rest (n,) bool: at rest
    (:func:`_at_rest`), centre within :attr:`RolloutConfig.placed_tolerance` of the placed
    one, and the placed orientation known."""
    out = _at_rest(velocities, cfg)
    for i, obj in enumerate(inventory):
        if obj.placed is None or obj.placed_quat is None:
            out[i] = False
            continue
        near = np.linalg.norm(centres[i] - np.asarray(obj.placed, dtype=float))
        out[i] &= near <= cfg.placed_tolerance
    return out


def _poses(
    inventory: Sequence[SceneObject],
    centres: np.ndarray,
    velocities: np.ndarray,
    cfg: RolloutConfig,
    dropped: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Start centres (n, 3), orientations (n, 4) and world-axis half extents (n, 3) of the
    rebuilt objects, and which of them start at their placed pose (n,) bool.

    An object that has not moved (:func:`_unmoved`) starts at its placed pose. A ``dropped``
    box (n,) bool (:func:`_lost`, :func:`_landing`) lies on its largest face. Any other is
    upright at yaw 0, except a box whose centre is too low to stand upright: it lies in the
    resting orientation whose half height is closest to its centre's height. Then, lowest
    first, slow objects near a support (the floor, or the top of an object below whose
    footprint overlaps theirs) are set onto it, and dropped ones onto the highest support
    below them, however far.
    """
    local = np.array([_half_extents(o) for o in inventory])
    out = np.array(centres, dtype=float)
    quats = np.tile(LYING_QUATS[0], (len(inventory), 1))
    half = local.copy()
    dropped = np.zeros(len(inventory), bool) if dropped is None else np.asarray(dropped, bool)
    unmoved = _unmoved(inventory, out, velocities, cfg) & ~dropped
    for i, obj in enumerate(inventory):
        if dropped[i] and obj.shape == "box":
            k = int(np.argmin([local[i, axes[2]] for axes in LYING_AXES]))
            quats[i] = LYING_QUATS[k]
            half[i] = local[i, list(LYING_AXES[k])]
        elif unmoved[i]:
            out[i] = obj.placed
            quats[i] = obj.placed_quat
            rotation = np.zeros(9)
            mujoco.mju_quat2Mat(rotation, quats[i])
            half[i] = np.abs(rotation.reshape(3, 3)) @ local[i]  # its bounding box's
        elif obj.shape == "box" and out[i, 2] < local[i, 2] - cfg.snap_tolerance:
            k = int(np.argmin([abs(local[i, axes[2]] - out[i, 2]) for axes in LYING_AXES]))
            quats[i] = LYING_QUATS[k]
            half[i] = local[i, list(LYING_AXES[k])]
    placed: list[int] = []
    for i in np.argsort(out[:, 2] - half[:, 2]):
        bottom = out[i, 2] - half[i, 2]
        if dropped[i] or abs(velocities[i, 2]) < cfg.snap_speed:
            support = 0.0
            for j in placed:
                top = out[j, 2] + half[j, 2]
                overlaps = np.all(np.abs(out[i, :2] - out[j, :2]) < half[i, :2] + half[j, :2])
                if overlaps and top <= bottom + cfg.snap_tolerance:
                    support = max(support, top)
            if dropped[i] or abs(bottom - support) <= cfg.snap_tolerance:
                out[i, 2] = support + half[i, 2]
        out[i, 2] = max(out[i, 2], half[i, 2])  # never start inside the floor
        placed.append(int(i))
    return out, quats, half, unmoved


def _build_model(
    inventory: Sequence[SceneObject], centres: np.ndarray, quats: np.ndarray, cfg: RolloutConfig
) -> mujoco.MjModel:
    """The rebuilt world, each object at its start pose (``centres``, ``quats``), with
    sleeping enabled (:func:`_sleep_at_rest`)."""
    spec = mujoco.MjSpec()
    spec.option.timestep = cfg.timestep
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 100.0
    spec.option.enableflags |= mujoco.mjtEnableBit.mjENBL_SLEEP
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05])
    for i, obj in enumerate(inventory):
        half = _half_extents(obj)
        body = spec.worldbody.add_body(
            name=obj.object_id, pos=centres[i].tolist(), quat=quats[i].tolist()
        )
        body.add_freejoint()
        sphere = obj.shape == "sphere"
        density = cfg.sphere_density if sphere else cfg.box_density
        if obj.mass is not None and not (np.isfinite(obj.mass) and obj.mass > 0.0):
            raise PredictionFailure(f"{obj.object_id}: the inventory's mass {obj.mass} is not > 0")
        body.add_geom(
            type=mujoco.mjtGeom.mjGEOM_SPHERE if sphere else mujoco.mjtGeom.mjGEOM_BOX,
            size=[half[0], 0.0, 0.0] if sphere else half.tolist(),
            mass=obj.mass if obj.mass is not None else density * _volume(obj),
        )
    return spec.compile()


def _separate(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    bodies: np.ndarray,
    give_way: np.ndarray,
    cfg: RolloutConfig,
) -> np.ndarray:
    """Push apart the rebuilt objects (free ``bodies``, inventory order) that start
    interpenetrating by more than :attr:`RolloutConfig.separation_tolerance`, moving their
    start positions (``model.qpos0``, which ``mj_resetData`` restores) along the contact
    normal; returns the start centres (n, 3). Tracks are sampled at different times, carried
    on and started back along their velocities (:func:`_lagged_start`), so two rebuilt
    objects may start inside each other; left to it, MuJoCo's contact solver throws them
    apart, faster than anything was measured moving.

    ``give_way`` (n,) ranks who moves: of an overlapping pair the object of the higher rank
    moves alone, two of one rank share the push, and two of rank 0 (objects rebuilt where the
    scene placed them, whose layout does not overlap) are left to the solver. The floor never
    moves: an object inside it is lifted. Pushes repeat, at most
    :attr:`RolloutConfig.separation_passes` times, until no pair overlaps that much (an
    object pushed into another is pushed again)."""
    index = {int(b): k for k, b in enumerate(bodies)}
    address = model.jnt_qposadr[model.body_jntadr[bodies]]
    rank = np.asarray(give_way, dtype=int)
    for _ in range(cfg.separation_passes):
        mujoco.mj_resetData(model, data)
        mujoco.mj_forward(model, data)
        shift = np.zeros((len(bodies), 3))
        for contact in data.contact[: data.ncon]:
            depth = -float(contact.dist) - cfg.separation_tolerance
            if depth <= 0.0:
                continue
            pair = [index.get(int(model.geom_bodyid[g])) for g in (contact.geom1, contact.geom2)]
            level = np.array([-1 if k is None else rank[k] for k in pair])
            if level.max() <= 0:
                continue  # two placed objects (or one and the floor): the layout's own
            share = (level == level.max()).astype(float)
            share /= share.sum()
            normal = np.asarray(contact.frame[:3], dtype=float)  # from geom1 toward geom2
            for k, sign, part in zip(pair, (-1.0, 1.0), share, strict=True):
                if k is not None and part > 0.0:
                    push = sign * part * depth * normal
                    # Of the object's contacts this pass, the largest push along each axis
                    # (a box on a box touches at up to four points with one normal).
                    shift[k] = np.where(np.abs(push) > np.abs(shift[k]), push, shift[k])
        if not np.any(shift):
            break
        for k, adr in enumerate(address):
            model.qpos0[adr : adr + 3] += shift[k]
    mujoco.mj_resetData(model, data)
    mujoco.mj_forward(model, data)
    return np.array(data.xpos[bodies], dtype=float)


def _touching_groups(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    bodies: np.ndarray,
    centres: np.ndarray,
    half: np.ndarray,
    cfg: RolloutConfig,
) -> np.ndarray:
    """A group label per object (the lowest index of its group): objects in contact at the
    start pose (after ``mj_forward``), or one above the other with overlapping footprints and
    a vertical gap of at most :attr:`RolloutConfig.stack_gap`, are in one group."""
    group = list(range(len(bodies)))

    def root(i: int) -> int:
        while group[i] != i:
            i = group[i]
        return i

    def join(a: int, b: int) -> None:
        ra, rb = root(a), root(b)
        group[max(ra, rb)] = min(ra, rb)

    index = {int(b): i for i, b in enumerate(bodies)}
    for contact in data.contact[: data.ncon]:
        a = index.get(int(model.geom_bodyid[contact.geom1]))
        b = index.get(int(model.geom_bodyid[contact.geom2]))
        if a is not None and b is not None:
            join(a, b)
    for a in range(len(bodies)):
        for b in range(a + 1, len(bodies)):
            overlaps = np.all(np.abs(centres[a, :2] - centres[b, :2]) < half[a, :2] + half[b, :2])
            gap = abs(centres[a, 2] - centres[b, 2]) - half[a, 2] - half[b, 2]
            if overlaps and gap <= cfg.stack_gap:
                join(a, b)
    return np.array([root(i) for i in range(len(bodies))])


def _sleep_at_rest(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    bodies: np.ndarray,
    at_rest: np.ndarray,
    centres: np.ndarray,
    half: np.ndarray,
    cfg: RolloutConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Start asleep every touching group (:func:`_touching_groups`, at the start pose) whose
    objects are all ``at_rest``. Returns which objects sleep, and each object's group label.
    A sleeping object keeps its pose until an awake body touches its group
    (:func:`_link_sleeping_groups`). A group that holds a moving object stays awake: MuJoCo
    would refuse to put it to sleep."""
    mujoco.mj_resetData(model, data)
    mujoco.mj_forward(model, data)
    groups = _touching_groups(model, data, bodies, centres, half, cfg)
    asleep = ~np.isin(groups, groups[~at_rest])  # no member of its group is moving
    model.tree_sleep_policy[model.body_treeid[bodies[asleep]]] = mujoco.mjtSleepPolicy.mjSLEEP_INIT
    return asleep, groups


def _link_sleeping_groups(
    data: mujoco.MjData, trees: np.ndarray, groups: np.ndarray, asleep: np.ndarray
) -> None:
    """Make each sleeping group one MuJoCo sleep cycle (``tree_asleep`` holds, per sleeping
    tree, the next tree of its cycle), so that a touch anywhere wakes the whole group, as it
    would wake a sleeping island. ``mj_resetData`` builds the cycles from contacts alone, and
    a box that starts a few cm above the box holding it is not in contact with it. Call after
    every ``mj_resetData``."""
    for label in np.unique(groups[asleep]):
        members = trees[asleep & (groups == label)]
        data.tree_asleep[members] = np.roll(members, -1)


def _ages(request: PredictionRequest) -> np.ndarray:
    """How much older than ``t_k`` each object's latest sample is (n,) s
    (:func:`~pss_drake.motion.sample_age`)."""
    return np.array(
        [sample_age(request.tracks.get(o.object_id), request.t_k) for o in request.inventory]
    )


def _lost(
    inventory: Sequence[SceneObject], ages: np.ndarray, velocities: np.ndarray, cfg: RolloutConfig
) -> np.ndarray:
    """Which objects (n,) bool are boxes last seen (``ages``, :func:`_ages`) moving more
    than ``motion.carry_on`` s before ``t_k``: taken to have come to rest where the carry-on
    left them, dropped onto the support below and answered ``uncertain``. Their velocity was
    fitted mid-fall or mid-tumble, and boxes stop within a second of landing; restarted with
    it at every later ``t_k``, a fallen block would be answered moving while it lies still.
    A sphere keeps its velocity: it rolls on."""
    boxes = np.array([o.shape == "box" for o in inventory])
    stale = ages > cfg.motion.carry_on + SAME_TIME
    return stale & boxes & ~_at_rest(velocities, cfg)


def _landing(
    inventory: Sequence[SceneObject],
    latest: np.ndarray,
    velocities: np.ndarray,
    lost: np.ndarray,
    cfg: RolloutConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Which objects (n,) bool are boxes seen falling (tracked downward faster than
    ``motion.land_speed``, not ``lost``) that are taken to rest where they land, and where
    that is (n, 3): the latest sample carried on at its planar velocity until its centre
    would reach its lowest resting height under gravity
    (:func:`~pss_drake.motion.landing_time`); others: ``latest``. Such a box is dropped onto
    the support below there, lying on its largest face, and answered ``uncertain``: its
    velocity is that of a topple or a fall, which the landing ends, and restarted with it a
    toppling slab would slide on across the floor. A box without known extents has no
    landing height and is rolled out as it is."""
    where = np.array(latest, dtype=float)
    speed = cfg.motion.land_speed
    fall = np.array(
        [
            landing_time(float(c[2]), float(v[2]), o, cfg.motion) if o.shape == "box" else np.inf
            for o, c, v in zip(inventory, latest, velocities, strict=True)
        ]
    )
    falling = np.isfinite(fall) & (velocities[:, 2] < -speed) & ~np.asarray(lost, bool)
    where[falling, :2] += velocities[falling, :2] * fall[falling, None]
    return falling, where


def _grounded(
    inventory: Sequence[SceneObject], centres: np.ndarray, half: np.ndarray, cfg: RolloutConfig
) -> np.ndarray:
    """Which rebuilt objects (n,) bool rest on the floor within
    :attr:`RolloutConfig.grounded_height` of their lowest resting height
    (:func:`~pss_drake.motion.resting_height`)."""
    lowest = np.array([resting_height(o) for o in inventory], dtype=float)
    on_floor = centres[:, 2] - half[:, 2] <= cfg.snap_tolerance
    return on_floor & (centres[:, 2] - lowest <= cfg.grounded_height)


def _lagged_start(
    ages: np.ndarray,
    seen: np.ndarray,
    latest: np.ndarray,
    velocities: np.ndarray,
    cfg: RolloutConfig,
) -> tuple[np.ndarray, float]:
    """Where the rollout starts each object (n, 3), and how long before ``t_k`` that is, s.

    ``seen`` is where the forecast takes each object to be at ``t_k``: its latest sample
    (``latest``, ``ages`` s before it, :func:`_ages`), carried on at its planar velocity
    for up to ``motion.carry_on`` s
    (:func:`~pss_drake.motion.reference_centre`). Carried on in a straight line, a ball last
    seen rolling into a domino may be put on the far side of it, and the domino it struck
    answered "still". So the rollout starts ``lag`` s before ``t_k`` (the
    longest carry of a moving object, at most ``carry_on``), with each moving object back
    along its velocity from its latest sample, so that it passes that sample when it was
    taken, and runs through the lag before the answer's times: the carry-on goes through the
    world's physics (also where the forecast's carry stops at a landing,
    :attr:`~pss_drake.motion.MotionConfig.land_speed`). Objects at rest start where they
    are."""
    moving = ~_at_rest(velocities, cfg)
    carried = np.minimum(ages, cfg.motion.carry_on)
    lag = float(np.max(carried[moving], initial=0.0))
    lag = round(lag / cfg.timestep) * cfg.timestep
    start = np.array(seen, dtype=float)
    back = (lag - carried[moving])[:, None]
    start[moving, :2] = latest[moving, :2] - velocities[moving, :2] * back
    return start, lag


def _rollout_answers(request: PredictionRequest, cfg: RolloutConfig) -> list[dict]:
    inventory = request.inventory
    if not inventory:
        return []
    observed = [_observed(request, obj.object_id) for obj in inventory]
    velocities = np.array([np.asarray(track.velocity, dtype=float) for track, _ in observed])
    # Where the forecast will start each object (the tracked centre carried on to t_k).
    seen = np.array(
        [
            reference_centre(request.tracks.get(obj.object_id), request.t_k, obj, cfg.motion)
            for obj in inventory
        ]
    )
    ages = _ages(request)
    lost = _lost(inventory, ages, velocities, cfg)
    latest = np.array([centre for _, centre in observed], dtype=float)
    landing, landed = _landing(inventory, latest, velocities, lost, cfg)
    # Come to rest where the carry-on left it, or where the fall ends.
    velocities[lost | landing] = 0.0
    start, lag = _lagged_start(ages, seen, latest, velocities, cfg)
    start[landing, :2] = landed[landing, :2]
    dropped = lost | landing
    centres, quats, half, unmoved = _poses(inventory, start, velocities, cfg, dropped=dropped)
    # Answers are displacements from where the forecast starts each object (the tracked
    # centre), but from the placed centre for one rebuilt there (its centroid's bias is no
    # motion).
    origin = np.where(unmoved[:, None], centres, seen)
    model = _build_model(inventory, centres, quats, cfg)
    data = mujoco.MjData(model)
    bodies = np.array([model.body(obj.object_id).id for obj in inventory])
    # Moving objects (carried on, started back along their velocities) give way to objects
    # at rest, and those to objects rebuilt where the scene placed them.
    rank = np.where(unmoved, 0, np.where(_at_rest(velocities, cfg), 1, 2))
    centres = _separate(model, data, bodies, rank, cfg)
    grounded = _grounded(inventory, centres, half, cfg)
    at_rest, groups = _sleep_at_rest(
        model, data, bodies, _at_rest(velocities, cfg), centres, half, cfg
    )
    mass0 = model.body_mass.copy()
    inertia0 = model.body_inertia.copy()
    n = len(inventory)
    t_seed = int(round(abs(request.t_k) * 1000.0))
    rng = np.random.default_rng([cfg.seed, t_seed, int(request.t_k < 0)])
    knots = np.round((lag + np.asarray(DISPLACEMENT_DT)) / cfg.timestep).astype(int)
    steps = np.diff(np.concatenate([[0], knots]))
    radius = np.array([o.size[0] if o.shape == "sphere" else 0.0 for o in inventory])
    on_floor = (radius > 0) & (np.abs(centres[:, 2] - radius) <= cfg.snap_tolerance)
    each = np.zeros((cfg.n_hypotheses, len(knots), n, 3))
    trees = model.body_treeid[bodies]
    woken = ~at_rest  # an object awake at some point of some rollout
    for h in range(cfg.n_hypotheses):
        factor = np.exp(rng.normal(0.0, cfg.mass_log_sigma, size=n))
        friction = rng.uniform(*cfg.friction)
        speed = 1.0 + rng.normal(0.0, cfg.speed_sigma, size=n)
        heading = rng.normal(0.0, cfg.heading_sigma, size=n)
        if h == 0:  # unperturbed; drawn all the same, so the others' draws stay
            factor, friction = np.ones(n), 0.5 * sum(cfg.friction)
            speed, heading = np.ones(n), np.zeros(n)
        model.body_mass[:] = mass0
        model.body_inertia[:] = inertia0
        model.body_mass[bodies] = mass0[bodies] * factor
        model.body_inertia[bodies] = inertia0[bodies] * factor[:, None]
        model.geom_friction[:, 0] = friction
        c, s = np.cos(heading), np.sin(heading)
        v = velocities.copy()
        v[:, 0] = c * velocities[:, 0] - s * velocities[:, 1]
        v[:, 1] = s * velocities[:, 0] + c * velocities[:, 1]
        v *= speed[:, None]
        v[at_rest] = 0.0
        mujoco.mj_resetData(model, data)  # every object at its start pose (the model's)
        _link_sleeping_groups(data, trees, groups, at_rest)
        qvel = data.qvel.reshape(n, 6)
        qvel[:, :3] = v
        qvel[on_floor, 3] = -v[on_floor, 1] / radius[on_floor]
        qvel[on_floor, 4] = v[on_floor, 0] / radius[on_floor]
        for k, nstep in enumerate(steps):
            # In chunks no longer than a woken tree must stay awake, so no wake is missed.
            for chunk in np.diff(np.append(np.arange(0, nstep, mujoco.mjMINAWAKE), nstep)):
                mujoco.mj_step(model, data, nstep=int(chunk))
                woken |= data.tree_awake[trees].astype(bool)
            each[h, k] = data.xpos[bodies] - origin
    # A group is disturbed as a whole (it also wakes as one: _link_sleeping_groups).
    woken = np.isin(groups, groups[woken])
    mean = each.mean(axis=0)
    if not np.all(np.isfinite(each)):
        raise PredictionFailure("the rollout diverged (non-finite positions)")
    dt = np.asarray(DISPLACEMENT_DT)
    states = np.where(woken | dropped, "uncertain", np.where(grounded, "grounded", "secure"))
    answers = []
    for i, obj in enumerate(inventory):
        answer = {
            "id": obj.object_id,
            # Secure (or grounded, debris on the floor): asleep through every rollout,
            # nothing reached it; uncertain: something did, or where it came to rest is
            # only assumed.
            "attachment_state": str(states[i]),
            "displacements": np.column_stack([dt, mean[:, i]]).round(4).tolist(),
            "motion": f"mean of {cfg.n_hypotheses} MuJoCo rollouts",
            "hypotheses": [
                np.column_stack([dt, each[h, :, i]]).round(4).tolist()
                for h in range(cfg.n_hypotheses)
            ],
        }
        answers.append(answer)
    return answers
