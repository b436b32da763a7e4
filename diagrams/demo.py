"""The ceiling-fixture demo (``pss-drake demo``): one case with ``backup_cbf`` and ``pss``.

For each method it runs the case over its whole horizon with Meshcat recording (the world,
the occupancy the filter sees as disks and its backup rollout) and samples the robot's
planar speed and the filter's braking. It writes, in ``--out``:

- ``CASE_backup_cbf.html`` and ``CASE_pss.html``: self-contained Meshcat replays;
- ``CASE_speed.png``: planar speed of both runs against time, with the braking start of each
  and the fixture's first release, full detachment and the time its debris reaches the
  route marked (the paper's ceiling-speed figure);
- ``CASE_summary.json`` (:func:`demo`), which the command prints as a two-row table.

The release times and the debris time are read from the scenario's hidden timeline (the
construction probe), for the figure only; no method sees them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pss_drake.scenarios import ceiling

from .episode import build_episode, run_episode
from .trace import TraceRecorder

DEMO_CASE = "ceiling_00"
DEMO_METHODS = ("backup_cbf", "pss")
SAMPLE_PERIOD = 0.02
"""Speed trace sampling, s."""
BRAKE_THRESHOLD = 0.1
"""The filter brakes when its acceleration opposes the motion by this much more than the
nominal's, m/s²."""
BRAKE_HOLD = 0.3
"""... for at least this long, s (a single corrected tick is not a brake)."""


@dataclass
class Trace:
    """Samples of one run: times (n,), planar speed (n,), braking (n,) bool."""

    times: list[float] = field(default_factory=list)
    speed: list[float] = field(default_factory=list)
    braking: list[bool] = field(default_factory=list)

    @staticmethod
    def from_frame(frame) -> Trace:
        """From an episode trace (:class:`~pss_drake.diagrams.trace.TraceRecorder`): the
        filter brakes where ``u_nom - u`` opposes the motion by more than
        :data:`BRAKE_THRESHOLD` (along +x while the robot is nearly still)."""
        v = frame[["vx", "vy"]].to_numpy()
        speed = np.linalg.norm(v, axis=1)
        heading = np.where(
            (speed > 0.05)[:, None], v / np.maximum(speed, 1e-12)[:, None], [1.0, 0.0]
        )
        du = frame[["u_nom_x", "u_nom_y"]].to_numpy() - frame[["u_x", "u_y"]].to_numpy()
        braking = np.nan_to_num(np.sum(du * heading, axis=1), nan=0.0) > BRAKE_THRESHOLD
        return Trace(frame["t"].tolist(), speed.tolist(), braking.tolist())

    def braking_start(self, cruise: float, hold: float = BRAKE_HOLD) -> float | None:
        """When the filter first brakes the moving robot: the first time, after the robot
        has reached half of its ``cruise`` speed, from which the filter brakes for at least
        ``hold`` s in a row (None: never)."""
        moving = False
        start = None
        for t, v, b in zip(self.times, self.speed, self.braking, strict=True):
            moving = moving or v >= 0.5 * cruise
            if not (moving and b):
                start = None
                continue
            start = t if start is None else start
            if t - start >= hold - 1e-9:
                return start
        return None


def run_traced(case, method: str, out: Path, meshcat=None) -> tuple[dict, Trace, Path | None]:
    """Run ``method`` on ``case`` over the whole horizon, recording a replay and a trace."""
    episode = build_episode(case, method, meshcat=meshcat)
    sample = TraceRecorder(episode, period=SAMPLE_PERIOD)
    visualizer = episode.visualizer
    if visualizer is not None:
        visualizer.start_recording()
    row = run_episode(episode, stop_at_goal=False, on_step=sample)
    html = None
    if visualizer is not None:
        visualizer.stop_recording()
        html = visualizer.write_html(out / f"{case.case_id}_{method}.html")
    return row, Trace.from_frame(sample.frame()), html


METHOD_COLOURS = {"backup_cbf": "tab:red", "pss": "tab:blue"}
EVENT_STYLES = {
    "first release": ("0.45", (0, (4, 2))),
    "full detachment": ("0.2", (0, (6, 2, 1, 2))),
    "debris on the route": ("black", "-."),
}
"""Colour and line style of each event mark of the speed figure."""


def plot_speed(case, traces: dict[str, Trace], marks: dict[str, float | None], path: Path) -> Path:
    """The planar speed of each run against time, with each run's braking start and the
    scene's events as vertical lines named, with their times, in the legend below the plot
    (labels on the plot itself ran into the traces)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9.0, 4.4))
    for method, trace in traces.items():
        colour = METHOD_COLOURS.get(method)
        ax.plot(trace.times, trace.speed, label=f"{method} speed", color=colour, linewidth=1.2)
        start = trace.braking_start(case.robot_speed)
        if start is not None:
            ax.axvline(
                start,
                color=colour,
                linestyle=":",
                linewidth=1.8,
                label=f"{method} brakes ({start:.2f} s)",
            )
    for label, t in marks.items():
        if t is None:
            continue
        colour, style = EVENT_STYLES.get(label, ("0.35", "--"))
        ax.axvline(t, color=colour, linestyle=style, linewidth=1.2, label=f"{label} ({t:.2f} s)")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("planar speed [m/s]")
    ax.set_title(f"{case.case_id}: planar speed of the robot, and when the fixture falls")
    ax.set_xlim(0.0, case.horizon)
    ax.set_ylim(bottom=0.0)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3, fontsize=9, frameon=False)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def summary_rows(
    rows: dict[str, dict], traces: dict[str, Trace], detached: float | None, cruise: float
):
    out = []
    for method, row in rows.items():
        start = traces[method].braking_start(cruise)
        out.append(
            {
                "method": method,
                "safe": row["safe"],
                "goal_reached": row["goal_reached"],
                "time_to_goal": row["time_to_goal"],
                "min_clearance": row["min_clearance"],
                "first_hazard_contact_time": row["first_hazard_contact_time"],
                "braking_start": start,
                "brakes_before_detachment": (
                    None if detached is None or start is None else bool(start < detached)
                ),
            }
        )
    return out


def demo(case, out: Path, replay: bool = True, say=print) -> dict:
    """Run the demo on ``case`` (a ceiling case) into ``out`` and return its summary (what
    ``CASE_summary.json`` holds); ``say`` gets a line per file written."""
    out.mkdir(parents=True, exist_ok=True)
    rows, traces = {}, {}
    for method in DEMO_METHODS:
        meshcat = None
        if replay:
            from pss_drake.systems.meshcat_visualizer import start_meshcat

            meshcat = start_meshcat()
        rows[method], traces[method], html = run_traced(case, method, out, meshcat)
        if html is not None:
            say(f"wrote {html} (Meshcat replay, {method})")
    first, second = ceiling.release_times(case)
    route = case.params.get("probe_route_time")
    marks = {"first release": first, "full detachment": second, "debris on the route": route}
    figure = plot_speed(case, traces, marks, out / f"{case.case_id}_speed.png")
    say(f"wrote {figure} (planar speed)")
    summary = {
        "case": case.case_id,
        "first_release": first,
        "full_detachment": second,
        "debris_on_route": route,
        "rows": summary_rows(rows, traces, second, case.robot_speed),
        "episodes": rows,
        "speed_figure": str(figure),
    }
    path = out / f"{case.case_id}_summary.json"
    path.write_text(json.dumps(summary, indent=1))
    say(f"wrote {path}")
    return summary
