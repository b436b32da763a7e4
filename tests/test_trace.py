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
