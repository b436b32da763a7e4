"""``pss-drake demo``: the ceiling-fixture case with ``backup_cbf`` and ``pss``.

For each method it runs the case over its whole horizon with Meshcat recording (the world,
the occupancy the filter sees as disks and its backup rollout) and samples the robot's
planar speed and the filter's braking. It writes, in ``--out``:

- ``CASE_backup_cbf.html`` and ``CASE_pss.html``: self-contained Meshcat replays;
- ``CASE_speed.png``: planar speed of both runs against time, with the braking start of each
  and the fixture's first release, full detachment and the time its debris reaches the
  route marked (the paper's ceiling-speed figure);
- ``CASE_summary.json`` and a two-row table on stdout.

The release times and the debris time are read from the scenario's hidden timeline (the
construction probe), for the figure only; no method sees them.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pss_drake.scenarios import ceiling
from pss_drake.scenarios.registry import case_by_id

from .episode import run_episode
from .methods import build_method_episode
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
    episode = build_method_episode(case, method, meshcat=meshcat)
    sample = TraceRecorder(episode, period=SAMPLE_PERIOD)
    visualizer = episode.systems.get("visualizer")
    if visualizer is not None:
        visualizer.start_recording()
    row = run_episode(episode, stop_at_goal=False, on_step=sample)
    html = None
    if visualizer is not None:
        visualizer.stop_recording()
        html = visualizer.write_html(out / f"{case.case_id}_{method}.html")
    return row, Trace.from_frame(sample.frame()), html


def plot_speed(case, traces: dict[str, Trace], marks: dict[str, float | None], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8.0, 3.6))
    colours = {"backup_cbf": "tab:red", "pss": "tab:blue"}
    for method, trace in traces.items():
        colour = colours.get(method)
        ax.plot(trace.times, trace.speed, label=method, color=colour)
        start = trace.braking_start(case.robot_speed)
        if start is not None:
            ax.axvline(start, color=colour, linestyle=":", linewidth=1.4)
            ax.annotate(
                f"{method} brakes",
                (start, 0.98),
                xycoords=("data", "axes fraction"),
                color=colour,
                fontsize=8,
                rotation=90,
                ha="right",
                va="top",
            )
    for label, t in marks.items():
        if t is None:
            continue
        ax.axvline(t, color="0.35", linestyle="--", linewidth=1.0)
        ax.annotate(
            label,
            (t, 0.02),
            xycoords=("data", "axes fraction"),
            color="0.25",
            fontsize=8,
            rotation=90,
            ha="left",
            va="bottom",
        )
    ax.set_xlabel("time [s]")
    ax.set_ylabel("planar speed [m/s]")
    ax.set_title(f"{case.case_id}: planar speed")
    ax.legend(loc="upper right")
    ax.set_xlim(0.0, case.horizon)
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


def _fmt(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.2f}"
    return str(value)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--case", default=DEMO_CASE, help="a ceiling case (default ceiling_00)")
    parser.add_argument("--out", type=Path, default=Path("out/demo"))
    parser.add_argument(
        "--no-replay", action="store_true", help="skip the Meshcat replays (faster)"
    )


def main(args: argparse.Namespace) -> int:
    case = case_by_id(args.case)
    if case.scenario != "ceiling":
        raise SystemExit(f"the demo shows a ceiling-fixture case, got {case.case_id}")
    args.out.mkdir(parents=True, exist_ok=True)
    rows, traces = {}, {}
    for method in DEMO_METHODS:
        meshcat = None
        if not args.no_replay:
            from pss_drake.systems.meshcat_visualizer import start_meshcat

            meshcat = start_meshcat()
        rows[method], traces[method], html = run_traced(case, method, args.out, meshcat)
        if html is not None:
            print(f"wrote {html} (Meshcat replay, {method})")
    first, second = ceiling.release_times(case)
    route = case.params.get("probe_route_time")
    marks = {"first release": first, "full detachment": second, "debris on the route": route}
    figure = plot_speed(case, traces, marks, args.out / f"{case.case_id}_speed.png")
    print(f"wrote {figure} (planar speed)")
    table = summary_rows(rows, traces, second, case.robot_speed)
    summary = {
        "case": case.case_id,
        "first_release": first,
        "full_detachment": second,
        "debris_on_route": route,
        "rows": table,
        "episodes": rows,
    }
    path = args.out / f"{case.case_id}_summary.json"
    path.write_text(json.dumps(summary, indent=1))
    print(f"wrote {path}")
    print(
        f"{case.case_id}: first release {_fmt(first)} s, full detachment {_fmt(second)} s, "
        f"debris on the route {_fmt(route)} s"
    )
    columns = ("method", "safe", "goal_reached", "time_to_goal", "braking_start")
    columns += ("brakes_before_detachment", "min_clearance")
    print(" | ".join(columns))
    for r in table:
        print(" | ".join(_fmt(r[c]) for c in columns))
    return 0
