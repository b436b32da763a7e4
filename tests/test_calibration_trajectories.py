"""Calibration trajectories: the stream of cases, the trajectory files, their closed loop,
censoring after the robot's first hazard contact, the calibration set they make, held-out
coverage and its re-splits, and ``calibrate`` end to end on a few real episodes."""

import json
import math

import numpy as np
import pytest

from pss_drake.calibration.classes import CLASS_RULES, split_by_class
from pss_drake.calibration.conformal import q_hat, resplit_coverage, scores, sigma_table
from pss_drake.calibration.files import (
    CalibrationSet,
    calibration_label,
    load_calibration,
    save_calibration,
)
from pss_drake.calibration.index_set import (
    EVENT_CLASSES,
    CalibrationError,
    IndexSet,
    class_keys,
    object_index_set,
    scenario_index_set,
)
from pss_drake.calibration.trajectories import (
    BLOCK,
    CALIBRATION_SEED,
    CALIBRATION_SEED_SPAN,
    DATA_POLICY,
    TRAJECTORY_FORMAT,
    TrajectorySpec,
    calibration_from_runs,
    censor_after_contact,
    check_closed_loop,
    coverage_by_seed,
    coverage_of_held_out,
    gather,
    held_out_scores,
    latency_figures,
    load_trajectory,
    rescore_trajectory,
    save_trajectory,
    trajectory_path,
)
from pss_drake.predictors.release_prior import PRIOR_SEEDS
from pss_drake.scenarios import registry
from pss_drake.scenarios.registry import SCENARIOS

SAFE_RUN = {"first_hazard_contact_time": None}
"""What a synthetic trajectory records of the robot's first hazard contact: none."""


def _meta(i, scenario, **more):
    return {"index": i, "scenario": scenario, "latencies": [0.01], "invalid": 0, **more}


def _save_stream(directory, n, errors_of, contact_of=lambda i, scenario: None):
    """Save ``n`` synthetic trajectories of the data policy, every answer still:
    ``errors_of(i, index_set)`` their errors, ``contact_of(i, scenario)`` the robot's first
    hazard contact."""
    for i in range(n):
        scenario = SCENARIOS[i % len(SCENARIOS)]
        layout = object_index_set(scenario)
        meta = _meta(i, scenario, first_hazard_contact_time=contact_of(i, scenario))
        classes = np.zeros(layout.shape[:2], dtype=np.int8)
        save_trajectory(directory, errors_of(i, layout), meta, classes)


def _gamma(seed, scale=0.2):
    rng = np.random.default_rng(seed)
    return lambda i, layout: rng.gamma(2.0, scale, size=layout.shape)


def _small_set():
    """A calibration file's contents: one part, q_hat = 2."""
    index = IndexSet(class_keys(("panel",)), np.array([1.0]), np.array([0.5]))
    return CalibrationSet(
        {"ceiling": index},
        {"ceiling": np.full(index.shape, 0.1)},
        {"ceiling": np.array([1.0, 2.0, 3.0])},
        2.0,
        0.5,
        {"ceiling": 3},
    )


# ----------------------------------------------------------------------------- the stream


def test_trajectory_stream_is_fresh_interleaved_and_deterministic():
    specs = [TrajectorySpec(i) for i in range(2 * BLOCK)]
    assert [s.scenario for s in specs[:6]] == ["ceiling", "stack", "dominoes"] * 2
    assert {s.seed for s in specs} == {CALIBRATION_SEED, CALIBRATION_SEED + 1}
    # The stream's seeds are none the benchmark's cases or the world model's prior drew.
    stream = set(range(CALIBRATION_SEED, CALIBRATION_SEED + CALIBRATION_SEED_SPAN))
    assert {s.seed for s in specs} <= stream
    assert TrajectorySpec(CALIBRATION_SEED_SPAN * BLOCK - 1).seed in stream
    assert registry.CASE_SEED not in stream and not set(PRIOR_SEEDS) & stream
    keys = {(s.seed, s.scenario, s.case_number) for s in specs}
    assert len(keys) == len(specs), "every trajectory is its own case"
    assert [s.pose_index for s in specs] == [TrajectorySpec(i).pose_index for i in range(60)]
    assert all(0 <= s.pose_index < 5 for s in specs)


