"""``pss-drake demo``: the ceiling-fixture case with ``backup_cbf`` and ``pss``: Meshcat
replays, the planar-speed figure and a summary."""

from __future__ import annotations

import argparse
from functools import partial
from pathlib import Path

from . import CliError, add_json, emit, say, writable_folder

DEMO_CASE = "ceiling_00"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--case", default=DEMO_CASE, help=f"a ceiling case (default {DEMO_CASE})")
    parser.add_argument("--out", type=Path, default=Path("out/demo"))
    parser.add_argument(
        "--no-replay", action="store_true", help="skip the Meshcat replays (faster)"
    )
    add_json(parser)


def _fmt(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.2f}"
    return str(value)


def main(args: argparse.Namespace) -> int:
    from pss_drake.diagrams.demo import demo

    from .episode import known_case

    case = known_case(args.case)
    if case.scenario != "ceiling":
        raise CliError(f"the demo shows a ceiling-fixture case, got {case.case_id}")
    summary = demo(
        case, writable_folder(args.out), replay=not args.no_replay, say=partial(say, args)
    )
    columns = ("method", "safe", "goal_reached", "time_to_goal", "braking_start")
    columns += ("brakes_before_detachment", "min_clearance")
    lines = [
        f"{case.case_id}: first release {_fmt(summary['first_release'])} s, full detachment"
        f" {_fmt(summary['full_detachment'])} s, debris on the route"
        f" {_fmt(summary['debris_on_route'])} s",
        " | ".join(columns),
    ]
    lines += [" | ".join(_fmt(r[c]) for c in columns) for r in summary["rows"]]
    emit(args, summary, "\n".join(lines))
    return 0
