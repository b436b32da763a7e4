"""Split conformal arithmetic: error entries, the normaliser sigma, scores, q_hat, coverage.

Errors are laid out ``errors[c, j, o, f]`` (trajectory c; row j, observation time o, future
time f, in index-set order; :func:`position_errors` says what one entry is); +inf marks a
missing or failed prediction, NaN an entry this trajectory has no claim on (past its horizon,
or an answer of another event class).

- ``sigma_j``: the normaliser, the largest finite training error of the row over all its
  times, floored at :data:`SIGMA_FLOOR` (:func:`sigma_table`). The paper takes the largest at
  each index entry; the largest of a few dozen training errors at one entry is a noisy
  normaliser, and a later trajectory that errs where those happened not to sets q_hat, so
  pss-drake pools each row (``docs/experiments.md``).
- ``R_c = max ‖p − p̂‖ / sigma`` over the index set, +∞ if any entry is missing
  (:func:`scores`).
- ``q_hat``: the ⌈(N+1)(1−δ)⌉-th smallest of ``{R_1 … R_N, +∞}`` (:func:`q_hat`); with
  exchangeable trajectories, a new one lies within ``ρ = q_hat·sigma`` of the mean prediction
  at every index jointly with probability ≥ 1 − δ.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from pss_drake.calibration.index_set import CalibrationError

DELTA = 0.05
"""Miscoverage level δ (paper)."""
N_CAL = 1000
"""Calibration trajectories N_cal (paper)."""
SIGMA_FLOOR = 0.05
"""Smallest normaliser sigma [m]. The paper floors at 1 mm; here many rows have no training
error at all (an object a case lacks, a whole-plane answer, an object that never moved), and
a 1 mm normaliser turns a later 5 cm tracking error there into a score of 50 that sets q_hat
for every entry. 5 cm is about the tracker's centroid noise."""
CONFIDENCE = 0.95
"""Confidence of the Clopper–Pearson intervals of empirical coverage."""


def position_errors(
    predicted_xy: np.ndarray,
    has_disk: np.ndarray,
    true_xy: np.ndarray,
    true_low: np.ndarray,
) -> np.ndarray:
    """One trajectory's error entries ``‖p − p̂‖`` [m], elementwise over index entries.

    ``predicted_xy`` (…, 2) mean predictions (NaN: missing), ``has_disk`` (…) whether the
    occupancy puts a disk there (:func:`~pss_drake.motion.disk_nodes` of the forecast's low
    mask), ``true_xy`` (…, 2) and ``true_low`` (…) the object's true planar centre and whether
    its lowest point is in the robot's plane.

    Where the true object is above the robot nothing needs to be covered: 0. Where it is low
    but the prediction has no disk there (it said the object would still be up) or no
    prediction: +∞, since no radius covers it. Otherwise the planar distance.
    """
    predicted_xy = np.asarray(predicted_xy, dtype=float)
    true_xy = np.asarray(true_xy, dtype=float)
    distance = np.linalg.norm(true_xy - predicted_xy, axis=-1)
    missing = ~np.asarray(has_disk, dtype=bool) | ~np.isfinite(distance)
    errors = np.where(missing, np.inf, distance)
    return np.where(np.asarray(true_low, dtype=bool), errors, 0.0)


def _as_index_array(errors: np.ndarray, shape: tuple[int, ...], what: str) -> np.ndarray:
    errors = np.asarray(errors, dtype=float)
    if errors.ndim < 1 or errors.shape[1:] != tuple(shape):
        raise CalibrationError(f"{what} must have shape (N, *{tuple(shape)}), got {errors.shape}")
    if np.any(errors < 0.0):
        raise CalibrationError(f"{what} contains negative errors; errors are distances")
    return errors


