"""Conformal calibration: sigma, scores, q_hat, coverage, calibration files, the predicted
occupancy and the ConformalOccupancy system."""

import dataclasses
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydrake.common.value import AbstractValue

from pss_drake.conformal import (
    CALIBRATION_VERSION,
    CEILING_INDEX,
    EVENT_CLASSES,
    LOST_AGE,
    LOST_SPEED,
    MEASURED_WINDOW,
    PARKED_CENTER,
    ROUTE_INDEX,
    SIGMA_FLOOR,
    Calibration,
    CalibrationError,
    CalibrationSet,
    IndexSet,
    answer_class,
    answer_classes,
    away_from,
    calibrate,
    calibrate_set,
    calibration_to_dict,
    class_keys,
    clopper_pearson,
    empirical_coverage,
    event_class,
    index_set_config,
    load_calibration,
    position_errors,
    predicted_occupancy,
    q_hat,
    row_groups,
    row_support,
    save_calibration,
    scores,
    sigma_lookup,
    sigma_table,
    split_by_class,
    within_reach,
)
from pss_drake.events import EventPrediction, ObjectEvent, ObjectTrack, Tracks
from pss_drake.motion import MotionConfig, disk_nodes, forecast
from pss_drake.scenarios.base import SceneObject
from pss_drake.systems.conformal import ConformalOccupancy

T_K = 3.0
PANEL = SceneObject("panel", "panel", 0.62, shape="box", size=(1.16, 0.46, 0.076))
BALL = SceneObject("ball", "ball", 0.15, shape="sphere", size=(0.15,))
ROWS = np.array([[0.5 * (k + 1), 0.3 * (k + 1), -0.1 * (k + 1), 0.0] for k in range(5)])


def _track(object_id, center, velocity=(0.0, 0.0, 0.0), extent=(1.16, 0.46, 0.076)):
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


def _seen_once(track):
    """``track`` with only its latest sample (no velocity measured)."""
    return dataclasses.replace(track, times=track.times[-1:], centroids=track.centroids[-1:])


def _never_seen(object_id):
    return ObjectTrack(
        object_id, np.zeros(0), np.zeros((0, 3)), np.full(3, np.nan), np.zeros(3), False, np.nan
    )


TRACKS = Tracks(
    T_K,
    (
        _track("panel", (1.2, 0.0, 2.0), (0.05, 0.02, 0.0)),
        _track("ball", (0.0, 1.0, 0.15), (0.6, -0.2, 0.0), extent=(0.3, 0.3, 0.3)),
    ),
)
PANEL_EVENT = ObjectEvent("panel", "loose", "supported", (1.0, 3.0))
BALL_EVENT = ObjectEvent("ball", "uncertain", "displacement", None, ROWS)
PREDICTION = EventPrediction(T_K, (PANEL_EVENT, BALL_EVENT))


def _calibration(object_ids=("panel", "ball"), obs=(2.0, 3.0, 4.0), fut=(0.1, 0.5, 1.0, 2.5)):
    """σ = 0.05 (1 + j) (1 + o) w_f, largest at the second future time (w = 1, 3, 2, 1.5, …);
    q_hat = 2 (δ = 0.5, scores 1, 2, 3)."""
    index = IndexSet(tuple(object_ids), np.array(obs), np.array(fut))
    j, o, f = np.meshgrid(*(np.arange(n) for n in index.shape), indexing="ij")
    w = np.array([1.0, 3.0, 2.0, 1.5, 1.2, 1.1])[: len(fut)]
    sigma = 0.05 * (1 + j) * (1 + o) * w[f]
    return Calibration(index, sigma, np.array([1.0, 2.0, 3.0]), 2.0, 0.5, n_train=10)


# ----------------------------------------------------------------------------- q_hat


def _brute_q_hat(values, delta):
    """Smallest v of {R_1..R_N, ∞} with at least (N+1)(1−δ) elements ≤ v."""
    augmented = [*values, math.inf]
    need = (len(values) + 1) * (1 - delta) - 1e-9
    return min(v for v in augmented if sum(x <= v for x in augmented) >= need)


@settings(max_examples=200, deadline=None)
@given(
    values=st.lists(
        st.one_of(st.floats(0.0, 100.0), st.just(math.inf), st.sampled_from([1.0, 2.0])),
        max_size=60,
    ),
    delta=st.one_of(st.sampled_from([0.05, 0.1, 0.2, 0.5]), st.floats(0.01, 0.9)),
)
def test_q_hat_is_the_conformal_order_statistic(values, delta):
    assert q_hat(np.array(values), delta) == _brute_q_hat(values, delta)


def test_q_hat_small_n_is_infinite_and_exact_ranks():
    assert q_hat(np.arange(10.0), 0.05) == math.inf  # ⌈11·0.95⌉ = 11 = N + 1
    assert q_hat(np.arange(19.0), 0.05) == 18.0  # ⌈20·0.95⌉ = 19: the largest
    assert q_hat(np.arange(1000.0), 0.05) == 950.0  # ⌈1001·0.95⌉ = 951
    assert q_hat(np.array([]), 0.05) == math.inf
    with pytest.raises(CalibrationError, match="NaN"):
        q_hat(np.array([1.0, np.nan]))


# ----------------------------------------------------------------------------- σ, scores


