"""The PSS methods with the ``vlm`` and ``replay`` backends, end to end: episodes, the CLI's
``--predictor`` flags and the rows that say which backend ran.

The VLM is a tiny random-weight checkpoint built here (:mod:`tiny_vlm`), offline: its answers
are never valid JSON, so every prediction is invalid and the robot brakes where it stands.
The replay runs answers written here in the authors' convention and they are used.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from pss_drake.calibration import CalibrationSet, q_hat, save_calibration, scenario_index_set
from pss_drake.diagrams.cli import main
from pss_drake.diagrams.episode import build_episode, run_episode
from pss_drake.diagrams.methods import METHODS, Replay, Vlm, WorldModel, predictor_label
from pss_drake.predictors import ResponseRecord, read_responses
from pss_drake.scenarios.registry import SCENARIOS, case_by_id

pytest.importorskip("torch")
pytest.importorskip("transformers")

from tiny_vlm import build_checkpoint  # noqa: E402

CASE = "ceiling_03"
"""A ceiling case whose panel stays up for the first seconds (the world model lets the robot
walk meanwhile)."""
HORIZON = 4.0
"""Simulated seconds: requests at 1, 2 and 3 s (the predictor's first request is at 1 s)."""
REQUEST_TIMES = (1.0, 2.0, 3.0)
MAX_NEW_TOKENS = 8
"""Enough for a random model to produce text that is not an answer, quickly."""
STANDS_STILL = 0.1
"""How far a braking robot may drift from its start in the horizon, m (the world model's pss
walks about a metre in it)."""
WALKS = 0.3
"""How far a robot whose answers are accepted walks at least in the horizon, m."""


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return build_checkpoint(tmp_path_factory.mktemp("tiny_vlm"))


def _calibration() -> CalibrationSet:
    """A small in-memory calibration of every scenario (the margin is not under test)."""
    parts = {s: scenario_index_set(s) for s in SCENARIOS}
    scores = np.linspace(0.0, 2.0, 100)
    return CalibrationSet(
        index_sets=parts,
        sigma={s: np.full(ix.shape, 0.05) for s, ix in parts.items()},
        scores={"ceiling": scores, "stack": np.array([]), "dominoes": np.array([])},
        q_hat=q_hat(scores),
        delta=0.05,
        n_train={s: 1 for s in parts},
    )


def _with(name: str, predictor) -> object:
    spec = METHODS[name]
    return replace(spec, occupancy=replace(spec.occupancy, predictor=predictor))


def _run(spec) -> tuple[dict, float]:
    """The row of a short episode of ``spec`` on :data:`CASE` and how far the robot got from
    its start, m."""
    episode = build_episode(case_by_id(CASE), spec)
    final = {}

    def read_state(root) -> None:
        station = episode.parts.station
        final["x"] = station.GetOutputPort("planar_state").Eval(station.GetMyContextFromRoot(root))

    row = run_episode(episode, horizon=HORIZON, stop_at_goal=False, on_finish=read_state)
    moved = float(np.hypot(*(np.asarray(final["x"][:2]) - np.asarray(episode.pose.xy))))
    return row, moved


def _ceiling_log(path, extra=None, *, valid: bool = True) -> None:
    """Valid ceiling answers at :data:`REQUEST_TIMES` in the authors' convention: the panel
    is secure and stays up (``supported``, no release), then a release is expected late
    (``free_fall`` with an interval, the panel up until then). ``valid`` False: answers that
    are not JSON instead."""
    events = [
        {"attachment_state": "secure", "evolution": "supported", "release_interval_s": None},
        {"attachment_state": "secure", "evolution": "supported", "release_interval_s": None},
        {"attachment_state": "loose", "evolution": "free_fall", "release_interval_s": [7.0, 8.0]},
    ]
    with open(path, "w", encoding="utf-8") as stream:
        for t_k, event in zip(REQUEST_TIMES, events, strict=True):
            answer = json.dumps({"id": "panel", **event, "motion": "hangs from the ceiling"})
            if not valid:
                answer = "The panel will probably stay up."
            record = ResponseRecord(
                t_k, "ceiling", ("The panel hangs as mounted.", answer), extra=extra or {}
            )
            stream.write(record.to_json() + "\n")


# --- the method specs --------------------------------------------------------------------


def test_vlm_episode_with_random_weights_brakes_and_counts_invalid_answers(checkpoint, tmp_path):
    log = tmp_path / "responses.jsonl"
    vlm = Vlm(str(checkpoint), max_new_tokens=MAX_NEW_TOKENS, log=str(log))
    spec = _with("pss", vlm).with_calibration(_calibration())

    row, moved = _run(spec)

    assert row["method"] == "pss" and row["predictor"] == f"vlm:{checkpoint}"
    assert row["predictions"] == {
        "requested": len(REQUEST_TIMES),
        "accepted": 0,
        "rejected": len(REQUEST_TIMES),
        "overtime": 0,
        "busy": 0,
    }
    assert row["safe"] and not row["hazard_contact"] and not row["fixed_obstacle_contact"]
    assert moved < STANDS_STILL, f"a robot without a valid prediction moved {moved:.2f} m"
    records = read_responses(log)
    assert [r.t_k for r in records] == list(REQUEST_TIMES)
    assert all(r.valid is False and len(r.responses) == 2 for r in records)
    assert {r.extra["episode"] for r in records} == {f"{CASE}_p0"}
    assert {r.extra["method"] for r in records} == {"pss"}


def test_replayed_answers_in_the_authors_convention_are_used(tmp_path):
    log = tmp_path / "answers.jsonl"
    _ceiling_log(log)

    row, moved = _run(_with("pss_no_conformal", Replay(str(log))))

    assert row["predictor"] == f"replay:{log}"
    assert row["predictions"]["accepted"] == len(REQUEST_TIMES)
    assert row["predictions"]["rejected"] == 0
    assert row["safe"] and moved > WALKS, f"the robot moved {moved:.2f} m"


def test_replay_selects_the_episode_records_of_a_benchmark_log(tmp_path):
    log = tmp_path / "benchmark.jsonl"
    other = {"episode": "ceiling_00_p1", "seed": 1, "method": "pss_no_conformal"}
    _ceiling_log(log, other, valid=False)
    mine = {"episode": f"{CASE}_p0", "seed": case_by_id(CASE).seed, "method": "pss_no_conformal"}
    text = log.read_text()
    _ceiling_log(log, mine)
    log.write_text(text + log.read_text())  # another episode's records first, then this one's

    row, _ = _run(_with("pss_no_conformal", Replay(str(log))))

    assert row["predictions"]["accepted"] == len(REQUEST_TIMES)
    assert row["predictions"]["rejected"] == 0


def test_rows_name_their_backend():
    assert predictor_label(METHODS["pss"].occupancy.predictor) == "world_model"
    assert predictor_label(METHODS["pss_oracle"].occupancy.predictor) == "oracle"
    assert predictor_label(Vlm("/models/x")) == "vlm:/models/x"
    assert predictor_label(Replay("a.jsonl")) == "replay:a.jsonl"
    assert predictor_label(WorldModel()) == "world_model" and predictor_label(None) is None


# --- the command line --------------------------------------------------------------------


def test_the_predictor_replaces_only_the_unprivileged_backends():
    from pss_drake.diagrams.cli import shipped_calibration_note, with_predictor

    vlm = Vlm("/models/x")
    names = ("pss", "pss_no_conformal", "pss_oracle", "backup_cbf")
    specs = dict(zip(names, with_predictor([METHODS[n] for n in names], vlm), strict=True))
    assert specs["pss"].occupancy.predictor == vlm
    assert specs["pss_no_conformal"].occupancy.predictor == vlm
    assert specs["pss"].calibrated and not specs["pss_no_conformal"].calibrated
    assert specs["pss_oracle"] == METHODS["pss_oracle"]
    assert specs["backup_cbf"] == METHODS["backup_cbf"]
    note = shipped_calibration_note(list(specs.values()), vlm, None)
    assert note.startswith("note: pss use(s) the shipped calibration, made from world-model")
    assert shipped_calibration_note(list(specs.values()), vlm, "mine.json") is None
    assert shipped_calibration_note([METHODS["pss"]], None, None) is None


def test_cli_episode_runs_pss_with_the_vlm(checkpoint, tmp_path, capsys):
    calibration = save_calibration(tmp_path / "calibration.json", _calibration())
    log = tmp_path / "responses.jsonl"
    argv = ["episode", CASE, "--method", "pss", "--predictor", "vlm"]
    argv += ["--checkpoint", str(checkpoint), "--max-new-tokens", str(MAX_NEW_TOKENS)]
    argv += ["--responses", str(log), "--calibration", str(calibration)]
    argv += ["--horizon", "2.5", "--json"]

    assert main(argv) == 0

    row = json.loads(capsys.readouterr().out)
    assert row["method"] == "pss" and row["predictor"] == f"vlm:{checkpoint}"
    assert row["predictions"]["requested"] == 2 and row["predictions"]["accepted"] == 0
    assert row["safe"]
    assert [r.valid for r in read_responses(log)] == [False, False]


def test_cli_episode_replays_a_log(tmp_path, capsys):
    log = tmp_path / "answers.jsonl"
    _ceiling_log(log)
    argv = ["episode", CASE, "--method", "pss_no_conformal", "--predictor", "replay"]
    argv += ["--responses", str(log), "--horizon", str(HORIZON), "--json"]

    assert main(argv) == 0

    row = json.loads(capsys.readouterr().out)
    assert row["predictor"] == f"replay:{log}"
    assert row["predictions"]["accepted"] == len(REQUEST_TIMES)


@pytest.mark.parametrize("command", ["episode", "benchmark", "calibrate"])
def test_cli_refuses_a_missing_checkpoint_folder_in_one_line(command, tmp_path, capsys):
    missing = tmp_path / "Code-as-World-VL-9B"
    argv = {
        "episode": ["episode", CASE, "--method", "pss"],
        "benchmark": ["benchmark", "--methods", "pss", "--out", str(tmp_path / "out")],
        "calibrate": ["calibrate", "--dir", str(tmp_path / "cal")],
    }[command]

    assert main([*argv, "--predictor", "vlm", "--checkpoint", str(missing)]) == 2

    err = capsys.readouterr().err.strip()
    assert "\n" not in err and str(missing) in err and "does not exist" in err
    assert not (tmp_path / "out" / "results.jsonl").exists()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--method", "pss", "--predictor", "vlm"], "needs --checkpoint DIR"),
        (["--method", "pss", "--predictor", "replay"], "needs --responses FILE"),
        (["--method", "pss", "--checkpoint", "x"], "--checkpoint does not go with"),
        (["--method", "backup_cbf", "--predictor", "replay", "--responses", "LOG"], "no predictor"),
        (["--method", "pss", "--predictor", "replay", "--responses", "nowhere"], "does not exist"),
    ],
)
def test_cli_refuses_predictor_flags_that_do_not_fit(extra, message, tmp_path, capsys):
    log = tmp_path / "answers.jsonl"
    _ceiling_log(log)
    extra = [str(log) if a == "LOG" else a for a in extra]

    assert main(["episode", CASE, *extra]) == 2

    assert message in capsys.readouterr().err


