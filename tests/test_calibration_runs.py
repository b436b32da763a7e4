"""Calibration trajectories: recording, truth, error entries, the trajectory stream, and the
``pss-drake calibrate`` pipeline end to end on a few real episodes."""

import argparse
import dataclasses
import json
import math

import mujoco
import numpy as np
import pytest

from pss_drake.calibration_runs import (
    CALIBRATED_OBJECTS,
    CALIBRATION_SEED,
    PredictionRecord,
    RecordingPredictor,
    answers_from_json,
    answers_to_json,
    object_truth,
    scenario_index_set,
    trajectory_classes,
    trajectory_errors,
)
from pss_drake.conformal import (
    CLASS_RULES,
    EVENT_CLASSES,
    IndexSet,
    load_calibration,
    save_calibration,
)
from pss_drake.events import EventPrediction, ObjectEvent, ObjectTrack, Tracks
from pss_drake.mujoco_world import INTEGRATION
from pss_drake.predictors.world_model import PRIOR_SEEDS
from pss_drake.scenarios import registry
from pss_drake.scenarios.base import SceneObject

BALL = SceneObject("ball", "ball", 0.15, shape="sphere", size=(0.15,))
BOX = SceneObject("box", "box", 0.3, shape="box", size=(0.4, 0.4, 0.4))
KNOTS = np.array([0.5, 1.0, 1.5])


def _track(object_id, centre, t_k):
    """Seen at rest at ``centre`` in two frames up to ``t_k``."""
    return ObjectTrack(
        object_id,
        np.array([t_k - 0.05, t_k]),
        np.tile(np.asarray(centre, dtype=float), (2, 1)),
        np.full(3, 0.3),
        np.zeros(3),
        True,
        t_k,
    )


def _rows(dx):
    """Displacements at 0.5 ... 2.5 s: dx per 0.5 s along x."""
    dt = np.array([0.5, 1.0, 1.5, 2.0, 2.5])
    return np.column_stack([dt, dx * dt / 0.5, np.zeros(5), np.zeros(5)])


def _record(t_k, events, centres):
    tracks = Tracks(t_k, tuple(_track(k, c, t_k) for k, c in centres.items()))
    return PredictionRecord(t_k, EventPrediction(t_k, tuple(events)), tracks, 0.0)


def _truth(xy, lowest, ids=("ball", "box"), times=None):
    from pss_drake.calibration_runs import ObjectTruth

    times = np.round(np.arange(0.0, 4.05, 0.1), 6) if times is None else times
    xy = np.broadcast_to(np.asarray(xy, dtype=float), (times.size, len(ids), 2)).copy()
    lowest = np.broadcast_to(np.asarray(lowest, dtype=float), (times.size, len(ids))).copy()
    return ObjectTruth(tuple(ids), times, xy, lowest)


def test_every_benchmark_object_is_in_its_scenario_index_set():
    for case in registry.load_cases():
        scene = registry.scenario(case.scenario).build_scene(case)
        ids = {o.object_id for o in scene.objects}
        assert ids <= set(CALIBRATED_OBJECTS[case.scenario]), case.case_id
    ceiling = scenario_index_set("ceiling")
    assert ceiling.object_ids == ("panel",) and ceiling.horizon == 20.0
    with pytest.raises(ValueError, match="no calibrated objects"):
        scenario_index_set("kitchen")


def test_recording_predictor_passes_answers_through_and_times_them():
    class Fixed:
        name = "fixed"

        def predict(self, request):
            return EventPrediction.invalid(request.t_k, "nothing", "fixed")

    from pss_drake.predictors.base import PredictionRequest

    recorder = RecordingPredictor(Fixed())
    request = PredictionRequest(2.0, "stack", (), Tracks(2.0), (BALL,))
    answer = recorder.predict(request)
    assert recorder.name == "fixed" and answer.reason == "nothing"
    [record] = recorder.records
    assert record.t_k == 2.0 and record.prediction is answer and record.tracks is request.tracks
    assert record.latency >= 0.0