def _in_set(mask: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """The (n_rows, n_obs, n_fut) membership of an index set's (n_obs, n_fut) ``mask``."""
    mask = np.asarray(mask, dtype=bool)
    if len(shape) != 3 or mask.shape != shape[1:]:
        raise CalibrationError(f"mask {mask.shape} does not fit an index shape {shape}")
    return np.broadcast_to(mask[None], shape)


def sigma_table(
    train_errors: np.ndarray, mask: np.ndarray, groups: Sequence[str] | None = None
) -> np.ndarray:
    """sigma (n_rows, n_obs, n_fut): each row's largest finite training error over its entries
    in the set, the same at all its times, floored at :data:`SIGMA_FLOOR`.

    ``train_errors`` (N_train, n_rows, n_obs, n_fut) [m]; non-finite entries (missing
    predictions, no claim) and entries outside ``mask`` (:attr:`IndexSet.mask`) are left out.
    A row without any finite training entry (a class no training answer of that object had)
    takes the largest sigma of the other rows of its group (``groups``, a label per row:
    :func:`~pss_drake.calibration.index_set.row_classes`, the event class), or of any row where
    its group has none: a conservative extension, and a fixed function of the training set, so
    the guarantee holds. Raises :class:`CalibrationError` if no row has a finite entry.
    """
    errors = np.asarray(train_errors, dtype=float)
    if errors.ndim != 4 or errors.shape[0] == 0:
        raise CalibrationError(
            f"train_errors must be (N_train >= 1, n_rows, n_obs, n_fut), got {errors.shape}"
        )
    inside = _in_set(mask, errors.shape[1:])
    errors = _as_index_array(errors, errors.shape[1:], "train_errors")
    entries = np.where(np.isfinite(errors) & inside[None], errors, -np.inf)
    largest = entries.reshape(errors.shape[0], errors.shape[1], -1).max(axis=(0, 2))
    empty = ~np.isfinite(largest)
    if np.all(empty):
        raise CalibrationError(
            "no index-set row has a finite training error; add training trajectories"
        )
    labels = np.asarray(groups if groups is not None else [""] * largest.size)
    if labels.shape != largest.shape:
        raise CalibrationError(f"{labels.size} row groups for {largest.size} rows")
    filled = largest.copy()
    for row in np.flatnonzero(empty):
        donors = np.flatnonzero((labels == labels[row]) & ~empty)
        filled[row] = largest[donors if donors.size else ~empty].max()
    sigma = np.maximum(filled, SIGMA_FLOOR)[:, None, None]
    return np.broadcast_to(sigma, errors.shape[1:]).copy()


def normalised_errors(cal_errors: np.ndarray, sigma: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``error / sigma`` at every entry (N, *sigma.shape): 0 for no entry (NaN) and outside
    ``mask`` (:attr:`IndexSet.mask`), +∞ for a missing prediction (+inf). :func:`scores` is
    its largest per trajectory."""
    sigma = np.asarray(sigma, dtype=float)
    inside = _in_set(mask, sigma.shape)
    errors = _as_index_array(cal_errors, sigma.shape, "cal_errors")
    ratio = np.where(np.isnan(errors), 0.0, np.where(np.isinf(errors), np.inf, errors / sigma))
    return np.where(inside[None], ratio, 0.0)


def scores(cal_errors: np.ndarray, sigma: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``R_c = max over the index set of error / sigma`` (N,); +∞ where any entry is missing.

    ``cal_errors`` (N, *sigma.shape) [m], +inf for a missing prediction, NaN for no entry;
    ``sigma`` (n_rows, n_obs, n_fut) [m]; ``mask`` (:attr:`IndexSet.mask`): entries outside
    the set are ignored.
    """
    ratio = normalised_errors(cal_errors, sigma, mask)
    return ratio.reshape(ratio.shape[0], int(np.prod(ratio.shape[1:]))).max(axis=1, initial=0.0)


def _rank(n: int, delta: float) -> int:
    """⌈(n+1)(1−δ)⌉, with the product rounded to 1e-9 so exact integers stay exact."""
    return math.ceil(round((n + 1) * (1.0 - delta), 9))


def q_hat(scores: np.ndarray, delta: float = DELTA) -> float:
    """The ⌈(N+1)(1−δ)⌉-th smallest of ``{R_1 … R_N, +∞}``: +∞ when N < (1−δ)/δ."""
    if not 0.0 < delta < 1.0:
        raise CalibrationError(f"delta must be in (0, 1), got {delta}")
    values = np.asarray(scores, dtype=float).ravel()
    if np.any(np.isnan(values)):
        raise CalibrationError("scores contain NaN; a missing prediction scores +inf")
    augmented = np.sort(np.append(values, np.inf))
    return float(augmented[max(_rank(values.size, delta), 1) - 1])


@dataclass(frozen=True)
class Coverage:
    """Empirical joint coverage on held-out trajectories with a Clopper–Pearson interval."""

    n: int
    covered: int
    rate: float
    lower: float
    upper: float
    confidence: float


def clopper_pearson(k: float, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Exact binomial interval for a rate from ``k`` successes in ``n`` trials (``k`` may be a
    fractional count, a sum of per-cluster rates: the beta quantiles take it as it is)."""
    from scipy import stats  # scipy costs 0.3 s to import; only coverage reports need it

    alpha = 1.0 - confidence
    lower = 0.0 if k <= 0 else float(stats.beta.ppf(alpha / 2, k, n - k + 1))
    upper = 1.0 if k >= n else float(stats.beta.ppf(1 - alpha / 2, k + 1, n - k))
    return lower, upper


def coverage_of_counts(covered: int, n: int, confidence: float = CONFIDENCE) -> Coverage:
    """``covered`` of ``n`` test trajectories covered, with a Clopper–Pearson interval."""
    if n == 0:
        raise CalibrationError("empirical coverage needs at least one test trajectory")
    lower, upper = clopper_pearson(covered, n, confidence)
    return Coverage(int(n), int(covered), covered / n, lower, upper, confidence)


def coverage_of_scores(r: np.ndarray, q_hat: float, confidence: float = CONFIDENCE) -> Coverage:
    """Fraction of test scores ``r`` at most ``q_hat``, with a Clopper–Pearson interval."""
    r = np.asarray(r, dtype=float).ravel()
    return coverage_of_counts(int(np.count_nonzero(r <= q_hat)), r.size, confidence)


@dataclass(frozen=True)
class ResplitReport:
    """Held-out joint coverage over random re-splits of the same trajectories."""

    rates: np.ndarray
    """Coverage of each re-split's held-out trajectories (n_resplits,)."""
    n_cal: int
    n_test: int
    target: float
    """1 − δ."""

    @property
    def mean(self) -> float:
        return float(np.mean(self.rates))

    def quantiles(self, q=(0.05, 0.95)) -> tuple[float, ...]:
        return tuple(float(v) for v in np.quantile(self.rates, q))

    @property
    def below_target(self) -> float:
        """Fraction of the re-splits whose held-out coverage is below 1 − δ."""
        return float(np.mean(self.rates < self.target - 1e-12))


def resplit_coverage(
    calibration_scores: Mapping[str, np.ndarray],
    held_out: Mapping[str, np.ndarray],
    *,
    delta: float = DELTA,
    n_resplits: int = 1000,
    seed: int = 0,
    per_part: bool = False,
) -> ResplitReport:
    """Coverage over re-splits of the calibration and held-out scores.

    Split conformal's coverage is a statement about the draw of the calibration set: one fixed
    held-out split is one sample of it. This pools a calibration's own scores (per part,
    ``calibration_scores``) with the ``held_out`` ones (sigma, from the training trajectories,
    stays fixed), shuffles the pool ``n_resplits`` times, takes the first N_cal of each shuffle
    as the calibration set (one joint q_hat, as the calibration does) and reports the joint
    coverage of the others. ``per_part``: each part is re-split on its own, with its own
    q_hat, as a per-scenario calibration does (the rates are then over all parts' held-out
    scores together)."""
    names = sorted(set(calibration_scores) | set(held_out))
    own = {n: np.asarray(calibration_scores.get(n, ()), float) for n in names}
    test = {n: np.asarray(held_out.get(n, ()), float) for n in names}
    groups = [[n] for n in names] if per_part else [names]
    pools = []  # (the pooled scores of a group, how many of them calibrate)
    for group in groups:
        n_cal = sum(own[n].size for n in group)
        score = np.concatenate([own[n] for n in group] + [test[n] for n in group])
        if not 0 < n_cal < score.size:
            what = f"part {group[0]!r}: its" if per_part else f"{score.size}"
            raise CalibrationError(f"{what} scores cannot be re-split into {n_cal} + rest")
        pools.append((score, n_cal))
    rng = np.random.default_rng(seed)
    rates = np.empty(n_resplits)
    for k in range(n_resplits):
        covered = total = 0
        for score, n_cal in pools:
            order = rng.permutation(score.size)
            limit = q_hat(score[order[:n_cal]], delta)
            covered += int(np.count_nonzero(score[order[n_cal:]] <= limit))
            total += score.size - n_cal
        rates[k] = covered / total
    n_cal = sum(c for _, c in pools)
    return ResplitReport(rates, n_cal, sum(p.size for p, _ in pools) - n_cal, 1.0 - delta)