def test_a_trajectory_spec_names_its_closed_loop(tmp_path):
    assert TrajectorySpec(0).closed_loop() == {"policy": DATA_POLICY, "calibration": None}
    path = save_calibration(tmp_path / "cal.json", _small_set())
    spec = TrajectorySpec(3, policy="pss", calibration=str(path))
    assert spec.closed_loop() == {"policy": "pss", "calibration": calibration_label(path)}
    with pytest.raises(ValueError, match="unknown policy"):
        TrajectorySpec(0, policy="backup_cbf")
    with pytest.raises(ValueError, match="runs with a calibration file"):
        TrajectorySpec(0, policy="pss")
    with pytest.raises(ValueError, match="runs with a calibration file"):
        TrajectorySpec(0, calibration=str(path))


# ----------------------------------------------------------------------------- files


def test_a_trajectory_file_gives_back_what_was_saved_and_refuses_other_layouts(tmp_path):
    layout = object_index_set("stack")
    errors = np.random.default_rng(0).uniform(0.0, 1.0, size=layout.shape)
    errors[0, 0, 0], errors[1, 12, 4] = np.inf, np.nan
    classes = np.arange(layout.shape[0] * layout.shape[1]).reshape(layout.shape[:2]) % 8
    path = save_trajectory(tmp_path, errors, _meta(1, "stack", **SAFE_RUN), classes, "[]")
    assert path == trajectory_path(tmp_path, 1) and path.name == "00001.npz"
    got, got_classes, meta = load_trajectory(path)
    np.testing.assert_array_equal(got, errors.astype(np.float32))  # kept as float32
    np.testing.assert_array_equal(got_classes, classes)
    assert meta["format"] == TRAJECTORY_FORMAT and meta["class_rules"] == CLASS_RULES
    assert meta["scenario"] == "stack" and not list(tmp_path.rglob("*.tmp.npz"))
    with pytest.raises(ValueError, match="did not record its answers and truth"):
        rescore_trajectory(path)  # saved without its truth: it cannot be scored again
    # A failed trajectory keeps its error and no arrays.
    failed = save_trajectory(tmp_path, None, {"index": 2, "scenario": "dominoes", "error": "boom"})
    assert rescore_trajectory(failed) is False  # nothing to score
    assert load_trajectory(failed)[:2] == (None, None)
    assert load_trajectory(failed)[2]["error"] == "boom"

    def rewrite(**changes):
        with np.load(path) as f:
            meta = {**json.loads(str(f["meta"])), **changes}
            meta = {k: v for k, v in meta.items() if v is not None}
            np.savez_compressed(
                path, errors=f["errors"], classes=f["classes"], meta=json.dumps(meta)
            )

    # Filed by other class rules: refused, not misread.
    rewrite(class_rules=CLASS_RULES - 1)
    with pytest.raises(ValueError, match="class rules"):
        load_trajectory(path)
    # Of an earlier format, or of the first (no format field): refused.
    rewrite(format=10)
    with pytest.raises(ValueError, match="format 10"):
        load_trajectory(path)
    rewrite(format=None)
    with pytest.raises(ValueError, match="format 1,"):
        load_trajectory(path)