def test_object_truth_reads_body_centres_and_lowest_points():
    xml = """<mujoco><worldbody>
      <body name="b" pos="1 2 0.5"><freejoint/><geom type="box" size="0.1 0.2 0.3"/></body>
    </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    states = []
    for z in (0.5, 0.3):
        data.qpos[:3] = [1.0, 2.0, z]
        state = np.zeros(mujoco.mj_stateSize(model, INTEGRATION))
        mujoco.mj_getState(model, data, state, INTEGRATION)
        states.append(state)
    obj = SceneObject("b", "b", 0.25, shape="box", size=(0.2, 0.4, 0.6))
    truth = object_truth(model, [obj], np.array([0.0, 0.1]), np.array(states))
    np.testing.assert_allclose(truth.xy[:, 0], [[1.0, 2.0], [1.0, 2.0]])
    np.testing.assert_allclose(truth.lowest[:, 0], [0.2, 0.0], atol=1e-12)
    assert truth.index(np.array([0.1, 0.05, 0.1 + 1e-9])).tolist() == [1, -1, 1]


INDEX = IndexSet(("ball", "box", "absent"), np.array([1.0, 2.0, 3.0]), KNOTS, horizon=4.0)
SAFE_RUN = {"first_hazard_contact_time": None}
"""What a synthetic trajectory records of the robot's first hazard contact: none."""


def _ball_and_box_records():
    """t_k = 1: the ball moves 0.1 m per 0.5 s, the box stays; t_k = 2: invalid (the whole
    plane); t_k = 3: no answer at all."""
    centres = {"ball": (0.0, 0.0, 0.15), "box": (5.0, 0.0, 0.2)}
    return [
        _record(
            1.0,
            [
                ObjectEvent("ball", "uncertain", "displacement", None, _rows(0.1)),
                ObjectEvent("box", "uncertain", "displacement", None, _rows(0.0)),
            ],
            centres,
        ),
        PredictionRecord(2.0, EventPrediction.invalid(2.0, "garbled"), Tracks(2.0), 0.0),
    ]


def test_error_entries_follow_the_occupancy():
    index = INDEX
    inventory = [BALL, BOX]
    records = _ball_and_box_records()
    # The truth: the ball at rest at the origin, the box low at x = 5.3.
    truth = _truth([[0.0, 0.0], [5.3, 0.0]], [0.0, 0.0])
    e = trajectory_errors(records, truth, inventory, index)
    assert e.shape == (3, 3, 3)
    np.testing.assert_allclose(e[0, 0], [0.1, 0.2, 0.3])  # the prediction moved, truth did not
    np.testing.assert_allclose(e[1, 0], [0.3, 0.3, 0.3])
    np.testing.assert_array_equal(e[:2, 1], 0.0)  # the whole plane covers everything
    np.testing.assert_array_equal(e[2, :2], 0.0)  # an object the case lacks
    # No answer at t_k = 3 while the objects are low: uncoverable; past 4 s: outside the set.
    assert np.isinf(e[:2, 2, :2]).all() and np.isnan(e[:, 2, 2]).all()
    # Truly high objects need no cover.
    high = trajectory_errors(
        records, _truth([[9.0, 9.0], [9.0, 9.0]], [2.0, 2.0]), inventory, index
    )
    np.testing.assert_array_equal(high[:, :2], 0.0)


def test_answer_classes_follow_the_index_set():
    classes = trajectory_classes(_ball_and_box_records(), [BALL, BOX], INDEX)
    # At 1 s the ball is moving and the box, answered still but "uncertain", doubtful;
    # everything else (invalid, no answer, absent) is filed as still.
    moving, doubtful = EVENT_CLASSES.index("moving"), EVENT_CLASSES.index("doubtful")
    np.testing.assert_array_equal(classes, [[moving, 0, 0], [doubtful, 0, 0], [0, 0, 0]])
    # Given the workspace, the box at x = 5 beyond its end is answered away; the ball, within
    # it, keeps its class.
    away = EVENT_CLASSES.index("away")
    region = (-1.0, 3.0, 1.0)
    classes = trajectory_classes(_ball_and_box_records(), [BALL, BOX], INDEX, region=region)
    np.testing.assert_array_equal(classes, [[moving, 0, 0], [away, 0, 0], [0, 0, 0]])


