"""The ``replay`` backend and the response log: round trip, order, and every mismatch invalid."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pss_drake.events import ObjectTrack, Tracks
from pss_drake.predictors import (
    PredictionRequest,
    Predictor,
    ReplayPredictor,
    ResponseLog,
    ResponseRecord,
    read_responses,
)
from pss_drake.predictors.replay import T_K_TOLERANCE
from pss_drake.scenarios.base import SceneObject

PANEL = SceneObject("panel", "panel", 0.62, shape="box", size=(1.16, 0.46, 0.076))
BLOCK = SceneObject("block0", "block0", 0.23, shape="box", size=(0.43, 0.16, 0.24))
BALL = SceneObject("ball", "ball", 0.15, shape="sphere", size=(0.15,))
DT = (0.5, 1.0, 1.5, 2.0, 2.5)


def _request(scenario: str, t_k: float) -> PredictionRequest:
    inventory = (PANEL,) if scenario == "ceiling" else (BLOCK, BALL)
    track = ObjectTrack(
        inventory[0].object_id,
        times=np.array([t_k - 0.1, t_k]),
        centroids=np.array([[1.0, 0.0, 2.0], [1.0, 0.0, np.nan]]),  # a NaN must not break JSON
        extent=np.array([1.16, 0.46, 0.076]),
        velocity=np.zeros(3),
        seen=True,
        last_seen=t_k,
    )
    frame = (t_k, np.zeros((4, 6, 3), dtype=np.uint8))
    return PredictionRequest(t_k, scenario, (frame,), Tracks(t_k, (track,)), inventory)


def _ceiling_answer(a: float, b: float) -> str:
    event = {
        "id": "panel",
        "attachment_state": "loose",
        "evolution": "free_fall",
        "release_interval_s": [a, b],
        "motion": "swings",
    }
    return json.dumps(event)


def _route_answer(speed: float) -> str:
    return json.dumps(
        [
            {
                "id": "block0",
                "attachment_state": "grounded",
                "displacements": [[dt, 0, 0, 0] for dt in DT],
            },
            {
                "id": "ball",
                "attachment_state": "grounded",
                "displacements": [[dt, speed * dt, 0, 0] for dt in DT],
                "motion": "rolls",
            },
        ]
    )


def test_response_log_round_trips_through_replay(tmp_path):
    log = ResponseLog(tmp_path / "runs" / "responses.jsonl")
    requests = [_request("ceiling", 1.0), _request("stack", 2.0), _request("ceiling", 3.0)]
    log.append(requests[0], ["it sways", _ceiling_answer(2.0, 3.5)], source="vlm")
    log.append(requests[1], [_route_answer(1.2)], source="vlm", extra={"wall_s": 1.5})
    log.append(
        requests[2], ["it fell", "```json\n" + _ceiling_answer(0.0, 0.0) + "\n```"], source="vlm"
    )

    replay = ReplayPredictor(log.path)
    assert isinstance(replay, Predictor) and replay.remaining == 3
    predictions = [replay.predict(r) for r in requests]

    assert all(p.valid and p.source == "replay" for p in predictions), [
        p.reason for p in predictions
    ]
    assert [p.t_k for p in predictions] == [1.0, 2.0, 3.0]
    assert predictions[0].event("panel").release_interval == (2.0, 3.5)
    assert predictions[2].event("panel").release_interval == (0.0, 0.0)
    np.testing.assert_allclose(predictions[1].event("ball").displacements[:, 1], 1.2 * np.array(DT))
    records = read_responses(log.path)
    assert records[1].extra == {"wall_s": 1.5} and records[1].request["inventory"] == [
        "block0",
        "ball",
    ]
    assert records[0].request["tracks"]["panel"]["centroid"] == [1.0, 0.0, None]
    assert replay.remaining == 0


def test_records_are_replayed_in_order_and_reset_rewinds(tmp_path):
    records = [
        ResponseRecord(1.0, "ceiling", ("a", _ceiling_answer(1.0, 2.0))),
        ResponseRecord(2.0, "ceiling", ("b", _ceiling_answer(3.0, 4.0))),
    ]
    replay = ReplayPredictor(records)
    first = replay.predict(_request("ceiling", 1.0))
    second = replay.predict(_request("ceiling", 2.0))
    assert first.event("panel").release_interval == (1.0, 2.0)
    assert second.event("panel").release_interval == (3.0, 4.0)
    replay.reset()
    assert replay.predict(_request("ceiling", 1.0)).event("panel").release_interval == (1.0, 2.0)


def test_running_out_of_records_is_invalid_with_a_reason():
    replay = ReplayPredictor([ResponseRecord(1.0, "stack", (_route_answer(1.0),))])
    assert replay.predict(_request("stack", 1.0)).valid
    prediction = replay.predict(_request("stack", 2.0))
    assert not prediction.valid and prediction.t_k == 2.0
    assert "no recorded response left" in prediction.reason


@pytest.mark.parametrize(
    ("offset", "valid"), [(0.5 * T_K_TOLERANCE, True), (-0.5 * T_K_TOLERANCE, True), (0.05, False)]
)
def test_a_record_for_another_time_is_invalid(offset, valid):
    replay = ReplayPredictor([ResponseRecord(5.0, "stack", (_route_answer(1.0),))])
    prediction = replay.predict(_request("stack", 5.0 + offset))
    assert prediction.valid is valid
    if not valid:
        assert "t_k = 5.0" in prediction.reason


def test_a_record_for_another_scenario_is_invalid():
    replay = ReplayPredictor([ResponseRecord(1.0, "dominoes", (_route_answer(1.0),))])
    prediction = replay.predict(_request("stack", 1.0))
    assert not prediction.valid and "'dominoes'" in prediction.reason


def test_a_record_without_every_step_is_invalid():
    failed = ResponseRecord(1.0, "ceiling", (), valid=False, reason="vlm failed: out of memory")
    half = ResponseRecord(2.0, "ceiling", (_ceiling_answer(1.0, 2.0),))
    replay = ReplayPredictor([failed, half])
    first = replay.predict(_request("ceiling", 1.0))
    second = replay.predict(_request("ceiling", 2.0))
    assert not first.valid and "out of memory" in first.reason
    assert not second.valid and "2 step" in second.reason


def test_replayed_answers_are_parsed_strictly():
    fast = ResponseRecord(1.0, "stack", (_route_answer(9.0),))  # 9 m/s > MAX_SPEED
    prose = ResponseRecord(2.0, "stack", ("Sure! " + _route_answer(1.0),))
    replay = ReplayPredictor([fast, prose])
    first = replay.predict(_request("stack", 1.0))
    second = replay.predict(_request("stack", 2.0))
    assert not first.valid and "speed" in first.reason
    assert not second.valid and "JSON" in second.reason


def test_a_malformed_log_names_the_line(tmp_path):
    path = tmp_path / "responses.jsonl"
    good = ResponseRecord(1.0, "stack", (_route_answer(1.0),)).to_json()
    path.write_text(good + "\n\n" + json.dumps({"t_k": 2.0, "scenario": "stack"}) + "\n")
    with pytest.raises(ValueError, match=r"line 3: responses"):
        ReplayPredictor(path)
    path.write_text(good + "\n{not json\n")
    with pytest.raises(ValueError, match="line 2: not JSON"):
        ReplayPredictor(path)
    with pytest.raises(FileNotFoundError, match="ResponseLog"):
        ReplayPredictor(tmp_path / "missing.jsonl")


def test_log_lines_are_strict_json_and_appended(tmp_path):
    log = ResponseLog(tmp_path / "responses.jsonl")
    log.append(_request("ceiling", 1.0), ["x", "y"], source="vlm")
    log.append(_request("ceiling", 2.0), ["z"], source="vlm")
    lines = log.path.read_text().splitlines()
    assert len(lines) == 2
    for line in lines:
        json.loads(line, parse_constant=lambda name: pytest.fail(f"{name} in the log"))
    assert [r.responses for r in log.read()] == [("x", "y"), ("z",)]


def test_requests_are_validated():
    request = _request("stack", 1.0)
    with pytest.raises(ValueError, match="scenario"):
        PredictionRequest(1.0, "kitchen", (), request.tracks, request.inventory)
    with pytest.raises(ValueError, match="uint8"):
        bad = ((1.0, np.zeros((4, 6, 3), dtype=float)),)
        PredictionRequest(1.0, "stack", bad, request.tracks, request.inventory)
    with pytest.raises(ValueError, match="oldest first"):
        frames = ((2.0, request.frames[0][1]), (1.0, request.frames[0][1]))
        PredictionRequest(2.0, "stack", frames, request.tracks, request.inventory)


def test_select_replays_one_episode_of_a_shared_log_from_its_last_run():
    a = {"episode": "ceiling_00_p0", "method": "pss"}
    b = {"episode": "ceiling_01_p0", "method": "pss"}
    records = [
        ResponseRecord(1.0, "ceiling", ("x", _ceiling_answer(5.0, 6.0)), extra=a),
        ResponseRecord(1.0, "ceiling", ("x", _ceiling_answer(7.0, 8.0)), extra=b),
        ResponseRecord(2.0, "ceiling", ("x", _ceiling_answer(5.0, 6.0)), extra=a),
        # The episode again (a resumed benchmark): only this last run is replayed.
        ResponseRecord(1.0, "ceiling", ("x", _ceiling_answer(1.0, 2.0)), extra=a),
        ResponseRecord(2.0, "ceiling", ("x", _ceiling_answer(3.0, 4.0)), extra=a),
        ResponseRecord(3.0, "ceiling", ("x", _ceiling_answer(4.0, 5.0)), extra=a),
    ]
    replay = ReplayPredictor(records, select=a)
    intervals = [
        replay.predict(_request("ceiling", t)).event("panel").release_interval for t in (1, 2, 3)
    ]
    assert intervals == [(1.0, 2.0), (3.0, 4.0), (4.0, 5.0)] and replay.remaining == 0
    other = ReplayPredictor(records, select=b)
    assert other.remaining == 1
    assert "episode ceiling_01_p0" in other.predict(_request("ceiling", 9.0)).reason
    # A log without the selected keys (one episode's) is replayed whole.
    untagged = [ResponseRecord(r.t_k, r.scenario, r.responses) for r in records[3:]]
    assert ReplayPredictor(untagged, select=a).remaining == 3
