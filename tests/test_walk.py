"""The Go1 walking in a Drake Simulator, and the walk / bench commands."""

import json

import numpy as np
import pytest

from pss_drake.command_profiles import (
    BRAKE_DURATION,
    CommandProfile,
    RandomProfileConfig,
    random_profile,
    walk_profile,
)
from pss_drake.diagrams.bench_locomotion import episode_metrics
from pss_drake.diagrams.cli import main as cli
from pss_drake.diagrams.walk import build_walk_diagram, simulate_walk
from pss_drake.go1 import fallen


def _forward_and_brake() -> CommandProfile:
    return CommandProfile(
        times=np.array([0.0, 0.8, 1.8, 4.0, 4.0 + BRAKE_DURATION, 5.5]),
        velocity=np.array([[0, 0], [0, 0], [0.5, 0], [0.5, 0], [0, 0], [0, 0.0]]),
        heading=np.zeros(6),
        brakes=np.array([4.0]),
    )


@pytest.fixture(scope="module")
def forward_log(go1_scene, policy):
    profile = _forward_and_brake()
    walk = build_walk_diagram(profile, scene=go1_scene, policy=policy)
    return profile, simulate_walk(walk, profile.duration)


def test_go1_walks_forward_tracks_and_brakes(forward_log):
    profile, log = forward_log
    assert not any(fallen(p) for p in log.base_pose)
    x = log.planar_state[:, 0]
    commanded = np.trapezoid(log.command[:, 0], log.times)
    assert abs(x[-1] - commanded) < 0.2 * commanded, "walks the commanded distance"
    steady = (log.times > 3.0) & (log.times < 4.0)
    assert abs(log.planar_state[steady, 2].mean() - 0.5) < 0.08
    assert abs(log.planar_state[steady, 1]).max() < 0.15, "keeps its lane"
    metrics = episode_metrics(log, profile)
    assert metrics.brake_times.shape == (1,) and metrics.brake_times[0] < 0.8
    assert np.linalg.norm(log.planar_state[-10:, 2:4], axis=1).max() < 0.1


def test_profiles_are_bounded_and_well_formed():
    cfg = RandomProfileConfig()
    for seed in range(40):
        p = random_profile(np.random.default_rng(seed), cfg)
        assert p.duration == pytest.approx(cfg.duration)
        assert np.linalg.norm(p.velocity, axis=1).max() <= cfg.max_speed + 1e-12
        for t in p.brakes:
            before, after = p.at(t), p.at(t + BRAKE_DURATION)
            assert np.hypot(*before[:2]) >= 0.5 and np.allclose(after[:2], 0)
    walk = walk_profile()
    assert walk.velocity[:, 0].max() == pytest.approx(0.6)
    assert walk.heading[-1] == pytest.approx(np.pi / 2)


def test_steady_mask_excludes_transients():
    p = _forward_and_brake()
    t = np.array([1.0, 2.5, 3.5, 4.05, 4.5, 5.3])
    assert p.steady_mask(t, 1.0).tolist() == [False, False, True, False, False, True]


def test_walk_command_writes_its_plot(tmp_path, capsys):
    assert cli(["walk", "--no-meshcat", "--duration", "2", "--out", str(tmp_path)]) == 0
    png = tmp_path / "walk_velocity.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert str(png) in capsys.readouterr().out


def test_bench_locomotion_prints_only_json(capsys):
    assert cli(["bench", "locomotion", "--episodes", "1", "--duration", "12", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert {
        "falls",
        "tracking_rmse",
        "brake_time_median",
        "brake_time_p95",
        "realtime_factor",
        "episodes",
    } <= set(result)
    assert result["episodes"] == 1 and result["falls"] == 0
    assert result["realtime_factor"] > 0


def test_walk_command_writes_a_meshcat_replay(tmp_path, capsys):
    assert cli(["walk", "--duration", "1", "--out", str(tmp_path)]) == 0
    html = tmp_path / "walk.html"
    text = html.read_text()
    assert "set_animation" in text, "the replay carries the recorded animation"
    assert len(text) > 1_000_000, "the Go1 meshes are embedded (self-contained)"
    out = capsys.readouterr().out
    assert "localhost" in out and str(html) in out
