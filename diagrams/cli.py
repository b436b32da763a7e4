"""The ``pss-drake`` command line: one subcommand per thing a user does."""

from __future__ import annotations

import argparse
import importlib
import sys

# Subcommands and the modules that implement them (each has add_arguments and main).
COMMANDS = {
    "assets": ("pss_drake.diagrams.assets_cli", "fetch and verify the Go1 model and policy"),
    "walk": ("pss_drake.diagrams.walk", "the Go1 walks a velocity profile; writes a replay"),
    "demo": (
        "pss_drake.diagrams.demo",
        "the ceiling case with backup_cbf and pss: replays, speed trace, summary",
    ),
    "cases": ("pss_drake.diagrams.cases_cli", "list, regenerate and probe the base cases"),
    "episode": ("pss_drake.diagrams.episode_cli", "run one episode and print its row"),
    "calibrate": (
        "pss_drake.diagrams.calibrate_cli",
        "conformal calibration from fresh-seed trajectories; --coverage on held-out ones",
    ),
    "benchmark": ("pss_drake.diagrams.benchmark_cli", "run many episodes (resumable)"),
    "summarize": ("pss_drake.diagrams.summary", "safe rates with intervals, table, chart"),
    "plot": ("pss_drake.diagrams.trace", "plot an episode trace written by `episode --trace`"),
    "standstill": (
        "pss_drake.diagrams.standstill",
        "where robots stood still in episode traces, and whose disk held them",
    ),
}
BENCHES = {
    "locomotion": ("pss_drake.diagrams.bench_locomotion", "falls, tracking, braking, speed"),
    "filter": ("pss_drake.diagrams.bench_filter", "per-tick latency of the safety filters"),
}


def _add(subparsers, name: str, module: str, help_text: str) -> None:
    parser = subparsers.add_parser(name, help=help_text, description=help_text)
    parser.set_defaults(_module=module)
    try:
        importlib.import_module(module).add_arguments(parser)
    except ModuleNotFoundError as error:
        if error.name != module:
            raise
        parser.set_defaults(_missing=str(error))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pss-drake",
        description="Predictive Semantic Safety for a Go1 in MuJoCo, as Drake systems.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module, help_text) in COMMANDS.items():
        _add(sub, name, module, help_text)
    bench = sub.add_parser("bench", help="benchmarks that print figures")
    bench_sub = bench.add_subparsers(dest="bench", required=True)
    for name, (module, help_text) in BENCHES.items():
        _add(bench_sub, name, module, help_text)
    return parser


def main(argv: list[str] | None = None) -> int:
    from pss_drake import use_headless_gl

    use_headless_gl()  # before anything imports mujoco
    args = build_parser().parse_args(argv)
    if getattr(args, "_missing", None):
        print(f"pss-drake: this command is not available: {args._missing}", file=sys.stderr)
        return 2
    module = importlib.import_module(args._module)
    from pss_drake.assets import AssetError
    from pss_drake.conformal import CalibrationError

    try:
        return int(module.main(args) or 0)
    except (AssetError, CalibrationError) as error:
        print(f"pss-drake: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
