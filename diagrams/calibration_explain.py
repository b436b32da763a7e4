"""Which calibration trajectories set a calibration's sigma rows and its largest scores.

A disk's radius is ``q_hat · sigma`` (:mod:`pss_drake.conformal`): sigma is the largest
training error of its row, ``q_hat`` a high quantile of the calibration scores, each score the
largest normalised error of one trajectory. Both are maxima, so one trajectory can set a row
(a target that rolled off a standing stack sets the target's *still* row) or the tail of the
scores (an error where the training trajectories happened not to err). This report names
them: for each row, the radius, the training trajectory, ``t_k`` and ``s`` of its largest
error (or that the row took a stand-in, :func:`~pss_drake.conformal.sigma_table`); and the
largest calibration scores with the trajectory, row and entry each comes from. The
trajectories are re-read from the calibration's folder, and their scores are checked against
the calibration file's, so the report is of the trajectories the calibration was made from.

``pss-drake calibrate --explain N`` prints it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pss_drake.conformal import CalibrationError, CalibrationSet, normalised_errors

from .calibration import _gather, after_contact_of

_STAND_IN = "a stand-in or the floor (no training error of its own that large)"
_SAME = 1e-9
"""Relative tolerance for "this training error is the row's sigma"."""


@dataclass(frozen=True)
class Origin:
    """One trajectory's entry: its index in the stream, case, pose, and the entry's row,
    ``t_k``, ``s``, error [m] and sigma [m]."""

    trajectory: int
    case_id: str
    hazardous: bool
    pose_index: int
    row: str
    t_k: float
    s: float
    error: float
    sigma: float


@dataclass(frozen=True)
class RowReport:
    """A sigma row of ``scenario``: its largest radius ``rho = q_hat · sigma`` [m] and the
    training entry that set it (None: the row's sigma is a stand-in or the floor, larger
    than any of its own training errors)."""

    scenario: str
    row: str
    rho: float
    origin: Origin | None


@dataclass(frozen=True)
class ScoreReport:
    """A calibration score of ``scenario`` and the entry it is the normalised error of
    (None for a failed trajectory, whose score is +inf with no entry)."""

    scenario: str
    score: float
    trajectory: int
    origin: Origin | None


@dataclass(frozen=True)
class CalibrationExplanation:
    rows: tuple[RowReport, ...]
    scores: tuple[ScoreReport, ...]


def _origin(meta: dict, index_set, j: int, k: int, m: int, error: float, sigma: float):
    return Origin(
        trajectory=int(meta["index"]),
        case_id=str(meta.get("case_id", "?")),
        hazardous=bool(meta.get("hazardous", False)),
        pose_index=int(meta.get("pose_index", -1)),
        row=index_set.object_ids[j],
        t_k=float(index_set.observation_times[k]),
        s=float(index_set.future_times[m]),
        error=float(error),
        sigma=float(sigma),
    )


def _by_scenario(metas: list[dict]) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for meta in metas:
        out.setdefault(meta["scenario"], []).append(meta)
    return out


def explain_calibration(
    directory: Path, calibration: CalibrationSet, *, top: int = 5
) -> CalibrationExplanation:
    """The report for ``calibration`` from the trajectories in ``directory`` (see the module
    docstring): every row with a finite sigma, largest radius first, and the ``top``
    largest calibration scores of each scenario.

    The training and calibration trajectories are the first ``n_train`` and the next ``n_cal``
    of the folder's stream (the calibration file's settings). Raises
    :class:`~pss_drake.conformal.CalibrationError` when the file lacks those settings, or
    when the folder's trajectories do not give the file's scores (another stream, seed or
    code)."""
    if top < 1:
        raise ValueError(f"top must be at least 1, got {top}")
    settings = calibration.settings
    try:
        n_train, n_cal = int(settings["n_train"]), int(settings["n_cal"])
    except (KeyError, TypeError, ValueError):
        raise CalibrationError(
            "the calibration's settings do not say which trajectories made it (n_train, n_cal)"
        ) from None
    class_split = {calibration.part(s).index_set.class_split for s in calibration.parts}
    if len(class_split) != 1:
        raise CalibrationError("a calibration set with both class-split and plain parts")
    split = class_split.pop()
    rule = after_contact_of(calibration)
    train, train_meta = _gather(directory, range(n_train), split, rule)
    cal, cal_meta = _gather(directory, range(n_train, n_train + n_cal), split, rule)
    train_meta, cal_meta = _by_scenario(train_meta), _by_scenario(cal_meta)
    q = calibration.q_hats
    rows: list[RowReport] = []
    score_reports: list[ScoreReport] = []
    for scenario in calibration.parts:
        part = calibration.part(scenario)
        ix, sigma = part.index_set, part.sigma
        inside = np.broadcast_to(ix.mask[None], sigma.shape)
        ratio = normalised_errors(cal[scenario], sigma, ix.mask)
        recomputed = ratio.reshape(ratio.shape[0], -1).max(axis=1, initial=0.0)
        stored = np.asarray(calibration.scores[scenario], dtype=float)
        if recomputed.shape != stored.shape or not np.allclose(
            np.sort(recomputed), np.sort(stored), rtol=1e-9, atol=0.0
        ):
            raise CalibrationError(
                f"the trajectories in {directory} do not give this calibration's {scenario}"
                " scores: another stream, seed or code made it"
            )
        errors = np.where(inside[None] & np.isfinite(train[scenario]), train[scenario], -1.0)
        for j, key in enumerate(ix.object_ids):
            row_sigma = np.where(inside[j], sigma[j], -np.inf)
            if not np.isfinite(row_sigma.max()):
                continue
            k, m = np.unravel_index(int(np.argmax(row_sigma)), row_sigma.shape)
            rho = float(q[scenario] * row_sigma[k, m])
            row_errors = errors[:, j]
            origin = None
            if row_errors.size and row_errors.max() >= 0.0:
                n, kk, mm = np.unravel_index(int(np.argmax(row_errors)), row_errors.shape)
                largest, own = row_errors[n, kk, mm], sigma[j, kk, mm]
                if abs(largest - own) <= _SAME * own:
                    origin = _origin(train_meta[scenario][n], ix, j, kk, mm, largest, own)
            rows.append(RowReport(scenario, key, rho, origin))
        for n in np.argsort(-recomputed, kind="stable")[:top]:
            meta = cal_meta[scenario][n]
            origin = None
            if meta.get("error") is None:
                j, k, m = np.unravel_index(int(np.argmax(ratio[n])), sigma.shape)
                origin = _origin(meta, ix, j, k, m, cal[scenario][n, j, k, m], sigma[j, k, m])
            score_reports.append(
                ScoreReport(scenario, float(recomputed[n]), int(meta["index"]), origin)
            )
    # Per scenario, largest radius first; of equal ones, the row whose own error it is.
    order = {s: i for i, s in enumerate(calibration.parts)}
    rows.sort(key=lambda r: (order[r.scenario], -r.rho, r.origin is None))
    return CalibrationExplanation(tuple(rows), tuple(score_reports))


def _where(o: Origin) -> str:
    kind = "hazardous" if o.hazardous else "benign"
    return (
        f"trajectory {o.trajectory} ({o.case_id} pose {o.pose_index}, {kind}) at t_k {o.t_k:g} s,"
        f" s {o.s:g} s: error {o.error:.2f} m"
    )


def format_explanation(report: CalibrationExplanation, top_rows: int | None = None) -> str:
    """The report as text: per scenario its rows (the ``top_rows`` largest radii, None: all),
    then its largest scores."""
    lines = []
    for scenario in dict.fromkeys(r.scenario for r in report.rows):
        lines.append(f"{scenario}: sigma rows, largest radius first")
        rows = [r for r in report.rows if r.scenario == scenario]
        for r in rows[:top_rows]:
            src = _where(r.origin) if r.origin else _STAND_IN
            lines.append(f"  {r.row:18s} rho {r.rho:5.2f} m  set by {src}")
        lines.append(f"{scenario}: largest calibration scores")
        for s in (s for s in report.scores if s.scenario == scenario):
            src = (
                f"{s.origin.row}, {_where(s.origin)}, sigma {s.origin.sigma:.2f} m"
                if s.origin
                else f"trajectory {s.trajectory} failed"
            )
            lines.append(f"  {s.score:8.2f}  {src}")
    return "\n".join(lines)


def explanation_dict(report: CalibrationExplanation) -> dict:
    """The report as JSON-ready data."""

    def origin(o: Origin | None):
        return None if o is None else dict(o.__dict__)

    return {
        "rows": [
            {"scenario": r.scenario, "row": r.row, "rho": r.rho, "set_by": origin(r.origin)}
            for r in report.rows
        ],
        "scores": [
            {
                "scenario": s.scenario,
                "score": s.score,
                "trajectory": s.trajectory,
                "entry": origin(s.origin),
            }
            for s in report.scores
        ],
    }