def test_sigma_is_the_largest_finite_training_error_floored():
    train = np.array([[[0.2, 0.0005]], [[np.nan, 0.0002]], [[0.5, np.inf]]])
    np.testing.assert_array_equal(sigma_table(train), [[0.5, SIGMA_FLOOR]])
    with pytest.raises(CalibrationError, match="no finite training error"):
        sigma_table(np.array([[np.nan, 1.0], [np.inf, 2.0]]))
    with pytest.raises(CalibrationError, match="negative"):
        sigma_table(np.array([[-1.0, 1.0]]))


def test_entries_outside_the_index_set_are_ignored_and_extended():
    index = IndexSet(("a", "b"), np.array([1.0, 2.0, 3.0]), np.array([0.5, 1.0]), horizon=3.5)
    mask = index.mask  # (1, 0.5) … (3, 0.5) in; (3, 1.0) out
    assert mask.tolist() == [[True, True], [True, True], [True, False]]
    rng = np.random.default_rng(0)
    train = rng.uniform(0.1, 1.0, size=(20, *index.shape))
    train[:, :, 2, 1] = np.nan  # never observable: no truth past the horizon
    sigma = sigma_table(train, mask)
    inside = np.where(np.isnan(train), -np.inf, train).max(axis=0)
    np.testing.assert_array_equal(sigma[:, :2], inside[:, :2])
    # Outside: the largest of the same object and future time inside the set.
    np.testing.assert_array_equal(sigma[:, 2, 1], inside[:, :2, 1].max(axis=1))
    errors = rng.uniform(0.0, 1.0, size=(4, *index.shape))
    errors[:, :, 2, 1] = 1e6  # outside the set: no effect on the score
    errors[3, 0, 0, 0] = np.inf
    expected = np.where(mask[None, None], errors / sigma, 0.0).reshape(4, -1).max(axis=1)
    np.testing.assert_array_equal(scores(errors, sigma, mask), expected)
    assert scores(errors, sigma, mask)[3] == np.inf
    with pytest.raises(CalibrationError, match="does not fit"):
        scores(errors, sigma, mask[:, :1])
    # Inside the set but uncovered in every training trajectory: extended the same way.
    train[:, 0, 1, 0] = np.inf
    extended = sigma_table(train, mask)
    assert extended[0, 1, 0] == max(inside[0, 0, 0], inside[0, 2, 0])
    # A row without any training error (a class no answer had): the largest of the other
    # rows, entry by entry.
    train[:, 1] = np.inf
    np.testing.assert_array_equal(sigma_table(train, mask)[1], extended[0])
    train[:, 0] = np.inf
    with pytest.raises(CalibrationError, match="anywhere"):
        sigma_table(train, mask)
    with pytest.raises(CalibrationError, match="horizon"):
        IndexSet(("a",), np.array([1.0]), np.array([0.5]), horizon=1.2)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_scores_are_the_max_normalised_error(seed):
    rng = np.random.default_rng(seed)
    sigma = rng.uniform(0.01, 1.0, size=(2, 3, 4))
    errors = rng.uniform(0.0, 1.0, size=(6, 2, 3, 4))
    errors[1, 0, 2, 3] = np.nan  # no entry there
    errors[4, 1, 0, 0] = np.inf  # a missing prediction
    r = scores(errors, sigma)
    for c in range(6):
        e = errors[c]
        expected = np.inf if np.any(np.isinf(e)) else np.nanmax(e / sigma)
        assert r[c] == expected
    assert r[4] == np.inf and np.isfinite(r[1])
    with pytest.raises(CalibrationError, match="shape"):
        scores(errors[:, :, :2], sigma)


def test_position_error_semantics():
    predicted = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [np.nan, np.nan]])
    true = np.array([[3.0, 4.0], [3.0, 4.0], [3.0, 4.0], [0.0, 0.0]])
    errors = position_errors(
        predicted, np.array([True, False, False, True]), true, np.array([True, True, False, True])
    )
    np.testing.assert_array_equal(errors, [5.0, np.inf, 0.0, np.inf])


# ----------------------------------------------------------------------------- coverage


def _rayleigh(rng, scale, n):
    """Planar Gaussian error norms, per index scale (…): (n, *scale.shape)."""
    return scale * np.linalg.norm(rng.normal(size=(n, *scale.shape, 2)), axis=-1)


def _true_coverage(q, sigma, scale):
    """P(every index error ≤ q σ) for independent Rayleigh errors of ``scale``."""
    return float(np.prod(1.0 - np.exp(-((q * sigma) ** 2) / (2 * scale**2))))


SCALE = np.linspace(0.02, 0.4, 12).reshape(1, 3, 4)
"""Synthetic error scales: growing along the index set (like error with lead time)."""


def test_joint_coverage_is_at_least_one_minus_delta():
    rng = np.random.default_rng(7)
    delta, n_cal = 0.05, 1000
    sigma = sigma_table(_rayleigh(rng, SCALE, 200))
    rates = []
    for _ in range(200):
        q = q_hat(scores(_rayleigh(rng, SCALE, n_cal), sigma), delta)
        rates.append(_true_coverage(q, sigma, SCALE))
    mean = float(np.mean(rates))
    # Split conformal: 1 − δ ≤ E[coverage] ≤ 1 − δ + 1/(N+1) (continuous scores).
    assert 1 - delta - 0.003 <= mean <= 1 - delta + 1 / (n_cal + 1) + 0.003
    assert min(rates) > 1 - delta - 0.03