def test_a_folder_is_never_mixed_across_closed_loops(tmp_path):
    cal_path = save_calibration(tmp_path / "cal.json", _small_set())
    pss = TrajectorySpec(0, policy="pss", calibration=str(cal_path))
    data, runs = tmp_path / "data", tmp_path / "pss"
    layout = object_index_set("ceiling")
    classes = np.zeros(layout.shape[:2], dtype=np.int8)
    save_trajectory(data, np.zeros(layout.shape), _meta(0, "ceiling", **SAFE_RUN), classes)
    loop = pss.closed_loop()
    save_trajectory(runs, np.zeros(layout.shape), _meta(3, "ceiling", **SAFE_RUN, **loop), classes)
    check_closed_loop(data, range(5), TrajectorySpec(0))  # missing files are not checked
    check_closed_loop(runs, [3], pss)
    with pytest.raises(ValueError, match="policy pss_no_conformal, not pss"):
        check_closed_loop(data, [0], pss)
    with pytest.raises(ValueError, match="policy pss and calibration .*, not pss_no_conformal"):
        check_closed_loop(runs, [3], TrajectorySpec(0))
    # The same calibration under another path is the same closed loop; changed, another.
    moved = tmp_path / "moved.json"
    moved.write_bytes(cal_path.read_bytes())
    check_closed_loop(runs, [3], TrajectorySpec(0, policy="pss", calibration=str(moved)))
    raw = json.loads(moved.read_text())
    raw["created"]["utc"] = "another run"
    moved.write_text(json.dumps(raw))
    with pytest.raises(ValueError, match="use another --dir"):
        check_closed_loop(runs, [3], TrajectorySpec(0, policy="pss", calibration=str(moved)))


def test_latency_figures_of_the_saved_trajectories(tmp_path):
    layout = object_index_set("stack")
    classes = np.zeros(layout.shape[:2], dtype=np.int8)
    for i, latencies in enumerate(([0.01, 0.03], [0.02, 0.04, 1.0])):
        meta = _meta(i, "stack", **SAFE_RUN) | {"latencies": latencies, "invalid": i}
        save_trajectory(tmp_path, np.zeros(layout.shape), meta, classes)
    save_trajectory(tmp_path, None, {"index": 2, "scenario": "stack", "error": "boom"})
    figures = latency_figures(tmp_path, range(3))
    assert figures["failed"] == 1 and figures["answers"] == 5 and figures["invalid_answers"] == 1
    stack = figures["latency"]["stack"]
    assert stack["n"] == 5 and stack["median_ms"] == pytest.approx(30.0)
    assert stack["median_ms"] <= stack["p95_ms"] <= stack["p99_ms"] <= 1000.0


# ----------------------------------------------------------------------------- calibration


def test_entries_after_the_first_hazard_contact_are_left_out(tmp_path):
    # What the robot's touch does to an object is not the world model's to foresee: the
    # entries whose future time lies after a trajectory's first hazard contact are no
    # entries, in sigma, the scores and held-out coverage alike.
    ix = object_index_set("stack")
    errors = np.ones(ix.shape)
    censored = censor_after_contact(errors, ix, 4.0)
    at = ix.observation_times[:, None] + ix.future_times[None, :]
    assert np.all(np.isnan(censored[:, at > 4.0 + 1e-9]))
    assert np.all(censored[:, at <= 4.0 + 1e-9] == 1.0)
    assert np.all(errors == 1.0), "the errors given are left as they were"
    np.testing.assert_array_equal(censor_after_contact(errors, ix, None), errors)
    with pytest.raises(ValueError, match="finite"):
        censor_after_contact(errors, ix, float("nan"))

    # Trajectories whose errors grow 10-fold once the robot has struck the stack at 5 s.
    rng = np.random.default_rng(7)
    raw = {}

    def errors_of(i, layout):
        e = rng.gamma(2.0, 0.1, size=layout.shape)
        if contact_of(i, SCENARIOS[i % 3]) is not None:
            e[:, layout.observation_times[:, None] + layout.future_times[None, :] > 5.0] *= 10.0
        raw[i] = e.astype(np.float32).astype(float)  # as the file keeps it
        return e

    def contact_of(i, scenario):
        return 5.0 if scenario == "stack" and i % 2 else None

    _save_stream(tmp_path, 150, errors_of, contact_of)
    cal = calibration_from_runs(tmp_path, n_train=30, n_cal=60)
    assert cal.settings["after_contact"] == "censored"
    stack = scenario_index_set("stack")
    grown = max(raw[i].max() for i in range(1, 30, 6))  # the training stack runs that struck it
    assert cal.part("stack").sigma.max() < grown / 3
    # The gathered errors: class-split, the entries after the contact no entries.
    train, metas = gather(tmp_path, range(30))
    assert [m["index"] for m in metas] == list(range(30))
    assert {s: a.shape for s, a in train.items()} == {
        s: (10, *scenario_index_set(s).shape) for s in SCENARIOS
    }
    struck = censor_after_contact(raw[1], object_index_set("stack"), 5.0)
    classes = np.zeros(struck.shape[:2], dtype=np.int8)
    np.testing.assert_array_equal(train["stack"][0], split_by_class(struck[None], classes[None])[0])
    sigma = sigma_table(train["stack"], stack.mask, [k.split("@")[1] for k in stack.object_ids])
    np.testing.assert_array_equal(cal.part("stack").sigma, sigma)
    # Held out: scored as the calibration was made.
    test = range(90, 150)
    held_out = held_out_scores(tmp_path, cal, test)
    assert set(held_out) == set(SCENARIOS) and held_out["stack"].size == 20
    every = np.stack([split_by_class(raw[i][None], classes[None])[0] for i in test if i % 3 == 1])
    uncensored = scores(every, cal.part("stack").sigma, stack.mask)
    assert np.all(uncensored >= held_out["stack"])
    assert uncensored.max() > 3 * held_out["stack"].max()
    # A trajectory that does not record the contact cannot be censored.
    layout = object_index_set("ceiling")
    classes = np.zeros(layout.shape[:2], dtype=np.int8)
    save_trajectory(tmp_path, np.ones(layout.shape), _meta(0, "ceiling"), classes)
    with pytest.raises(ValueError, match="first hazard contact"):
        calibration_from_runs(tmp_path, n_train=30, n_cal=60)


