"""Method names a benchmark row can carry, and how each episode is built."""

from __future__ import annotations

from pss_drake.scenarios.base import CaseSpec

from .episode import BASELINES, Episode, build_episode

METHODS = (*BASELINES, "pss", "pss_no_conformal", "pss_oracle", "omnivla")
"""Methods available in this version. ``pss`` is the PSS chain (camera, tracker, world-model
predictor) with the shipped conformal calibration; ``pss_no_conformal`` the same predictions
without the conformal margin; ``pss_oracle`` the chain with privileged future positions (an
upper-bound ablation, never a PSS result); ``omnivla`` the learned navigation baseline (needs
a local checkpoint, see :func:`unavailable_reason`)."""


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
    case: CaseSpec, method: str, *, pose_index: int = 0, meshcat=None
) -> Episode:
    """The episode diagram of ``method`` on ``case``."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; available: {', '.join(METHODS)}")
    if method == "pss_oracle":
        from .pss import build_pss_oracle_episode

        return build_pss_oracle_episode(case, pose_index=pose_index, meshcat=meshcat)
    if method == "omnivla":
        from .omnivla import build_omnivla_episode

        return build_omnivla_episode(case, pose_index=pose_index, meshcat=meshcat)
    if method == "pss":
        from .pss import build_pss_episode

        return build_pss_episode(case, pose_index=pose_index, meshcat=meshcat)
    if method == "pss_no_conformal":
        from .pss import build_pss_no_conformal_episode

        return build_pss_no_conformal_episode(case, pose_index=pose_index, meshcat=meshcat)
    return build_episode(case, method, pose_index=pose_index, meshcat=meshcat)
