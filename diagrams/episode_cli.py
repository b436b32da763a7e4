"""``pss-drake episode CASE --method M``: run one episode and print its row."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pss_drake.scenarios.registry import case_by_id

from .episode import run_episode
from .methods import METHODS, build_method_episode


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("case", help="a base case id (see `pss-drake cases`)")
    parser.add_argument("--method", default="backup_cbf", choices=METHODS)
    parser.add_argument("--pose", type=int, default=0, help="pose variation 0-4")
    parser.add_argument(
        "--meshcat-html", type=Path, default=None, help="write a Meshcat replay of the episode here"
    )
    parser.add_argument(
        "--horizon",
        type=float,
        default=None,
        help="simulate this long instead of the case's horizon, s",
    )
    parser.add_argument(
        "--trace",
        type=Path,
        default=None,
        help="log time series (state, u_nom, u, margins, predictions) to this parquet file",
    )
    parser.add_argument(
        "--calibration",
        type=Path,
        default=None,
        help="a calibration file (pss-drake calibrate --out) for pss instead of the shipped one",
    )
    parser.add_argument(
        "--full",
        action="store_true",
        help="simulate the whole horizon even after the goal is reached",
    )


def main(args: argparse.Namespace) -> int:
    case = case_by_id(args.case)
    meshcat = None
    if args.meshcat_html is not None:
        from pss_drake.systems.meshcat_visualizer import start_meshcat

        meshcat = start_meshcat()
    try:
        episode = build_method_episode(
            case, args.method, pose_index=args.pose, meshcat=meshcat, calibration=args.calibration
        )
    except ValueError as error:  # a calibration for a method that takes none
        raise SystemExit(f"pss-drake episode: {error}") from None
    visualizer = episode.systems.get("visualizer")
    if visualizer is not None:
        visualizer.start_recording()
    recorder = None
    if args.trace is not None:
        from .trace import TraceRecorder

        recorder = TraceRecorder(episode)
    row = run_episode(episode, horizon=args.horizon, stop_at_goal=not args.full, on_step=recorder)
    if recorder is not None:
        print(f"wrote {recorder.save(args.trace)} ({len(recorder.rows)} samples)")
    if visualizer is not None:
        visualizer.stop_recording()
        print(f"wrote {visualizer.write_html(args.meshcat_html)} (Meshcat replay)")
    print(json.dumps(row, indent=1))
    return 0