def test_saved_answers_give_back_the_records_and_their_classes():
    # What a trajectory file keeps of its answers (an invalid one, a track never seen: NaN)
    # is what the class rules read, to the bit.
    records = list(_ball_and_box_records())
    unseen = ObjectTrack(
        "box",
        np.zeros(0),
        np.zeros((0, 3)),
        np.full(3, np.nan),
        np.full(3, np.nan),
        False,
        math.nan,
    )
    records.append(
        PredictionRecord(
            3.0, EventPrediction.invalid(3.0, "bad json", "vlm"), Tracks(3.0, (unseen,)), 0.25
        )
    )
    region = (-1.0, 3.0, 1.0)
    text = answers_to_json(records, [BALL, BOX], region)
    back, inventory, got_region = answers_from_json(text)
    assert inventory == (BALL, BOX) and got_region == region
    assert [r.t_k for r in back] == [r.t_k for r in records]
    assert not back[-1].prediction.valid and back[-1].prediction.reason == "bad json"
    assert back[-1].latency == 0.25 and np.isnan(back[-1].tracks.get("box").last_seen)
    for got, want in zip(back[:-1], records[:-1], strict=True):
        for e, f in zip(got.prediction.events, want.prediction.events, strict=True):
            assert (e.object_id, e.attachment_state, e.mechanism) == (
                f.object_id,
                f.attachment_state,
                f.mechanism,
            )
            if f.displacements is not None:
                np.testing.assert_array_equal(e.displacements, f.displacements)
            assert e.hypotheses is None and f.hypotheses is None
        for t, u in zip(got.tracks.tracks, want.tracks.tracks, strict=True):
            np.testing.assert_array_equal(t.centroids, u.centroids)
            np.testing.assert_array_equal(t.times, u.times)
    for r in (None, region):
        np.testing.assert_array_equal(
            trajectory_classes(back, inventory, INDEX, region=r),
            trajectory_classes(records, [BALL, BOX], INDEX, region=r),
        )
    # An answer's displacement hypotheses are kept too.
    first = records[0]
    event = next(e for e in first.prediction.events if e.displacements is not None)
    hypotheses = np.stack([event.displacements, event.displacements])
    with_them = dataclasses.replace(event, hypotheses=hypotheses)
    events = tuple(with_them if e is event else e for e in first.prediction.events)
    record = dataclasses.replace(
        first, prediction=dataclasses.replace(first.prediction, events=events)
    )
    (again,), _, _ = answers_from_json(answers_to_json([record], [BALL, BOX], region))
    np.testing.assert_array_equal(again.prediction.event(event.object_id).hypotheses, hypotheses)


def test_a_low_object_the_answer_keeps_up_is_uncoverable():
    panel = SceneObject("panel", "panel", 0.62, shape="box", size=(1.16, 0.46, 0.076))
    index = IndexSet(("panel",), np.array([1.0]), np.array([0.5, 1.0]), horizon=2.0)
    secure = _record(
        1.0, [ObjectEvent("panel", "secure", "supported", None)], {"panel": (1.0, 0.0, 2.0)}
    )
    # The panel falls: low from 1.5 s.
    times = np.round(np.arange(0.0, 2.05, 0.1), 6)
    lowest = np.where(times >= 1.5 - 1e-9, 0.0, 1.96)[:, None]
    truth = _truth(np.array([[1.0, 0.0]]), lowest, ids=("panel",), times=times)
    e = trajectory_errors([secure], truth, [panel], index)
    assert e[0, 0, 0] == np.inf and e[0, 0, 1] == np.inf


def test_trajectory_stream_is_fresh_interleaved_and_deterministic():
    from pss_drake.diagrams.calibration import BLOCK, TrajectorySpec

    specs = [TrajectorySpec(i) for i in range(2 * BLOCK)]
    assert [s.scenario for s in specs[:6]] == ["ceiling", "stack", "dominoes"] * 2
    assert {s.seed for s in specs} == {CALIBRATION_SEED, CALIBRATION_SEED + 1}
    assert registry.CASE_SEED not in {s.seed for s in specs}
    assert not set(PRIOR_SEEDS) & {s.seed for s in specs}
    keys = {(s.seed, s.scenario, s.case_number) for s in specs}
    assert len(keys) == len(specs), "every trajectory is its own case"
    assert [s.pose_index for s in specs] == [TrajectorySpec(i).pose_index for i in range(60)]
    assert all(0 <= s.pose_index < 5 for s in specs)


