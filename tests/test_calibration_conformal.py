"""Split conformal arithmetic: error entries, the row-pooled normaliser sigma, scores, the
q_hat order statistic, coverage and its re-splits."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pss_drake.calibration.conformal import (
    SIGMA_FLOOR,
    clopper_pearson,
    coverage_of_counts,
    coverage_of_scores,
    normalised_errors,
    position_errors,
    q_hat,
    resplit_coverage,
    scores,
    sigma_table,
)
from pss_drake.calibration.index_set import CalibrationError, IndexSet, row_classes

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
    for delta in (0.0, 1.0):
        with pytest.raises(CalibrationError, match="delta"):
            q_hat(np.arange(10.0), delta)


# ----------------------------------------------------------------------------- sigma, scores


def test_sigma_is_each_rows_largest_finite_training_error_floored():
    # (3 trajectories, 2 rows, 1 observation time, 2 future times). NaN is no entry, +inf a
    # missing prediction: neither is a training error.
    train = np.array(
        [
            [[[0.2, np.nan]], [[0.0005, 0.0002]]],
            [[[0.5, np.inf]], [[np.nan, 0.001]]],
            [[[0.1, 0.3]], [[np.inf, 0.0]]],
        ]
    )
    mask = np.ones((1, 2), dtype=bool)
    sigma = sigma_table(train, mask)
    np.testing.assert_array_equal(sigma, [[[0.5, 0.5]], [[SIGMA_FLOOR, SIGMA_FLOOR]]])
    with pytest.raises(CalibrationError, match="no index-set row has a finite training error"):
        sigma_table(np.where(np.isfinite(train), np.inf, np.nan), mask)
    with pytest.raises(CalibrationError, match="negative"):
        sigma_table(-train, mask)
    with pytest.raises(CalibrationError, match="N_train"):
        sigma_table(train[0], mask)
    with pytest.raises(CalibrationError, match="does not fit"):
        sigma_table(train, mask[:, :1])
    with pytest.raises(CalibrationError, match="row groups"):
        sigma_table(train, mask, groups=("still",))


def test_entries_outside_the_index_set_are_ignored():
    index = IndexSet(("a", "b"), np.array([1.0, 2.0, 3.0]), np.array([0.5, 1.0]), horizon=3.5)
    mask = index.mask  # (1, 0.5) … (3, 0.5) in; (3, 1.0) out
    assert mask.tolist() == [[True, True], [True, True], [True, False]]
    rng = np.random.default_rng(0)
    train = rng.uniform(0.1, 1.0, size=(20, *index.shape))
    train[:, :, 2, 1] = 50.0  # outside the set: no effect on sigma
    sigma = sigma_table(train, mask)
    for j in range(2):
        np.testing.assert_array_equal(sigma[j], train[:, j][:, mask].max())
    errors = rng.uniform(0.0, 1.0, size=(4, *index.shape))
    errors[:, :, 2, 1] = 1e6  # outside the set: no effect on the score
    errors[3, 0, 0, 0] = np.inf
    expected = np.where(mask[None, None], errors / sigma, 0.0).reshape(4, -1).max(axis=1)
    np.testing.assert_array_equal(scores(errors, sigma, mask), expected)
    assert scores(errors, sigma, mask)[3] == np.inf
    ratio = normalised_errors(errors, sigma, mask)
    assert np.all(ratio[:, :, 2, 1] == 0.0) and ratio[3, 0, 0, 0] == np.inf
    with pytest.raises(CalibrationError, match="does not fit"):
        scores(errors, sigma, mask[:, :1])
    # A row without any training error (a class no answer had): the largest of the others.
    train[:, 1] = np.inf
    np.testing.assert_array_equal(sigma_table(train, mask)[1], sigma[0])


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_scores_are_the_max_normalised_error(seed):
    rng = np.random.default_rng(seed)
    sigma = rng.uniform(0.01, 1.0, size=(2, 3, 4))
    errors = rng.uniform(0.0, 1.0, size=(6, 2, 3, 4))
    errors[1, 0, 2, 3] = np.nan  # no entry there
    errors[4, 1, 0, 0] = np.inf  # a missing prediction
    mask = rng.random((3, 4)) < 0.7
    mask[0, 0] = True
    r = scores(errors, sigma, mask)
    for c in range(6):
        e = np.where(mask[None], errors[c], np.nan)  # outside the set: no entry
        expected = np.inf if np.any(np.isinf(e)) else np.nanmax(np.append(e / sigma, 0.0))
        assert r[c] == expected
    assert r[4] == np.inf and np.isfinite(r[1])
    with pytest.raises(CalibrationError, match="shape"):
        scores(errors[:, :, :2], sigma, mask)


def test_position_error_semantics():
    predicted = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [np.nan, np.nan]])
    true = np.array([[3.0, 4.0], [3.0, 4.0], [3.0, 4.0], [0.0, 0.0]])
    errors = position_errors(
        predicted, np.array([True, False, False, True]), true, np.array([True, True, False, True])
    )
    np.testing.assert_array_equal(errors, [5.0, np.inf, 0.0, np.inf])


def test_row_pooled_sigma_is_each_rows_largest_training_error():
    rng = np.random.default_rng(5)
    train = rng.uniform(0.0, 1.0, size=(6, 3, 4, 5))
    train[2, 0, 1, 1] = np.inf  # a missing prediction is no training error
    train[:, 2] = np.nan  # a row no training trajectory has an entry of
    mask = np.ones((4, 5), dtype=bool)
    mask[3, 4] = False
    train[0, 1, 3, 4] = 50.0  # outside the set: ignored
    sigma = sigma_table(train, mask)
    assert sigma.shape == (3, 4, 5)
    for j in range(2):
        inside = np.where(np.isfinite(train[:, j]) & mask[None], train[:, j], -np.inf)
        np.testing.assert_allclose(sigma[j], max(inside.max(), SIGMA_FLOOR))
    np.testing.assert_allclose(sigma[2], sigma[:2].max())  # the conservative extension
    with pytest.raises(CalibrationError, match="no index-set row"):
        sigma_table(np.full((2, 1, 1, 1), np.nan), np.ones((1, 1), bool))


def test_an_empty_row_takes_the_sigma_of_its_class():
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
    groups = row_classes(index_set)
    assert groups == ("still", "grounded", "still", "grounded")
    sigma = sigma_table(train, mask, groups=groups)
    np.testing.assert_allclose(sigma[3], 0.3)  # a's grounded row, not the largest (2.0)
    np.testing.assert_allclose(sigma[:3, 0, 0], [2.0, 0.3, 1.5])  # the others keep theirs
    np.testing.assert_allclose(sigma_table(train, mask)[3], 2.0)  # without groups: any row
    # A group with no row of its own anywhere falls back to every row.
    train[:, 1] = np.nan
    np.testing.assert_allclose(sigma_table(train, mask, groups=groups)[3], 2.0)


# ----------------------------------------------------------------------------- coverage


def _rayleigh(rng, scale, n):
    """Planar Gaussian error norms, per index scale (…): (n, *scale.shape)."""
    return scale * np.linalg.norm(rng.normal(size=(n, *scale.shape, 2)), axis=-1)


def _true_coverage(q, sigma, scale):
    """P(every index error ≤ q σ) for independent Rayleigh errors of ``scale``."""
    return float(np.prod(1.0 - np.exp(-((q * sigma) ** 2) / (2 * scale**2))))


SCALE = np.linspace(0.02, 0.4, 12).reshape(1, 3, 4)
"""Synthetic error scales: growing along the index set (like error with lead time)."""
MASK = np.ones(SCALE.shape[1:], dtype=bool)


def test_joint_coverage_is_at_least_one_minus_delta():
    rng = np.random.default_rng(7)
    delta, n_cal = 0.05, 1000
    sigma = sigma_table(_rayleigh(rng, SCALE, 200), MASK)
    rates = []
    for _ in range(200):
        q = q_hat(scores(_rayleigh(rng, SCALE, n_cal), sigma, MASK), delta)
        rates.append(_true_coverage(q, sigma, SCALE))
    mean = float(np.mean(rates))
    # Split conformal: 1 − δ ≤ E[coverage] ≤ 1 − δ + 1/(N+1) (continuous scores).
    assert 1 - delta - 0.003 <= mean <= 1 - delta + 1 / (n_cal + 1) + 0.003
    assert min(rates) > 1 - delta - 0.03


def test_empirical_coverage_interval_contains_the_true_rate():
    rng = np.random.default_rng(11)
    sigma = sigma_table(_rayleigh(rng, SCALE, 200), MASK)
    q = q_hat(scores(_rayleigh(rng, SCALE, 1000), sigma, MASK), 0.05)
    true_rate = _true_coverage(q, sigma, SCALE)
    hits, rates = 0, []
    for _ in range(200):
        cov = coverage_of_scores(scores(_rayleigh(rng, SCALE, 500), sigma, MASK), q)
        assert cov.n == 500 and cov.rate == cov.covered / 500
        assert cov.lower <= cov.rate <= cov.upper
        hits += cov.lower <= true_rate <= cov.upper
        rates.append(cov.rate)
    assert hits >= 0.92 * 200  # a 95 % Clopper–Pearson interval (conservative)
    assert np.mean(rates) == pytest.approx(true_rate, abs=0.005)
    assert np.mean(rates) >= 0.95 - 0.01


def test_coverage_counts_the_scores_within_q_hat():
    cov = coverage_of_scores(np.array([0.5, 1.0, 1.5, np.inf]), 1.0)
    assert (cov.n, cov.covered, cov.rate) == (4, 2, 0.5)
    assert (cov.lower, cov.upper) == clopper_pearson(2, 4) and cov.confidence == 0.95
    with pytest.raises(CalibrationError, match="at least one"):
        coverage_of_counts(0, 0)


def test_clopper_pearson_edges_and_known_value():
    assert clopper_pearson(0, 10) == (0.0, pytest.approx(0.30849, abs=1e-4))
    assert clopper_pearson(10, 10)[1] == 1.0
    lo, hi = clopper_pearson(950, 1000)
    assert 0.934 < lo < 0.936 and 0.962 < hi < 0.964


def test_resplits_pool_every_parts_scores_and_recalibrate_one_joint_q_hat():
    rng = np.random.default_rng(2)
    own = {"ceiling": rng.random(25), "stack": rng.random(15)}
    held_out = {"stack": rng.random(10), "dominoes": rng.random(30)}
    report = resplit_coverage(own, held_out, delta=0.1, n_resplits=300, seed=4)
    assert report.rates.shape == (300,) and report.n_cal == 40 and report.n_test == 40
    assert report.target == pytest.approx(0.9)
    # Exchangeable scores: a held-out one is within q_hat with probability k / (n + 1).
    assert abs(report.mean - math.ceil(41 * 0.9) / 41) < 0.01
    assert report.below_target == pytest.approx(np.mean(report.rates < 0.9 - 1e-12))
    again = resplit_coverage(own, held_out, delta=0.1, n_resplits=300, seed=4)
    np.testing.assert_array_equal(again.rates, report.rates)
    with pytest.raises(CalibrationError, match="re-split"):
        resplit_coverage(own, {})
