"""The in-loop calibration (``pss-drake calibrate``'s default): rounds run by ``pss`` with the
previous round's file in the loop, stopped by the rule fixed in advance, resumable, the last
file shipped byte for byte, held-out coverage in the same loop. The episodes are replaced by
synthetic trajectories whose error scale depends on the closed loop, so the rounds' logic is
seen in seconds (the closed loop with real episodes: test_calibration_trajectories.py)."""

import json
import math

import numpy as np
import pytest

from pss_drake.calibration.files import load_calibration, same_calibration
from pss_drake.calibration.index_set import object_index_set
from pss_drake.calibration.trajectories import (
    DATA_POLICY,
    TrajectorySpec,
    load_trajectory,
    save_trajectory,
    trajectory_path,
)
from pss_drake.diagrams import calibration as calibration_module
from pss_drake.diagrams.calibration import calibrate_in_loop, margins, q_hat_change, theory_band

SIZES = {"n_train": 30, "n_cal": 300, "n_test": 60, "progress": False}


def _fake_generate(scale_of, calls):
    """A stand-in for running episodes: trajectory ``i`` of the closed loop (policy,
    calibration file) gets gamma errors of (shape, scale) ``scale_of(policy, folder name)``;
    every call is logged in ``calls``. A score is an error over sigma, so only the shape
    moves q_hat."""

    def generate(directory, indices, *, seed0, workers, policy, calibration, progress, predictor):
        calls.append((directory.name, policy, None if calibration is None else str(calibration)))
        label = None if calibration is None else str(calibration)
        for i in indices:
            if trajectory_path(directory, i).exists():
                continue
            spec = TrajectorySpec(i, seed0, policy, label)
            layout = object_index_set(spec.scenario)
            rng = np.random.default_rng(i)
            scale = scale_of(policy, directory.name)
            meta = {
                "index": i,
                "seed": spec.seed,
                "scenario": spec.scenario,
                "latencies": [0.01],
                "invalid": 0,
                "first_hazard_contact_time": None,
                "episode": {
                    "max_route_offset": 0.1 * (i % 30),
                    "safe": policy == "pss" or i % 2 == 0,
                    "goal_reached": i % 5 == 0,
                },
                **spec.closed_loop(),
            }
            shape, size = scale
            errors = rng.gamma(shape, size, size=layout.shape)
            save_trajectory(directory, errors, meta, np.zeros(layout.shape[:2], dtype=np.int8))
        return []

    return generate


