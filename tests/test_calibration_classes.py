"""Event classes: what an answer says of an object, whether what it was made from accounts
for it, and the class-split error entries they make.

The answers and tracks here (``PREDICTION``, ``TRACKS``, ...) are also those of
``test_calibration_occupancy``."""

import dataclasses

import numpy as np
import pytest

from pss_drake.calibration.classes import (
    LOST_AGE,
    LOST_SPEED,
    MEASURED_WINDOW,
    answer_class,
    away_from,
    event_class,
    split_by_class,
    within_reach,
)
from pss_drake.calibration.conformal import scores
from pss_drake.calibration.index_set import EVENT_CLASSES, CalibrationError
from pss_drake.calibration.occupancy import answer_classes
from pss_drake.events import EventPrediction, ObjectEvent, ObjectTrack, Tracks
from pss_drake.motion import forecast
from pss_drake.scenarios.base import SceneObject

T_K = 3.0
PANEL = SceneObject("panel", "panel", 0.62, shape="box", size=(1.16, 0.46, 0.076))
BALL = SceneObject("ball", "ball", 0.15, shape="sphere", size=(0.15,))
ROWS = np.array([[0.5 * (k + 1), 0.3 * (k + 1), -0.1 * (k + 1), 0.0] for k in range(5)])
"""A displacement forecast at the five knots 0.5 … 2.5 s: 0.3 m along x, −0.1 m along y per
knot."""


def track(object_id, center, velocity=(0.0, 0.0, 0.0), extent=(1.16, 0.46, 0.076)):
    """Seen at ``center`` in two frames 0.05 s apart up to ``T_K``."""
    center = np.asarray(center, dtype=float)
    return ObjectTrack(
        object_id,
        np.array([T_K - 0.05, T_K]),
        np.vstack([center, center]),
        np.asarray(extent, dtype=float),
        np.asarray(velocity, dtype=float),
        True,
        T_K,
    )


def seen_once(track):
    """``track`` with only its latest sample (no velocity measured)."""
    return dataclasses.replace(track, times=track.times[-1:], centroids=track.centroids[-1:])


def never_seen(object_id):
    return ObjectTrack(
        object_id, np.zeros(0), np.zeros((0, 3)), np.full(3, np.nan), np.zeros(3), False, np.nan
    )


def aged(track, age):
    """``track`` with its samples ``age`` s older."""
    return dataclasses.replace(track, times=track.times - age, last_seen=track.last_seen - age)


TRACKS = Tracks(
    T_K,
    (
        track("panel", (1.2, 0.0, 2.0), (0.05, 0.02, 0.0)),
        track("ball", (0.0, 1.0, 0.15), (0.6, -0.2, 0.0), extent=(0.3, 0.3, 0.3)),
    ),
)
PANEL_EVENT = ObjectEvent("panel", "loose", "free_fall", (1.0, 3.0))
BALL_EVENT = ObjectEvent("ball", "uncertain", "displacement", None, ROWS)
PREDICTION = EventPrediction(T_K, (PANEL_EVENT, BALL_EVENT))


def _at_rest():
    """A displacement forecast that keeps the object where it is."""
    rest = np.zeros((5, 4))
    rest[:, 0] = ROWS[:, 0]
    return rest


def test_event_class_of_each_kind_of_answer():
    still_rows = ROWS.copy()
    still_rows[:, 1:3] = 0.01
    assert event_class(BALL_EVENT) == "moving"
    still = ObjectEvent("ball", "uncertain", "displacement", None, still_rows)
    assert event_class(still) == "still"
    assert event_class(PANEL_EVENT) == "moving"  # a release interval
    assert event_class(ObjectEvent("panel", "secure", "supported", None)) == "still"
    assert event_class(ObjectEvent("panel", "grounded", "rest", None)) == "still"
    assert event_class(ObjectEvent("panel", "detached", "free_fall", None)) == "moving"
    # Not measured by t_k: unseen, whatever the answer says.
    assert event_class(BALL_EVENT, measured=False) == "unseen"
    assert event_class(still, measured=False) == "unseen"


