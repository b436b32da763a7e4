"""The predicted occupancy: disks ``r_j + d_j + ρ_j`` about the mean forecast, ρ looked up
under the answer's event class, and the ConformalOccupancy system around it."""

import copy
import dataclasses
import math

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from test_calibration_classes import (
    BALL,
    PANEL,
    PANEL_EVENT,
    PREDICTION,
    T_K,
    TRACKS,
    aged,
    never_seen,
)

from pss_drake.calibration.classes import LOST_AGE, answer_class
from pss_drake.calibration.files import Calibration
from pss_drake.calibration.index_set import (
    EVENT_CLASSES,
    CalibrationError,
    IndexSet,
    class_keys,
    sigma_lookup,
)
from pss_drake.calibration.occupancy import PARKED_CENTER, predicted_occupancy
from pss_drake.events import EventPrediction, ObjectEvent, Tracks
from pss_drake.motion import MotionConfig, disk_nodes, forecast
from pss_drake.systems.conformal import ConformalOccupancy


def _calibration(object_ids=("panel", "ball"), obs=(2.0, 3.0, 4.0), fut=(0.1, 0.5, 1.0, 2.5)):
    """σ = 0.05 (1 + j) (1 + o) w_f, largest at the second future time (w = 1, 3, 2, 1.5, …);
    q_hat = 2 (δ = 0.5, scores 1, 2, 3)."""
    index = IndexSet(tuple(object_ids), np.array(obs), np.array(fut))
    j, o, f = np.meshgrid(*(np.arange(n) for n in index.shape), indexing="ij")
    w = np.array([1.0, 3.0, 2.0, 1.5, 1.2, 1.1])[: len(fut)]
    sigma = 0.05 * (1 + j) * (1 + o) * w[f]
    return Calibration(index, sigma, np.array([1.0, 2.0, 3.0]), 2.0, 0.5, n_train=10)


def _shift(track, dt):
    return dataclasses.replace(track, times=track.times + dt, last_seen=track.last_seen + dt)


def test_invalid_or_incomplete_predictions_give_the_whole_plane():
    inventory = [PANEL, BALL]
    invalid = EventPrediction.invalid(T_K, "unparseable answer")
    occ = predicted_occupancy(invalid, TRACKS, inventory)
    assert occ.is_whole_plane and occ.object_ids == ("panel", "ball") and occ.t_k == T_K
    only_panel = EventPrediction(T_K, (PANEL_EVENT,))
    assert predicted_occupancy(only_panel, TRACKS, inventory).is_whole_plane
    no_ball_track = Tracks(T_K, (TRACKS.get("panel"),))
    assert predicted_occupancy(PREDICTION, no_ball_track, inventory).is_whole_plane
    assert not predicted_occupancy(PREDICTION, TRACKS, inventory).is_whole_plane


def test_infinite_q_hat_or_uncalibrated_index_gives_the_whole_plane():
    index = IndexSet(("panel", "ball"), np.array([3.0]), np.array([0.5]))
    unusable = Calibration(index, np.ones(index.shape), np.arange(5.0), math.inf, 0.05, 3)
    assert predicted_occupancy(PREDICTION, TRACKS, [PANEL, BALL], unusable).is_whole_plane
    with pytest.raises(CalibrationError, match="no finite radius"):
        unusable.rho("ball", T_K, np.array([0.5]))
    cal = _calibration()
    assert not predicted_occupancy(PREDICTION, TRACKS, [PANEL, BALL], cal).is_whole_plane
    late = EventPrediction(6.0, PREDICTION.events)  # outside the calibrated window 2 … 4 s
    late_tracks = Tracks(6.0, tuple(_shift(t, 3.0) for t in TRACKS.tracks))
    assert not predicted_occupancy(late, late_tracks, [PANEL, BALL]).is_whole_plane
    assert predicted_occupancy(late, late_tracks, [PANEL, BALL], cal).is_whole_plane
    panel_only = _calibration(object_ids=("panel",))
    assert predicted_occupancy(PREDICTION, TRACKS, [PANEL, BALL], panel_only).is_whole_plane