@pytest.mark.slow
def test_calibrate_command_end_to_end(tmp_path, capsys):
    """Six real calibration episodes (two per scenario): three train sigma, three give the
    scores; the file loads, and a broken trajectory scores +inf instead of vanishing."""
    from pss_drake.diagrams import calibrate_cli
    from pss_drake.diagrams.calibration import held_out_coverage, load_trajectory, trajectory_path

    out = tmp_path / "cal.json"
    args = argparse.Namespace(
        dir=tmp_path / "runs",
        n_train=3,
        n_cal=3,
        seed=CALIBRATION_SEED,
        delta=0.05,
        workers=1,
        out=out,
        coverage=False,
        n_test=0,
        calibration=None,
        class_split=False,
        sigma="index",
        min_support=10,
        quantile="part",
        resplits=0,
        explain=0,
        json=True,
        policy="pss_no_conformal",
        reclassify=False,
        after_contact=None,
    )
    assert calibrate_cli.main(args) == 0
    figures = json.loads(capsys.readouterr().out)
    cal = load_calibration(out)
    assert cal.parts == ("ceiling", "stack", "dominoes")
    assert cal.n_cal == 3 and all(n == 1 for n in cal.n_train.values())
    assert cal.q_hat == math.inf  # three scores cannot give a 95 % quantile
    assert cal.quantile == "part" and figures["quantile"] == "part"
    assert figures["q_hat_per_part"] == {
        "ceiling": math.inf,
        "stack": math.inf,
        "dominoes": math.inf,
    }
    assert figures["n_cal"] == 3 and set(figures["latency"]) == {"ceiling", "stack", "dominoes"}
    assert figures["latency"]["stack"]["median_ms"] > 0
    errors, classes, meta = load_trajectory(trajectory_path(args.dir, 0))
    assert meta["scenario"] == "ceiling" and errors.shape == scenario_index_set("ceiling").shape
    # The one panel is always measured, and the world model is sure of a still panel (secure
    # or grounded): still or moving.
    allowed = {EVENT_CLASSES.index(c) for c in ("still", "moving")}
    assert classes.shape == errors.shape[:2] and set(np.unique(classes)) <= allowed
    assert meta["seed"] == CALIBRATION_SEED and meta["episode"]["sim_time"] >= 20.0
    # When the robot first touched a hazard (None: it never did; a run that did is unsafe).
    contact = meta["first_hazard_contact_time"]
    assert contact is None or (not meta["episode"]["safe"] and 0.0 < contact <= 20.0)
    # An answer every second from 1 s to the horizon (the index set uses 1 ... 19 s).
    assert len(meta["latencies"]) == 20
    report = held_out_coverage(args.dir, cal, range(3, 6))
    assert report.overall.n == 3 and report.overall.covered == 3  # q_hat = inf covers all
    # A failed trajectory is kept and scores +inf.
    from pss_drake.diagrams.calibration import (
        MIN_SUPPORT,
        calibration_from_runs,
        save_trajectory,
    )

    save_trajectory(args.dir, None, {"index": 5, "scenario": "dominoes", "error": "boom"})
    broken = calibration_from_runs(args.dir, n_train=3, n_cal=3)
    assert np.isinf(broken.scores["dominoes"]).all()
    assert broken.settings["failed_trajectories"] == 1
    assert broken.settings["sigma_pooling"] == "row" and broken.settings["class_split"]
    assert broken.settings["sigma_min_support"] == MIN_SUPPORT
    assert f"--min-support {MIN_SUPPORT}" in broken.settings["command"]
    assert cal.settings["sigma_min_support"] == 10  # what the command was given
    assert broken.part("stack").index_set.object_ids[:2] == ("block0@still", "block0@moving")
    # The paper's normaliser: per object, per index entry.
    paper = calibration_from_runs(
        args.dir, n_train=3, n_cal=3, class_split=False, pooling="index", min_support=0
    )
    assert paper.part("stack").index_set.object_ids[0] == "block0"
    assert paper.settings["sigma_pooling"] == "index"
    assert (
        "--sigma index --min-support 0 --quantile joint --no-class-split"
        in paper.settings["command"]
    )
    # Each file keeps its answers: filed anew by the same class rules they give the same
    # classes; a file filed by other rules is refused until reclassified.
    from pss_drake.diagrams.calibration import reclassify

    route = trajectory_path(args.dir, 1)
    _, classes, meta = load_trajectory(route)
    assert meta["scenario"] == "stack" and meta["class_rules"] == CLASS_RULES
    with np.load(route) as f:
        stale = {**json.loads(str(f["meta"])), "class_rules": CLASS_RULES - 1}
        np.savez_compressed(
            route,
            errors=f["errors"],
            classes=np.zeros_like(f["classes"]),
            meta=json.dumps(stale),
            answers=f["answers"],
        )
    with pytest.raises(ValueError, match="--reclassify"):
        load_trajectory(route)
    assert reclassify(args.dir, [1]) == 1
    np.testing.assert_array_equal(load_trajectory(route)[1], classes)
    assert reclassify(args.dir) == 5  # every saved file but the failed one
    # A file saved without its answers cannot be refiled, and says so.
    errors4, classes4, meta4 = load_trajectory(trajectory_path(args.dir, 4))
    save_trajectory(args.dir, errors4, meta4, classes4)
    with pytest.raises(ValueError, match="no answers"):
        reclassify(args.dir, [4])
    # A file of an earlier format (no saved answers) is refused.
    with np.load(route) as f:
        meta = {**json.loads(str(f["meta"])), "format": 10}
        np.savez_compressed(route, errors=f["errors"], classes=f["classes"], meta=json.dumps(meta))
    with pytest.raises(ValueError, match="format 10"):
        load_trajectory(route)
    with pytest.raises(ValueError, match="format 10"):
        reclassify(args.dir, [1])
    # A trajectory file of the earlier format (no event classes) is refused, not misread.
    old = trajectory_path(args.dir, 2)
    with np.load(old) as f:
        meta = {k: v for k, v in json.loads(str(f["meta"])).items() if k != "format"}
        np.savez_compressed(old, errors=f["errors"], meta=json.dumps(meta))
    with pytest.raises(ValueError, match="format 1"):
        load_trajectory(old)