def test_empirical_coverage_interval_contains_the_true_rate():
    rng = np.random.default_rng(11)
    sigma = sigma_table(_rayleigh(rng, SCALE, 200))
    q = q_hat(scores(_rayleigh(rng, SCALE, 1000), sigma), 0.05)
    true_rate = _true_coverage(q, sigma, SCALE)
    hits, rates = 0, []
    for _ in range(200):
        cov = empirical_coverage(_rayleigh(rng, SCALE, 500), sigma, q)
        assert cov.n == 500 and cov.rate == cov.covered / 500
        assert cov.lower <= cov.rate <= cov.upper
        hits += cov.lower <= true_rate <= cov.upper
        rates.append(cov.rate)
    assert hits >= 0.92 * 200  # a 95 % Clopper–Pearson interval (conservative)
    assert np.mean(rates) == pytest.approx(true_rate, abs=0.005)
    assert np.mean(rates) >= 0.95 - 0.01


def test_clopper_pearson_edges_and_known_value():
    assert clopper_pearson(0, 10) == (0.0, pytest.approx(0.30849, abs=1e-4))
    assert clopper_pearson(10, 10)[1] == 1.0
    lo, hi = clopper_pearson(950, 1000)
    assert 0.934 < lo < 0.936 and 0.962 < hi < 0.964


# ----------------------------------------------------------------------------- index set


def test_index_sets_of_the_scenarios():
    # The predictor's observation times (1 Hz from 1 s) within the episode.
    ceiling = IndexSet.from_config(index_set_config("ceiling"), ["panel"])
    np.testing.assert_array_equal(ceiling.observation_times, np.arange(1.0, 20.0))
    assert ceiling.future_times.size == 80 and ceiling.future_times[-1] == 8.0
    assert ceiling.shape == (1, 19, 80) and ceiling.horizon == 20.0
    route = IndexSet.from_config(index_set_config("dominoes"), ["a", "b"])
    np.testing.assert_array_equal(route.future_times, [0.5, 1.0, 1.5, 2.0, 2.5])
    np.testing.assert_array_equal(route.observation_times, np.arange(1.0, 14.0))
    # Entries past the episode's end are not in the set.
    mask = route.mask
    assert mask[:11].all() and mask[12].tolist() == [True, True, False, False, False]
    assert ceiling.mask.sum() == sum(min(80, round((20 - t) / 0.1)) for t in range(1, 20))
    assert index_set_config("stack") is ROUTE_INDEX and index_set_config("ceiling") is CEILING_INDEX
    with pytest.raises(ValueError, match="no conformal index set"):
        index_set_config("kitchen")


def test_sigma_lookup_never_undercuts_a_calibrated_neighbour():
    cal = _calibration()
    sigma = cal.sigma
    s = np.array([0.0, 0.1, 0.3, 0.5, 2.5, 4.0])
    row = sigma_lookup(cal.index_set, sigma, "ball", 3.0, s)
    expected_row = sigma[1, 1]
    np.testing.assert_allclose(
        row,
        [
            expected_row[0],  # before the first calibrated future time: the first
            expected_row[0],
            max(expected_row[0], expected_row[1]),  # between: the larger
            expected_row[1],
            expected_row[3],
            expected_row.max(),  # beyond the last: the largest
        ],
    )
    between = sigma_lookup(cal.index_set, sigma, "ball", 3.4, np.array([0.5]))
    assert between[0] == max(sigma[1, 1, 1], sigma[1, 2, 1])
    assert (
        sigma_lookup(cal.index_set, sigma, "ball", 3.0 + 1e-8, np.array([0.5]))[0]
        == (sigma[1, 1, 1])
    )
    with pytest.raises(CalibrationError, match="outside the calibrated window"):
        sigma_lookup(cal.index_set, sigma, "ball", 4.5, s)
    with pytest.raises(CalibrationError, match="not in the calibration"):
        sigma_lookup(cal.index_set, sigma, "crate", 3.0, s)


# ----------------------------------------------------------------------------- files


def test_calibrate_and_file_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    index = IndexSet(("panel",), np.array([1.0, 1.05]), np.array([0.1, 0.2, 0.3]))
    train = _rayleigh(rng, np.full(index.shape, 0.1), 50)
    cal_errors = _rayleigh(rng, np.full(index.shape, 0.1), 40)
    cal_errors[5, 0, 1, 2] = np.inf  # a missing prediction scores +inf
    cal = calibrate(train, cal_errors, index, delta=0.1, settings={"scenario": "ceiling"})
    assert cal.n_train == 50 and cal.n_cal == 40 and cal.scores[5] == np.inf
    assert cal.q_hat == q_hat(scores(cal_errors, sigma_table(train)), 0.1)
    path = save_calibration(tmp_path / "cal" / "ceiling.json", cal)
    loaded = load_calibration(path).part("default")
    np.testing.assert_array_equal(loaded.sigma, cal.sigma)
    np.testing.assert_array_equal(loaded.scores, cal.scores)
    np.testing.assert_array_equal(loaded.index_set.observation_times, [1.0, 1.05])
    assert loaded.q_hat == cal.q_hat and loaded.delta == 0.1 and loaded.n_train == 50
    assert loaded.settings["scenario"] == "ceiling" and "utc" in loaded.created
    assert json.loads(path.read_text())["version"] == CALIBRATION_VERSION
    # q_hat = ∞ round-trips too.
    small = calibrate(train, cal_errors[:5], index, delta=0.05)
    assert small.q_hat == math.inf
    assert load_calibration(save_calibration(tmp_path / "small.json", small)).q_hat == math.inf