def test_a_failed_trajectory_scores_inf_instead_of_vanishing(tmp_path):
    _save_stream(tmp_path, 60, _gamma(1))
    save_trajectory(tmp_path, None, {"index": 59, "scenario": "dominoes", "error": "boom"})
    cal = calibration_from_runs(tmp_path, n_train=30, n_cal=30)
    assert cal.settings["failed_trajectories"] == 1
    assert cal.n_cal == 30 and cal.n_train == {s: 10 for s in SCENARIOS}
    assert cal.scores["dominoes"][-1] == math.inf and np.isfinite(cal.scores["dominoes"][:-1]).all()
    assert cal.q_hat == q_hat(cal.all_scores(), cal.delta)
    for s in SCENARIOS:
        assert cal.index_sets[s].object_ids == scenario_index_set(s).object_ids
    assert cal.settings["command"] == (
        f"pss-drake calibrate --n-train 30 --n-cal 30 --seed {CALIBRATION_SEED}"
        " --quantile per_scenario"
    )
    # Per scenario (the default), each part's q_hat is its own scores' quantile, and the
    # failed dominoes trajectory makes only the dominoes' worse; joint: one for all.
    assert cal.quantile == "per_scenario" and cal.settings["quantile"] == "per_scenario"
    for s in SCENARIOS:
        assert cal.part_q_hat(s) == q_hat(cal.scores[s], cal.delta)
        np.testing.assert_array_equal(cal.part(s).scores, cal.scores[s])
    joint = calibration_from_runs(tmp_path, n_train=30, n_cal=30, quantile="joint")
    assert all(joint.part_q_hat(s) == joint.q_hat == cal.q_hat for s in SCENARIOS)
    # Both kinds survive a file, with the part's q_hat written beside its scores.
    for made in (cal, joint):
        path = save_calibration(tmp_path / f"{made.quantile}.json", made)
        again = load_calibration(path)
        assert again.quantile == made.quantile
        assert {s: again.part_q_hat(s) for s in SCENARIOS} == {
            s: made.part_q_hat(s) for s in SCENARIOS
        }
    raw = json.loads((tmp_path / "per_scenario.json").read_text())
    raw["parts"]["stack"]["q_hat"] = 99.0
    (tmp_path / "edited.json").write_text(json.dumps(raw))
    with pytest.raises(CalibrationError, match="states q_hat 99.0"):
        load_calibration(tmp_path / "edited.json")


