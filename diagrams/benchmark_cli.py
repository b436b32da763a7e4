"""``pss-drake benchmark``: many episodes into a resumable results folder.

By default the episodes are the 30 committed base cases. ``--case-seed S`` generates 30 fresh
ones instead (scenario ``k`` of :data:`~pss_drake.scenarios.registry.SCENARIOS` from seed
``S + k``, as the committed ones come from
:data:`~pss_drake.scenarios.registry.CASE_SEED`): a check that a figure, or a change made
while looking at the committed cases, holds beyond them. Seeds that the calibration streams or
the world model's prior draw cases from are refused, since those cases are not fresh; a
results folder of another seed's cases is refused by :func:`~.batch.run_batch`.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from pss_drake.calibration_runs import CALIBRATION_SEED
from pss_drake.predictors.world_model import PRIOR_SEEDS
from pss_drake.scenarios.base import CaseSpec
from pss_drake.scenarios.registry import SCENARIOS, generate_all, load_cases

from .batch import ResultsFolderError, configurations, run_batch
from .methods import METHODS

CALIBRATION_SEED_SPAN = 100
"""Calibration trajectories draw their cases from seeds ``CALIBRATION_SEED`` onwards, one seed
per 30 trajectories: a stream of up to 3000 (the shipped one has 1480, held-out ones
included) stays within this many seeds."""


def fresh_seed_conflicts(case_seed: int) -> list[str]:
    """Why cases generated from ``case_seed`` would not be fresh (empty: they are)."""
    seeds = [case_seed + k for k in range(len(SCENARIOS))]
    calibration = range(CALIBRATION_SEED, CALIBRATION_SEED + CALIBRATION_SEED_SPAN)
    conflicts = []
    for name, seed in zip(SCENARIOS, seeds, strict=True):
        if seed in calibration:
            conflicts.append(
                f"{name} would use seed {seed}, one the calibration trajectories draw cases"
                f" from ({calibration.start}-{calibration.stop - 1})"
            )
        if seed in PRIOR_SEEDS:
            conflicts.append(
                f"{name} would use seed {seed}, one the world model's timing prior was fitted"
                f" on {PRIOR_SEEDS}"
            )
    return conflicts


def benchmark_cases(case_seed: int | None) -> list[CaseSpec]:
    """The committed base cases, or 30 fresh ones generated from ``case_seed``."""
    if case_seed is None:
        return load_cases()
    conflicts = fresh_seed_conflicts(case_seed)
    if conflicts:
        raise SystemExit(f"--case-seed {case_seed}: " + "; ".join(conflicts))
    return generate_all(case_seed)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument(
        "--cases", nargs="+", default=None, help="base case ids or scenario names (default: all 30)"
    )
    parser.add_argument("--poses", type=int, default=5, help="pose variations per case (1-5)")
    parser.add_argument(
        "--case-seed",
        type=int,
        default=None,
        help="run 30 fresh base cases generated from this seed instead of the committed ones",
    )
    parser.add_argument(
        "--calibration",
        type=Path,
        default=None,
        help="a calibration file (pss-drake calibrate --out) for pss instead of the shipped one",
    )
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--executor", choices=("local", "ray"), default="local")
    parser.add_argument(
        "--ray-address", default=None, help="an existing Ray cluster (default: start a local one)"
    )
    parser.add_argument("--out", type=Path, required=True, help="results folder")


def main(args: argparse.Namespace) -> int:
    cases = benchmark_cases(args.case_seed)
    if args.cases:
        wanted = set(args.cases)
        cases = [c for c in cases if c.case_id in wanted or c.scenario in wanted]
        unknown = wanted - {c.case_id for c in cases} - set(SCENARIOS)
        if unknown:
            raise SystemExit(f"unknown cases: {sorted(unknown)} (see `pss-drake cases`)")
    if args.calibration is not None:
        from .methods import CALIBRATED_METHODS, calibration_file

        if not set(args.methods) & set(CALIBRATED_METHODS):
            raise SystemExit(
                f"--calibration: none of {args.methods} uses a calibration"
                f" ({', '.join(CALIBRATED_METHODS)} do)"
            )
        calibration_file(args.calibration)  # a bad file stops here, not in every episode
    configs = configurations(cases, args.methods, poses=args.poses, calibration=args.calibration)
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
        raise SystemExit(str(error)) from None
    wall = time.perf_counter() - start
    print(
        f"{counts['ran']} episodes run ({counts['skipped']} already done,"
        f" {counts['errors']} errors) in {wall:.0f} s with {args.workers} worker(s);"
        f" rows in {counts['results']}"
    )
    for method, reason in counts["unavailable_reasons"].items():
        print(f"{method}: unavailable, recorded as n/a rows: {reason}")
    print(f"summarize with: pss-drake summarize {args.out}")
    return 0 if counts["errors"] == 0 else 1
