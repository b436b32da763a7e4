"""``pss-drake episode CASE --method M``: run one episode and print its row.

``--predictor vlm --checkpoint DIR`` runs ``pss`` or ``pss_no_conformal`` with the paper's
VLM from a local checkpoint folder (offline), e.g.
``pss-drake episode ceiling_03 --method pss --predictor vlm --checkpoint
~/models/Code-as-World-VL-9B --responses out/ceiling_03.jsonl``; ``--predictor replay
--responses FILE`` runs it again from the logged answers, without the model.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from . import (
    CliError,
    add_json,
    add_predictor,
    emit,
    positive_float,
    predictor_spec,
    say,
    shipped_calibration_note,
    with_predictor,
)

POSES = 5
"""Pose variations per base case (``--pose`` takes 0 … 4)."""


def known_case(case_id: str):
    """The committed base case ``case_id``; :class:`CliError` listing the known ids."""
    from pss_drake.scenarios.registry import case_by_id

    try:
        return case_by_id(case_id)
    except KeyError as error:
        raise CliError(error.args[0]) from None


def pose_index(text: str) -> int:
    """An argparse type: a pose variation 0 … 4."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if not 0 <= value < POSES:
        raise argparse.ArgumentTypeError(f"must be 0 to {POSES - 1}, got {value}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pss_drake.diagrams.methods import METHODS

    parser.add_argument("case", help="a base case id (see `pss-drake cases`)")
    parser.add_argument("--method", default="backup_cbf", choices=list(METHODS))
    parser.add_argument("--pose", type=pose_index, default=0, help="pose variation 0-4")
    parser.add_argument(
        "--meshcat-html", type=Path, default=None, help="write a Meshcat replay of the episode here"
    )
    parser.add_argument(
        "--horizon",
        type=positive_float,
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
    add_predictor(parser)
    add_json(parser)


def _row_text(row: dict) -> str:
    keys = ("safe", "hazard_contact", "fixed_obstacle_contact", "goal_reached", "time_to_goal")
    keys += ("min_clearance", "first_hazard_contact_time", "sim_time", "realtime_factor")
    keys += ("predictions",) if "predictions" in row else ()
    width = max(map(len, keys))
    notes = [f"{k} {row[k]}" for k in ("predictor", "calibration") if row.get(k)]
    head = f"{row['case_id']} {row['method']}" + (f" ({', '.join(notes)})" if notes else "")
    return "\n".join([head] + [f"  {k:<{width}} {row.get(k)}" for k in keys])


def main(args: argparse.Namespace) -> int:
    from pss_drake.calibration import calibration_file
    from pss_drake.diagrams.episode import build_episode, run_episode
    from pss_drake.diagrams.methods import METHODS
    from pss_drake.predictors.vlm import CheckpointError

    case = known_case(args.case)
    predictor = predictor_spec(args)
    [spec] = with_predictor([METHODS[args.method]], predictor)
    note = shipped_calibration_note([spec], predictor, args.calibration)
    if note:
        say(args, note)
    if args.calibration is not None:
        if not spec.calibrated:
            raise CliError(f"--calibration: method {spec.name} uses no conformal calibration")
        calibration_file(args.calibration)  # a bad file stops here, before the episode
        spec = spec.with_calibration(str(args.calibration))
    for path in (args.meshcat_html, args.trace):
        if path is not None and not path.parent.exists():
            raise CliError(f"no folder {path.parent} to write {path.name} into")
    meshcat = None
    if args.meshcat_html is not None:
        from pss_drake.systems.meshcat_visualizer import start_meshcat

        meshcat = start_meshcat()
    try:
        episode = build_episode(case, spec, pose_index=args.pose, meshcat=meshcat)
    except CheckpointError as error:  # a VLM checkpoint that does not load
        raise CliError(str(error)) from None
    if episode.visualizer is not None:
        episode.visualizer.start_recording()
    recorder = None
    if args.trace is not None:
        from pss_drake.diagrams.trace import TraceRecorder

        recorder = TraceRecorder(episode)
    row = run_episode(episode, horizon=args.horizon, stop_at_goal=not args.full, on_step=recorder)
    if recorder is not None:
        say(args, f"wrote {recorder.save(args.trace)} ({len(recorder.rows)} samples)")
    if episode.visualizer is not None:
        episode.visualizer.stop_recording()
        say(args, f"wrote {episode.visualizer.write_html(args.meshcat_html)} (Meshcat replay)")
    emit(args, row, _row_text(row))
    return 0
