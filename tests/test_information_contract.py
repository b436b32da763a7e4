"""The information contract holds in the loop: what it hides cannot reach a prediction.

Each test runs the PSS chain (the world model; ``pss_no_conformal``, so that no calibration
file is needed) on a committed case and again on the same case with
something the contract hides changed — the true masses and frictions, a support's lifetime,
where an object not yet seen starts — and compares the two runs' requests and answers. Every
answer made before the change shows in what the predictor is given (its frames and tracks)
must be the same, answer for answer; the comparison must cover several answers.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, replace

import numpy as np
import pytest

pytest.importorskip("pydrake")

from pss_drake.diagrams.episode import build_episode, run_episode  # noqa: E402
from pss_drake.diagrams.methods import METHODS, WorldModel  # noqa: E402
from pss_drake.events import EventPrediction  # noqa: E402
from pss_drake.predictors.base import PredictionRequest  # noqa: E402
from pss_drake.scenarios.registry import case_by_id  # noqa: E402

CAPTURED: dict[int, CapturingPredictor] = {}
"""Each capturing predictor made by a spec, by the spec's id (the episode builds it)."""


class CapturingPredictor:
    """The world model, keeping a digest of every request's inputs and its answer."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.name = inner.name
        self.log: list[tuple[float, str, str]] = []

    def predict(self, request: PredictionRequest) -> EventPrediction:
        answer = self.inner.predict(request)
        self.log.append((request.t_k, _inputs_digest(request), _answer_text(answer)))
        return answer


@dataclass(frozen=True, eq=False)
class Capturing:
    """A predictor spec: the world model, captured (:class:`CapturingPredictor`)."""

    privileged = False

    def make(self, parts) -> CapturingPredictor:
        predictor = CapturingPredictor(WorldModel().make(parts))
        CAPTURED[id(self)] = predictor
        return predictor


def _inputs_digest(request: PredictionRequest) -> str:
    """A digest of everything the predictor is given: the contract, frames and tracks."""
    h = hashlib.sha256(json.dumps(request.knowledge.to_dict(), sort_keys=True).encode())
    for time, rgb in request.frames:
        h.update(np.float64(time).tobytes())
        h.update(rgb.tobytes())
    for track in request.tracks.tracks:
        h.update(track.object_id.encode())
        for values in (track.times, track.centroids, track.extent, track.velocity):
            h.update(np.ascontiguousarray(values, dtype=float).tobytes())
        h.update(bytes([track.seen]))
    return h.hexdigest()


def _answer_text(answer: EventPrediction) -> str:
    events = [
        {
            "id": e.object_id,
            "state": e.attachment_state,
            "mechanism": e.mechanism,
            "interval": e.release_interval,
            "motion": e.description,
            "displacements": None if e.displacements is None else e.displacements.tolist(),
            "hypotheses": None if e.hypotheses is None else e.hypotheses.tolist(),
        }
        for e in answer.events
    ]
    return json.dumps([answer.valid, answer.reason, events], sort_keys=True)


def _answers(case, horizon: float) -> list[tuple[float, str, str]]:
    spec = Capturing()
    # The data policy's chain (no calibration file needed): the contract is the predictor's.
    base = METHODS["pss_no_conformal"]
    method = replace(base, occupancy=replace(base.occupancy, predictor=spec))
    run_episode(build_episode(case, method), horizon=horizon, stop_at_goal=False)
    return CAPTURED.pop(id(spec)).log


def _compare(base, changed, *, at_least: int) -> int:
    """How many answers came before the change showed in the inputs; each must be equal."""
    same = 0
    for (t_a, inputs_a, answer_a), (t_b, inputs_b, answer_b) in zip(base, changed, strict=False):
        assert t_a == t_b
        if inputs_a != inputs_b:
            break
        assert answer_a == answer_b, f"the answer at t_k = {t_a} s changed with hidden state"
        same += 1
    assert same >= at_least, f"only {same} answers came before the change was observable"
    return same


def _with_params(case, **changes):
    return replace(case, params={**case.params, **changes})


def test_true_masses_and_frictions_do_not_reach_the_stack_predictions():
    case = case_by_id("stack_00")
    p = case.params
    heavier = _with_params(
        case,
        block_masses=[2.0 * m for m in p["block_masses"]],
        target_mass=2.0 * p["target_mass"],
        ball_mass=2.0 * p["ball_mass"],
        block_friction=0.9,
        target_friction=0.9,
    )
    # A heavier object sits a little deeper in its soft contacts, which the tracker may see
    # within a few frames; at least the first two answers come before that.
    _compare(_answers(case, 4.5), _answers(heavier, 4.5), at_least=2)


def test_support_lifetimes_do_not_reach_the_ceiling_predictions():
    case = case_by_id("ceiling_00")
    longer = _with_params(case, lifetime_left=2.0 * case.params["lifetime_left"])
    _compare(_answers(case, 4.5), _answers(longer, 4.5), at_least=3)


def test_where_an_unseen_object_starts_does_not_reach_the_dominoes_predictions():
    # The ball starts 3 m farther out to the side, out of the camera's view for a while;
    # where exactly it starts there is hidden until it is seen.
    case = case_by_id("dominoes_00")
    x, y, z = case.params["ball_start"]
    far = _with_params(case, ball_start=[x, y + 3.0, z])
    moved = _with_params(case, ball_start=[x + 0.3, y + 3.5, z])
    base = _answers(far, 3.5)
    assert "never seen" in base[0][2], "the ball has no pose before it is seen"
    _compare(base, _answers(moved, 3.5), at_least=2)


def test_the_documented_priors_are_the_ones_the_rollouts_draw_from():
    from pathlib import Path

    from pss_drake.knowledge import MATERIALS

    doc = (Path(__file__).parents[1] / "docs" / "information_contract.md").read_text()
    rows = {
        cells[1].strip("` "): cells
        for cells in (line.split("|") for line in doc.splitlines() if line.startswith("| `"))
    }
    assert set(rows) == set(MATERIALS)
    for name, material in MATERIALS.items():
        cells = rows[name]
        lo, hi = material.density
        assert f"{material.mass_model}: {lo:g}–{hi:g} kg/m" in cells[3], name
        assert f"{material.friction[0]:g}–{material.friction[1]:g}" == cells[4].strip(), name
        restitution = f"{material.restitution[0]:g}–{material.restitution[1]:g}"
        assert restitution == cells[5].strip(), name