def test_benchmark_refuses_a_folder_of_another_backend(checkpoint, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    row = {"case_id": f"{CASE}_p0", "method": "pss_no_conformal", "seed": case_by_id(CASE).seed}
    (out / "results.jsonl").write_text(json.dumps({**row, "error": None}) + "\n")  # world model
    argv = [
        "benchmark",
        "--methods",
        "pss_no_conformal",
        "--cases",
        CASE,
        "--poses",
        "1",
        "--out",
        str(out),
    ]
    argv += ["--predictor", "vlm", "--checkpoint", str(checkpoint)]

    assert main(argv) == 2

    err = capsys.readouterr().err
    assert "another predictor" in err and "world_model" in err and f"vlm:{checkpoint}" in err


# --- calibration trajectories ------------------------------------------------------------


def test_calibration_trajectories_ask_the_chosen_backend_and_a_folder_keeps_one(tmp_path):
    from pss_drake.calibration.trajectories import TrajectorySpec, trajectory_case
    from pss_drake.diagrams.calibration import generate, trajectory_method
    from pss_drake.diagrams.methods import Recorded

    log = tmp_path / "answers.jsonl"
    _ceiling_log(log)
    replay = Replay(str(log))
    spec = TrajectorySpec(0)
    assert trajectory_case(spec).scenario == "ceiling"
    assert trajectory_method(spec).occupancy.predictor == Recorded(WorldModel())
    assert trajectory_method(spec, replay).occupancy.predictor == Recorded(replay)

    [meta] = generate(tmp_path / "runs", [0], workers=1, predictor=replay, progress=False)

    assert meta["error"] is None and meta["predictor"] == f"replay:{log}"
    requests = len(meta["latencies"])
    assert requests > len(REQUEST_TIMES)
    assert meta["invalid"] == requests - len(REQUEST_TIMES)  # the log's answers, then none left
    with pytest.raises(ValueError, match="was run with predictor replay:"):
        generate(tmp_path / "runs", [0], workers=1, progress=False)  # the world model