def test_resplit_coverage_is_the_rank_bound_on_average(tmp_path, capsys):
    # Exchangeable synthetic trajectories: over random re-splits of a fixed pool, a held-out
    # score is within q_hat with probability k / (n + 1) exactly (k = ceil((n+1)(1-delta))).
    from pss_drake.diagrams.calibration import (
        calibration_from_runs,
        held_out_scores,
        resplit_coverage,
        save_trajectory,
    )

    rng = np.random.default_rng(3)
    scenarios = ("ceiling", "stack", "dominoes")
    for i in range(150):
        scenario = scenarios[i % 3]
        shape = scenario_index_set(scenario).shape
        errors = rng.gamma(2.0, 0.2, size=shape)
        classes = np.zeros(shape[:2], dtype=np.int8)
        meta = {"index": i, "scenario": scenario, "latencies": [0.01], "invalid": 0, **SAFE_RUN}
        save_trajectory(tmp_path, errors, meta, classes)
    cal = calibration_from_runs(tmp_path, n_train=30, n_cal=60)
    held_out = held_out_scores(tmp_path, cal, range(90, 150))
    report = resplit_coverage(cal, held_out, n_resplits=400, seed=1)
    assert report.rates.shape == (400,) and report.n_cal == 60 and report.n_test == 60
    assert np.all((report.rates >= 0.0) & (report.rates <= 1.0))
    assert abs(report.mean - 58 / 61) < 0.01
    lo, hi = report.quantiles()
    assert lo < report.mean < hi and 0.0 < report.below_target < 1.0
    # Per-part q_hat: 20 scores each give rank ceil(21 * 0.95) = 20, i.e. 20 / 21 on average.
    part = calibration_from_runs(tmp_path, n_train=30, n_cal=60, quantile="part")
    by_part = resplit_coverage(
        part, held_out_scores(tmp_path, part, range(90, 150)), n_resplits=400, seed=1
    )
    assert by_part.mean > report.mean
    with pytest.raises(ValueError, match="re-split"):
        resplit_coverage(cal, held_out_scores(tmp_path, cal, range(150, 150)))
    # The command: the fixed split's coverage, then the re-splits' spread.
    from pss_drake.diagrams import calibrate_cli

    parser = argparse.ArgumentParser()
    calibrate_cli.add_arguments(parser)
    argv = ["--dir", str(tmp_path), "--n-train", "30", "--n-cal", "60", "--n-test", "60"]
    args = parser.parse_args([*argv, "--coverage", "--resplits", "50", "--json"])
    assert calibrate_cli.main(args) == 0
    figures = json.loads(capsys.readouterr().out)
    spread = figures["resplit_coverage"]
    assert spread["resplits"] == 50 and spread["n_cal"] == 60 and spread["n_test"] == 60
    assert spread["p05"] <= spread["mean"] <= spread["p95"]
    with pytest.raises(SystemExit, match="--coverage"):
        calibrate_cli.main(parser.parse_args([*argv, "--resplits", "5"]))


