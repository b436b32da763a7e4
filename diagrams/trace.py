"""Per-episode diagnostics: time series sampled while an episode runs, saved as parquet, and
``pss-drake plot TRACE``.

:class:`TraceRecorder` is an ``on_step`` callback of
:func:`~pss_drake.diagrams.episode.run_episode`: every ``period`` s of simulated time it
samples the robot's planar state, the filter's ``u_nom`` and ``u``, its margins, status and
active rows, and (PSS methods) the event predictor's active prediction and counters. One row
per sample; columns:

``t, x, y, vx, vy, speed, u_nom_x, u_nom_y, u_x, u_y, status, h_C_min, h_S_min,
h_static_min, n_rows, n_active, active_kinds, prediction_t_k, prediction_valid,
predictions_accepted, predictions_rejected``

(the filter and prediction columns are empty where the episode has no filter or
predictor).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

TRACE_PERIOD = 0.02
"""Sampling period of a trace, s (the control rate)."""


class TraceRecorder:
    """Samples an episode's signals (see the module docstring); ``rows`` holds them."""

    def __init__(self, episode, period: float = TRACE_PERIOD) -> None:
        self.episode = episode
        self.period = period
        self.rows: list[dict] = []
        self._contexts: dict = {}
        try:
            self._predictor = episode.diagram.GetSubsystemByName("event_predictor")
        except RuntimeError:
            self._predictor = None

    def _context(self, system, root):
        key = id(system)
        if key not in self._contexts:
            self._contexts[key] = system.GetMyContextFromRoot(root)
        return self._contexts[key]

    def __call__(self, root) -> None:
        t = root.get_time()
        if self.rows and t < self.rows[-1]["t"] + self.period - 1e-9:
            return
        plant = self.episode.go1.plant
        x = np.asarray(plant.GetOutputPort("planar_state").Eval(self._context(plant, root)))
        row = {
            "t": float(t),
            "x": float(x[0]),
            "y": float(x[1]),
            "vx": float(x[2]),
            "vy": float(x[3]),
            "speed": float(np.hypot(x[2], x[3])),
        }
        row.update(_filter_columns(self.episode.safety_filter, root, self._context))
        row.update(_predictor_columns(self._predictor, root, self._context))
        self.rows.append(row)

    def frame(self):
        import pandas as pd

        return pd.DataFrame(self.rows)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.frame().to_parquet(path, index=False)
        return path


def _filter_columns(safety_filter, root, context_of) -> dict:
    empty = {
        "u_nom_x": np.nan,
        "u_nom_y": np.nan,
        "u_x": np.nan,
        "u_y": np.nan,
        "status": "",
        "h_C_min": np.nan,
        "h_S_min": np.nan,
        "h_static_min": np.nan,
        "n_rows": -1,
        "n_active": -1,
        "active_kinds": "",
    }
    if safety_filter is None:
        return empty
    result = safety_filter.GetOutputPort("diagnostics").Eval(context_of(safety_filter, root))
    if not hasattr(result, "u_nom"):
        return empty
    return {
        "u_nom_x": float(result.u_nom[0]),
        "u_nom_y": float(result.u_nom[1]),
        "u_x": float(result.u[0]),
        "u_y": float(result.u[1]),
        "status": str(getattr(result.status, "name", result.status)),
        "h_C_min": float(result.h_C_min),
        "h_S_min": float(result.h_S_min),
        "h_static_min": float(result.h_static_min),
        "n_rows": int(result.n_rows),
        "n_active": int(np.size(result.active_rows)),
        "active_kinds": ",".join(str(k) for k in np.asarray(result.active_kinds).tolist()),
    }


def _predictor_columns(predictor, root, context_of) -> dict:
    if predictor is None:
        return {
            "prediction_t_k": np.nan,
            "prediction_valid": False,
            "predictions_accepted": -1,
            "predictions_rejected": -1,
        }
    memory = predictor.memory(context_of(predictor, root))
    return {
        "prediction_t_k": float(memory.active.t_k),
        "prediction_valid": bool(memory.active.valid),
        "predictions_accepted": int(memory.accepted),
        "predictions_rejected": int(memory.rejected),
    }


def plot_trace(trace, path: str | Path, title: str = "") -> Path:
    """Speed, accelerations, margins and prediction updates of a trace (a DataFrame)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 1, figsize=(8.0, 8.0), sharex=True)
    t = trace["t"]
    axes[0].plot(t, trace["speed"], label="planar speed")
    axes[0].set_ylabel("m/s")
    axes[1].plot(t, trace["u_nom_x"], label="u_nom x", linestyle="--")
    axes[1].plot(t, trace["u_x"], label="u x")
    axes[1].plot(t, trace["u_y"], label="u y")
    axes[1].set_ylabel("m/s²")
    for column in ("h_C_min", "h_S_min", "h_static_min"):
        values = np.where(np.isfinite(trace[column]), trace[column], np.nan)
        axes[2].plot(t, values, label=column)
    axes[2].axhline(0.0, color="0.4", linewidth=0.8)
    axes[2].set_ylabel("margin [m]")
    axes[2].set_ylim(-1.0, 5.0)
    axes[3].plot(t, trace["n_active"], label="active rows")
    if np.any(trace["predictions_accepted"] >= 0):
        axes[3].plot(t, trace["predictions_accepted"], label="predictions accepted")
        axes[3].plot(t, trace["predictions_rejected"], label="predictions rejected")
    axes[3].set_xlabel("time [s]")
    for ax in axes:
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    if title:
        axes[0].set_title(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("trace", type=Path, help="a trace written by `pss-drake episode --trace`")
    parser.add_argument("--out", type=Path, default=None, help="figure (default: TRACE.png)")


def main(args: argparse.Namespace) -> int:
    import pandas as pd

    trace = pd.read_parquet(args.trace)
    out = args.out or args.trace.with_suffix(".png")
    print(f"wrote {plot_trace(trace, out, title=args.trace.stem)}")
    return 0
