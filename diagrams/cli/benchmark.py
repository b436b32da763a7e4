"""``pss-drake benchmark``: many episodes into a resumable results folder.

By default the episodes are the 30 committed base cases × 5 poses. ``--case-seed S`` generates
30 fresh ones instead; seeds the calibration trajectories or the world model's prior drew
cases from are refused, and so is a results folder of another seed's cases.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from . import CliError, add_json, emit, non_negative_int, positive_int, say, writable_folder

POSES = 5


def poses(text: str) -> int:
    """An argparse type: pose variations per case, 1 … 5."""
    value = positive_int(text)
    if value > POSES:
        raise argparse.ArgumentTypeError(f"a case has {POSES} pose variations, got {value}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pss_drake.diagrams.methods import METHODS

    parser.add_argument(
        "--methods",
        nargs="+",
        default=list(METHODS),
        choices=list(METHODS),
        metavar="METHOD",
        help=f"methods to run (default all: {', '.join(METHODS)})",
    )
    parser.add_argument(
        "--cases", nargs="+", default=None, help="base case ids or scenario names (default: all 30)"
    )
    parser.add_argument("--poses", type=poses, default=POSES, help="pose variations per case (1-5)")
    parser.add_argument(
        "--case-seed",
        type=non_negative_int,
        default=None,
        help="run 30 fresh base cases generated from this seed instead of the committed ones",
    )
    parser.add_argument(
        "--calibration",
        type=Path,
        default=None,
        help="a calibration file (pss-drake calibrate --out) for pss instead of the shipped one",
    )
    parser.add_argument("--workers", type=positive_int, default=1)
    parser.add_argument("--executor", choices=("local", "ray"), default="local")
    parser.add_argument(
        "--ray-address", default=None, help="an existing Ray cluster (default: start a local one)"
    )
    parser.add_argument("--out", type=Path, required=True, help="results folder")
    add_json(parser)


def main(args: argparse.Namespace) -> int:
    from pss_drake.calibration import calibration_file
    from pss_drake.diagrams.batch import (
        ResultsFolderError,
        benchmark_cases,
        check_calibrations,
        configurations,
        run_batch,
    )
    from pss_drake.diagrams.methods import METHODS
    from pss_drake.scenarios.registry import SCENARIOS

    try:
        cases = benchmark_cases(args.case_seed)
    except ValueError as error:
        raise CliError(str(error)) from None
    if args.cases:
        wanted = set(args.cases)
        unknown = wanted - {c.case_id for c in cases} - set(SCENARIOS)
        if unknown:
            known = ", ".join([*SCENARIOS, *(c.case_id for c in cases)])
            raise CliError(f"unknown cases {sorted(unknown)}; known: {known}")
        cases = [c for c in cases if c.case_id in wanted or c.scenario in wanted]
    specs = [METHODS[m] for m in dict.fromkeys(args.methods)]
    if args.calibration is not None:
        if not any(s.calibrated for s in specs):
            calibrated = ", ".join(n for n, s in METHODS.items() if s.calibrated)
            raise CliError(f"--calibration: none of {args.methods} uses one ({calibrated} do)")
        calibration_file(args.calibration)  # a bad file stops here, not in every episode
    writable_folder(args.out)
    configs = configurations(cases, specs, poses=args.poses, calibration=args.calibration)
    check_calibrations(configs)  # a calibration that does not fit a scene stops the run here
    start = time.perf_counter()
    try:
        counts = run_batch(
            configs,
            args.out,
            workers=args.workers,
            executor=args.executor,
            ray_address=args.ray_address,
        )
    except ResultsFolderError as error:
        raise CliError(str(error)) from None
    wall = time.perf_counter() - start
    counts["wall_time"] = wall
    lines = [
        f"{counts['ran']} episodes run ({counts['skipped']} already done,"
        f" {counts['errors']} errors) in {wall:.0f} s with {args.workers} worker(s);"
        f" rows in {counts['results']}"
    ]
    lines += [
        f"{method}: unavailable, recorded as n/a rows: {reason}"
        for method, reason in counts["unavailable_reasons"].items()
    ]
    lines.append(f"summarize with: pss-drake summarize {args.out}")
    if args.json:
        for line in lines:
            say(args, line)
    emit(args, counts, "\n".join(lines))
    return 0 if counts["errors"] == 0 else 1
