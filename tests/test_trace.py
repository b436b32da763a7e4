"""Per-episode traces: `pss-drake episode --trace` and `pss-drake plot`."""

import pandas as pd
import pytest

from pss_drake.diagrams.cli import main


def test_episode_trace_and_plot(tmp_path, capsys):
    trace = tmp_path / "trace.parquet"
    code = main(
        ["episode", "stack_00", "--method", "backup_cbf", "--horizon", "1.5", "--trace", str(trace)]
    )
    assert code == 0
    frame = pd.read_parquet(trace)
    assert frame["t"].is_monotonic_increasing and frame["t"].iloc[-1] >= 1.45
    assert len(frame) >= 70  # every 20 ms
    for column in ("x", "vx", "u_nom_x", "u_x", "h_C_min", "status", "n_active"):
        assert column in frame
    moving = frame[frame["t"] > 1.0]
    assert (moving["status"] != "").all() and moving["u_nom_x"].notna().all()
    assert not frame["prediction_valid"].any()  # no predictor in a baseline
    assert main(["plot", str(trace)]) == 0
    assert trace.with_suffix(".png").stat().st_size > 10_000
    assert "wrote" in capsys.readouterr().out


def test_a_pss_trace_names_each_disk_its_class_and_the_nearest(tmp_path):
    """Which object's disk, looked up under which event class, is nearest the robot."""
    trace = tmp_path / "pss.parquet"
    code = main(
        ["episode", "stack_00", "--method", "pss", "--horizon", "3.1", "--trace", str(trace)]
    )
    assert code == 0
    frame = pd.read_parquet(trace)
    assert frame.loc[frame["t"] < 0.9, "occupancy_whole"].all(), "no prediction before 1 s"
    later = frame[frame["t"] > 2.5]
    assert not later["occupancy_whole"].any()
    ids = ("block0", "block1", "block2", "block3", "target", "ball")
    for object_id in ids:
        assert later[f"{object_id}_radius"].gt(0.0).all()
        assert (
            later[f"{object_id}_class"]
            .isin(["still", "moving", "unseen", "doubtful", "grounded", "lost", "away"])
            .all()
        )
    clearance = later[[f"{i}_clearance" for i in ids]].to_numpy()
    nearest = [ids[k] for k in clearance.argmin(axis=1)]
    assert later["nearest"].tolist() == nearest
    assert main(["plot", str(trace)]) == 0
    assert trace.with_suffix(".png").stat().st_size > 10_000


def test_a_baseline_trace_has_clearances_but_no_classes(tmp_path):
    trace = tmp_path / "backup.parquet"
    args = ["episode", "stack_00", "--method", "backup_cbf", "--horizon", "0.5"]
    assert main([*args, "--trace", str(trace)]) == 0
    frame = pd.read_parquet(trace)
    assert not frame["occupancy_whole"].any()
    assert any(c.endswith("_clearance") for c in frame.columns)
    assert not any(c.endswith("_class") for c in frame.columns)


def _still_trace():
    """Five samples 0.5 s apart: moving, braked on the whole plane, held by the target's
    lost disk twice, then by a block's disk of a trace without classes."""
    return pd.DataFrame(
        {
            "t": [0.0, 0.5, 1.0, 1.5, 2.0],
            "speed": [0.6, 0.0, 0.05, 0.02, 0.0],
            "occupancy_whole": [False, True, False, False, False],
            "nearest": ["target", "", "target", "target", "block0"],
            "target_class": ["moving", "", "lost", "lost", "still"],
        }
    )


def test_standstill_adds_up_still_time_by_the_disk_that_held_the_robot():
    from pss_drake.diagrams.standstill import STILL_SPEED, WHOLE_PLANE, standstill

    assert STILL_SPEED == 0.1
    trace = _still_trace()
    # A sample stands for the 0.5 s to the next; the last for none (left out).
    assert standstill(trace) == {"target:lost": 1.0, WHOLE_PLANE: 0.5}
    assert standstill(trace, after=1.2) == {"target:lost": 0.5}
    assert standstill(trace, speed_below=0.03) == {
        WHOLE_PLANE: 0.5,
        "target:lost": 0.5,
    }
    baseline = trace.drop(columns=["occupancy_whole", "nearest", "target_class"])
    assert standstill(baseline) == {"none": 1.5}
    # The block's disk, in a trace without its class, holds the robot once it stands there.
    assert standstill(pd.concat([trace, trace.tail(1).assign(t=2.5)])) == {
        "target:lost": 1.0,
        WHOLE_PLANE: 0.5,
        "block0": 0.5,
    }
    with pytest.raises(ValueError, match="no 'speed' column"):
        standstill(trace.drop(columns=["speed"]))
    with pytest.raises(ValueError, match="must not decrease"):
        standstill(trace.iloc[::-1])
    with pytest.raises(ValueError, match="speed_below"):
        standstill(trace, speed_below=0.0)


def test_standstill_command_prints_each_trace_and_the_total(tmp_path, capsys):
    import json

    first, second = tmp_path / "a.parquet", tmp_path / "b.parquet"
    _still_trace().to_parquet(first)
    _still_trace().to_parquet(second)
    assert main(["standstill", str(first), str(second), "--after", "0.2"]) == 0
    out = capsys.readouterr().out
    assert "a: still 1.5 s (target:lost 1.0 s, whole plane 0.5 s)" in out
    assert "2 trace(s), still 3.0 s after 0.2 s" in out and "target:lost 2.0 s" in out
    assert main(["standstill", str(first), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["total"] == {"target:lost": 1.0, "whole plane": 0.5}