def test_a_still_answer_is_doubtful_when_what_it_was_made_from_says_so():
    rest = _at_rest()

    def answer(state):
        return EventPrediction(
            T_K,
            (PANEL_EVENT, ObjectEvent("ball", state, "displacement", None, rest)),
        )

    assert answer_class(answer("secure"), TRACKS, "ball") == "still"
    # Debris on the floor (nothing left to fall) has a row of its own ...
    assert answer_class(answer("grounded"), TRACKS, "ball") == "grounded"
    # ... but only for a displacement forecast: the ceiling's fallen panel stays still.
    fallen = EventPrediction(T_K, (ObjectEvent("panel", "grounded", "rest", None, None),))
    assert answer_class(fallen, Tracks(T_K, (TRACKS.get("panel"),)), "panel") == "still"
    # The answer is not sure of it (the world model: something touched it in a rollout).
    assert answer_class(answer("uncertain"), TRACKS, "ball") == "doubtful"
    # Another object has no sample yet: the answer cannot account for it.
    blind = Tracks(T_K, (never_seen("panel"), TRACKS.get("ball")))
    assert answer_class(answer("secure"), blind, "ball") == "doubtful"
    assert answer_class(answer("grounded"), blind, "ball") == "doubtful"
    assert answer_class(answer("secure"), blind, "panel") == "unseen"
    # ... or one sample (seen in one frame: no velocity measured).
    panel = TRACKS.get("panel")
    assert panel.times.size >= 2
    glimpsed = Tracks(T_K, (seen_once(panel), TRACKS.get("ball")))
    assert answer_class(answer("secure"), glimpsed, "ball") == "doubtful"
    # A displacement forecast of an object seen once is still when nothing else says
    # otherwise (the world model's rollouts account for it: its own state says uncertain).
    alone = Tracks(T_K, (seen_once(TRACKS.get("ball")),))
    single = EventPrediction(T_K, (ObjectEvent("ball", "secure", "displacement", None, rest),))
    assert answer_class(single, alone, "ball") == "still"
    # A moving answer stays moving whatever the tracks say.
    assert answer_class(PREDICTION, blind, "ball") == "moving"


def test_a_still_mechanism_answer_of_an_object_whose_velocity_is_not_measured_is_doubtful():
    """The ceiling's panel last seen whole mid-fall, then glimpsed once lying on the floor,
    is answered at rest where the fall was last seen: that is not a measured rest."""
    fallen = EventPrediction(T_K, (ObjectEvent("panel", "grounded", "rest", None, None),))
    hanging = EventPrediction(T_K, (ObjectEvent("panel", "secure", "supported", None),))
    panel = TRACKS.get("panel")  # two samples 0.05 s apart
    for answer in (fallen, hanging):
        assert answer_class(answer, Tracks(T_K, (panel,)), "panel") == "still"
        # One sample: no velocity measured.
        assert answer_class(answer, Tracks(T_K, (seen_once(panel),)), "panel") == "doubtful"
    # Two samples further apart than MEASURED_WINDOW: the latest is a glimpse after a gap.
    gap = dataclasses.replace(panel, times=np.array([T_K - MEASURED_WINDOW - 0.05, T_K]))
    assert answer_class(fallen, Tracks(T_K, (gap,)), "panel") == "doubtful"
    near = dataclasses.replace(panel, times=np.array([T_K - MEASURED_WINDOW + 0.05, T_K]))
    assert answer_class(fallen, Tracks(T_K, (near,)), "panel") == "still"
    # The samples that count are those by t_k: one taken later is not what the answer saw.
    later = dataclasses.replace(panel, times=np.array([T_K, T_K + 0.05]), last_seen=T_K + 0.05)
    assert answer_class(fallen, Tracks(T_K, (later,)), "panel") == "doubtful"
    # A moving mechanism answer stays moving.
    glimpsed = Tracks(T_K, (seen_once(panel), TRACKS.get("ball")))
    assert answer_class(PREDICTION, glimpsed, "panel") == "moving"


