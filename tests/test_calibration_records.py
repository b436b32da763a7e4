"""Calibration records: the recorded answers, the true object states, and the error entries
and event classes of one trajectory."""

import dataclasses
import math

import mujoco
import numpy as np
import pytest

from pss_drake.calibration.index_set import EVENT_CLASSES, IndexSet
from pss_drake.calibration.records import (
    ObjectTruth,
    PredictionRecord,
    RecordingPredictor,
    answers_from_json,
    answers_to_json,
    match_interchangeable,
    object_truth,
    trajectory_classes,
    trajectory_errors,
)
from pss_drake.events import EventPrediction, ObjectEvent, ObjectTrack, Tracks
from pss_drake.knowledge import ObjectKnowledge, SceneKnowledge
from pss_drake.mujoco_world import INTEGRATION
from pss_drake.predictors.base import PredictionRequest
from pss_drake.scenarios.base import SceneObject

BALL = SceneObject("ball", "ball", 0.15, shape="sphere", size=(0.15,))
BOX = SceneObject("box", "box", 0.3, shape="box", size=(0.4, 0.4, 0.4))
INDEX = IndexSet(("ball", "box", "absent"), np.array([1.0, 2.0, 3.0]), [0.5, 1.0, 1.5], 4.0)
"""One row per object (the layout of one trajectory's errors); ``absent`` is not in the
case."""


def _track(object_id, centre, t_k):
    """Seen at rest at ``centre`` in two frames up to ``t_k``."""
    return ObjectTrack(
        object_id,
        np.array([t_k - 0.05, t_k]),
        np.tile(np.asarray(centre, dtype=float), (2, 1)),
        np.full(3, 0.3),
        np.zeros(3),
        True,
        t_k,
    )


def unseen_track(object_id):
    """A track with no sample: the tracker has never seen the object."""
    return ObjectTrack(
        object_id, np.zeros(0), np.zeros((0, 3)), np.full(3, np.nan), np.zeros(3), False, np.nan
    )


def _rows(dx):
    """Displacements at 0.5 ... 2.5 s: dx per 0.5 s along x."""
    dt = np.array([0.5, 1.0, 1.5, 2.0, 2.5])
    return np.column_stack([dt, dx * dt / 0.5, np.zeros(5), np.zeros(5)])


def _record(t_k, events, centres):
    tracks = Tracks(t_k, tuple(_track(k, c, t_k) for k, c in centres.items()))
    return PredictionRecord(t_k, EventPrediction(t_k, tuple(events)), tracks, 0.0)


def _truth(xy, lowest, ids=("ball", "box"), times=None):
    times = np.round(np.arange(0.0, 4.05, 0.1), 6) if times is None else times
    xy = np.broadcast_to(np.asarray(xy, dtype=float), (times.size, len(ids), 2)).copy()
    lowest = np.broadcast_to(np.asarray(lowest, dtype=float), (times.size, len(ids))).copy()
    return ObjectTruth(tuple(ids), times, xy, lowest)


def _ball_and_box_records():
    """t_k = 1: the ball moves 0.1 m per 0.5 s, the box stays; t_k = 2: invalid (the whole
    plane); t_k = 3: no answer at all."""
    centres = {"ball": (0.0, 0.0, 0.15), "box": (5.0, 0.0, 0.2)}
    return [
        _record(
            1.0,
            [
                ObjectEvent("ball", "uncertain", "displacement", None, _rows(0.1)),
                ObjectEvent("box", "uncertain", "displacement", None, _rows(0.0)),
            ],
            centres,
        ),
        PredictionRecord(2.0, EventPrediction.invalid(2.0, "garbled"), Tracks(2.0), 0.0),
    ]


def test_recording_predictor_passes_answers_through_and_times_them():
    class Fixed:
        name = "fixed"

        def predict(self, request):
            return EventPrediction.invalid(request.t_k, "nothing", "fixed")

    recorder = RecordingPredictor(Fixed())
    request = PredictionRequest(2.0, "stack", (), Tracks(2.0), (BALL,))
    answer = recorder.predict(request)
    assert recorder.name == "fixed" and answer.reason == "nothing"
    [record] = recorder.records
    assert record.t_k == 2.0 and record.prediction is answer and record.tracks is request.tracks
    assert record.latency >= 0.0