def test_rounds_stop_once_q_hat_settles_and_the_last_file_ships(tmp_path, monkeypatch):
    """pss's loop has a heavier tail than the data policy's (gamma shape 1 against 8):
    round 1 moves q_hat a lot, round 2 (pss again) little: it stops there, ships file 3."""
    calls = []
    scale = lambda policy, folder: (8.0, 0.1) if policy == DATA_POLICY else (1.0, 0.5)  # noqa: E731
    monkeypatch.setattr(calibration_module, "generate", _fake_generate(scale, calls))
    out = tmp_path / "shipped.json"
    figures = calibrate_in_loop(tmp_path / "runs", out=out, rounds=3, tolerance=0.2, **SIZES)
    runs = tmp_path / "runs"
    assert [c[:2] for c in calls] == [
        ("round0", DATA_POLICY),
        ("round1", "pss"),
        ("round2", "pss"),
        ("held_out", "pss"),
    ]
    # Each in-loop round ran with the file the round before made.
    assert calls[1][2] == str(runs / "calibration1.json")
    assert calls[2][2] == str(runs / "calibration2.json")
    assert calls[3][2] == str(runs / "calibration3.json")
    assert not (runs / "calibration4.json").exists()
    assert out.read_bytes() == (runs / "calibration3.json").read_bytes()
    shipped = load_calibration(out)
    fp = shipped.settings["fixed_point"]
    assert fp["converged"] and fp["stopped"] and fp["round"] == 2 and fp["rounds_max"] == 3
    changes = [h["change"] for h in fp["history"]]
    assert changes[0] is None and changes[1] > 0.2 > changes[2], changes
    assert shipped.settings["data_policy"] == "pss"
    # The file names the closed loop it was made in: pss with file 2 (path@digest).
    label = shipped.settings["in_loop_calibration"]
    assert same_calibration(label, f"x@{_digest(runs / 'calibration2.json')}")
    assert shipped.settings["first_index"] == 2 * 330
    # Fresh cases every round: round r holds indices 330 r ... 330 (r + 1) - 1; the held-out
    # trajectories follow the last round's and ran with the shipped file.
    assert trajectory_path(runs / "round2", 660).exists()
    _, _, meta = load_trajectory(trajectory_path(runs / "held_out", 990))
    assert meta["policy"] == "pss" and same_calibration(meta["calibration"], f"x@{_digest(out)}")
    assert figures["coverage"]["overall"]["n"] == 60
    assert figures["fixed_point"]["converged"]
    # Offsets 0 ... 2.9 m, each twice: a body of radius 0.403 m is out of the 3 m band from
    # 2.6 m on.
    assert figures["held_out_left_workspace"] == {"n": 60, "left": 2 * 4}
    assert set(figures["held_out_q_hat"]) == {"ceiling", "stack", "dominoes"}
    # Each file's coverage of the round it was in the loop of: file 1 (the data policy's
    # light tail) covers few of pss's heavy-tailed round 1, file 2 most of round 2.
    rounds = figures["rounds_coverage"]
    assert list(rounds) == ["calibration1", "calibration2"]
    assert rounds["calibration1"]["overall"]["n"] == 330 == rounds["calibration2"]["overall"]["n"]
    assert (
        rounds["calibration1"]["overall"]["rate"] < 0.8 < rounds["calibration2"]["overall"]["rate"]
    )
    # How each round's episodes went (the data policy's robot struck in half of them here).
    episodes = figures["rounds_episodes"]
    assert episodes["round0"]["ceiling"] == {"n": 110, "safe": 55, "goal": 22}  # i = 0, 15, ...
    assert episodes["round1"]["stack"]["safe"] == episodes["round1"]["stack"]["n"] == 110
    assert sum(v["n"] for v in figures["held_out_episodes"].values()) == 60


def _digest(path):
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()[:12]


def test_rounds_that_do_not_settle_stop_at_the_limit_and_say_so(tmp_path, monkeypatch):
    calls = []
    # Every round's loop has a heavier tail than the one before.
    scale = lambda policy, folder: (4.0 / 4 ** int(folder.removeprefix("round")), 0.1)  # noqa: E731
    monkeypatch.setattr(calibration_module, "generate", _fake_generate(scale, calls))
    figures = calibrate_in_loop(tmp_path, rounds=2, coverage=False, **SIZES)
    assert [c[0] for c in calls] == ["round0", "round1", "round2"]
    fp = load_calibration(tmp_path / "calibration.json").settings["fixed_point"]
    assert fp["stopped"] and not fp["converged"] and fp["round"] == 2
    assert "coverage" not in figures and not figures["fixed_point"]["converged"]


