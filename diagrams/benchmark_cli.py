"""``pss-drake benchmark``: many episodes into a resumable results folder."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from pss_drake.scenarios.registry import SCENARIOS, load_cases

from .batch import configurations, run_batch
from .methods import METHODS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument(
        "--cases", nargs="+", default=None, help="base case ids or scenario names (default: all 30)"
    )
    parser.add_argument("--poses", type=int, default=5, help="pose variations per case (1-5)")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--executor", choices=("local", "ray"), default="local")
    parser.add_argument(
        "--ray-address", default=None, help="an existing Ray cluster (default: start a local one)"
    )
    parser.add_argument("--out", type=Path, required=True, help="results folder")


def main(args: argparse.Namespace) -> int:
    cases = load_cases()
    if args.cases:
        wanted = set(args.cases)
        cases = [c for c in cases if c.case_id in wanted or c.scenario in wanted]
        unknown = wanted - {c.case_id for c in cases} - set(SCENARIOS)
        if unknown:
            raise SystemExit(f"unknown cases: {sorted(unknown)} (see `pss-drake cases`)")
    configs = configurations(cases, args.methods, poses=args.poses)
    start = time.perf_counter()
    counts = run_batch(
        configs,
        args.out,
        workers=args.workers,
        executor=args.executor,
        ray_address=args.ray_address,
    )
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