def test_calibration_set_has_one_joint_q_hat_over_its_parts(tmp_path):
    rng = np.random.default_rng(5)
    ceiling = IndexSet(("panel",), np.array([1.0, 2.0]), np.array([0.5, 1.0]), horizon=2.5)
    route = IndexSet(("ball", "slab0"), np.array([1.0]), np.array([0.5, 1.0, 1.5]))
    train = {
        "ceiling": _rayleigh(rng, np.full(ceiling.shape, 0.3), 30),
        "route": _rayleigh(rng, np.full(route.shape, 0.1), 30),
    }
    cal_errors = {
        "ceiling": _rayleigh(rng, np.full(ceiling.shape, 0.3), 25),
        "route": _rayleigh(rng, np.full(route.shape, 0.1), 15),
    }
    parts = {"ceiling": ceiling, "route": route}
    cal = calibrate_set(train, cal_errors, parts, delta=0.1, settings={"predictor": "x"})
    assert cal.parts == ("ceiling", "route") and cal.n_cal == 40
    joint = np.concatenate(
        [scores(cal_errors[k], sigma_table(train[k], parts[k].mask), parts[k].mask) for k in parts]
    )
    assert cal.q_hat == q_hat(joint, 0.1)
    part = cal.part("route")
    assert isinstance(part, Calibration) and part.q_hat == cal.q_hat and part.n_cal == 40
    np.testing.assert_array_equal(part.sigma, sigma_table(train["route"]))
    assert part.settings["part"] == "route" and part.settings["predictor"] == "x"
    with pytest.raises(CalibrationError, match="no calibrated part"):
        cal.part("kitchen")
    loaded = load_calibration(save_calibration(tmp_path / "set.json", cal))
    assert isinstance(loaded, CalibrationSet) and loaded.parts == cal.parts
    assert loaded.index_sets["ceiling"].horizon == 2.5
    for k in parts:
        np.testing.assert_array_equal(loaded.sigma[k], cal.sigma[k])
        np.testing.assert_array_equal(loaded.scores[k], cal.scores[k])
    assert loaded.q_hat == cal.q_hat and loaded.n_train == {"ceiling": 30, "route": 30}


def test_a_calibration_set_may_take_a_q_hat_per_part(tmp_path):
    rng = np.random.default_rng(6)
    easy = IndexSet(("panel",), np.array([1.0, 2.0]), np.array([0.5, 1.0]))
    hard = IndexSet(("ball",), np.array([1.0]), np.array([0.5, 1.0]))
    train = {"easy": _rayleigh(rng, np.full(easy.shape, 0.3), 30)}
    train["hard"] = _rayleigh(rng, np.full(hard.shape, 0.1), 30)
    # The hard part's calibration trajectories err three times as much as its training ones.
    cal_errors = {"easy": _rayleigh(rng, np.full(easy.shape, 0.3), 40)}
    cal_errors["hard"] = _rayleigh(rng, np.full(hard.shape, 0.3), 40)
    parts = {"easy": easy, "hard": hard}
    joint = calibrate_set(train, cal_errors, parts, delta=0.1)
    mondrian = calibrate_set(train, cal_errors, parts, delta=0.1, quantile="part")
    assert joint.quantile == "joint" and set(joint.q_hats.values()) == {joint.q_hat}
    for name in parts:
        own = q_hat(mondrian.scores[name], 0.1)
        assert mondrian.q_hats[name] == own and mondrian.part(name).q_hat == own
        np.testing.assert_array_equal(mondrian.part(name).scores, mondrian.scores[name])
    assert mondrian.q_hat == max(mondrian.q_hats.values()) == mondrian.q_hats["hard"]
    # The easy part no longer pays for the hard one, and the hard one covers its own scores.
    assert mondrian.q_hats["easy"] < joint.q_hat < mondrian.q_hats["hard"]
    assert mondrian.settings["quantile"] == "part"
    loaded = load_calibration(save_calibration(tmp_path / "mondrian.json", mondrian))
    assert loaded.quantile == "part" and loaded.q_hats == mondrian.q_hats
    # A stored q_hat that is not the largest part's is refused.
    raw = calibration_to_dict(mondrian)
    raw["q_hat"] = mondrian.q_hats["easy"]
    (tmp_path / "bad.json").write_text(json.dumps(raw))
    with pytest.raises(CalibrationError, match="largest part"):
        load_calibration(tmp_path / "bad.json")
    with pytest.raises(CalibrationError, match="quantile"):
        calibrate_set(train, cal_errors, parts, quantile="scenario")


def _corrupt(tmp_path, edit, name="bad.json"):
    raw = calibration_to_dict(_calibration())
    edit(raw)
    path = tmp_path / name
    path.write_text(json.dumps(raw))
    return path


