"""Calibration records: what the predictor answered along an episode, where the objects truly
went, and the conformal error entries and event classes that makes.

While a calibration trajectory runs, a :class:`RecordingPredictor` keeps every answer of the
backend with the tracks it was made from, and the simulator's object states are sampled every
:data:`TRUTH_PERIOD`. Afterwards :func:`trajectory_errors` evaluates every answer exactly as
:func:`~pss_drake.calibration.occupancy.predicted_occupancy` does (same forecast, same disk
nodes) against the true planar centre and height at every (object, ``t_k``, ``s``) of the
scenario's index set, within the robot's workspace: an object that has rolled or fallen out of
the robot's reach needs no cover. The episode runner (Drake) is
:mod:`pss_drake.diagrams.calibration`; this module has no Drake in it.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import mujoco
import numpy as np
from scipy.optimize import linear_sum_assignment

from pss_drake.calibration.classes import within_reach
from pss_drake.calibration.conformal import position_errors
from pss_drake.calibration.index_set import EVENT_CLASSES, TIME_TOLERANCE, IndexSet, Region
from pss_drake.calibration.occupancy import answer_classes
from pss_drake.events import EventPrediction, ObjectEvent, ObjectTrack, Tracks
from pss_drake.knowledge import ObjectKnowledge, SceneKnowledge
from pss_drake.motion import ForecastError, MotionConfig, disk_nodes, forecast, never_seen
from pss_drake.mujoco_world import INTEGRATION, geom_aabbs, subtree_geoms
from pss_drake.predictors.base import PredictionRequest, Predictor
from pss_drake.scenarios.base import SceneObject

TRUTH_PERIOD = 0.1
"""The true object states are sampled this often, s (the index set's times are on it)."""


@dataclass(frozen=True, eq=False)
class PredictionRecord:
    """One answer of the backend: observation time, the answer, the tracks it saw, and how
    long ``predict`` took (wall s)."""

    t_k: float
    prediction: EventPrediction
    tracks: Tracks
    latency: float


class RecordingPredictor:
    """A :class:`~pss_drake.predictors.base.Predictor` that passes requests to ``inner`` and
    keeps every answer as a :class:`PredictionRecord` (``records``), timing each call."""

    def __init__(self, inner: Predictor) -> None:
        self.inner = inner
        self.name = inner.name
        self.records: list[PredictionRecord] = []

    def predict(self, request: PredictionRequest) -> EventPrediction:
        start = time.perf_counter()
        answer = self.inner.predict(request)
        latency = time.perf_counter() - start
        self.records.append(PredictionRecord(request.t_k, answer, request.tracks, latency))
        return answer


def answers_to_json(
    records: Sequence[PredictionRecord],
    inventory: Sequence[SceneObject],
    region: Region | None,
) -> str:
    """Everything :func:`trajectory_classes` reads, as JSON: every answer with the tracks it
    was made from, the inventory the episode's occupancy used and the workspace. A saved
    trajectory keeps it so that its event classes can be recomputed when the class rules
    change, without running the episode again (:func:`answers_from_json` reads it back)."""
    return json.dumps(
        {
            "inventory": [asdict(ObjectKnowledge.of(o)) for o in inventory],
            "region": None if region is None else [float(v) for v in region],
            "records": [_record_dict(r) for r in records],
        }
    )


def answers_from_json(
    text: str,
) -> tuple[tuple[PredictionRecord, ...], tuple[ObjectKnowledge, ...], Region | None]:
    """``(records, inventory, region)`` saved by :func:`answers_to_json`."""
    raw = json.loads(text)
    inventory = tuple(
        ObjectKnowledge(**{k: tuple(v) if isinstance(v, list) else v for k, v in o.items()})
        for o in raw["inventory"]
    )
    region = None if raw["region"] is None else tuple(float(v) for v in raw["region"])
    return tuple(_record_from(r) for r in raw["records"]), inventory, region


def _record_dict(record: PredictionRecord) -> dict:
    p = record.prediction
    return {
        "t_k": float(record.t_k),
        "latency": float(record.latency),
        "prediction": {
            "t_k": float(p.t_k),
            "valid": bool(p.valid),
            "reason": p.reason,
            "source": p.source,
            "events": [
                {
                    "object_id": e.object_id,
                    "attachment_state": e.attachment_state,
                    "mechanism": e.mechanism,
                    "release_interval": None
                    if e.release_interval is None
                    else [float(v) for v in e.release_interval],
                    "displacements": None
                    if e.displacements is None
                    else np.asarray(e.displacements, dtype=float).tolist(),
                    "description": e.description,
                    "hypotheses": None
                    if e.hypotheses is None
                    else np.asarray(e.hypotheses, dtype=float).tolist(),
                }
                for e in p.events
            ],
        },
        "tracks": {
            "t": float(record.tracks.t),
            "tracks": [
                {
                    "object_id": t.object_id,
                    "times": t.times.tolist(),
                    "centroids": t.centroids.tolist(),
                    "extent": t.extent.tolist(),
                    "velocity": t.velocity.tolist(),
                    "seen": bool(t.seen),
                    "last_seen": float(t.last_seen),
                }
                for t in record.tracks.tracks
            ],
        },
    }


def _record_from(raw: dict) -> PredictionRecord:
    p = raw["prediction"]
    events = tuple(
        ObjectEvent(
            e["object_id"],
            e["attachment_state"],
            e["mechanism"],
            None if e["release_interval"] is None else tuple(e["release_interval"]),
            None if e["displacements"] is None else np.asarray(e["displacements"], dtype=float),
            e["description"],
            None if e.get("hypotheses") is None else np.asarray(e["hypotheses"], dtype=float),
        )
        for e in p["events"]
    )
    prediction = EventPrediction(p["t_k"], events, p["valid"], p["reason"], p["source"])
    tracks = Tracks(
        raw["tracks"]["t"],
        tuple(
            ObjectTrack(
                t["object_id"],
                np.asarray(t["times"], dtype=float),
                np.asarray(t["centroids"], dtype=float).reshape(-1, 3),
                np.asarray(t["extent"], dtype=float),
                np.asarray(t["velocity"], dtype=float),
                t["seen"],
                t["last_seen"],
            )
            for t in raw["tracks"]["tracks"]
        ),
    )
    return PredictionRecord(raw["t_k"], prediction, tracks, raw["latency"])


@dataclass(frozen=True, eq=False)
class ObjectTruth:
    """True object states over an episode: ``times`` (n,), per object (inventory order)
    planar body centre ``xy`` (n, n_obj, 2) and lowest point ``lowest`` (n, n_obj) [m]."""

    object_ids: tuple[str, ...]
    times: np.ndarray
    xy: np.ndarray
    lowest: np.ndarray

    def index(self, t: np.ndarray) -> np.ndarray:
        """Sample index of each time in ``t`` (-1 where no sample lies within 1 µs)."""
        t = np.asarray(t, dtype=float)
        i = np.clip(np.searchsorted(self.times, t), 0, self.times.size - 1)
        j = np.clip(i - 1, 0, self.times.size - 1)
        best = np.where(np.abs(self.times[j] - t) < np.abs(self.times[i] - t), j, i)
        return np.where(np.abs(self.times[best] - t) <= TIME_TOLERANCE, best, -1)


def object_truth(
    model: mujoco.MjModel,
    objects: Sequence[SceneObject],
    times: np.ndarray,
    states: np.ndarray,
) -> ObjectTruth:
    """:class:`ObjectTruth` from sampled MuJoCo integration states (n, state size) of
    ``model`` at ``times`` (n,): each object's body position and the lowest point of its
    colliding geoms (world AABBs)."""
    times = np.asarray(times, dtype=float)
    states = np.asarray(states, dtype=float)
    size = mujoco.mj_stateSize(model, INTEGRATION)
    if states.shape != (times.size, size):
        raise ValueError(f"states must be ({times.size}, {size}), got {states.shape}")
    data = mujoco.MjData(model)
    bodies = [model.body(o.body).id for o in objects]
    geoms = [subtree_geoms(model, b, colliding=True) for b in bodies]
    xy = np.zeros((times.size, len(objects), 2))
    lowest = np.zeros((times.size, len(objects)))
    for k, state in enumerate(states):
        mujoco.mj_setState(model, data, state, INTEGRATION)
        mujoco.mj_kinematics(model, data)
        for j, (body, g) in enumerate(zip(bodies, geoms, strict=True)):
            xy[k, j] = data.xpos[body, :2]
            lowest[k, j] = geom_aabbs(model, data, g)[:, 2].min()
    return ObjectTruth(tuple(o.object_id for o in objects), times, xy, lowest)


def trajectory_errors(
    records: Sequence[PredictionRecord],
    truth: ObjectTruth,
    inventory: Sequence[SceneObject],
    index_set: IndexSet,
    config: MotionConfig | None = None,
    region: Region | None = None,
) -> np.ndarray:
    """Error entries ``(n_obj, n_obs, n_fut)`` of one trajectory (see
    :func:`~pss_drake.calibration.conformal.position_errors`).

    For each observation time of the index set the answer made at it is forecast on
    ``[0, *future_times]`` (the occupancy's nodes) and compared with the truth at
    ``t_k + s``: the planar distance of the mean from the true centre where the object is
    truly low (lowest point at or below ``config.low_height``), 0 where it is not, +inf where
    it is low but the answer has no disk there or no answer was made at ``t_k``; NaN (no
    claim) for an object never seen by ``t_k``, which has no pose to forecast from. An invalid
    answer (or one the motion model cannot forecast) is the whole plane, which covers
    everything: 0. An index-set object the case lacks has nothing to cover (0). Entries past
    the horizon (or past the truth) are NaN. With ``region`` (the workspace,
    :func:`~pss_drake.calibration.index_set.workspace`), an object truly outside it (no part of
    its footprint within reach of the robot) needs no cover either (0): the guarantee covers
    the robot's workspace.

    Objects the contract cannot tell apart (:meth:`~pss_drake.knowledge.SceneKnowledge.
    interchangeable`, four dominoes of one size and wood) are scored without regard to which
    id the tracker gave which: at each ``t_k`` the group's answers for objects seen by then
    are matched one to one with the group's true objects (:func:`match_interchangeable`),
    and each answer is scored against the object it is matched with. The occupancy is the
    union of every object's disks, so a matching under which every answer's disk holds its
    object still puts every object of the group inside a disk; the score stays a fixed
    function of (input, answer, truth). A true object left unmatched is one of those never
    seen, for which nothing is claimed.
    """
    config = config if config is not None else MotionConfig()
    n_obj, n_obs, n_fut = index_set.shape
    errors = np.zeros(index_set.shape)
    ids = tuple(o.object_id for o in inventory)
    unknown = set(ids) - set(index_set.object_ids)
    if unknown:
        raise ValueError(f"objects {sorted(unknown)} are not in the index set")
    rows = [index_set.object_ids.index(i) for i in ids]
    truth_col = [truth.object_ids.index(i) for i in ids]
    groups = [
        [ids.index(i) for i in group]
        for group in SceneKnowledge.of("", inventory).interchangeable()
    ]
    s_nodes = np.concatenate([[0.0], index_set.future_times])
    by_time = {round(r.t_k, 6): r for r in records}
    for o, t_k in enumerate(index_set.observation_times):
        at = truth.index(t_k + index_set.future_times)
        present = at >= 0
        if index_set.horizon is not None:
            present &= index_set.mask[o]
        true_xy = truth.xy[np.maximum(at, 0)][:, truth_col]  # (n_fut, n, 2)
        true_low = truth.lowest[np.maximum(at, 0)][:, truth_col] <= config.low_height
        if region is not None:
            r = np.array([obj.radius for obj in inventory])[None]
            true_low = true_low & within_reach(true_xy, r, region)
        predicted = np.full((len(ids), n_fut, 2), np.nan)
        has_disk = np.zeros((len(ids), n_fut), dtype=bool)
        record = by_time.get(round(float(t_k), 6))
        whole_plane = False
        if record is not None:
            fs = None
            if record.prediction.valid:
                try:
                    fs = forecast(record.prediction, record.tracks, inventory, config, s_nodes)
                except ForecastError:
                    fs = None
            whole_plane = fs is None
            for j, f in enumerate(fs or ()):
                predicted[j] = f.mean_xy[1:]
                has_disk[j] = disk_nodes(f.low)[1:]
        true_xy, true_low = np.swapaxes(true_xy, 0, 1), np.swapaxes(true_low, 0, 1)
        seen = np.ones(len(ids), dtype=bool)
        if record is not None and not whole_plane:
            seen = np.array([not never_seen(record.tracks.get(i), t_k) for i in ids])
            scored = true_low & present[None]  # entries past the horizon cost nothing
            for group in groups:
                order = match_interchangeable(
                    predicted, has_disk, true_xy, scored, [j for j in group if seen[j]], group
                )
                true_xy[list(order)], true_low[list(order)] = (
                    true_xy[list(order.values())],
                    true_low[list(order.values())],
                )
        e = position_errors(predicted, has_disk, true_xy, true_low)
        errors[rows, o] = 0.0 if whole_plane else e
        # An object never seen by t_k has no pose and no disk: nothing is claimed for it.
        errors[[r for r, s in zip(rows, seen, strict=True) if not s], o] = np.nan
        errors[:, o][:, ~present] = np.nan
    return errors


MATCH_MISS = 1.0e3
"""What an entry no radius covers (+inf: the object low where the answer has no disk) costs
the matching, m: more than any distance in a scene, so the matching avoids it when it can."""


def match_interchangeable(
    predicted: np.ndarray,
    has_disk: np.ndarray,
    true_xy: np.ndarray,
    true_low: np.ndarray,
    answers: Sequence[int],
    objects: Sequence[int],
) -> dict[int, int]:
    """Which true object each of ``answers`` is scored against: ``{answer: object}``, one to
    one, over ``objects`` (indices into the first axis of the arrays, laid out as in
    :func:`trajectory_errors`: ``predicted`` (n, n_fut, 2), ``has_disk`` (n, n_fut),
    ``true_xy`` (n, n_fut, 2), ``true_low`` (n, n_fut)). The matching minimises the summed
    error entries (:func:`~pss_drake.calibration.conformal.position_errors`; no entry (NaN)
    costs 0, an uncovered one :data:`MATCH_MISS`). Ties keep an answer with its own id."""
    answers, objects = list(answers), list(objects)
    if not answers:
        return {}
    cost = np.zeros((len(answers), len(objects)))
    for r, a in enumerate(answers):
        for c, j in enumerate(objects):
            e = position_errors(predicted[a], has_disk[a], true_xy[j], true_low[j])
            e = np.where(np.isinf(e), MATCH_MISS, e)
            cost[r, c] = float(np.nansum(e)) - (1e-9 if a == j else 0.0)
    chosen_rows, chosen_cols = linear_sum_assignment(cost)
    return {answers[r]: objects[c] for r, c in zip(chosen_rows, chosen_cols, strict=True)}


def trajectory_classes(
    records: Sequence[PredictionRecord],
    inventory: Sequence[SceneObject],
    index_set: IndexSet,
    region: Region | None = None,
    config: MotionConfig | None = None,
) -> np.ndarray:
    """The event class of every answer at the index set's observation times, ``(n_obj,
    n_obs)`` indices into :data:`~pss_drake.calibration.index_set.EVENT_CLASSES`
    (:func:`~pss_drake.calibration.classes.answer_class`), laid out as :func:`trajectory_errors`. An
    object without an answer at ``t_k`` (no record, an invalid answer, an object the case
    lacks) is filed as still: its entries are then +inf (no answer) or 0 (whole plane,
    absent), so its row changes no sigma it should not, and a missing answer still scores +inf.
    With ``region`` (the workspace, as the occupancy is given it), an answer that keeps an
    object out of it is ``away`` (:func:`~pss_drake.calibration.occupancy.answer_classes`); one
    the motion model cannot forecast is the whole plane, filed as still.
    """
    config = config if config is not None else MotionConfig()
    n_obj, n_obs, _ = index_set.shape
    classes = np.zeros((n_obj, n_obs), dtype=np.int8)
    rows = {i: k for k, i in enumerate(index_set.object_ids)}
    by_time = {round(r.t_k, 6): r for r in records}
    for o, t_k in enumerate(index_set.observation_times):
        record = by_time.get(round(float(t_k), 6))
        if record is None or not record.prediction.valid:
            continue
        try:
            labels = answer_classes(
                record.prediction, record.tracks, inventory, region=region, config=config
            )
        except (KeyError, ForecastError):
            continue
        for obj, label in zip(inventory, labels, strict=True):
            classes[rows[obj.object_id], o] = EVENT_CLASSES.index(label)
    return classes
