"""When a new prediction replaces the one the filter uses (the paper's update acceptance).

A predictor answers about once a second. A new answer is *accepted* only if

* it is valid (it passed the event schema),
* it answers for exactly the objects of the inventory,
* it is fresh: made at or before now and not older than ``max_age``, and
* the robot's current state is in the recoverable set it implies: the brake backup from the
  current state keeps every margin non-negative against the new occupancy (otherwise the
  filter would have no feasible input under it).

A rejected answer leaves the previous prediction in force while that one still covers the
present (its forecast horizon has not run out); with none in force the prediction is invalid,
the occupancy is the whole plane, and the robot brakes.

One choice departs from a literal reading: an answer that is valid and fresh but under which
the current state is *not* recoverable says the robot is already in trouble. Keeping the
older prediction would hide that (the robot would walk on into a toppling stack that the
older forecast has not yet reached). Such an answer is put in force anyway, so the filter,
finding no feasible input, applies the brake backup.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from pss_drake.events import DISPLACEMENT, DISPLACEMENT_DT, RELEASE_WINDOW, EventPrediction, Tracks

UNRECOVERABLE = "the current state is not recoverable under this prediction"
TIME_LIMIT = 30.0
"""Wall time a backend may take for one answer by default, s: the world model's p99 is well
under 1 s on 2 cores, a 9B VLM's two query steps a few seconds on a GPU."""
DECLARED_LATENCY = 0.4
"""How long after its request a ``pss`` answer comes into force by default, s: at least the
world model's p99 compute time per answer on a 2-core machine with both cores busy, rounded up
to 0.1 s (the stack's rollouts are the slowest, ~0.35 s at p99 with other work on the cores;
``pss-drake calibrate`` measures it again on its trajectories and says whether it is still
within this). The robot acts on an answer only once it could have
been computed. A slower backend (a 9B VLM) declares its own (``PredictedOccupancy.latency``)."""
RECOVERABLE_TOLERANCE = 1e-9
"""Margins above ``-tolerance`` count as non-negative, m."""


@dataclass(frozen=True)
class AcceptanceConfig:
    """Update acceptance settings."""

    max_age: float = 2.0
    """An answer older than this when it would become active is stale, s."""


@dataclass(frozen=True, eq=False)
class PredictorMemory:
    """What the predictor system remembers (its abstract state; immutable, so shared on copy).

    ``active``: the prediction the filter uses, and ``active_tracks`` the tracks it was made
    from (the tracker's at its ``t_k``); ``pending``: an answer waiting out the latency,
    active from ``pending_at``, with its ``pending_tracks``; ``frames``: recent
    ``(time, rgb)`` frames, oldest first; counters of requests, acceptances, rejections and
    answers that came over the backend's time limit (``overtime``, each also invalid), and
    request times skipped because the backend was still busy with the last (``busy``);
    ``last_reason``: why the last answer was rejected (empty if accepted).

    The occupancy is drawn from ``active`` with ``active_tracks``, as the calibration scores
    each answer with the tracks it was made from: the tracker's later tracks may have dropped
    every sample by ``t_k`` (an object seen again after 2 s out of view starts a new history),
    which left a valid prediction without a measured centre, the whole plane, until the next
    answer; and their velocities are no longer those the answer was made from.
    """

    active: EventPrediction
    active_tracks: Tracks = Tracks(0.0)
    pending: EventPrediction | None = None
    pending_tracks: Tracks | None = None
    pending_at: float = float("nan")
    frames: tuple[tuple[float, np.ndarray], ...] = ()
    requests: int = 0
    accepted: int = 0
    rejected: int = 0
    overtime: int = 0
    busy: int = 0
    last_reason: str = ""

    def __deepcopy__(self, memo) -> PredictorMemory:
        return self  # immutable: a Context clone may share it

    @staticmethod
    def initial() -> PredictorMemory:
        return PredictorMemory(EventPrediction.invalid(0.0, "no prediction yet", "none"))


def forecast_horizon(prediction: EventPrediction) -> float:
    """How long after ``t_k`` a prediction says anything, s (displacements: the last knot;
    mechanisms: the release window)."""
    if not prediction.events:
        return 0.0
    if all(e.mechanism == DISPLACEMENT for e in prediction.events):
        return DISPLACEMENT_DT[-1]
    return RELEASE_WINDOW


def in_force(prediction: EventPrediction, t: float) -> bool:
    """Whether a prediction still covers time ``t``."""
    return prediction.valid and prediction.t_k <= t <= prediction.t_k + forecast_horizon(prediction)


def review(
    candidate: EventPrediction,
    *,
    t: float,
    inventory_ids: Sequence[str],
    recoverable: Callable[[EventPrediction], bool] | None,
    config: AcceptanceConfig,
) -> str:
    """Why ``candidate`` must be rejected at time ``t``, or ``""`` to accept it
    (``recoverable`` None: no recoverability check)."""
    if not candidate.valid:
        return f"invalid answer: {candidate.reason}"
    ids = sorted(e.object_id for e in candidate.events)
    if ids != sorted(inventory_ids):
        return f"answers for {ids}, the inventory is {sorted(inventory_ids)}"
    if candidate.t_k > t + 1e-9:
        return f"made at t_k={candidate.t_k:.3f} s, after now ({t:.3f} s)"
    if t - candidate.t_k > config.max_age:
        return f"stale: made {t - candidate.t_k:.2f} s ago (max {config.max_age} s)"
    if recoverable is not None and not recoverable(candidate):
        return UNRECOVERABLE
    return ""


def apply_answer(
    memory: PredictorMemory,
    candidate: EventPrediction,
    *,
    t: float,
    inventory_ids: Sequence[str],
    recoverable: Callable[[EventPrediction], bool] | None,
    config: AcceptanceConfig,
    tracks: Tracks | None = None,
) -> PredictorMemory:
    """The memory after reviewing ``candidate`` at ``t`` (accepted, or the old one kept).

    ``tracks``: what ``candidate`` was made from; they become ``active_tracks`` with it
    (None: an empty ``Tracks``, for answers that need none)."""
    reason = review(
        candidate, t=t, inventory_ids=inventory_ids, recoverable=recoverable, config=config
    )
    made_from = tracks if tracks is not None else Tracks(float(candidate.t_k))
    if not reason:
        return replace(
            memory,
            active=candidate,
            active_tracks=made_from,
            accepted=memory.accepted + 1,
            last_reason="",
        )
    if reason == UNRECOVERABLE:  # put in force: the filter brakes (module docstring)
        return replace(
            memory,
            active=candidate,
            active_tracks=made_from,
            accepted=memory.accepted + 1,
            last_reason=f"{reason} (put in force: the filter brakes)",
        )
    active = memory.active
    if not in_force(active, t):
        active = EventPrediction.invalid(t, f"no prediction in force ({reason})", candidate.source)
    return replace(memory, active=active, rejected=memory.rejected + 1, last_reason=reason)


def expire(memory: PredictorMemory, t: float) -> PredictorMemory:
    """Drop the active prediction once it no longer covers ``t`` (the robot then brakes)."""
    if memory.active.valid and not in_force(memory.active, t):
        stale = EventPrediction.invalid(t, "the prediction in force ran out", memory.active.source)
        return replace(memory, active=stale)
    return memory