def test_explain_names_the_trajectories_behind_sigma_rows_and_the_largest_scores(tmp_path, capsys):
    from pss_drake.diagrams import calibrate_cli
    from pss_drake.diagrams.calibration import calibration_from_runs, save_trajectory
    from pss_drake.diagrams.calibration_explain import explain_calibration

    rng = np.random.default_rng(5)
    scenarios = ("ceiling", "stack", "dominoes")
    stack_ids = scenario_index_set("stack", class_split=True).object_ids
    for i in range(90):
        scenario = scenarios[i % 3]
        shape = scenario_index_set(scenario).shape
        errors = rng.uniform(0.1, 0.3, size=shape)
        classes = np.zeros(shape[:2], dtype=np.int8)  # every answer still
        if i == 7:  # a training stack trajectory: the target rolled off its standing stack
            errors[stack_ids.index("target@still") // len(EVENT_CLASSES), 2, 1] = 1.9
        if i == 58:  # a calibration stack trajectory erring where training did not
            errors[0, 3, 0] = 2.4  # block0, t_k 4 s, first future time
        meta = {
            "index": i,
            "scenario": scenario,
            "case_id": f"{scenario}_{i:02d}",
            "hazardous": i != 7,
            "pose_index": i % 5,
            "latencies": [0.01],
            "invalid": 0,
            **SAFE_RUN,
        }
        save_trajectory(tmp_path, errors, meta, classes)
    cal = calibration_from_runs(tmp_path, n_train=30, n_cal=60)
    report = explain_calibration(tmp_path, cal, top=2)
    row = next(r for r in report.rows if r.row == "target@still")
    assert row.origin.trajectory == 7 and row.origin.case_id == "stack_07"
    assert not row.origin.hazardous and row.origin.error == pytest.approx(1.9)
    ix = cal.part("stack").index_set
    assert (row.origin.t_k, row.origin.s) == (ix.observation_times[2], ix.future_times[1])
    assert row.rho == pytest.approx(cal.q_hat * 1.9)
    # Rows no training answer fell in (every answer was still) take a stand-in.
    moving = next(r for r in report.rows if r.row == "target@moving")
    assert moving.origin is None
    # The stack's largest score is trajectory 58's block0 error over its row's sigma.
    stack_scores = [s for s in report.scores if s.scenario == "stack"]
    assert len(stack_scores) == 2 and stack_scores[0].trajectory == 58
    top = stack_scores[0].origin
    assert top.row == "block0@still" and top.error == pytest.approx(2.4)
    assert stack_scores[0].score == pytest.approx(2.4 / top.sigma)
    assert stack_scores[0].score >= stack_scores[1].score
    assert (top.t_k, top.s) == (ix.observation_times[3], ix.future_times[0])
    # The command prints it, and refuses trajectories that did not make the calibration.
    parser = argparse.ArgumentParser()
    calibrate_cli.add_arguments(parser)
    argv = ["--dir", str(tmp_path), "--n-train", "30", "--n-cal", "60", "--explain", "3"]
    assert calibrate_cli.main(parser.parse_args(argv)) == 0
    text = capsys.readouterr().out
    assert "target@still" in text and "trajectory 7 (stack_07 pose 2, benign)" in text
    assert "trajectory 58" in text
    other = tmp_path / "other"
    for i in range(90):
        scenario = scenarios[i % 3]
        shape = scenario_index_set(scenario).shape
        meta = {"index": i, "scenario": scenario, "latencies": [0.01], "invalid": 0, **SAFE_RUN}
        errors = rng.uniform(0.1, 0.3, size=shape)
        save_trajectory(other, errors, meta, np.zeros(shape[:2], dtype=np.int8))
    from pss_drake.conformal import CalibrationError

    with pytest.raises(CalibrationError, match="do not give"):
        explain_calibration(other, cal)
    calibration_file = tmp_path / "calibration.json"
    missing = ["--dir", str(tmp_path / "none"), "--calibration", str(calibration_file)]
    with pytest.raises(SystemExit, match="missing"):
        calibrate_cli.main(parser.parse_args([*missing, "--explain", "2"]))


def test_coverage_in_the_closed_loop_that_uses_the_calibration(tmp_path, capsys):
    """``--policy pss``: held-out trajectories run by the method itself, with the calibration
    under test in the loop, in a folder of their own; mixing closed loops is refused."""
    from pss_drake.diagrams import calibrate_cli
    from pss_drake.diagrams.calibration import (
        calibration_from_runs,
        load_trajectory,
        save_trajectory,
        trajectory_path,
    )
    from pss_drake.diagrams.methods import calibration_label

    data = tmp_path / "data"
    rng = np.random.default_rng(5)
    for i in range(90):
        scenario = ("ceiling", "stack", "dominoes")[i % 3]
        shape = scenario_index_set(scenario).shape
        meta = {"index": i, "scenario": scenario, "latencies": [0.01], "invalid": 0, **SAFE_RUN}
        classes = np.zeros(shape[:2], dtype=np.int8)
        save_trajectory(data, rng.gamma(2.0, 0.2, size=shape), meta, classes)
    cal_file = save_calibration(
        tmp_path / "cal.json", calibration_from_runs(data, n_train=30, n_cal=60)
    )
    parser = argparse.ArgumentParser()
    calibrate_cli.add_arguments(parser)
    split = ["--n-train", "3", "--n-cal", "0", "--n-test", "1"]  # held out: 3, a ceiling case
    pss = ["--policy", "pss", "--calibration", str(cal_file), "--coverage", *split]
    # It needs the calibration and --coverage, and no re-splits.
    for argv in (pss[:2] + pss[4:], pss[:4] + split, [*pss, "--resplits", "5"]):
        with pytest.raises(SystemExit, match="--calibration FILE and --coverage"):
            calibrate_cli.main(parser.parse_args(["--dir", str(tmp_path / "x"), *argv]))
    # A folder of the data policy's trajectories is not reused for it ...
    with pytest.raises(SystemExit, match="policy pss_no_conformal, not pss"):
        calibrate_cli.main(parser.parse_args(["--dir", str(data), *pss]))
    runs = tmp_path / "pss"
    assert calibrate_cli.main(parser.parse_args(["--dir", str(runs), *pss, "--json"])) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["policy"] == "pss" and figures["coverage"]["overall"]["n"] == 1
    errors, classes, meta = load_trajectory(trajectory_path(runs, 3))
    assert meta["scenario"] == "ceiling" and meta["policy"] == "pss"
    assert meta["calibration"] == calibration_label(cal_file)
    assert (
        errors.shape == scenario_index_set("ceiling").shape and meta["episode"]["sim_time"] >= 20.0
    )
    # ... nor is its folder for the data policy's sigma and scores ...
    with pytest.raises(ValueError, match="policy pss"):
        calibration_from_runs(runs, n_train=3, n_cal=1)
    # ... or for another calibration (the file changed since).
    raw = json.loads(cal_file.read_text())
    raw["created"]["utc"] = "another run"
    cal_file.write_text(json.dumps(raw))
    with pytest.raises(SystemExit, match="calibration"):
        calibrate_cli.main(parser.parse_args(["--dir", str(runs), *pss]))


def test_entries_after_the_first_hazard_contact_can_be_left_out(tmp_path, capsys):
    # What the robot's touch does to an object is not the world model's to foresee: with
    # after_contact="censored" the entries whose future time lies after the trajectory's first
    # hazard contact are no entries, in sigma, the scores and held-out coverage alike.
    from pss_drake.diagrams import calibrate_cli
    from pss_drake.diagrams.calibration import (
        calibration_from_runs,
        censor_after_contact,
        held_out_scores,
        save_trajectory,
    )

    ix = scenario_index_set("stack")
    errors = np.ones(ix.shape)
    censored = censor_after_contact(errors, ix, 4.0)
    at = ix.observation_times[:, None] + ix.future_times[None, :]
    assert np.all(np.isnan(censored[:, at > 4.0 + 1e-9]))
    assert np.all(censored[:, at <= 4.0 + 1e-9] == 1.0)
    np.testing.assert_array_equal(censor_after_contact(errors, ix, None), errors)
    with pytest.raises(ValueError, match="finite"):
        censor_after_contact(errors, ix, float("nan"))

    # Trajectories whose errors grow 10-fold once the robot has struck the stack at 5 s.
    rng = np.random.default_rng(7)
    scenarios = ("ceiling", "stack", "dominoes")
    for i in range(150):
        scenario = scenarios[i % 3]
        index_set = scenario_index_set(scenario)
        e = rng.gamma(2.0, 0.1, size=index_set.shape)
        contact = None
        if scenario == "stack" and i % 2:
            contact = 5.0
            t = index_set.observation_times[:, None] + index_set.future_times[None, :]
            e[:, t > contact] *= 10.0
        meta = {
            "index": i,
            "scenario": scenario,
            "latencies": [0.01],
            "invalid": 0,
            "first_hazard_contact_time": contact,
        }
        save_trajectory(tmp_path, e, meta, np.zeros(index_set.shape[:2], dtype=np.int8))
    scored = calibration_from_runs(tmp_path, n_train=30, n_cal=60)
    kept = calibration_from_runs(tmp_path, n_train=30, n_cal=60, after_contact="censored")
    assert scored.settings["after_contact"] == "scored"
    assert kept.settings["after_contact"] == "censored"
    assert kept.part("stack").sigma.max() < scored.part("stack").sigma.max() / 3
    np.testing.assert_array_equal(kept.part("ceiling").sigma, scored.part("ceiling").sigma)
    # Held out: scored as the calibration was made, unless asked otherwise.
    test = range(90, 150)
    as_made = held_out_scores(tmp_path, kept, test)
    every = held_out_scores(tmp_path, kept, test, after_contact="scored")
    assert np.all(every["stack"] >= as_made["stack"])
    assert every["stack"].max() > 3 * as_made["stack"].max()
    # The command records the rule in the file and says which coverage it reports.
    parser = argparse.ArgumentParser()
    calibrate_cli.add_arguments(parser)
    argv = ["--dir", str(tmp_path), "--n-train", "30", "--n-cal", "60", "--n-test", "60"]
    out = tmp_path / "censored.json"
    args = parser.parse_args([*argv, "--after-contact", "censored", "--out", str(out), "--json"])
    assert calibrate_cli.main(args) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["after_contact"] == "censored"
    assert load_calibration(out).settings["after_contact"] == "censored"
    args = parser.parse_args([*argv, "--calibration", str(out), "--coverage"])
    assert calibrate_cli.main(args) == 0
    assert "before the robot's first hazard contact" in capsys.readouterr().out
    args = parser.parse_args(
        [*argv, "--calibration", str(out), "--coverage", "--after-contact", "scored", "--json"]
    )
    assert calibrate_cli.main(args) == 0
    assert json.loads(capsys.readouterr().out)["coverage_after_contact"] == "scored"
    with pytest.raises(SystemExit, match="scored as it was made"):
        calibrate_cli.main(
            parser.parse_args(
                [
                    *argv,
                    "--calibration",
                    str(out),
                    "--coverage",
                    "--resplits",
                    "5",
                    "--after-contact",
                    "scored",
                ]
            )
        )
    # A trajectory that does not record the contact cannot be censored.
    meta = {"index": 0, "scenario": "ceiling", "latencies": [0.01], "invalid": 0}
    ix0 = scenario_index_set("ceiling")
    save_trajectory(tmp_path, np.ones(ix0.shape), meta, np.zeros(ix0.shape[:2], dtype=np.int8))
    with pytest.raises(ValueError, match="first hazard contact"):
        calibration_from_runs(tmp_path, n_train=30, n_cal=60, after_contact="censored")
