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
  or a drop of the centroid seen in the track history) -> ``loose`` / ``free_fall`` with a
  release interval: the fitted prior ``[a, b]`` of the time from the first release to the
  second (:class:`ReleasePrior`), minus the time since the tilt was first seen, clipped at 0
  (the history must show the panel level before the drop; a panel tilted over its whole
  history, at least its span ``T`` ago, gets ``[0, b - T]``; a single sample, ``[a, b]``);
- high, level and not falling, while the episode is inside the prior's *level window*
  (:attr:`ReleasePrior.level_interval`: the fitted range of the absolute time of the fall,
  ``[A, B]``) -> ``uncertain`` / ``free_fall`` with the release interval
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

*Stack / dominoes*: a MuJoCo world is rebuilt from the tracks and the inventory and rolled out
under sampled hypotheses (:mod:`pss_drake.predictors.rollout`).

An object never seen by ``t_k`` has no pose (the contract, :mod:`pss_drake.knowledge`, gives
none): it is answered ``uncertain`` with no motion
(:func:`~pss_drake.predictors.observed.unseen_answer`), and the occupancy has no disk for it
until it is seen. Anything else unusable (an object without a track, a NaN centroid or
velocity, an unsupported shape, a simulation that diverges) gives an invalid prediction with a
reason; ``predict`` never raises.

The prior is package data (:mod:`pss_drake.predictors.release_prior`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pss_drake.events import EventPrediction, ObjectTrack, parse_prediction
from pss_drake.knowledge import ObjectKnowledge
from pss_drake.predictors.base import PredictionRequest
from pss_drake.predictors.observed import (
    PredictionFailure,
    Unseen,
    observed,
    samples,
    unseen_answer,
)
from pss_drake.predictors.release_prior import ReleasePrior, load_prior
from pss_drake.predictors.rollout import RolloutConfig, rollout_answers

SOURCE = "world_model"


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
    """A centre more than half the panel's longest side plus this below where it hung (the
    highest sample of its track) is below any pose a support can hold it in: it is falling,
    m."""
    plateau_band: float = 0.02
    """... within this band, m; the onset is the first sample below the band. A panel
    swinging from one support (about +-0.06 m, period ~1.2 s) holds no such plateau, so its
    swing is not taken for the onset."""


@dataclass(frozen=True)
class WorldModelConfig:
    ceiling: CeilingRules = field(default_factory=CeilingRules)
    rollout: RolloutConfig = field(default_factory=RolloutConfig)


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
                answers = rollout_answers(request, self.config.rollout)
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
    def _ceiling_answer(self, request: PredictionRequest, obj: ObjectKnowledge) -> dict:
        rules = self.config.ceiling
        try:
            track, centre = observed(request, obj.object_id)
        except Unseen:
            return unseen_answer(obj.object_id)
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
        times, centroids = samples(track, request.t_k)
        onset = _tilt_onset(times, centroids[:, 2], rules)
        if not tilted and onset is None:
            level = self.prior.level_interval
            if level is not None and request.t_k < level[1]:
                lo, hi = level
                return answer | {
                    "attachment_state": "uncertain",
                    "evolution": "free_fall",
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
            "evolution": "free_fall",
            "release_interval_s": interval,
            "motion": motion,
        }


def _below_any_hang(
    obj: ObjectKnowledge, track: ObjectTrack, centre: np.ndarray, t_k: float, rules: CeilingRules
) -> bool:
    """Whether the fixture's centre is lower than any support can hold it: more than half its
    longest side plus :attr:`CeilingRules.hang_margin` below where it hung (the highest sample
    of its track). Hanging from one edge drops the centre by at most half the longest side; a
    centre below that, off the floor, is in the air (a fixture seen last mid-fall, out of view
    since)."""
    _, centroids = samples(track, t_k)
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