def test_resplit_coverage_is_the_rank_bound_on_average(tmp_path, capsys):
    # Exchangeable synthetic trajectories: over random re-splits of a fixed pool, a held-out
    # score is within q_hat with probability k / (n + 1) exactly (k = ceil((n+1)(1-delta))).
    from pss_drake.diagrams.calibration import calibrate

    _save_stream(tmp_path, 150, _gamma(3))
    cal = calibration_from_runs(tmp_path, n_train=30, n_cal=60)
    held_out = held_out_scores(tmp_path, cal, range(90, 150))
    report = resplit_coverage(cal.scores, held_out, n_resplits=400, seed=1)
    assert report.rates.shape == (400,) and report.n_cal == 60 and report.n_test == 60
    assert np.all((report.rates >= 0.0) & (report.rates <= 1.0))
    assert abs(report.mean - 58 / 61) < 0.01
    # Each part re-split on its own (a per-scenario calibration): 20 scores each, k = 20.
    per_part = resplit_coverage(cal.scores, held_out, n_resplits=400, seed=1, per_part=True)
    assert per_part.n_cal == 60 and per_part.n_test == 60
    assert abs(per_part.mean - 20 / 21) < 0.015
    lo, hi = report.quantiles()
    assert lo < report.mean < hi and 0.0 < report.below_target < 1.0
    with pytest.raises(CalibrationError, match="re-split"):
        resplit_coverage(cal.scores, held_out_scores(tmp_path, cal, range(150, 150)))
    # calibrate: the fixed split's coverage, then the re-splits' spread.
    figures = calibrate(
        tmp_path, n_train=30, n_cal=60, n_test=60, coverage=True, resplits=50, progress=False
    )
    assert figures["q_hat"] == cal.q_hat and figures["n_cal"] == 60
    assert figures["calibration"] == str(tmp_path / "calibration.json")
    assert load_calibration(tmp_path / "calibration.json").q_hat == cal.q_hat
    fixed = coverage_of_held_out(cal, held_out)
    assert figures["coverage"]["overall"]["covered"] == fixed.overall.covered
    assert figures["coverage"]["overall"]["n"] == 60 and figures["coverage_policy"] == DATA_POLICY
    assert {k: v["n"] for k, v in figures["coverage"].items()} == {
        "overall": 60,
        **{s: 20 for s in SCENARIOS},
    }
    assert figures["latency"]["stack"]["n"] == 30 and figures["held_out"]["answers"] == 60
    by_seed = figures["coverage_by_seed"]  # trajectories 30-149: seeds 101-104
    assert list(by_seed) == [str(CALIBRATION_SEED + b) for b in range(1, 5)]
    held = [v["covered"] for k, v in by_seed.items() if int(k) >= CALIBRATION_SEED + 3]
    assert sum(held) == fixed.overall.covered
    spread = figures["resplit_coverage"]
    assert spread["resplits"] == 50 and spread["n_cal"] == 60 and spread["n_test"] == 60
    assert spread["p05"] <= spread["mean"] <= spread["p95"]
    with pytest.raises(ValueError, match="re-splits need the held-out coverage"):
        calibrate(tmp_path, n_train=30, n_cal=60, resplits=5, progress=False)
    # `pss-drake calibrate` prints those figures, or says what it refused.
    from pss_drake.diagrams.cli import main

    argv = ["calibrate", "--dir", str(tmp_path), "--loop", DATA_POLICY, "--n-train", "30"]
    argv += ["--n-cal", "60", "--n-test", "60", "--coverage"]
    assert main([*argv, "--resplits", "50", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == json.loads(json.dumps(figures))
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert f"q_hat = {cal.q_hat:.3f} (joint" in text
    assert "coverage of the entries before the robot's first hazard contact" in text
    assert f"coverage by case seed (calibration, then held out): {CALIBRATION_SEED + 1} " in text
    assert main(argv[:-1] + ["--resplits", "5"]) == 2
    assert "re-splits need the held-out coverage" in capsys.readouterr().err


def test_held_out_coverage_counts_the_scores_within_the_joint_q_hat(tmp_path):
    _save_stream(tmp_path, 150, _gamma(4))
    cal = calibration_from_runs(tmp_path, n_train=30, n_cal=60, quantile="joint")
    held_out = held_out_scores(tmp_path, cal, range(90, 150))
    for s, r in held_out.items():
        part = cal.part(s)
        errors = gather(tmp_path, range(90, 150))[0][s]
        np.testing.assert_array_equal(r, scores(errors, part.sigma, part.index_set.mask))
    report = coverage_of_held_out(cal, held_out)
    for s, c in report.per_scenario.items():
        assert (c.n, c.covered) == (20, int(np.count_nonzero(held_out[s] <= cal.q_hat)))
    assert report.overall.n == 60
    assert report.overall.covered == sum(c.covered for c in report.per_scenario.values())
    # Only the scenarios held out are reported.
    assert set(held_out_scores(tmp_path, cal, [90, 91])) == {"ceiling", "stack"}
    # Per case seed: trajectories 90-119 share the fourth seed, 120-149 the fifth.
    by_seed = coverage_by_seed(cal, held_out, range(90, 150), CALIBRATION_SEED)
    assert list(by_seed) == [CALIBRATION_SEED + 3, CALIBRATION_SEED + 4]
    assert sum(c for c, _ in by_seed.values()) == report.overall.covered
    assert all(n == BLOCK for _, n in by_seed.values())


# ----------------------------------------------------------------------------- real episodes


@pytest.mark.slow
def test_calibrate_end_to_end(tmp_path):
    """Six real calibration episodes (two per scenario): three train sigma, three give the
    scores; the file loads, and a broken trajectory scores +inf instead of vanishing."""
    from pss_drake.calibration.records import answers_from_json, trajectory_classes
    from pss_drake.diagrams.calibration import calibrate, rescore

    runs, out = tmp_path / "runs", tmp_path / "cal.json"
    figures = calibrate(runs, n_train=3, n_cal=3, workers=1, out=out, progress=False)
    cal = load_calibration(out)
    assert figures["calibration"] == str(out) and cal.parts == SCENARIOS
    assert cal.n_cal == 3 and all(n == 1 for n in cal.n_train.values())
    assert cal.q_hat == math.inf == figures["q_hat"]  # three scores cannot give a 95 % quantile
    assert figures["n_cal"] == 3 and figures["n_train"] == {s: 1 for s in SCENARIOS}
    assert {k: v["n"] for k, v in figures["scores_per_part"].items()} == {s: 1 for s in SCENARIOS}
    assert set(figures["latency"]) == set(SCENARIOS)
    assert figures["latency"]["stack"]["median_ms"] > 0
    errors, classes, meta = load_trajectory(trajectory_path(runs, 0))
    assert meta["scenario"] == "ceiling" and errors.shape == object_index_set("ceiling").shape
    assert meta["policy"] == DATA_POLICY and meta["calibration"] is None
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
    # Each file keeps its answers: filed anew by the same class rules they give its classes.
    for i in range(6):
        path = trajectory_path(runs, i)
        _, classes, meta = load_trajectory(path)
        with np.load(path) as f:
            records, inventory, region = answers_from_json(str(f["answers"]))
        refiled = trajectory_classes(
            records, inventory, object_index_set(meta["scenario"]), region=region
        )
        np.testing.assert_array_equal(refiled, classes)
    # ... and its truth: scored again (after a change to the scoring or the class rules) it
    # gives back the same errors and classes, without running the episode.
    saved = [load_trajectory(trajectory_path(runs, i)) for i in range(6)]
    assert rescore(runs, progress=False) == {"rescored": 6, "failed": 0}
    for i, (errors, classes, _) in enumerate(saved):
        again = load_trajectory(trajectory_path(runs, i))
        np.testing.assert_array_equal(again[0], errors)
        np.testing.assert_array_equal(again[1], classes)
    # The workspace's width is this code's: a file scored over a narrower band (an older
    # index set) is scored over this one again.
    from pss_drake.calibration.index_set import WORKSPACE_HALF_WIDTH
    from pss_drake.calibration.records import answers_to_json
    from pss_drake.calibration.trajectories import load_recorded_run

    run = load_recorded_run(trajectory_path(runs, 1))
    narrow = (run.region[0], run.region[1], 0.2)
    save_trajectory(
        runs,
        np.zeros_like(saved[1][0]),
        run.meta,
        saved[1][1],
        answers_to_json(run.records, run.inventory, narrow),
        run.truth,
    )
    rescore(runs, progress=False)
    np.testing.assert_array_equal(load_trajectory(trajectory_path(runs, 1))[0], saved[1][0])
    assert load_recorded_run(trajectory_path(runs, 1)).region[2] == WORKSPACE_HALF_WIDTH
    report = coverage_of_held_out(cal, held_out_scores(runs, cal, range(3, 6)))
    assert report.overall.n == 3 and report.overall.covered == 3  # q_hat = inf covers all
    # A failed trajectory is kept and scores +inf.
    save_trajectory(runs, None, {"index": 5, "scenario": "dominoes", "error": "boom"})
    assert rescore(runs, progress=False) == {"rescored": 5, "failed": 1}
    broken = calibration_from_runs(runs, n_train=3, n_cal=3)
    assert np.isinf(broken.scores["dominoes"]).all()
    assert broken.settings["failed_trajectories"] == 1
    assert broken.settings["after_contact"] == "censored"
    assert broken.part("stack").index_set.object_ids[:2] == ("block0@still", "block0@moving")


def test_coverage_in_the_closed_loop_that_uses_the_calibration(tmp_path):
    """``policy="pss"``: held-out trajectories run by the method itself, with the calibration
    under test in the loop, in a folder of their own; mixing closed loops is refused."""
    from pss_drake.diagrams.calibration import calibrate

    data = tmp_path / "data"
    _save_stream(data, 90, _gamma(5))
    cal_file = save_calibration(
        tmp_path / "cal.json", calibration_from_runs(data, n_train=30, n_cal=60)
    )
    split = {"n_train": 3, "n_cal": 0, "n_test": 1, "progress": False}  # held out: 3, a ceiling
    pss = {"policy": "pss", "calibration": cal_file, "coverage": True, **split}
    # It needs the calibration and the coverage, and no re-splits.
    for wrong in ({"calibration": None}, {"coverage": False}, {"resplits": 5}):
        with pytest.raises(ValueError, match="needs a calibration file and the coverage"):
            calibrate(tmp_path / "x", **{**pss, **wrong})
    # A folder of the data policy's trajectories is not reused for it ...
    with pytest.raises(ValueError, match="policy pss_no_conformal, not pss"):
        calibrate(data, **pss)
    runs = tmp_path / "pss"
    figures = calibrate(runs, **pss)
    assert figures["coverage_policy"] == "pss" and figures["coverage"]["overall"]["n"] == 1
    assert figures["calibration"] == str(cal_file)
    assert figures["q_hat"] == load_calibration(cal_file).q_hat
    errors, classes, meta = load_trajectory(trajectory_path(runs, 3))
    assert meta["scenario"] == "ceiling" and meta["policy"] == "pss"
    assert meta["calibration"] == calibration_label(cal_file)
    assert errors.shape == object_index_set("ceiling").shape
    assert meta["episode"]["sim_time"] >= 20.0
    # ... nor is its folder for the data policy's sigma and scores ...
    with pytest.raises(ValueError, match="policy pss"):
        calibration_from_runs(runs, n_train=3, n_cal=1)
    # ... or for another calibration (the file changed since).
    raw = json.loads(cal_file.read_text())
    raw["created"]["utc"] = "another run"
    cal_file.write_text(json.dumps(raw))
    with pytest.raises(ValueError, match="calibration"):
        calibrate(runs, **pss)