def test_radii_are_object_radius_plus_spread_plus_conformal_radius():
    cal = _calibration()
    inventory = [PANEL, BALL]
    occ = predicted_occupancy(PREDICTION, TRACKS, inventory, cal)
    bare = predicted_occupancy(PREDICTION, TRACKS, inventory, None)
    s = occ.times - T_K
    np.testing.assert_allclose(s, np.arange(81) * 0.1, atol=1e-9)  # union of both grids
    forecasts = forecast(PREDICTION, TRACKS, inventory, future_times=s)
    for j, (obj, f) in enumerate(zip(inventory, forecasts, strict=True)):
        disk = disk_nodes(f.low)
        rho = cal.q_hat * sigma_lookup(cal.index_set, cal.sigma, obj.object_id, T_K, s)
        np.testing.assert_allclose(occ.radii[j, disk], (obj.radius + f.spread + rho)[disk])
        np.testing.assert_allclose(bare.radii[j, disk], (obj.radius + f.spread)[disk])
        np.testing.assert_allclose(occ.centers[j, disk], f.mean_xy[disk])
        np.testing.assert_array_equal(occ.radii[j, ~disk], 0.0)
        assert np.all(occ.centers[j, ~disk] == PARKED_CENTER)
    # The ball (displacement, low) has a disk everywhere; beyond its last knot σ is the max.
    ball_rho = occ.radii[1] - BALL.radius - forecasts[1].spread
    assert cal.sigma[1, 1].max() > cal.sigma[1, 1, 3]
    np.testing.assert_allclose(ball_rho[s > 2.5 + 1e-9], 2.0 * cal.sigma[1, 1].max())
    np.testing.assert_allclose(ball_rho[np.isclose(s, 2.5)], 2.0 * cal.sigma[1, 1, 3])
    # The hanging panel: no disk before the earliest release could bring it down.
    panel_disk = disk_nodes(forecasts[0].low)
    assert not panel_disk[s <= 1.0].any() and panel_disk[-1]


def test_every_hypothesis_inside_its_disk_at_disk_nodes():
    occ = predicted_occupancy(PREDICTION, TRACKS, [PANEL, BALL], _calibration())
    fs = forecast(PREDICTION, TRACKS, [PANEL, BALL], future_times=occ.times - T_K)
    for j, f in enumerate(fs):
        disk = disk_nodes(f.low)
        d = np.linalg.norm(f.trajectories[:, disk, :2] - occ.centers[j, disk][None], axis=-1)
        assert np.all(d + [PANEL, BALL][j].radius <= occ.radii[j, disk][None] + 1e-12)


def test_high_objects_leave_the_plane_free():
    secure = EventPrediction(T_K, (ObjectEvent("panel", "secure", "supported", None),))
    occ = predicted_occupancy(secure, TRACKS, [PANEL], _calibration(object_ids=("panel",)))
    assert occ.valid
    np.testing.assert_array_equal(occ.radii, 0.0)
    assert np.all(np.linalg.norm(occ.centers - [1.2, 0.0], axis=-1) > 1e3)
    # With a robot height above the panel it is an obstacle again.
    tall = predicted_occupancy(secure, TRACKS, [PANEL], None, MotionConfig(low_height=3.0))
    np.testing.assert_allclose(tall.centers[0], np.tile([1.2, 0.0], (81, 1)))
    np.testing.assert_allclose(tall.radii, PANEL.radius)


# ----------------------------------------------------------------------------- event classes


