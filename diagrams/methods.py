"""Method names a benchmark row can carry, and how each episode is built."""

from __future__ import annotations

import hashlib
from functools import lru_cache
from pathlib import Path

from pss_drake.conformal import (
    SHIPPED_CALIBRATION,
    CalibrationError,
    CalibrationSet,
    load_calibration,
)
from pss_drake.scenarios.base import CaseSpec

from .episode import BASELINES, Episode, build_episode

METHODS = (*BASELINES, "pss", "pss_no_conformal", "pss_oracle", "omnivla")
"""Methods available in this version. ``pss`` is the PSS chain (camera, tracker, world-model
predictor) with the shipped conformal calibration; ``pss_no_conformal`` the same predictions
without the conformal margin; ``pss_oracle`` the chain with privileged future positions (an
upper-bound ablation, never a PSS result); ``omnivla`` the learned navigation baseline (needs
a local checkpoint, see :func:`unavailable_reason`)."""
CALIBRATED_METHODS = ("pss",)
"""The methods whose margin comes from a conformal calibration (``calibration`` of
:func:`build_method_episode`); the others have none to swap."""
SHIPPED = "shipped"
"""The name :func:`calibration_label` gives the shipped calibration."""


@lru_cache(maxsize=4)
def _load(path: str, mtime_ns: int) -> CalibrationSet:
    return load_calibration(path)


def calibration_file(path: str | Path) -> CalibrationSet:
    """The calibration set in ``path`` (read once per process while the file is unchanged);
    raises :class:`~pss_drake.conformal.CalibrationError` for a file that is not one."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"no calibration file {path}")
    return _load(str(path.resolve()), path.stat().st_mtime_ns)


def calibration_label(path: str | Path | None) -> str:
    """What a result row records of its calibration: the file's path (:data:`SHIPPED` for the
    shipped one) and the first 12 hex digits of its sha256, so a file changed between two
    runs is another label."""
    if path is None:
        from importlib.resources import files

        name, data = SHIPPED, files("pss_drake.models").joinpath(SHIPPED_CALIBRATION).read_bytes()
    else:
        name, data = str(path), Path(path).read_bytes()
    return f"{name}@{hashlib.sha256(data).hexdigest()[:12]}"


def unavailable_reason(method: str) -> str | None:
    """Why ``method`` cannot run on this machine (None: it can). Only ``omnivla`` depends on
    something outside the package (its checkpoint)."""
    if method != "omnivla":
        return None
    from pss_drake.omnivla import OmniVlaUnavailable, load_omnivla

    try:
        load_omnivla()
    except OmniVlaUnavailable as error:
        return str(error)
    return None


def build_method_episode(
    case: CaseSpec,
    method: str,
    *,
    pose_index: int = 0,
    meshcat=None,
    calibration: str | Path | CalibrationSet | None = None,
) -> Episode:
    """The episode diagram of ``method`` on ``case``. ``calibration`` (a calibration set or
    the path of a file ``pss-drake calibrate`` wrote; None: the shipped one) replaces the
    shipped calibration of a method in :data:`CALIBRATED_METHODS`; any other method raises
    ``ValueError`` if given one."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; available: {', '.join(METHODS)}")
    if calibration is not None and method not in CALIBRATED_METHODS:
        raise ValueError(
            f"method {method!r} uses no conformal calibration (these do:"
            f" {', '.join(CALIBRATED_METHODS)})"
        )
    if isinstance(calibration, str | Path):
        calibration = calibration_file(calibration)
    if method == "pss_oracle":
        from .pss import build_pss_oracle_episode

        return build_pss_oracle_episode(case, pose_index=pose_index, meshcat=meshcat)
    if method == "omnivla":
        from .omnivla import build_omnivla_episode

        return build_omnivla_episode(case, pose_index=pose_index, meshcat=meshcat)
    if method == "pss":
        from .pss import build_pss_episode

        return build_pss_episode(
            case, pose_index=pose_index, meshcat=meshcat, calibration=calibration
        )
    if method == "pss_no_conformal":
        from .pss import build_pss_no_conformal_episode

        return build_pss_no_conformal_episode(case, pose_index=pose_index, meshcat=meshcat)
    return build_episode(case, method, pose_index=pose_index, meshcat=meshcat)