def _part(raw):
    return raw["parts"]["default"]


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda r: r.update(version=CALIBRATION_VERSION + 1), "version"),
        (lambda r: r.update(schema="something-else"), "not a calibration file"),
        (lambda r: _part(r)["sigma"].pop(), "shape"),
        (lambda r: _part(r)["sigma"][0][0].__setitem__(0, None), "non-finite"),
        (lambda r: r.update(q_hat=1.5), "does not match"),
        (lambda r: r.update(n_cal=7), "n_cal"),
        (lambda r: _part(r).pop("scores"), "missing fields"),
        (lambda r: r.pop("parts"), "missing fields"),
        (lambda r: r.update(parts={}), "non-empty"),
        (lambda r: _part(r)["index_set"].update(future_times=[0.5, 0.1, 1.0, 2.5]), "increasing"),
    ],
)
def test_load_refuses_bad_files(tmp_path, edit, message):
    with pytest.raises(CalibrationError, match=message):
        load_calibration(_corrupt(tmp_path, edit))


def test_load_refuses_nan_and_non_json(tmp_path):
    raw = calibration_to_dict(_calibration())
    _part(raw)["sigma"][0][0][0] = float("nan")
    path = tmp_path / "nan.json"
    path.write_text(json.dumps(raw))  # writes a bare NaN
    with pytest.raises(CalibrationError, match="non-finite"):
        load_calibration(path)
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        load_calibration(tmp_path / "junk.json")


def test_calibration_refuses_bad_sigma():
    index = IndexSet(("a",), np.array([1.0]), np.array([0.5]))
    with pytest.raises(CalibrationError, match="finite"):
        Calibration(index, np.array([[[np.inf]]]), np.array([1.0]), math.inf, 0.05, 1)
    with pytest.raises(CalibrationError, match="shape"):
        Calibration(index, np.ones((1, 2, 1)), np.array([1.0]), math.inf, 0.05, 1)


# ----------------------------------------------------------------------------- occupancy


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
    cal = _calibration()
    assert not predicted_occupancy(PREDICTION, TRACKS, [PANEL, BALL], cal).is_whole_plane
    late = EventPrediction(6.0, PREDICTION.events)  # outside the calibrated window 2 … 4 s
    late_tracks = Tracks(6.0, tuple(_shift(t, 3.0) for t in TRACKS.tracks))
    assert not predicted_occupancy(late, late_tracks, [PANEL, BALL]).is_whole_plane
    assert predicted_occupancy(late, late_tracks, [PANEL, BALL], cal).is_whole_plane
    panel_only = _calibration(object_ids=("panel",))
    assert predicted_occupancy(PREDICTION, TRACKS, [PANEL, BALL], panel_only).is_whole_plane


def _shift(track, dt):
    return ObjectTrack(
        track.object_id,
        track.times + dt,
        track.centroids,
        track.extent,
        track.velocity,
        track.seen,
        track.last_seen + dt,
    )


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


@pytest.mark.parametrize("calibration", [None, _calibration()])
def test_system_output_equals_the_core_function(calibration):
    system = ConformalOccupancy(inventory=[PANEL, BALL], calibration=calibration)
    occ = system.GetOutputPort("occupancy").Eval(_fixed(system))
    expected = predicted_occupancy(PREDICTION, TRACKS, [PANEL, BALL], calibration)
    assert occ.valid and occ.object_ids == expected.object_ids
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
    import copy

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


# ----------------------------------------------------------------------------- event classes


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
    rest = np.zeros((5, 4))
    rest[:, 0] = ROWS[:, 0]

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
    blind = Tracks(
        T_K,
        (
            _never_seen("panel"),
            TRACKS.get("ball"),
        ),
    )
    assert answer_class(answer("secure"), blind, "ball") == "doubtful"
    assert answer_class(answer("grounded"), blind, "ball") == "doubtful"
    assert answer_class(answer("secure"), blind, "panel") == "unseen"
    # ... or one sample (seen in one frame: no velocity measured).
    panel = TRACKS.get("panel")
    assert panel.times.size >= 2
    glimpsed = Tracks(T_K, (_seen_once(panel), TRACKS.get("ball")))
    assert answer_class(answer("secure"), glimpsed, "ball") == "doubtful"
    # A displacement forecast of an object seen once is still when nothing else says
    # otherwise (the world model's rollouts account for it: its own state says uncertain).
    alone = Tracks(T_K, (_seen_once(TRACKS.get("ball")),))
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
        assert answer_class(answer, Tracks(T_K, (_seen_once(panel),)), "panel") == "doubtful"
    # Two samples further apart than MEASURED_WINDOW: the latest is a glimpse after a gap.
    gap = dataclasses.replace(panel, times=np.array([T_K - MEASURED_WINDOW - 0.05, T_K]))
    assert answer_class(fallen, Tracks(T_K, (gap,)), "panel") == "doubtful"
    near = dataclasses.replace(panel, times=np.array([T_K - MEASURED_WINDOW + 0.05, T_K]))
    assert answer_class(fallen, Tracks(T_K, (near,)), "panel") == "still"
    # The samples that count are those by t_k: one taken later is not what the answer saw.
    later = dataclasses.replace(panel, times=np.array([T_K, T_K + 0.05]), last_seen=T_K + 0.05)
    assert answer_class(fallen, Tracks(T_K, (later,)), "panel") == "doubtful"
    # A moving mechanism answer stays moving.
    assert (
        answer_class(PREDICTION, Tracks(T_K, (_seen_once(panel), TRACKS.get("ball"))), "panel")
        == "moving"
    )