def test_a_class_split_calibration_looks_sigma_up_under_the_answer_class():
    keys = class_keys(("panel", "ball"))
    row = {c: keys.index(f"ball@{c}") for c in EVENT_CLASSES}
    cal = _calibration(object_ids=keys)
    assert cal.index_set.class_split and not _calibration().index_set.class_split
    s = np.array([0.5])
    for c in EVENT_CLASSES:
        np.testing.assert_allclose(cal.rho("ball", T_K, s, c), 2.0 * cal.sigma[row[c], 1, 1])
    with pytest.raises(CalibrationError, match="event class"):
        cal.rho("ball", T_K, s)
    # A calibration whose rows are objects ignores the class.
    plain = _calibration()
    np.testing.assert_array_equal(plain.rho("ball", T_K, s, "lost"), plain.rho("ball", T_K, s))
    # The occupancy draws the ball (moving) and the panel (a release: moving) so.
    occ = predicted_occupancy(PREDICTION, TRACKS, [PANEL, BALL], cal)
    at = np.isclose(occ.times - T_K, 0.5)
    radius = (
        BALL.radius
        + forecast(PREDICTION, TRACKS, [BALL], future_times=occ.times - T_K)[0].spread[at]
    )
    np.testing.assert_allclose(occ.radii[1, at], radius + 2.0 * cal.sigma[row["moving"], 1, 1])
    # A ball with no sample by t_k has no pose: it is filed unseen, and has no disk.
    unseen = Tracks(T_K, (TRACKS.get("panel"), never_seen("ball")))
    assert answer_class(PREDICTION, unseen, "ball") == "unseen"
    assert answer_class(PREDICTION, TRACKS, "ball") == "moving"
    occ = predicted_occupancy(PREDICTION, unseen, [PANEL, BALL], cal)
    assert occ.classes == ("moving", "unseen"), "the occupancy says what each radius was"
    no_margin = predicted_occupancy(PREDICTION, unseen, [PANEL, BALL])
    assert no_margin.classes == ("moving", "unseen"), "without a calibration too"
    np.testing.assert_array_equal(occ.radii[1], 0.0)
    assert np.all(occ.centers[1] == PARKED_CENTER)
    # A lost ball, in its own row.
    stale = Tracks(T_K, (TRACKS.get("panel"), aged(TRACKS.get("ball"), LOST_AGE + 0.5)))
    lost = predicted_occupancy(PREDICTION, stale, [PANEL, BALL], cal)
    assert lost.classes == ("moving", "lost")


def test_the_occupancy_looks_an_away_answer_up_in_its_own_row():
    # Beside a workspace 0.2 m either side of the route the ball's forecast never reaches it
    # (test_calibration_classes): its radius is the away row's.
    beside = (-1.0, 4.0, 0.2)
    keys = class_keys(("panel", "ball"))
    cal = _calibration(object_ids=keys)
    row = {c: keys.index(f"ball@{c}") for c in EVENT_CLASSES}
    near = predicted_occupancy(PREDICTION, TRACKS, [PANEL, BALL], cal)
    far = predicted_occupancy(PREDICTION, TRACKS, [PANEL, BALL], cal, region=beside)
    assert near.classes == ("moving", "moving") and far.classes == ("moving", "away")
    at = np.isclose(far.times - T_K, 0.5)
    rho = far.radii[1, at] - near.radii[1, at]
    np.testing.assert_allclose(
        rho, 2.0 * (cal.sigma[row["away"], 1, 1] - cal.sigma[row["moving"], 1, 1])
    )
    np.testing.assert_array_equal(far.radii[0], near.radii[0])
    # So does the system, given the same region.
    system = ConformalOccupancy(inventory=[PANEL, BALL], calibration=cal, region=beside)
    occupancy = system.GetOutputPort("occupancy").Eval(_fixed(system))
    np.testing.assert_allclose(occupancy.radii, far.radii)


# ----------------------------------------------------------------------------- system


def _fixed(system, prediction=PREDICTION, tracks=TRACKS):
    context = system.CreateDefaultContext()
    if prediction is not None:
        system.GetInputPort("prediction").FixValue(context, AbstractValue.Make(prediction))
    if tracks is not None:
        system.GetInputPort("tracks").FixValue(context, AbstractValue.Make(tracks))
    return context