def test_object_truth_reads_body_centres_and_lowest_points():
    xml = """<mujoco><worldbody>
      <body name="b" pos="1 2 0.5"><freejoint/><geom type="box" size="0.1 0.2 0.3"/></body>
    </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    states = []
    for z in (0.5, 0.3):
        data.qpos[:3] = [1.0, 2.0, z]
        state = np.zeros(mujoco.mj_stateSize(model, INTEGRATION))
        mujoco.mj_getState(model, data, state, INTEGRATION)
        states.append(state)
    obj = SceneObject("b", "b", 0.25, shape="box", size=(0.2, 0.4, 0.6))
    truth = object_truth(model, [obj], np.array([0.0, 0.1]), np.array(states))
    np.testing.assert_allclose(truth.xy[:, 0], [[1.0, 2.0], [1.0, 2.0]])
    np.testing.assert_allclose(truth.lowest[:, 0], [0.2, 0.0], atol=1e-12)
    assert truth.index(np.array([0.1, 0.05, 0.1 + 1e-9])).tolist() == [1, -1, 1]
    with pytest.raises(ValueError, match="states must be"):
        object_truth(model, [obj], np.array([0.0]), np.array(states))


def test_error_entries_follow_the_occupancy():
    inventory = [BALL, BOX]
    records = _ball_and_box_records()
    # The truth: the ball at rest at the origin, the box low at x = 5.3.
    truth = _truth([[0.0, 0.0], [5.3, 0.0]], [0.0, 0.0])
    e = trajectory_errors(records, truth, inventory, INDEX)
    assert e.shape == (3, 3, 3)
    np.testing.assert_allclose(e[0, 0], [0.1, 0.2, 0.3])  # the prediction moved, truth did not
    np.testing.assert_allclose(e[1, 0], [0.3, 0.3, 0.3])
    np.testing.assert_array_equal(e[:2, 1], 0.0)  # the whole plane covers everything
    np.testing.assert_array_equal(e[2, :2], 0.0)  # an object the case lacks
    # No answer at t_k = 3 while the objects are low: uncoverable; past 4 s: outside the set.
    assert np.isinf(e[:2, 2, :2]).all() and np.isnan(e[:, 2, 2]).all()
    # Truly high objects need no cover.
    high = trajectory_errors(
        records, _truth([[9.0, 9.0], [9.0, 9.0]], [2.0, 2.0]), inventory, INDEX
    )
    np.testing.assert_array_equal(high[:, :2], 0.0)
    # Nor do objects out of the robot's workspace: the box at x = 5.3 beyond its end.
    region = (-1.0, 3.0, 1.0)
    within = trajectory_errors(records, truth, inventory, INDEX, region=region)
    np.testing.assert_array_equal(within[1], np.where(np.isnan(e[1]), np.nan, 0.0))
    assert np.isinf(e[1, 2, :2]).all()  # (it was uncoverable without the workspace)
    np.testing.assert_array_equal(within[0], e[0])
    # An object the index set lacks cannot be scored.
    crate = SceneObject("crate", "crate", 0.3, shape="box", size=(0.4, 0.4, 0.4))
    with pytest.raises(ValueError, match="not in the index set"):
        trajectory_errors(records, truth, [BALL, crate], INDEX)


SLABS = tuple(
    SceneObject(f"slab{i}", f"slab{i}", 0.3, shape="box", size=(0.1, 0.5, 1.0), material="wood")
    for i in range(3)
)


def test_interchangeable_objects_are_scored_whichever_id_the_tracker_gave_them():
    """Three slabs the contract cannot tell apart: the tracker named the one at y = 1 slab0
    and the one at y = 0 slab1 (truly the other way round), and never saw slab2. Each answer
    is scored against the slab it is matched with, and nothing is claimed for the unseen."""
    index = IndexSet(tuple(o.object_id for o in SLABS), np.array([1.0]), [0.5, 1.0], 2.0)
    still = _rows(0.0)
    centres = {"slab0": (0.0, 1.0, 0.5), "slab1": (0.0, 0.0, 0.5)}
    events = [ObjectEvent(i, "grounded", "displacement", None, still) for i in centres]
    events.append(ObjectEvent("slab2", "uncertain", "displacement", None, still))
    tracks = Tracks(1.0, (*(_track(k, c, 1.0) for k, c in centres.items()), unseen_track("slab2")))
    record = PredictionRecord(1.0, EventPrediction(1.0, tuple(events)), tracks, 0.0)
    ids = ("slab0", "slab1", "slab2")
    truth = _truth([[0.0, 0.05], [0.0, 1.0], [3.0, 0.0]], [0.0, 0.0, 0.0], ids=ids)
    e = trajectory_errors([record], truth, SLABS, index)
    np.testing.assert_allclose(e[0, 0], [0.0, 0.0])  # slab0's answer holds the slab at y = 1
    np.testing.assert_allclose(e[1, 0], [0.05, 0.05])
    assert np.isnan(e[2, 0]).all()
    # Objects the contract tells apart keep their ids: a ball is not matched with a box.
    assert SceneKnowledge.of("", [BALL, BOX]).interchangeable() == ()
    assert SceneKnowledge.of("", SLABS).interchangeable() == (ids,)


def test_the_matching_is_one_to_one_and_prefers_covered_entries():
    predicted = np.array([[[0.0, 0.0]], [[1.0, 0.0]]])
    has_disk = np.array([[True], [False]])
    true_xy = np.array([[[1.0, 0.0]], [[0.0, 0.0]]])
    low = np.ones((2, 1), dtype=bool)
    # Answer 1 has no disk: whichever object it gets is uncovered, so answer 0 takes the one
    # it holds exactly, and the two are matched one to one.
    assert match_interchangeable(predicted, has_disk, true_xy, low, [0, 1], [0, 1]) == {
        0: 1,
        1: 0,
    }
    assert match_interchangeable(predicted, has_disk, true_xy, low, [], [0, 1]) == {}
    # With one answer seen, it is matched with the nearest of the group.
    assert match_interchangeable(predicted, has_disk, true_xy, low, [0], [0, 1]) == {0: 1}


def test_answer_classes_follow_the_index_set():
    classes = trajectory_classes(_ball_and_box_records(), [BALL, BOX], INDEX)
    # At 1 s the ball is moving and the box, answered still but "uncertain", doubtful;
    # everything else (invalid, no answer, absent) is filed as still.
    moving, doubtful = EVENT_CLASSES.index("moving"), EVENT_CLASSES.index("doubtful")
    np.testing.assert_array_equal(classes, [[moving, 0, 0], [doubtful, 0, 0], [0, 0, 0]])
    # Given the workspace, the box at x = 5 beyond its end is answered away; the ball, within
    # it, keeps its class.
    away = EVENT_CLASSES.index("away")
    region = (-1.0, 3.0, 1.0)
    classes = trajectory_classes(_ball_and_box_records(), [BALL, BOX], INDEX, region=region)
    np.testing.assert_array_equal(classes, [[moving, 0, 0], [away, 0, 0], [0, 0, 0]])


def test_saved_answers_give_back_the_records_and_their_classes():
    # What a trajectory file keeps of its answers (an invalid one, a track never seen: NaN)
    # is what the class rules read, to the bit.
    records = list(_ball_and_box_records())
    unseen = ObjectTrack(
        "box",
        np.zeros(0),
        np.zeros((0, 3)),
        np.full(3, np.nan),
        np.full(3, np.nan),
        False,
        math.nan,
    )
    records.append(
        PredictionRecord(
            3.0, EventPrediction.invalid(3.0, "bad json", "vlm"), Tracks(3.0, (unseen,)), 0.25
        )
    )
    region = (-1.0, 3.0, 1.0)
    text = answers_to_json(records, [BALL, BOX], region)
    back, inventory, got_region = answers_from_json(text)
    assert inventory == tuple(ObjectKnowledge.of(o) for o in (BALL, BOX))
    assert got_region == region
    assert [r.t_k for r in back] == [r.t_k for r in records]
    assert not back[-1].prediction.valid and back[-1].prediction.reason == "bad json"
    assert back[-1].latency == 0.25 and np.isnan(back[-1].tracks.get("box").last_seen)
    for got, want in zip(back[:-1], records[:-1], strict=True):
        for e, f in zip(got.prediction.events, want.prediction.events, strict=True):
            assert (e.object_id, e.attachment_state, e.mechanism) == (
                f.object_id,
                f.attachment_state,
                f.mechanism,
            )
            if f.displacements is not None:
                np.testing.assert_array_equal(e.displacements, f.displacements)
            assert e.hypotheses is None and f.hypotheses is None
        for t, u in zip(got.tracks.tracks, want.tracks.tracks, strict=True):
            np.testing.assert_array_equal(t.centroids, u.centroids)
            np.testing.assert_array_equal(t.times, u.times)
    for r in (None, region):
        np.testing.assert_array_equal(
            trajectory_classes(back, inventory, INDEX, region=r),
            trajectory_classes(records, [BALL, BOX], INDEX, region=r),
        )
    assert answers_from_json(answers_to_json(records, [BALL, BOX], None))[2] is None
    # An answer's displacement hypotheses are kept too.
    first = records[0]
    event = next(e for e in first.prediction.events if e.displacements is not None)
    hypotheses = np.stack([event.displacements, event.displacements])
    with_them = dataclasses.replace(event, hypotheses=hypotheses)
    events = tuple(with_them if e is event else e for e in first.prediction.events)
    record = dataclasses.replace(
        first, prediction=dataclasses.replace(first.prediction, events=events)
    )
    (again,), _, _ = answers_from_json(answers_to_json([record], [BALL, BOX], region))
    np.testing.assert_array_equal(again.prediction.event(event.object_id).hypotheses, hypotheses)


def test_a_low_object_the_answer_keeps_up_is_uncoverable():
    panel = SceneObject("panel", "panel", 0.62, shape="box", size=(1.16, 0.46, 0.076))
    index = IndexSet(("panel",), np.array([1.0]), np.array([0.5, 1.0]), horizon=2.0)
    secure = _record(
        1.0, [ObjectEvent("panel", "secure", "supported", None)], {"panel": (1.0, 0.0, 2.0)}
    )
    # The panel falls: low from 1.5 s.
    times = np.round(np.arange(0.0, 2.05, 0.1), 6)
    lowest = np.where(times >= 1.5 - 1e-9, 0.0, 1.96)[:, None]
    truth = _truth(np.array([[1.0, 0.0]]), lowest, ids=("panel",), times=times)
    e = trajectory_errors([secure], truth, [panel], index)
    assert e[0, 0, 0] == np.inf and e[0, 0, 1] == np.inf