def test_a_still_forecast_of_an_object_seen_moving_whose_velocity_is_not_measured_is_unsettled():
    """The stack's toppled target, seen at 4.35 s and again at 4.90 s 0.16 m on (the tracker
    has no velocity for it), answered secure and at rest, then rolled 1.88 m."""
    rest = np.zeros((5, 4))
    rest[:, 0] = ROWS[:, 0]
    target = _track("ball", (1.04, 0.15, 0.52), extent=(0.3, 0.3, 0.3))

    def cls(state, times, step):
        centroids = np.array([[1.04 - step, 0.15, 0.59], [1.04, 0.15, 0.52]])
        track = dataclasses.replace(target, times=np.asarray(times), centroids=centroids)
        event = ObjectEvent("ball", state, "displacement", None, rest)
        return answer_class(EventPrediction(T_K, (event,)), Tracks(T_K, (track,)), "ball")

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
    track = dataclasses.replace(
        target, times=np.asarray(gap), centroids=np.array([[0.88, 0.15, 0.55], [1.04, 0.15, 0.52]])
    )
    moving = EventPrediction(T_K, (ObjectEvent("ball", "secure", "displacement", None, ROWS),))
    assert answer_class(moving, Tracks(T_K, (track,)), "ball") == "moving"
    # A mechanism answer is doubtful, as the ceiling's panel is (its own rule).
    fallen = EventPrediction(T_K, (ObjectEvent("ball", "grounded", "rest", None, None),))
    assert answer_class(fallen, Tracks(T_K, (track,)), "ball") == "doubtful"


def _aged(track, age):
    """``track`` with its samples ``age`` s older."""
    return dataclasses.replace(track, times=track.times - age, last_seen=track.last_seen - age)


def test_a_forecast_of_an_object_last_seen_moving_long_ago_is_lost():
    rest = np.zeros((5, 4))
    rest[:, 0] = ROWS[:, 0]
    panel, ball = TRACKS.get("panel"), TRACKS.get("ball")  # the ball tracked at 0.63 m/s

    def cls(event, ball_track):
        return answer_class(
            EventPrediction(T_K, (PANEL_EVENT, event)), Tracks(T_K, (panel, ball_track)), "ball"
        )

    resting = ObjectEvent("ball", "uncertain", "displacement", None, rest)
    for event in (BALL_EVENT, resting, dataclasses.replace(resting, attachment_state="grounded")):
        # Last seen moving more than LOST_AGE ago: lost, whatever the forecast says.
        assert cls(event, _aged(ball, LOST_AGE + 0.05)) == "lost"
        # Seen within LOST_AGE: what the forecast says.
        assert cls(event, _aged(ball, LOST_AGE - 0.05)) != "lost"
    # Last seen at rest, however long ago: not lost.
    still = dataclasses.replace(ball, velocity=np.array([0.5 * LOST_SPEED, 0.0, 0.0]))
    assert cls(resting, _aged(still, 3.0)) == "doubtful"
    # Only displacement forecasts: the ceiling's rule answers keep their classes.
    stale_panel = _aged(dataclasses.replace(panel, velocity=np.array([0.0, 0.0, -2.0])), 2.0)
    fallen = EventPrediction(T_K, (ObjectEvent("panel", "grounded", "rest", None, None),))
    assert answer_class(fallen, Tracks(T_K, (stale_panel,)), "panel") == "still"
    # Not measured yet: unseen.
    assert cls(BALL_EVENT, _never_seen("ball")) == "unseen"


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
    assert answer_classes(PREDICTION, TRACKS, [PANEL, BALL], region=beside) == [
        "moving",
        "away",
    ]
    assert answer_classes(PREDICTION, TRACKS, [PANEL, BALL], region=across) == [
        "moving",
        "moving",
    ]
    assert answer_classes(PREDICTION, TRACKS, [PANEL, BALL]) == ["moving", "moving"]
    # Away comes before lost; an object not measured yet stays unseen.
    ball = TRACKS.get("ball")
    stale = Tracks(T_K, (TRACKS.get("panel"), _aged(ball, LOST_AGE + 0.5)))
    assert answer_class(PREDICTION, stale, "ball") == "lost"
    assert answer_class(PREDICTION, stale, "ball", away=True) == "away"
    unseen = Tracks(T_K, (TRACKS.get("panel"), _never_seen("ball")))
    assert answer_class(PREDICTION, unseen, "ball", away=True) == "unseen"
    # Seen once (no measured velocity): not away, whatever the forecast says.
    once = Tracks(T_K, (TRACKS.get("panel"), _seen_once(ball)))
    assert answer_class(PREDICTION, once, "ball", away=True) == "moving"
    # The occupancy looks the away ball up in its own row, given the workspace.
    keys = class_keys(("panel", "ball"))
    cal = _calibration(object_ids=keys)
    row = {c: keys.index(f"ball@{c}") for c in EVENT_CLASSES}
    near = predicted_occupancy(PREDICTION, TRACKS, [PANEL, BALL], cal)
    far = predicted_occupancy(PREDICTION, TRACKS, [PANEL, BALL], cal, region=beside)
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
    np.testing.assert_array_equal(
        scores(split, np.repeat(sigma, n_cls, axis=0)), scores(errors, sigma)
    )
    with pytest.raises(CalibrationError, match="EVENT_CLASSES"):
        split_by_class(errors, classes + n_cls)


