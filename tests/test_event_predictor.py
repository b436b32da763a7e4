"""Update acceptance, the EventPredictor system, the oracle backend and the PSS chain."""

import dataclasses

import numpy as np
import pytest
import toy_scenario
from pydrake.systems.analysis import Simulator

from pss_drake.events import EventPrediction, ObjectEvent, ObjectTrack, Tracks
from pss_drake.prediction_updates import (
    DECLARED_LATENCY,
    UNRECOVERABLE,
    AcceptanceConfig,
    PredictorMemory,
    apply_answer,
    expire,
    in_force,
    review,
)
from pss_drake.systems.predictor import EventPredictor

IDS = ("box",)


def _answer(t_k, ids=IDS, valid=True):
    if not valid:
        return EventPrediction.invalid(t_k, "garbled", "test")
    rows = np.column_stack([[0.5, 1.0, 1.5, 2.0, 2.5], np.zeros((5, 3))])
    events = tuple(ObjectEvent(i, "secure", "displacement", None, rows) for i in ids)
    return EventPrediction(t_k, events, source="test")


def _review(candidate, t=1.0, recoverable=None, **config):
    return review(
        candidate,
        t=t,
        inventory_ids=IDS,
        recoverable=recoverable,
        config=AcceptanceConfig(**config),
    )


def test_review_names_every_reason_to_reject():
    assert _review(_answer(1.0)) == ""
    assert "invalid answer: garbled" in _review(_answer(1.0, valid=False))
    assert "inventory" in _review(_answer(1.0, ids=("other",)))
    assert "after now" in _review(_answer(1.5))
    assert "stale" in _review(_answer(1.0), t=4.0)
    assert _review(_answer(1.0), recoverable=lambda p: False) == UNRECOVERABLE
    assert _review(_answer(1.0), recoverable=lambda p: True) == ""


def test_rejected_answers_keep_the_previous_while_it_covers_the_present():
    memory = apply_answer(
        PredictorMemory.initial(),
        _answer(1.0),
        t=1.0,
        inventory_ids=IDS,
        recoverable=None,
        config=AcceptanceConfig(),
    )
    assert memory.active.t_k == 1.0 and memory.accepted == 1
    kept = apply_answer(
        memory,
        _answer(2.0, valid=False),
        t=2.0,
        inventory_ids=IDS,
        recoverable=None,
        config=AcceptanceConfig(),
    )
    assert kept.active.t_k == 1.0 and kept.rejected == 1 and "garbled" in kept.last_reason
    assert in_force(kept.active, 3.5) and not in_force(kept.active, 3.6)
    assert not expire(kept, 3.6).active.valid, "a prediction that ran out means: brake"
    lost = apply_answer(
        kept,
        _answer(4.0, valid=False),
        t=4.0,
        inventory_ids=IDS,
        recoverable=None,
        config=AcceptanceConfig(),
    )
    assert not lost.active.valid


def test_an_unrecoverable_answer_is_put_in_force_so_the_filter_brakes():
    memory = apply_answer(
        PredictorMemory.initial(),
        _answer(1.0),
        t=1.0,
        inventory_ids=IDS,
        recoverable=None,
        config=AcceptanceConfig(),
    )
    braking = apply_answer(
        memory,
        _answer(2.0),
        t=2.0,
        inventory_ids=IDS,
        recoverable=lambda p: False,
        config=AcceptanceConfig(),
    )
    assert braking.active.t_k == 2.0 and UNRECOVERABLE in braking.last_reason
    assert braking.accepted == 2 and braking.rejected == 0


class Scripted:
    """A backend that answers with a valid forecast, or garbage at chosen times."""

    name = "scripted"

    def __init__(self, bad_at=()):
        self.bad_at = set(bad_at)
        self.asked = []

    def predict(self, request):
        self.asked.append(request.t_k)
        return _answer(request.t_k, valid=round(request.t_k, 3) not in self.bad_at)


def _simulate(system, until):
    context = system.CreateDefaultContext()
    system.GetInputPort("tracks").FixValue(context, Tracks(0.0))
    simulator = Simulator(system, context)
    simulator.AdvanceTo(until)
    return simulator.get_context()


def _system(backend, **kwargs):
    scene = toy_scenario.build_scene(toy_scenario.case())
    return EventPredictor(predictor=backend, scenario="stack", inventory=scene.objects, **kwargs)


