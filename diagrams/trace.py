"""Per-episode diagnostics: time series sampled while an episode runs, saved as parquet and
plotted (``pss-drake episode --trace``, ``pss-drake plot``).

:class:`TraceRecorder` is an ``on_step`` callback of
:func:`~pss_drake.diagrams.episode.run_episode`: every ``period`` s of simulated time it
samples the robot's planar state, the filter's ``u_nom`` and ``u``, its margins, status and
active rows, and (PSS methods) the event predictor's active prediction and counters. One row
per sample; columns:

``t, x, y, vx, vy, speed, u_nom_x, u_nom_y, u_x, u_y, status, h_C_min, h_S_min,
h_static_min, n_rows, n_active, active_kinds, prediction_t_k, prediction_valid,
predictions_accepted, predictions_rejected, occupancy_whole, nearest``

(the filter and prediction columns are empty where the episode has no filter or
predictor), and per object of the occupancy, ``<id>_radius`` (its disk's radius now, m),
``<id>_clearance`` (the distance from the robot's centre to that disk, m: negative inside
it; the filter also keeps the robot's radius and margin off it) and, where the occupancy is
a predicted one (the PSS methods), ``<id>_class`` (the event class of its answer, under which
a calibration looks its conformal radius up). ``nearest`` names the object of least
clearance; ``occupancy_whole`` is True while the
occupancy is the whole plane (no prediction in force: the robot brakes). They answer the
usual question about a stopped robot: whose disk, of what class, holds it.
"""

from __future__ import annotations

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
        parts = episode.parts
        perception = parts.perception
        self._predictor = None if perception is None else perception.predictor
        self._station = parts.station
        self._filter = parts.safety_filter
        self._occupancy = parts.occupancy

    def _context(self, system, root):
        key = id(system)
        if key not in self._contexts:
            self._contexts[key] = system.GetMyContextFromRoot(root)
        return self._contexts[key]

    def __call__(self, root) -> None:
        t = root.get_time()
        if self.rows and t < self.rows[-1]["t"] + self.period - 1e-9:
            return
        station = self._station
        x = np.asarray(station.GetOutputPort("planar_state").Eval(self._context(station, root)))
        row = {
            "t": float(t),
            "x": float(x[0]),
            "y": float(x[1]),
            "vx": float(x[2]),
            "vy": float(x[3]),
            "speed": float(np.hypot(x[2], x[3])),
        }
        row.update(_filter_columns(self._filter, root, self._context))
        row.update(_predictor_columns(self._predictor, root, self._context))
        row.update(_occupancy_columns(self._occupancy, x[:2], root, self._context))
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
    if safety_filter is None or not safety_filter.HasOutputPort("diagnostics"):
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


def _occupancy_columns(source, position: np.ndarray, root, context_of) -> dict:
    if source is None:
        return {"occupancy_whole": False, "nearest": ""}
    from pss_drake.occupancy import disks_now

    occupancy = source.GetOutputPort("occupancy").Eval(context_of(source, root))
    if occupancy.is_whole_plane:
        return {"occupancy_whole": True, "nearest": ""}
    row: dict = {"occupancy_whole": False, "nearest": ""}
    if occupancy.n_objects == 0:
        return row
    _, radii, clearance = disks_now(occupancy, root.get_time(), position)
    for j, object_id in enumerate(occupancy.object_ids):
        row[f"{object_id}_radius"] = float(radii[j])
        row[f"{object_id}_clearance"] = float(clearance[j])
        if occupancy.classes:
            row[f"{object_id}_class"] = occupancy.classes[j]
    row["nearest"] = occupancy.object_ids[int(np.argmin(clearance))]
    return row


def plot_trace(trace, path: str | Path, title: str = "") -> Path:
    """Speed, accelerations, margins, prediction updates and (where the trace has them) each
    disk's clearance of a trace (a DataFrame)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    clearances = [c for c in trace.columns if c.endswith("_clearance")]
    rows = 5 if clearances else 4
    fig, axes = plt.subplots(rows, 1, figsize=(8.0, 2.0 * rows), sharex=True)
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
    for column in clearances:
        axes[4].plot(t, trace[column], label=column.removesuffix("_clearance"))
    if clearances:
        axes[4].axhline(0.0, color="0.4", linewidth=0.8)
        axes[4].set_ylabel("clearance [m]")
        axes[4].set_ylim(-2.0, 5.0)
    axes[-1].set_xlabel("time [s]")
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