def test_an_interrupted_calibration_resumes_without_remaking_a_round(tmp_path, monkeypatch):
    calls = []
    scale = lambda policy, folder: (2.0, 0.3)  # noqa: E731
    monkeypatch.setattr(calibration_module, "generate", _fake_generate(scale, calls))
    first = calibrate_in_loop(tmp_path, rounds=2, resplits=20, **SIZES)
    assert len(calls) == 3 and first["fixed_point"]["converged"]  # after round 1
    made = {p.name: p.read_bytes() for p in tmp_path.glob("calibration*.json")}
    # Interrupted during the held-out trajectories: some are gone.
    for path in sorted((tmp_path / "held_out" / "trajectories").glob("*.npz"))[-40:]:
        path.unlink()
    again = calibrate_in_loop(tmp_path, rounds=2, resplits=20, **SIZES)
    # The round files are kept as they were (the held-out trajectories' closed loop names
    # the last one's contents), and the figures are the same.
    assert {p.name: p.read_bytes() for p in tmp_path.glob("calibration*.json")} == made
    assert again["coverage"] == first["coverage"]
    assert again["resplit_coverage"] == first["resplit_coverage"]
    # A run with other settings does not resume from this folder's rounds.
    with pytest.raises(ValueError, match="other settings .*tolerance 0.25, not 0.3"):
        calibrate_in_loop(tmp_path, rounds=2, tolerance=0.3, **SIZES)
    with pytest.raises(ValueError, match="n_cal 300, not 270"):
        calibrate_in_loop(tmp_path, rounds=2, **{**SIZES, "n_cal": 270})
    lo, hi = again["resplit_coverage"]["theory"]
    assert lo == pytest.approx(0.95) and hi == pytest.approx(0.95 + 1 / 101)


def test_settings_that_do_not_fit_together_are_refused(tmp_path):
    with pytest.raises(ValueError, match="at least one round"):
        calibrate_in_loop(tmp_path, rounds=0)
    with pytest.raises(ValueError, match="tolerance"):
        calibrate_in_loop(tmp_path, tolerance=1.5)
    with pytest.raises(ValueError, match="re-splits need"):
        calibrate_in_loop(tmp_path, coverage=False, resplits=10)


def test_q_hat_change_is_relative_and_infinite_only_for_one_infinite_q_hat():
    class Made:
        def __init__(self, **q):
            self.parts, self._q = tuple(q), q
            self.sigma = {k: np.array([[[0.1]], [[0.2]], [[0.5]]]) for k in q}

        def part_q_hat(self, k):
            return self._q[k]

    assert q_hat_change(Made(a=2.0, b=1.0), Made(a=2.2, b=0.95)) == pytest.approx(0.1)
    assert q_hat_change(Made(a=math.inf), Made(a=math.inf)) == 0.0
    assert q_hat_change(Made(a=1.0), Made(a=math.inf)) == math.inf
    # The margin a round records: q_hat times its median row's sigma.
    assert margins(Made(a=2.0, b=1.0)) == pytest.approx({"a": 0.4, "b": 0.2})


def test_theory_band_uses_the_scores_each_q_hat_is_ranked_among():
    class Made:
        delta, quantile = 0.05, "per_scenario"
        scores = {"a": np.zeros(99), "b": np.zeros(199)}

    assert theory_band(Made()) == pytest.approx([0.95, 0.96])
    Made.quantile = "joint"
    assert theory_band(Made()) == pytest.approx([0.95, 0.95 + 1 / 299])


def test_the_cli_calibrates_in_the_deployed_loop_by_default(tmp_path, monkeypatch, capsys):
    from pss_drake.diagrams.cli import main

    calls = []
    scale = lambda policy, folder: (2.0, 0.3)  # noqa: E731
    monkeypatch.setattr(calibration_module, "generate", _fake_generate(scale, calls))
    args = ["calibrate", "--dir", str(tmp_path), "--n-train", "30", "--n-cal", "300"]
    assert main([*args, "--n-test", "30", "--coverage", "--resplits", "10", "--json"]) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["data_policy"] == "pss" and figures["fixed_point"]["converged"]
    assert figures["coverage"]["overall"]["n"] == 30
    assert [c[0] for c in calls] == ["round0", "round1", "held_out"]
    assert main([*args, "--n-test", "30", "--coverage"]) == 0
    text = capsys.readouterr().out
    assert "round 1 (pss)" in text and "fixed point: converged after round 1" in text
    assert "trajectories run by pss" in text
    # --policy is for checking a file; the deployed loop runs pss itself.
    assert main([*args, "--policy", "pss"]) == 2