def test_system_ports():
    system = ConformalOccupancy(inventory=[PANEL, BALL])
    assert system.get_name() == "ConformalOccupancy"
    assert [system.get_input_port(i).get_name() for i in range(2)] == ["prediction", "tracks"]
    assert system.num_output_ports() == 1
    assert system.get_output_port(0).get_name() == "occupancy"
    assert system.HasDirectFeedthrough(0, 0) and system.HasDirectFeedthrough(1, 0)


@pytest.mark.parametrize(
    "calibration",
    [None, _calibration(), _calibration(object_ids=class_keys(("panel", "ball")))],
    ids=["none", "object rows", "class rows"],
)
def test_system_output_equals_the_core_function(calibration):
    system = ConformalOccupancy(inventory=[PANEL, BALL], calibration=calibration)
    occ = system.GetOutputPort("occupancy").Eval(_fixed(system))
    expected = predicted_occupancy(PREDICTION, TRACKS, [PANEL, BALL], calibration)
    assert occ.valid and occ.object_ids == expected.object_ids
    assert occ.classes == expected.classes
    np.testing.assert_array_equal(occ.times, expected.times)
    np.testing.assert_array_equal(occ.centers, expected.centers)
    np.testing.assert_array_equal(occ.radii, expected.radii)


def test_system_unconnected_or_invalid_is_the_whole_plane():
    system = ConformalOccupancy(inventory=[PANEL, BALL], calibration=_calibration())
    port = system.GetOutputPort("occupancy")
    context = _fixed(system, prediction=None, tracks=None)
    context.SetTime(1.5)
    occ = port.Eval(context)
    assert occ.is_whole_plane and occ.t_k == 1.5
    assert port.Eval(_fixed(system, tracks=None)).is_whole_plane
    invalid = EventPrediction.invalid(T_K, "timeout")
    assert port.Eval(_fixed(system, prediction=invalid)).is_whole_plane


def test_system_draws_each_prediction_once(monkeypatch):
    """Drake recomputes the port whenever an input is set again; the same prediction and
    tracks give the occupancy already drawn, a new prediction a new one."""
    import pss_drake.systems.conformal as module

    drawn = []

    def counted(*args, **kwargs):
        drawn.append(args[0])
        return predicted_occupancy(*args, **kwargs)

    monkeypatch.setattr(module, "predicted_occupancy", counted)
    system = ConformalOccupancy(inventory=[PANEL, BALL], calibration=_calibration())
    port = system.GetOutputPort("occupancy")
    context = _fixed(system)
    first = port.Eval(context)
    system.GetInputPort("tracks").FixValue(context, AbstractValue.Make(TRACKS))  # invalidates
    assert port.Eval(context) is first and len(drawn) == 1
    later = dataclasses.replace(PREDICTION, t_k=T_K + 0.5)
    system.GetInputPort("prediction").FixValue(context, AbstractValue.Make(later))
    occ = port.Eval(context)
    assert len(drawn) == 2 and occ.t_k == later.t_k
    np.testing.assert_array_equal(
        occ.radii, predicted_occupancy(later, TRACKS, [PANEL, BALL], _calibration()).radii
    )


def test_tracks_and_filter_results_are_immutable_and_copy_as_themselves():
    """Drake copies abstract state on every update; immutable values make that free."""
    track = TRACKS.tracks[0]
    assert copy.deepcopy(TRACKS) is TRACKS and copy.deepcopy(track) is track
    for name in ("times", "centroids", "extent", "velocity"):
        with pytest.raises(ValueError, match="read-only"):
            getattr(track, name)[...] = 0.0
    from pss_drake.filters import FilterResult

    result = FilterResult.initial(1.0)
    assert copy.deepcopy(result) is result
    with pytest.raises(ValueError, match="read-only"):
        result.u[0] = 1.0
