"""``pss-drake benchmark``: many episodes into a resumable results folder.

By default the episodes are the 30 committed base cases × 5 poses. ``--case-seed S`` generates
30 fresh ones instead; seeds the calibration trajectories or the world model's prior drew
cases from are refused, and so is a results folder of another seed's cases.

``--predictor vlm --checkpoint DIR`` runs the PSS methods with the paper's VLM from a local
checkpoint folder (offline) instead of the world model; the paper's benchmark with it is::

    pss-drake benchmark --methods pss --predictor vlm \\
        --checkpoint ~/models/Code-as-World-VL-9B --out out/vlm

Every raw answer is appended to ``OUT/responses.jsonl`` (or ``--responses FILE``), and
``--predictor replay --responses FILE`` runs the same episodes again from it without the
model. Rows record the backend (``predictor``); a folder of rows run with another is refused.
One worker is the setting for one GPU (each worker process loads its own copy of the model).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from . import (
    RESPONSES_FILE,
    CliError,
    add_json,
    add_predictor,
    emit,
    non_negative_float,
    non_negative_int,
    positive_int,
    predictor_spec,
    say,
    shipped_calibration_note,
    with_occupancy,
    with_predictor,
    writable_folder,
)

POSES = 5


def poses(text: str) -> int:
    """An argparse type: pose variations per case, 1 … 5."""
    value = positive_int(text)
    if value > POSES:
        raise argparse.ArgumentTypeError(f"a case has {POSES} pose variations, got {value}")
    return value


def with_latency(specs: list, latency: float) -> list:
    """``specs`` with ``latency`` declared by every method whose answers come in with one (the
    PSS methods); :class:`CliError` if none does."""
    return with_occupancy(
        specs,
        lambda s: hasattr(s.occupancy, "latency"),
        "--latency: none of the methods asks a predictor (pss and pss_no_conformal do)",
        latency=latency,
    )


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
    parser.add_argument(
        "--latency",
        type=non_negative_float,
        default=None,
        metavar="S",
        help="how long after its request a PSS answer comes into force, s (default: the"
        " declared latency, the world model's measured p99 rounded up); a slower predictor's",
    )
    add_predictor(parser)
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
    from pss_drake.diagrams.methods import METHODS, Vlm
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
    predictor = predictor_spec(args, default_log=args.out / RESPONSES_FILE)
    specs = with_predictor([METHODS[m] for m in dict.fromkeys(args.methods)], predictor)
    if args.latency is not None:
        specs = with_latency(specs, args.latency)
    if args.calibration is not None:
        if not any(s.calibrated for s in specs):
            calibrated = ", ".join(n for n, s in METHODS.items() if s.calibrated)
            raise CliError(f"--calibration: none of {args.methods} uses one ({calibrated} do)")
        calibration_file(args.calibration)  # a bad file stops here, not in every episode
    writable_folder(args.out)
    note = shipped_calibration_note(specs, predictor, args.calibration)
    if note:
        say(args, note)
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
    if isinstance(predictor, Vlm) and predictor.log is not None:
        lines.append(f"raw VLM answers appended to {predictor.log}")
    lines.append(f"summarize with: pss-drake summarize {args.out}")
    if args.json:
        for line in lines:
            say(args, line)
    emit(args, counts, "\n".join(lines))
    return 0 if counts["errors"] == 0 else 1
