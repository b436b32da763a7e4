"""Per-episode traces: `pss-drake episode --trace` and `pss-drake plot`."""

import pandas as pd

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
