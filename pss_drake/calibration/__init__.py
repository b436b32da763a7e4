"""Conformal calibration: split conformal prediction of position errors over a fixed index set.

- :mod:`~pss_drake.calibration.index_set`: which (object, event class, observation time,
  future time) the guarantee covers, and the sigma lookup.
- :mod:`~pss_drake.calibration.classes`: the event class of an answer (sigma depends on it).
- :mod:`~pss_drake.calibration.conformal`: error entries, sigma, scores, q_hat, coverage.
- :mod:`~pss_drake.calibration.files`: :class:`CalibrationSet` and its versioned file.
- :mod:`~pss_drake.calibration.occupancy`: the predicted occupancy with its conformal margin.
- :mod:`~pss_drake.calibration.records`: what a calibration episode records and the errors
  that makes.
- :mod:`~pss_drake.calibration.trajectories`: the stream of calibration trajectories, their
  files, the calibration set they make and held-out coverage.

Nothing here imports Drake; the episodes themselves run in
:mod:`pss_drake.diagrams.calibration`.
"""

from pss_drake.calibration.classes import answer_class, event_class, split_by_class
from pss_drake.calibration.conformal import DELTA, N_CAL, Coverage, q_hat, scores, sigma_table
from pss_drake.calibration.files import (
    Calibration,
    CalibrationSet,
    calibrate_set,
    calibration_file,
    calibration_label,
    load_calibration,
    part_for_scene,
    save_calibration,
    shipped_calibration,
)
from pss_drake.calibration.index_set import (
    EVENT_CLASSES,
    CalibrationError,
    IndexSet,
    Region,
    scenario_index_set,
    workspace,
)
from pss_drake.calibration.occupancy import predicted_occupancy

__all__ = [
    "DELTA",
    "EVENT_CLASSES",
    "N_CAL",
    "Calibration",
    "CalibrationError",
    "CalibrationSet",
    "Coverage",
    "IndexSet",
    "Region",
    "answer_class",
    "calibrate_set",
    "calibration_file",
    "calibration_label",
    "event_class",
    "load_calibration",
    "part_for_scene",
    "predicted_occupancy",
    "q_hat",
    "save_calibration",
    "scenario_index_set",
    "scores",
    "shipped_calibration",
    "sigma_table",
    "split_by_class",
    "workspace",
]