def test_a_still_forecast_of_an_object_seen_moving_whose_velocity_is_not_measured_is_unsettled():
    """The stack's toppled target, seen at 4.35 s and again at 4.90 s 0.16 m on (the tracker
    has no velocity for it), answered secure and at rest, then rolled 1.88 m."""
    rest = _at_rest()
    target = track("ball", (1.04, 0.15, 0.52), extent=(0.3, 0.3, 0.3))

    def cls(state, times, step):
        centroids = np.array([[1.04 - step, 0.15, 0.59], [1.04, 0.15, 0.52]])
        seen = dataclasses.replace(target, times=np.asarray(times), centroids=centroids)
        event = ObjectEvent("ball", state, "displacement", None, rest)
        return answer_class(EventPrediction(T_K, (event,)), Tracks(T_K, (seen,)), "ball")

    gap = (T_K - MEASURED_WINDOW - 0.05, T_K)
    assert cls("secure", gap, 0.16) == "unsettled"
    assert cls("grounded", gap, 0.16) == "unsettled"
    # Not sure of it in the first place: doubtful, as before.
    assert cls("uncertain", gap, 0.16) == "doubtful"
    # The same gap, but the two samples agree in the plane (a standing object glimpsed
    # again, 7 cm lower, as a partial view shifts its centroid): still.
    assert cls("secure", gap, 0.0) == "still"
    assert cls("grounded", gap, 0.0) == "grounded"
    # Samples close enough to measure the velocity: the forecast accounts for it.
    near = (T_K - MEASURED_WINDOW + 0.05, T_K)
    assert cls("secure", near, 0.16) == "still"
    # A moving forecast stays moving.
    moved = dataclasses.replace(
        target, times=np.asarray(gap), centroids=np.array([[0.88, 0.15, 0.55], [1.04, 0.15, 0.52]])
    )
    moving = EventPrediction(T_K, (ObjectEvent("ball", "secure", "displacement", None, ROWS),))
    assert answer_class(moving, Tracks(T_K, (moved,)), "ball") == "moving"
    # A mechanism answer is doubtful, as the ceiling's panel is (its own rule).
    fallen = EventPrediction(T_K, (ObjectEvent("ball", "grounded", "rest", None, None),))
    assert answer_class(fallen, Tracks(T_K, (moved,)), "ball") == "doubtful"


def test_a_forecast_of_an_object_last_seen_moving_long_ago_is_lost():
    rest = _at_rest()
    panel, ball = TRACKS.get("panel"), TRACKS.get("ball")  # the ball tracked at 0.63 m/s

    def cls(event, ball_track):
        return answer_class(
            EventPrediction(T_K, (PANEL_EVENT, event)), Tracks(T_K, (panel, ball_track)), "ball"
        )

    resting = ObjectEvent("ball", "uncertain", "displacement", None, rest)
    for event in (BALL_EVENT, resting, dataclasses.replace(resting, attachment_state="grounded")):
        # Last seen moving more than LOST_AGE ago: lost, whatever the forecast says.
        assert cls(event, aged(ball, LOST_AGE + 0.05)) == "lost"
        # Seen within LOST_AGE: what the forecast says.
        assert cls(event, aged(ball, LOST_AGE - 0.05)) != "lost"
    # Last seen at rest, however long ago: not lost.
    still = dataclasses.replace(ball, velocity=np.array([0.5 * LOST_SPEED, 0.0, 0.0]))
    assert cls(resting, aged(still, 3.0)) == "doubtful"
    # Only displacement forecasts: the ceiling's rule answers keep their classes.
    stale_panel = aged(dataclasses.replace(panel, velocity=np.array([0.0, 0.0, -2.0])), 2.0)
    fallen = EventPrediction(T_K, (ObjectEvent("panel", "grounded", "rest", None, None),))
    assert answer_class(fallen, Tracks(T_K, (stale_panel,)), "panel") == "still"
    # Not measured yet: unseen.
    assert cls(BALL_EVENT, never_seen("ball")) == "unseen"