def test_a_class_split_calibration_looks_sigma_up_under_the_answer_class():
    keys = class_keys(("panel", "ball"))
    assert keys == tuple(f"{o}@{c}" for o in ("panel", "ball") for c in EVENT_CLASSES)
    # Saved trajectories keep classes as indices into EVENT_CLASSES: a new class is appended.
    assert " ".join(EVENT_CLASSES) == "still moving unseen doubtful grounded lost away unsettled"
    row = {c: keys.index(f"ball@{c}") for c in EVENT_CLASSES}
    cal = _calibration(object_ids=keys)
    assert cal.index_set.class_split and not _calibration().index_set.class_split
    s = np.array([0.5])
    for c in EVENT_CLASSES:
        np.testing.assert_allclose(cal.rho("ball", T_K, s, c), 2.0 * cal.sigma[row[c], 1, 1])
    with pytest.raises(CalibrationError, match="event class"):
        cal.rho("ball", T_K, s)
    # The occupancy draws the ball (moving) and the panel (a release: moving) so.
    occ = predicted_occupancy(PREDICTION, TRACKS, [PANEL, BALL], cal)
    at = np.isclose(occ.times - T_K, 0.5)
    radius = (
        BALL.radius
        + forecast(PREDICTION, TRACKS, [BALL], future_times=occ.times - T_K)[0].spread[at]
    )
    np.testing.assert_allclose(occ.radii[1, at], radius + 2.0 * cal.sigma[row["moving"], 1, 1])
    # A ball with no measured sample by t_k (drawn where it was placed) is looked up unseen.
    unseen = Tracks(
        T_K,
        (
            TRACKS.get("panel"),
            _never_seen("ball"),
        ),
    )
    placed = SceneObject(
        "ball",
        "ball",
        BALL.radius,
        shape="sphere",
        size=(BALL.radius,),
        placed=(2.0, 0.5, BALL.radius),
    )
    assert answer_class(PREDICTION, unseen, "ball") == "unseen"
    assert answer_class(PREDICTION, TRACKS, "ball") == "moving"
    occ = predicted_occupancy(PREDICTION, unseen, [PANEL, placed], cal)
    assert occ.classes == ("moving", "unseen"), "the occupancy says what each radius was"
    no_margin = predicted_occupancy(PREDICTION, unseen, [PANEL, placed])
    assert no_margin.classes == ("moving", "unseen"), "without a calibration too"
    at = np.isclose(occ.times - T_K, 0.5)
    spread = forecast(PREDICTION, unseen, [placed], future_times=occ.times - T_K)[0].spread[at]
    np.testing.assert_allclose(
        occ.radii[1, at], BALL.radius + spread + 2.0 * cal.sigma[row["unseen"], 1, 1]
    )
    with pytest.raises(CalibrationError, match="mixes"):
        IndexSet(("panel@still", "ball"), np.array([1.0]), np.array([0.5]))


def test_row_pooled_sigma_is_each_rows_largest_training_error():
    rng = np.random.default_rng(5)
    train = rng.uniform(0.0, 1.0, size=(6, 3, 4, 5))
    train[2, 0, 1, 1] = np.inf  # a missing prediction is no training error
    train[:, 2] = np.nan  # a row no training trajectory has an entry of
    mask = np.ones((4, 5), dtype=bool)
    mask[3, 4] = False
    train[0, 1, 3, 4] = 50.0  # outside the set: ignored
    sigma = sigma_table(train, mask, pooling="row")
    assert sigma.shape == (3, 4, 5)
    for j in range(2):
        inside = np.where(np.isfinite(train[:, j]) & mask[None], train[:, j], -np.inf)
        np.testing.assert_allclose(sigma[j], max(inside.max(), SIGMA_FLOOR))
    np.testing.assert_allclose(sigma[2], sigma[:2].max())  # the conservative extension
    with pytest.raises(CalibrationError, match="pooling"):
        sigma_table(train, mask, pooling="entry")
    with pytest.raises(CalibrationError, match="no index-set row"):
        sigma_table(np.full((2, 1, 1, 1), np.nan), np.ones((1, 1), bool), pooling="row")


@pytest.mark.parametrize("pooling", ["row", "index", "observation", "lead"])
def test_an_empty_row_takes_the_sigma_of_its_class(pooling):
    # Rows a@still, a@grounded, b@still, b@grounded; no training answer filed b as grounded.
    train = np.ones((4, 4, 3, 5))
    train[:, 0] = 2.0  # a@still
    train[:, 1] = 0.3  # a@grounded
    train[:, 2] = 1.5  # b@still
    train[:, 3] = np.nan  # b@grounded: empty
    mask = np.ones((3, 5), dtype=bool)
    index_set = IndexSet(
        ("a@still", "a@grounded", "b@still", "b@grounded"),
        (1.0, 2.0, 3.0),
        (0.5, 1.0, 1.5, 2.0, 2.5),
    )
    groups = row_groups(index_set)
    assert groups == ("still", "grounded", "still", "grounded")
    sigma = sigma_table(train, mask, pooling=pooling, groups=groups)
    np.testing.assert_allclose(sigma[3], 0.3)  # a's grounded row, not the largest (2.0)
    np.testing.assert_allclose(sigma_table(train, mask, pooling=pooling)[3], 2.0)
    # A group with no row of its own anywhere falls back to every row.
    train[:, 1] = np.nan
    np.testing.assert_allclose(sigma_table(train, mask, pooling=pooling, groups=groups)[3], 2.0)
    assert row_groups(IndexSet(("a", "b"), (1.0,), (0.5,))) is None