def test_predictor_asks_at_1_hz_and_holds_the_accepted_answer():
    backend = Scripted(bad_at={2.0})
    system = _system(backend)
    context = _simulate(system, 2.51)
    assert backend.asked == pytest.approx([1.0, 2.0])
    memory = system.memory(context)
    assert memory.requests == 2 and memory.accepted == 1 and memory.rejected == 1
    assert system.GetOutputPort("prediction").Eval(context).t_k == pytest.approx(1.0)


def test_latency_delays_activation_and_keeps_t_k():
    system = _system(Scripted(), latency=0.3)
    context = _simulate(system, 1.26)
    assert not system.GetOutputPort("prediction").Eval(context).valid
    context = _simulate(system, 1.36)
    prediction = system.GetOutputPort("prediction").Eval(context)
    assert prediction.valid and prediction.t_k == pytest.approx(1.0)


def test_a_backend_slower_than_the_period_is_asked_when_free_and_its_answers_come_into_force():
    """A 2 s answer with a 1 s period: one request per 2 s, each in force when it arrives
    (a pending answer is never replaced by a newer request before it is due)."""
    backend = Scripted()
    system = _system(backend, latency=2.0)
    context = _simulate(system, 5.01)
    assert backend.asked == pytest.approx([1.0, 3.0, 5.0])
    memory = system.memory(context)
    assert memory.requests == 3 and memory.busy == 2 and memory.accepted == 2
    prediction = system.GetOutputPort("prediction").Eval(context)
    assert prediction.valid and prediction.t_k == pytest.approx(3.0)


def _tracks_at(t):
    track = ObjectTrack("box", np.array([t]), np.zeros((1, 3)), np.ones(3), np.zeros(3), True, t)
    return Tracks(t, (track,))


def test_the_tracks_output_is_what_the_prediction_in_force_was_made_from():
    """The occupancy is drawn from the answer and the tracks it was made from (as the
    calibration scores it), not from tracks the tracker has updated since."""
    system = _system(Scripted(bad_at={2.0}))
    context = system.CreateDefaultContext()
    port = system.GetInputPort("tracks")
    port.FixValue(context, _tracks_at(0.95))
    simulator = Simulator(system, context)
    simulator.AdvanceTo(1.01)
    assert system.GetOutputPort("prediction").Eval(simulator.get_context()).t_k == 1.0
    made_from = system.GetOutputPort("tracks").Eval(simulator.get_context())
    assert made_from.t == pytest.approx(0.95)
    port.FixValue(simulator.get_context(), _tracks_at(1.5))
    simulator.AdvanceTo(1.6)
    assert system.GetOutputPort("tracks").Eval(simulator.get_context()).t == pytest.approx(0.95)
    simulator.AdvanceTo(2.01)  # the answer at 2.0 is rejected: the one of 1.0 stays, so do its
    context = simulator.get_context()
    assert system.GetOutputPort("prediction").Eval(context).t_k == pytest.approx(1.0)
    assert system.GetOutputPort("tracks").Eval(context).t == pytest.approx(0.95)
    simulator.AdvanceTo(3.01)
    assert system.GetOutputPort("prediction").Eval(context).t_k == pytest.approx(3.0)
    assert system.GetOutputPort("tracks").Eval(context).t == pytest.approx(1.5)


def test_a_delayed_answer_comes_into_force_with_the_tracks_it_was_asked_with():
    system = _system(Scripted(), latency=0.3)
    context = system.CreateDefaultContext()
    port = system.GetInputPort("tracks")
    port.FixValue(context, _tracks_at(0.95))
    simulator = Simulator(system, context)
    simulator.AdvanceTo(1.1)
    port.FixValue(simulator.get_context(), _tracks_at(1.05))
    simulator.AdvanceTo(1.36)
    context = simulator.get_context()
    assert system.GetOutputPort("prediction").Eval(context).t_k == pytest.approx(1.0)
    assert system.GetOutputPort("tracks").Eval(context).t == pytest.approx(0.95)


def test_oracle_reads_the_robot_absent_future_through_the_schema():
    from pss_drake.predictors.base import PredictionRequest
    from pss_drake.predictors.oracle import OraclePredictor

    scene = toy_scenario.build_scene(toy_scenario.case(box_z=2.5))
    oracle = OraclePredictor.from_scene(scene, 3.0, "stack")
    request = PredictionRequest(
        t_k=0.2, scenario="stack", frames=(), tracks=Tracks(0.2), inventory=scene.objects
    )
    answer = oracle.predict(request)
    assert answer.valid and answer.source == "oracle"
    rows = answer.event("box").displacements
    assert np.allclose(rows[:, 0], [0.5, 1.0, 1.5, 2.0, 2.5])
    truth = oracle.position("box", 0.2 + rows[:, 0]) - oracle.position("box", 0.2)
    assert np.allclose(rows[:, 1:], truth)
    assert rows[-1, 3] < -2.0, "the box has fallen by then"
    assert "oracle" in answer.event("box").description