def test_within_reach_of_the_workspace():
    region = (-1.0, 4.0, 1.0)
    xy = np.array([[0.0, 0.0], [0.0, 1.4], [0.0, -1.4], [-1.4, 0.0], [4.5, 0.0], [2.0, 3.0]])
    np.testing.assert_array_equal(
        within_reach(xy, 0.5, region), [True, True, True, True, True, False]
    )
    np.testing.assert_array_equal(
        within_reach(xy, 0.3, region), [True, False, False, False, False, False]
    )


def test_a_forecast_that_keeps_the_object_out_of_the_workspace_is_away():
    # The ball is forecast from (0, 1) out along +y (ROWS): beside a workspace 0.2 m either
    # side of the route it never reaches into it; within 1.5 m it does.
    beside, across = (-1.0, 4.0, 0.2), (-1.0, 4.0, 1.5)
    fs = forecast(PREDICTION, TRACKS, [PANEL, BALL])
    np.testing.assert_array_equal(away_from(fs, [PANEL, BALL], beside), [False, True])
    np.testing.assert_array_equal(away_from(fs, [PANEL, BALL], across), [False, False])
    np.testing.assert_array_equal(away_from(fs, [PANEL, BALL], None), [False, False])
    # The panel (a release interval, not a displacement forecast) is never away.
    assert answer_classes(PREDICTION, TRACKS, [PANEL, BALL], region=beside) == ["moving", "away"]
    assert answer_classes(PREDICTION, TRACKS, [PANEL, BALL], region=across) == ["moving", "moving"]
    assert answer_classes(PREDICTION, TRACKS, [PANEL, BALL]) == ["moving", "moving"]
    # Lost comes before away (where a lost object went is only assumed, so a forecast that
    # keeps it away is no evidence); an object not measured yet stays unseen.
    ball = TRACKS.get("ball")
    stale = Tracks(T_K, (TRACKS.get("panel"), aged(ball, LOST_AGE + 0.5)))
    assert answer_class(PREDICTION, stale, "ball") == "lost"
    assert answer_class(PREDICTION, stale, "ball", away=True) == "lost"
    assert answer_class(PREDICTION, TRACKS, "ball", away=True) == "away"
    unseen = Tracks(T_K, (TRACKS.get("panel"), never_seen("ball")))
    assert answer_class(PREDICTION, unseen, "ball", away=True) == "unseen"
    # Seen once (no measured velocity): not away, whatever the forecast says.
    once = Tracks(T_K, (TRACKS.get("panel"), seen_once(ball)))
    assert answer_class(PREDICTION, once, "ball", away=True) == "moving"
    # An object without an event cannot be filed.
    with pytest.raises(KeyError):
        answer_classes(EventPrediction(T_K, (PANEL_EVENT,)), TRACKS, [PANEL, BALL], region=beside)


def test_split_by_class_files_each_entry_under_its_answer_class():
    rng = np.random.default_rng(0)
    errors = rng.uniform(0.0, 1.0, size=(4, 2, 3, 5))
    errors[1, 0, 2, 0] = np.inf
    n_cls = len(EVENT_CLASSES)
    classes = rng.integers(0, n_cls, size=(4, 2, 3))
    split = split_by_class(errors, classes)
    assert split.shape == (4, 2 * n_cls, 3, 5)
    for c, j, o in np.ndindex(4, 2, 3):
        k = classes[c, j, o]
        np.testing.assert_array_equal(split[c, n_cls * j + k, o], errors[c, j, o])
        others = [n_cls * j + m for m in range(n_cls) if m != k]
        assert np.isnan(split[c, others, o]).all()
    # The max score over the split set is the same with a sigma that does not depend on the
    # class, and an entry of another class is no entry at all.
    sigma = rng.uniform(0.1, 1.0, size=(2, 3, 5))
    mask = np.ones((3, 5), dtype=bool)
    mask[2, 3:] = False
    np.testing.assert_array_equal(
        scores(split, np.repeat(sigma, n_cls, axis=0), mask), scores(errors, sigma, mask)
    )
    with pytest.raises(CalibrationError, match="EVENT_CLASSES"):
        split_by_class(errors, classes + n_cls)
    with pytest.raises(CalibrationError, match="do not fit"):
        split_by_class(errors, classes[:, :1])
