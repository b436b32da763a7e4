"""Event-conditioned motion: ballistic fall, release hypotheses, enclosure, displacement."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pss_drake.events import DISPLACEMENT_DT, EventPrediction, ObjectEvent, ObjectTrack, Tracks
from pss_drake.motion import (
    GRAVITY,
    ForecastError,
    MotionConfig,
    ballistic_trajectories,
    disk_nodes,
    forecast,
    half_height,
    landing_time,
    mechanism_future_times,
    never_seen,
    reference_centre,
    resting_height,
)
from pss_drake.occupancy import Occupancy, interpolate
from pss_drake.scenarios.base import SceneObject

PANEL = SceneObject("panel", "panel", 0.62, shape="box", size=(1.16, 0.46, 0.076))
HALF = 0.038
T_K = 3.0

finite = st.floats(allow_nan=False, allow_infinity=False)


def _track(object_id, center, velocity=(0.0, 0.0, 0.0), t=T_K, extent=(1.16, 0.46, 0.076)):
    center = np.asarray(center, dtype=float)
    return ObjectTrack(
        object_id,
        np.array([t - 0.05, t]),
        np.vstack([center, center]),
        np.asarray(extent, dtype=float),
        np.asarray(velocity, dtype=float),
        True,
        t,
    )


def _panel_forecast(event, center=(1.2, 0.0, 2.0), velocity=(0.0, 0.0, 0.0), config=None):
    tracks = Tracks(T_K, (_track("panel", center, velocity),))
    prediction = EventPrediction(T_K, (event,))
    return forecast(prediction, tracks, [PANEL], config or MotionConfig())[0]


def test_mechanism_grid_is_t_k_then_80_steps_of_a_tenth():
    f = _panel_forecast(ObjectEvent("panel", "loose", "free_fall", (1.0, 3.0)))
    assert f.times.shape == (81,)
    assert f.times[0] == T_K
    np.testing.assert_allclose(np.diff(f.times), 0.1, atol=1e-9)
    assert f.times[-1] == pytest.approx(T_K + 8.0)
    assert f.trajectories.shape == (17, 81, 3)
    assert f.mean_xy.shape == (81, 2) and f.spread.shape == (81,) and f.low.shape == (81,)


@settings(max_examples=60, deadline=None)
@given(
    z0=st.floats(0.2, 3.0),
    vz=st.floats(-2.0, 2.0),
    vxy=st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)),
    half=st.floats(0.01, 0.15),
)
def test_free_fall_is_ballistic_until_the_floor_then_rests(z0, vz, vxy, half):
    box = SceneObject("b", "b", 0.3, shape="box", size=(0.3, 0.3, 2 * half))
    velocity = np.array([*vxy, vz])
    center = np.array([0.5, -0.3, z0])
    tracks = Tracks(T_K, (_track("b", center, velocity),))
    prediction = EventPrediction(T_K, (ObjectEvent("b", "detached", "free_fall"),))
    f = forecast(prediction, tracks, [box])[0]
    assert f.n_hypotheses == 1
    s = f.times - T_K
    z = f.trajectories[0, :, 2]
    z_rest = min(z0, half)
    ballistic = z0 + vz * s - 0.5 * GRAVITY * s**2
    flying = ballistic > z_rest
    # Ballistic while above the floor (and after the apex, only down to it) ...
    t_land = (vz + np.sqrt(vz**2 + 2 * GRAVITY * (z0 - z_rest))) / GRAVITY
    before = s < t_land
    np.testing.assert_allclose(z[before], ballistic[before], atol=1e-9)
    np.testing.assert_allclose(
        f.trajectories[0, before, :2], center[:2] + s[before, None] * velocity[:2], atol=1e-9
    )
    # ... then at rest on the floor where it landed.
    after = ~before
    np.testing.assert_allclose(z[after] - z_rest, 0.0, atol=1e-12)
    landed = center[:2] + t_land * velocity[:2]
    np.testing.assert_allclose(f.trajectories[0, after, :2] - landed, 0.0, atol=1e-9)
    assert np.all(z >= z_rest - 1e-12)
    assert np.all(flying <= before)  # never below the floor while "flying"


@settings(max_examples=40, deadline=None)
@given(
    a=st.floats(0.0, 8.0),
    width=st.floats(0.01, 4.0),
)
def test_seventeen_release_times_evenly_spaced(a, width):
    b = min(a + width, 8.0)
    if b <= a:
        return
    f = _panel_forecast(ObjectEvent("panel", "loose", "free_fall", (a, b)))
    r = f.release_times
    assert r.shape == (17,)
    assert r[0] == pytest.approx(a) and r[-1] == pytest.approx(b)
    np.testing.assert_allclose(np.diff(r), (b - a) / 16, atol=1e-9)
    # Each hypothesis hangs exactly until its release time.
    s = f.times - T_K
    for h in range(17):
        hanging = s <= r[h]
        np.testing.assert_allclose(f.trajectories[h, hanging] - [1.2, 0.0, 2.0], 0.0, atol=1e-12)
        assert np.all(f.trajectories[h, s > r[h] + 1e-6, 2] < 2.0)


def test_equal_release_bounds_give_one_hypothesis_and_no_spread():
    f = _panel_forecast(
        ObjectEvent("panel", "loose", "free_fall", (2.0, 2.0)), velocity=(0.3, -0.2, 0.0)
    )
    assert f.n_hypotheses == 1
    np.testing.assert_array_equal(f.spread, 0.0)
    np.testing.assert_allclose(f.mean_xy, f.trajectories[0, :, :2])
    assert f.release_times[0] == 2.0


@settings(max_examples=60, deadline=None)
@given(
    interval=st.tuples(st.floats(0.0, 8.0), st.floats(0.0, 8.0)).map(sorted),
    velocity=st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(-1.0, 1.0)),
    z0=st.floats(0.5, 3.0),
)
def test_mean_and_spread_enclose_every_hypothesis(interval, velocity, z0):
    event = ObjectEvent("panel", "loose", "free_fall", tuple(interval))
    f = _panel_forecast(event, center=(1.0, 0.2, z0), velocity=velocity)
    distance = np.linalg.norm(f.trajectories[..., :2] - f.mean_xy[None], axis=-1)
    assert np.all(distance <= f.spread[None] + 1e-12)
    np.testing.assert_allclose(distance.max(axis=0), f.spread, atol=1e-12)  # and tightly
    np.testing.assert_allclose(f.mean_xy, f.trajectories[..., :2].mean(axis=0), atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(
    velocity=st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5)),
    tau=st.lists(st.floats(0.0, 8.0), min_size=1, max_size=20),
)
def test_interpolated_disk_encloses_interpolated_hypotheses(velocity, tau):
    f = _panel_forecast(
        ObjectEvent("panel", "loose", "free_fall", (0.5, 4.0)), velocity=(*velocity, 0.0)
    )
    occ = Occupancy(f.mean_xy[None], f.spread[None], f.times, T_K)
    t = T_K + np.asarray(tau)
    centers, radii = interpolate(occ, t)
    for h in range(f.n_hypotheses):
        xy = np.stack([np.interp(t, f.times, f.trajectories[h, :, i]) for i in range(2)], -1)
        assert np.all(np.linalg.norm(xy - centers[0], axis=-1) <= radii[0] + 1e-9)


def test_supported_without_interval_and_rest_stay_put():
    for event in (
        ObjectEvent("panel", "secure", "supported", None),
        ObjectEvent("panel", "grounded", "rest", None),
    ):
        f = _panel_forecast(event, velocity=(0.4, 0.1, -0.3))
        assert f.n_hypotheses == 1 and np.isinf(f.release_times[0])
        np.testing.assert_allclose(f.trajectories[0], np.tile([1.2, 0.0, 2.0], (81, 1)))
        assert not f.low.any()  # 2 m up, above the robot


def test_hanging_panel_is_high_until_it_has_come_down():
    f = _panel_forecast(ObjectEvent("panel", "loose", "free_fall", (1.0, 1.0)))
    s = f.times - T_K
    lowest = f.trajectories[0, :, 2] - HALF
    # Low from 0.55 m plus the mechanism margin (0.5 m): the measured centre lags.
    np.testing.assert_array_equal(f.low, lowest <= 0.55 + 0.5)
    assert not f.low[s <= 1.0].any() and f.low[-1]
    first = int(np.argmax(f.low))
    assert 1.0 < s[first] < 1.0 + np.sqrt(2 * (2.0 - 1.05) / GRAVITY) + 0.1 + 1e-9
    strict = _panel_forecast(
        ObjectEvent("panel", "loose", "free_fall", (1.0, 1.0)), config=MotionConfig(low_margin=0)
    )
    np.testing.assert_array_equal(strict.low, lowest <= 0.55)
    disk = disk_nodes(f.low)
    assert disk[first - 1] and not disk[first - 2] and disk[first:].all()


def test_disk_nodes_mark_low_nodes_and_their_neighbours():
    low = np.array([False, False, True, False, False, False, True])
    expected = [False, True, True, True, False, True, True]
    np.testing.assert_array_equal(disk_nodes(low), expected)
    np.testing.assert_array_equal(disk_nodes(np.stack([low, ~low]))[0], expected)


def test_low_height_is_configurable():
    event = ObjectEvent("panel", "secure", "supported", None)
    assert not _panel_forecast(event).low.any()
    assert _panel_forecast(event, config=MotionConfig(low_height=2.5)).low.all()


def test_displacement_forecast_is_piecewise_linear_through_the_knots():
    rows = np.array(
        [[0.5, 0.2, 0.0, 0.0], [1.0, 0.5, 0.1, -0.1], [1.5, 0.9, 0.1, -0.3], [2.0, 1.2, 0.2, -0.4]]
        + [[2.5, 1.3, 0.2, -0.4]]
    )
    box = SceneObject("slab", "slab", 0.2, shape="box", size=(0.24, 0.1, 1.1))
    center = np.array([1.0, 0.7, 0.55])
    tracks = Tracks(T_K, (_track("slab", center, extent=(0.24, 0.1, 1.1)),))
    prediction = EventPrediction(
        T_K, (ObjectEvent("slab", "uncertain", "displacement", None, rows),)
    )
    f = forecast(prediction, tracks, [box])[0]
    np.testing.assert_allclose(f.times, T_K + np.array([0.0, 0.5, 1.0, 1.5, 2.0, 2.5]))
    np.testing.assert_allclose(f.trajectories[0, 0], center)
    np.testing.assert_allclose(f.trajectories[0, 1:], center + rows[:, 1:])
    np.testing.assert_array_equal(f.spread, 0.0)
    assert f.low.all()  # a standing slab reaches the floor
    # On a finer common grid: linear between knots, held after the last.
    s = np.array([0.0, 0.25, 0.75, 3.0, 5.0])
    g = forecast(prediction, tracks, [box], future_times=s)[0]
    np.testing.assert_allclose(g.trajectories[0, 1], center + 0.5 * rows[0, 1:])
    np.testing.assert_allclose(g.trajectories[0, 2], center + 0.5 * (rows[0, 1:] + rows[1, 1:]))
    np.testing.assert_allclose(g.trajectories[0, 3:], np.tile(center + rows[-1, 1:], (2, 1)))


def test_centre_is_the_sample_the_predictor_saw_at_t_k():
    # Tracks newer than the prediction: the forecast starts from the latest sample by t_k.
    track = ObjectTrack(
        "panel",
        np.array([2.5, 3.0, 3.5]),
        np.array([[1.0, 0.0, 2.0], [1.2, 0.0, 2.0], [1.4, 0.0, 2.0]]),
        np.array([1.16, 0.46, 0.076]),
        np.array([0.4, 0.0, 0.0]),
        True,
        3.5,
    )
    events = (ObjectEvent("panel", "secure", "supported", None),)
    tracks = Tracks(3.5, (track,))
    # ... carried on at the measured 0.4 m/s for the sample's age (at most 0.5 s).
    cases = ((3.0, 1.2), (3.0 - 1e-9, 1.2), (3.3, 1.32), (3.6, 1.44), (2.7, 1.08))
    for t_k, expected in cases:
        f = forecast(EventPrediction(t_k, events), tracks, [PANEL])[0]
        np.testing.assert_allclose(f.trajectories[0, 0], [expected, 0.0, 2.0])
    late = forecast(EventPrediction(5.0, events), tracks, [PANEL])[0]
    np.testing.assert_allclose(late.trajectories[0, 0], [1.4 + 0.4 * 0.5, 0.0, 2.0])
    # Before its first sample the object was never seen: no centre, no disk (not an error).
    before = forecast(EventPrediction(1.0, events), tracks, [PANEL])[0]
    assert np.isnan(before.mean_xy).all() and not before.low.any()
    # Seen, but longer ago than max_track_age: no measured centre.
    fresh = MotionConfig(max_track_age=0.2)
    forecast(EventPrediction(3.1, events), tracks, [PANEL], fresh)
    with pytest.raises(ForecastError, match="no measured centre"):
        forecast(EventPrediction(3.3, events), tracks, [PANEL], fresh)


def test_invalid_or_incomplete_inputs_raise():
    event = ObjectEvent("panel", "loose", "free_fall", (1.0, 2.0))
    tracks = Tracks(T_K, (_track("panel", (1.2, 0.0, 2.0)),))
    with pytest.raises(ForecastError, match="invalid prediction"):
        forecast(EventPrediction.invalid(T_K, "bad json"), tracks, [PANEL])
    with pytest.raises(ForecastError, match="no event or track"):
        forecast(EventPrediction(T_K, (event,)), Tracks(T_K), [PANEL])
    nan_velocity = Tracks(T_K, (_track("panel", (1.2, 0.0, 2.0), (np.nan, 0.0, 0.0)),))
    with pytest.raises(ForecastError, match="velocity"):
        forecast(EventPrediction(T_K, (event,)), nan_velocity, [PANEL])


def test_half_height_from_inventory_or_extent():
    assert half_height(PANEL) == pytest.approx(0.038)
    assert half_height(SceneObject("ball", "ball", 0.15, shape="sphere", size=(0.15,))) == 0.15
    assert half_height(SceneObject("x", "x", 0.1), np.array([0.1, 0.1, 0.4])) == 0.2
    with pytest.raises(ForecastError, match="half height"):
        half_height(SceneObject("x", "x", 0.1), np.array([np.nan] * 3))


def test_ballistic_release_never_is_static():
    s = mechanism_future_times()
    out = ballistic_trajectories(
        np.array([0.0, 1.0, 2.0]), np.array([1.0, 0.0, 0.0]), np.array([np.inf]), s, rest_height=0.1
    )
    np.testing.assert_array_equal(out, np.tile([0.0, 1.0, 2.0], (1, s.size, 1)))


def test_a_stale_track_is_carried_on_for_at_most_carry_on():
    ball = SceneObject("ball", "ball", 0.15, shape="sphere", size=(0.15,))
    box = SceneObject("box", "box", 0.3, shape="box", size=(0.4, 0.4, 0.4))

    def track(object_id, z):
        return ObjectTrack(
            object_id,
            np.array([1.0]),
            np.array([[0.0, 0.0, z]]),
            np.full(3, 0.3),
            np.array([1.0, 0.5, 0.0]),
            True,
            1.0,
        )

    # Last seen 3 s ago: carried on 0.5 s at its planar velocity, a ball rolling on the floor
    # (its velocity is no guide for seconds) as a box.
    held = reference_centre(track("ball", 0.15), 4.0, ball)
    np.testing.assert_allclose(held, [0.5, 0.25, 0.15])
    box_centre = reference_centre(track("box", 0.2), 4.0, box)
    np.testing.assert_allclose(box_centre, [0.5, 0.25, 0.2])
    # Seen 0.2 s ago: carried on those 0.2 s.
    np.testing.assert_allclose(reference_centre(track("box", 0.2), 1.2, box), [0.2, 0.1, 0.2])
    assert reference_centre(track("ball", 0.15), 0.5, ball) is None  # nothing seen by then


def test_a_box_seen_falling_is_carried_on_only_until_it_lands():
    slab = SceneObject("slab", "slab", 0.6, shape="box", size=(0.24, 0.1, 1.1))

    def falling(z, v):
        return ObjectTrack(
            "slab",
            np.array([1.0]),
            np.array([[0.0, 0.0, z]]),
            np.full(3, 0.3),
            np.array(v),
            True,
            1.0,
        )

    # Seen toppling, already at its lowest resting height (0.05 m): not carried at all.
    landed = reference_centre(falling(0.05, [0.0, -1.8, -2.3]), 2.0, slab)
    np.testing.assert_allclose(landed, [0.0, 0.0, 0.05])
    # Seen 0.4 m up, falling at 1 m/s: carried on until its centre is 0.05 m up.
    t_land = landing_time(0.4, -1.0, slab, MotionConfig())
    assert 0.4 - 1.0 * t_land - 0.5 * GRAVITY * t_land**2 == pytest.approx(0.05)
    assert 0.0 < t_land < 0.5
    up = reference_centre(falling(0.4, [0.0, -1.8, -1.0]), 2.0, slab)
    np.testing.assert_allclose(up, [0.0, -1.8 * t_land, 0.4])
    # Moving down slower than land_speed: the whole carry.
    sliding = reference_centre(falling(0.05, [0.0, -1.8, -0.2]), 2.0, slab)
    np.testing.assert_allclose(sliding, [0.0, -0.9, 0.05])
    ball = SceneObject("ball", "ball", 0.15, shape="sphere", size=(0.15,))
    assert landing_time(0.15, -1.0, ball, MotionConfig()) == 0.0
    assert resting_height(slab) == pytest.approx(0.05) and resting_height(ball) == 0.15
    assert (
        landing_time(1.0, -1.0, SceneObject("x", "x", 0.2, shape="mesh"), MotionConfig()) == np.inf
    )


def test_an_object_never_seen_has_no_centre_and_no_disk():
    # The information contract gives no pose: an object never seen by t_k is nowhere the
    # forecast can say, so it gets no disk until it is seen (not a ForecastError, which
    # would make the whole plane occupied).
    ball = SceneObject("ball", "ball", 0.15, shape="sphere", size=(0.15,))
    unseen = ObjectTrack(
        "ball", np.zeros(0), np.zeros((0, 3)), np.full(3, np.nan), np.zeros(3), False, np.nan
    )
    assert never_seen(unseen, 1.0)
    assert reference_centre(unseen, 1.0, ball) is None
    later = _track("ball", (2.0, 3.0, 0.15), t=2.0)  # first seen at 1.95 s
    assert never_seen(later, 1.0) and not never_seen(later, 2.0)
    still = np.column_stack([DISPLACEMENT_DT, np.zeros((5, 3))])
    for track in (unseen, later):
        for event in (
            ObjectEvent("ball", "uncertain", "displacement", None, still),
            ObjectEvent("ball", "detached", "free_fall", None),
        ):
            f = forecast(EventPrediction(1.0, (event,)), Tracks(1.0, (track,)), [ball])[0]
            assert f.object_id == "ball" and f.n_hypotheses == 0
            assert f.times[0] == 1.0 and f.times.shape == f.low.shape == f.spread.shape
            assert np.isnan(f.mean_xy).all() and not f.low.any()
            assert not disk_nodes(f.low).any()  # no node in the plane: no disk
    # On a common grid as well, beside a seen object, which keeps its disk.
    s = np.array([0.0, 0.5, 1.0])
    box = SceneObject("box", "box", 0.3, shape="box", size=(0.4, 0.4, 0.4))
    both = forecast(
        EventPrediction(
            1.0,
            (
                ObjectEvent("ball", "uncertain", "free_fall", None),
                ObjectEvent("box", "grounded", "rest", None),
            ),
        ),
        Tracks(1.0, (unseen, _track("box", (1.0, 0.0, 0.2), t=1.0))),
        [ball, box],
        future_times=s,
    )
    np.testing.assert_allclose(both[0].times, 1.0 + s)
    assert not both[0].low.any() and both[1].low.all()
    np.testing.assert_allclose(both[1].mean_xy, np.tile([1.0, 0.0], (3, 1)))


def test_a_release_due_now_on_a_stale_track_may_have_happened_out_of_view():
    stale = Tracks(T_K, (_track("panel", (1.2, 0.0, 2.0), t=T_K - 1.0),))

    def panel(event):
        return forecast(EventPrediction(T_K, (event,)), stale, [PANEL], MotionConfig())[0]

    due = panel(ObjectEvent("panel", "loose", "free_fall", (0.0, 3.0)))
    r = due.release_times
    assert r.shape == (34,)
    np.testing.assert_allclose(r[:17], np.linspace(-1.0, 0.0, 17, endpoint=False))
    np.testing.assert_allclose(r[17:], np.linspace(0.0, 3.0, 17))
    # Released a second ago, a hypothesis is on the floor already: the disk starts now.
    assert due.low[0] and disk_nodes(due.low).all()
    assert due.trajectories[0, 0, 2] == pytest.approx(HALF)
    # A fall seen under way, then lost: it may have landed by now.
    falling = panel(ObjectEvent("panel", "detached", "free_fall"))
    assert falling.release_times.shape == (18,) and falling.low[0]
    # Not due before a: the interval alone.
    later = panel(ObjectEvent("panel", "loose", "free_fall", (0.5, 3.0)))
    assert later.release_times.shape == (17,) and not later.low[0]


def test_displacement_hypotheses_give_the_mean_and_their_spread():
    # An answer with the hypotheses its displacements are the mean of: the forecast keeps
    # each as a trajectory, so the disk about the mean reaches the farthest (d_j), as with
    # a mechanism's release times.
    from pss_drake.events import parse_object_event

    stays = [[dt, 0.0, 0.0, 0.0] for dt in DISPLACEMENT_DT]
    topples = [[dt, 0.4 * dt, 0.0, -0.2] for dt in DISPLACEMENT_DT]
    mean = [[dt, 0.2 * dt, 0.0, -0.1] for dt in DISPLACEMENT_DT]
    raw = {"id": "slab", "attachment_state": "uncertain", "displacements": mean}
    box = SceneObject("slab", "slab", 0.2, shape="box", size=(0.24, 0.1, 1.1))
    center = np.array([1.0, 0.7, 0.55])
    tracks = Tracks(T_K, (_track("slab", center, extent=(0.24, 0.1, 1.1)),))
    plain = parse_object_event(raw, known_ids=["slab"])
    both = parse_object_event({**raw, "hypotheses": [stays, topples]}, known_ids=["slab"])
    assert plain.hypotheses is None and both.hypotheses.shape == (2, 5, 4)
    f_plain = forecast(EventPrediction(T_K, (plain,)), tracks, [box])[0]
    f_both = forecast(EventPrediction(T_K, (both,)), tracks, [box])[0]
    np.testing.assert_allclose(f_both.mean_xy, f_plain.mean_xy)  # the same mean
    np.testing.assert_array_equal(f_plain.spread, 0.0)
    np.testing.assert_allclose(f_both.spread, 0.2 * np.array([0.0, 0.5, 1.0, 1.5, 2.0, 2.5]))
    assert f_both.n_hypotheses == 2 and np.isnan(f_both.release_times).all()