@pytest.mark.parametrize("pooling", ["row", "index", "observation", "lead"])
def test_a_sparsely_supported_row_also_takes_the_sigma_of_its_class(pooling):
    # Rows a@lost, b@lost, c@lost over 12 training trajectories; only 3 of them have an
    # answer of b as lost (errors 0.2), a and c have 12 and 10 (errors up to 1.0 and 0.6).
    train = np.full((12, 3, 2, 5), np.nan)
    train[:, 0] = np.linspace(0.1, 1.0, 12)[:, None, None]
    train[:3, 1] = 0.2
    train[:10, 2] = 0.6
    train[0, 2, 1, 4] = 9.0  # outside the set: counts for nothing
    mask = np.ones((2, 5), dtype=bool)
    mask[1, 4] = False
    np.testing.assert_array_equal(row_support(train, mask), [12, 3, 10])
    groups = ("lost", "lost", "lost")
    plain = sigma_table(train, mask, pooling=pooling, groups=groups)
    np.testing.assert_allclose(plain[1][mask], 0.2)  # min_support 0: its own three errors
    sigma = sigma_table(train, mask, pooling=pooling, groups=groups, min_support=10)
    # b takes the larger of its own and the well-supported rows' (a and c: 1.0) ...
    np.testing.assert_allclose(sigma[1][mask], 1.0)
    # ... the others keep theirs, and no entry shrinks.
    np.testing.assert_array_equal(sigma[[0, 2]], plain[[0, 2]])
    assert np.all(sigma >= plain)
    # With c under the bar too, only a is a donor; with every row under it, the non-empty
    # rows are (a row never shrinks below its own).
    np.testing.assert_allclose(
        sigma_table(train, mask, pooling=pooling, groups=groups, min_support=11)[2][mask], 1.0
    )
    every = sigma_table(train, mask, pooling=pooling, groups=groups, min_support=13)
    np.testing.assert_array_equal(every, np.maximum(plain, plain.max(axis=0)))
    with pytest.raises(CalibrationError, match="min_support"):
        sigma_table(train, mask, pooling=pooling, min_support=-1)


def _pooling_case(seed):
    """Training errors (6 trajectories, 3 rows, 4 observation times, 5 future times) with a
    row no training trajectory has an entry of (row 2), an entry outside the set (50 m) and
    the mask that leaves it out."""
    train = np.random.default_rng(seed).uniform(0.0, 1.0, size=(6, 3, 4, 5))
    train[:, 2] = np.nan
    mask = np.ones((4, 5), dtype=bool)
    mask[3, 4] = False
    train[0, 0, 3, 4] = 50.0
    return train, mask


def test_observation_pooled_sigma_is_the_largest_over_each_rows_future_times():
    train, mask = _pooling_case(6)
    train[2, 0, 1, 1] = np.inf  # a missing prediction is no training error
    train[:, 1, 2] = np.nan  # an observation time without entries in row 1
    sigma = sigma_table(train, mask, pooling="observation")
    row = sigma_table(train, mask, pooling="row")
    for j, o in np.ndindex(2, 4):
        entries = np.where(np.isfinite(train[:, j, o]) & mask[o][None], train[:, j, o], -np.inf)
        expected = entries.max() if np.isfinite(entries.max()) else row[j, o, 0]
        np.testing.assert_allclose(sigma[j, o], max(expected, SIGMA_FLOOR))
    np.testing.assert_allclose(sigma[1, 2], row[1, 2])  # the row's largest
    np.testing.assert_allclose(sigma[2], row[2])  # the other rows' largest
    assert np.all(sigma <= row + 1e-12)
    with pytest.raises(CalibrationError, match="observation pooling"):
        sigma_table(np.ones((2, 3, 4)), pooling="observation")


def test_lead_pooled_sigma_is_the_running_largest_over_each_rows_observation_times():
    train, mask = _pooling_case(7)
    train[:, 0, :, 3] = 0.01  # a smaller error further ahead: never a smaller margin
    train[:, 1, :, 0] = np.nan  # a future time without entries in row 1
    sigma = sigma_table(train, mask, pooling="lead")
    row = sigma_table(train, mask, pooling="row")
    for j in range(2):
        entries = np.where(np.isfinite(train[:, j]) & mask[None], train[:, j], -np.inf)
        per_lead = np.maximum.accumulate(entries.max(axis=(0, 1)))
        per_lead = np.where(np.isfinite(per_lead), per_lead, row[j, 0, 0])
        per_lead = np.maximum.accumulate(per_lead)
        for o in range(4):
            np.testing.assert_allclose(sigma[j, o], np.maximum(per_lead, SIGMA_FLOOR))
    assert np.all(np.diff(sigma, axis=2) >= 0.0)
    np.testing.assert_allclose(sigma[1, :, 0], row[1, 0, 0])  # the row's largest
    np.testing.assert_allclose(sigma[2], row[2])  # the other rows' largest
    assert np.all(sigma <= row + 1e-12)
    with pytest.raises(CalibrationError, match="lead pooling"):
        sigma_table(np.ones((2, 3, 4)), pooling="lead")