def test_pss_oracle_episode_runs_and_its_predictions_are_accepted():
    from pss_drake.diagrams.episode import build_episode, run_episode
    from pss_drake.scenarios.registry import case_by_id

    case = dataclasses.replace(case_by_id("stack_00"), horizon=2.2)
    episode = build_episode(case, "pss_oracle")
    row = run_episode(episode)
    assert row["error"] is None and row["method"] == "pss_oracle" and row["safe"]
    simulator = Simulator(episode.diagram)
    simulator.AdvanceTo(2.0 + DECLARED_LATENCY + 0.05)  # both answers in force
    perception = episode.parts.perception
    assert perception.camera is None, "the oracle reads exact tracks, not the camera"
    predictor = perception.predictor
    memory = predictor.memory(predictor.GetMyContextFromRoot(simulator.get_context()))
    assert memory.requests == 2 and memory.accepted == 2
    tracks = perception.tracker
    context = tracks.GetMyContextFromRoot(simulator.get_context())
    assert tracks.GetOutputPort("tracks").Eval(context).tracks[0].times.size > 10


def test_camera_chain_feeds_frames_and_tracks_to_the_predictor():
    from pss_drake.diagrams.episode import build_episode
    from pss_drake.diagrams.methods import BackupCbf, MethodSpec, Oracle, PredictedOccupancy
    from pss_drake.scenarios.registry import case_by_id

    @dataclasses.dataclass(frozen=True)
    class OracleBehindTheCamera(Oracle):
        privileged = False  # the camera and tracker feed it, as they feed the world model

    spec = MethodSpec(
        "pss_camera_oracle", PredictedOccupancy(OracleBehindTheCamera(), None), BackupCbf()
    )
    episode = build_episode(case_by_id("stack_00"), spec)
    perception = episode.parts.perception
    simulator = Simulator(episode.diagram)
    simulator.AdvanceTo(2.05)
    predictor = perception.predictor
    memory = predictor.memory(predictor.GetMyContextFromRoot(simulator.get_context()))
    assert memory.requests == 2 and memory.accepted >= 1
    assert len(memory.frames) == 16, "camera frames reach the predictor"
    assert memory.frames[-1][1].shape == (120, 160, 3)
    # The occupancy reads the tracks the prediction in force was made from, not the
    # tracker's latest (which move on with every frame after the request at 2.0 s).
    simulator.AdvanceTo(2.0 + DECLARED_LATENCY + 0.1)
    memory = predictor.memory(predictor.GetMyContextFromRoot(simulator.get_context()))
    occupancy = perception.occupancy
    root = simulator.get_context()
    read = occupancy.GetInputPort("tracks").Eval(occupancy.GetMyContextFromRoot(root))
    tracker = perception.tracker
    live = tracker.GetOutputPort("tracks").Eval(tracker.GetMyContextFromRoot(root))
    assert memory.active.t_k == pytest.approx(2.0)
    assert read.t <= memory.active.t_k < live.t
    assert read.t == memory.active_tracks.t


def test_pss_no_conformal_wires_camera_tracker_and_world_model():
    from pss_drake.diagrams.episode import build_episode
    from pss_drake.scenarios.registry import case_by_id

    episode = build_episode(case_by_id("ceiling_03"), "pss_no_conformal")
    assert episode.parts.perception.camera is not None
    simulator = Simulator(episode.diagram)
    # Answers asked at 1 s and 2 s come into force after the declared latency.
    simulator.AdvanceTo(2.0 + DECLARED_LATENCY + 0.05)
    predictor = episode.parts.perception.predictor
    assert predictor.predictor.name == "world_model"
    memory = predictor.memory(predictor.GetMyContextFromRoot(simulator.get_context()))
    assert memory.requests == 2 and memory.accepted == 2, memory.last_reason
    assert memory.active.t_k == pytest.approx(2.0)
    event = memory.active.event("panel")
    assert (event.attachment_state, event.mechanism) == ("uncertain", "free_fall"), (
        "a level, hanging panel at 2 s may yet fall (the release prior's level window)"
    )
