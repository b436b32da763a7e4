"""``pss-drake bench locomotion|filter|startup|parser|resume|tracking``: benchmarks that print
figures (medians, ratios, counts)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from . import CliError, add_json, emit, non_negative_int, positive_float, positive_int


def _bench(sub, name: str, text: str) -> argparse.ArgumentParser:
    parser = sub.add_parser(name, help=text, description=text)
    add_json(parser)
    return parser


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench", required=True, metavar="BENCH")
    walk = _bench(sub, "locomotion", "falls, tracking, braking and speed of the walking Go1")
    walk.add_argument("--episodes", type=positive_int, default=50, help="random sequences")
    walk.add_argument("--duration", type=positive_float, default=20.0, help="seconds each")
    walk.add_argument("--seed", type=non_negative_int, default=0)
    cbf = _bench(
        sub, "filter", "per-tick latency of the Backup CBF filter (rows + QP), OSQP and DAQP"
    )
    cbf.add_argument("--ticks", type=positive_int, default=1000, help="timed ticks per case")
    cbf.add_argument("--seed", type=non_negative_int, default=0, help="scene seed")
    cbf.add_argument(
        "--repeat", type=positive_int, default=3, help="timed passes per case; the quietest is kept"
    )
    cbf.add_argument(
        "--no-system", action="store_true", help="skip the Drake system timings (core only)"
    )
    start = _bench(
        sub, "startup", "how fast `pss-drake --help` starts, against `python -c 'import numpy'`"
    )
    start.add_argument("--repeat", type=positive_int, default=20, help="timed runs of each")
    parse = _bench(
        sub, "parser", "the model-answer parser: time on pathological answers, and a fuzz run"
    )
    parse.add_argument("--answers", type=positive_int, default=20_000, help="fuzzed answers")
    parse.add_argument("--seed", type=non_negative_int, default=0)
    resume = _bench(
        sub, "resume", "kill-and-resume cycles of a small benchmark: rows lost, workers left"
    )
    resume.add_argument("--cycles", type=positive_int, default=20)
    resume.add_argument("--seed", type=non_negative_int, default=0)
    resume.add_argument("--out", type=Path, required=True, help="a fresh results folder")
    tracking = _bench(
        sub,
        "tracking",
        "the tracker on masks perceived from RGB-D against the simulator's labels, per scenario",
    )
    tracking.add_argument(
        "--cases", type=positive_int, default=10, help="committed cases per scenario (first N)"
    )


def main(args: argparse.Namespace) -> int:
    benches = {
        "locomotion": _locomotion,
        "filter": _filter,
        "startup": _startup,
        "parser": _parser,
        "resume": _resume,
        "tracking": _tracking,
    }
    return benches[args.bench](args)


def _tracking(args: argparse.Namespace) -> int:
    from pss_drake.diagrams.bench_tracking import run

    result = run(args.cases, progress=not args.json)
    lines = [
        f"tracker on perceived masks vs the simulator's labels, {len(result['cases'])} cases"
        " (scripted walks, 20 Hz)",
        f"{'scenario':9} {'labels':9} {'err med':>8} {'err p95':>8} {'seen':>5} {'switch':>6}"
        f" {'wrong':>6} {'IoU med':>7} {'IoU p10':>7} {'ms med':>6} {'ms p95':>6}",
    ]
    for scenario, by_labels in result["scenarios"].items():
        for labels, f in by_labels.items():
            ms = (
                f"{f['segment_ms_median']:6.2f} {f['segment_ms_p95']:6.2f}"
                if np.isfinite(f["segment_ms_median"])
                else f"{'-':>6} {'-':>6}"
            )
            lines.append(
                f"{scenario:9} {labels:9} {f['error_median_m']:8.3f} {f['error_p95_m']:8.3f}"
                f" {f['seen']:5.2f} {f['switches']:6d} {f['wrong']:6.3f}"
                f" {f['iou_median']:7.3f} {f['iou_p10']:7.3f} {ms}"
            )
    lines.append("errors in m; seen: fraction of visible object-frames that updated the track")
    emit(args, result, "\n".join(lines))
    return 0


def _parser(args: argparse.Namespace) -> int:
    from pss_drake.diagrams.bench_parser import SIZES, fuzz, pathological, time_pathological

    times = time_pathological()
    result = fuzz(args.answers, args.seed)
    lines = ["parse time of pathological answers (median ms):"]
    for name in pathological(SIZES[0]):
        cells = ", ".join(f"{size}: {times[f'{name}_{size}_ms']:.3f}" for size in SIZES)
        lines.append(f"  {name:28s} {cells}")
    lines.append(
        f"fuzz: {result['answers']} answers, {result['escaped_exceptions']} escaped exceptions,"
        f" {result['validity_mismatches']} validity mismatches, {result['accepted']} accepted,"
        f" slowest {result['slowest_ms']:.1f} ms"
    )
    emit(args, {"pathological_ms": times, "fuzz": result}, "\n".join(lines))
    return 0 if result["escaped_exceptions"] == 0 and result["validity_mismatches"] == 0 else 1


def _resume(args: argparse.Namespace) -> int:
    from pss_drake.diagrams.bench_resume import cycles

    if args.out.exists() and any(args.out.iterdir()):
        raise CliError(f"{args.out} is not empty; the cycles need a fresh results folder")
    result = cycles(args.out, args.cycles, args.seed)
    text = (
        f"{result['cycles']} cycles ({result['killed']} killed): {result['rows_lost']} rows lost,"
        f" {result['torn_tails_after_kills']} torn tails after kills,"
        f" {result['torn_lines_repaired']} torn lines repaired,"
        f" {result['unreadable_lines_left']} unreadable lines left,"
        f" {result['orphaned_workers']} orphaned workers;"
        f" {result['configurations_done']}/{result['configurations']} configurations done"
    )
    emit(args, result, text)
    ok = result["rows_lost"] == 0 and result["orphaned_workers"] == 0
    ok = ok and result["configurations_done"] == result["configurations"]
    return 0 if ok else 1


def _startup(args: argparse.Namespace) -> int:
    from pss_drake.diagrams.bench_startup import bench

    figures = bench(args.repeat)
    text = (
        f"pss-drake --help: median {1e3 * figures['help_median_s']:.0f} ms, p90"
        f" {1e3 * figures['help_p90_s']:.0f} ms; python -c 'import numpy': median"
        f" {1e3 * figures['import_numpy_median_s']:.0f} ms ({args.repeat} runs each);"
        f" ratio {figures['ratio_median']:.2f}"
    )
    emit(args, figures, text)
    return 0


def _locomotion(args: argparse.Namespace) -> int:
    from pss_drake.diagrams.bench_locomotion import run

    result = run(args.episodes, args.duration, args.seed, progress=True)
    lines = [
        f"episodes            {result['episodes']} x {result['duration_s']:.0f} s",
        f"falls               {result['falls']}",
        f"tracking RMSE       {result['tracking_rmse']:.3f} m/s (0.2 s average;"
        f" raw {result['tracking_rmse_raw']:.3f})",
    ]
    if result["brakes"]:
        lines.append(
            f"brake time          median {result['brake_time_median']:.2f} s,"
            f" p95 {result['brake_time_p95']:.2f} s over {result['brakes']} brakes"
        )
    else:
        lines.append(
            "brake time          no hard brake in these sequences (use a longer --duration)"
        )
    lines.append(f"real-time factor    {result['realtime_factor']:.1f}x")
    emit(args, result, "\n".join(lines))
    return 0


def _filter(args: argparse.Namespace) -> int:
    from pss_drake.diagrams.bench_filter import ROW_TARGETS, bench

    if args.ticks < 10:
        raise CliError(f"--ticks must be at least 10, got {args.ticks}")
    figures, table = bench(args.ticks, args.repeat, args.seed, system=not args.no_system)
    lines = [
        f"Backup CBF filter tick latency, {args.ticks} ticks per case, quietest of "
        f"{args.repeat} passes (µs; rows + QP)",
        f"{'rows':>12} {'backend':>7} {'core med':>9} {'core p99':>9}"
        f" {'sys med':>9} {'sys p99':>9} {'QP rows':>8} {'fallback':>8}",
    ]
    for rows, backend, core_us, system_us, info in table:
        rows_text = f"{info['rows_min']}–{info['rows_max']}"
        line = f"{rows_text:>12} {backend:>7} {np.median(core_us):9.1f}"
        line += f" {np.percentile(core_us, 99):9.1f}"
        if system_us is not None:
            line += f" {np.median(system_us):9.1f} {np.percentile(system_us, 99):9.1f}"
        else:
            line += f" {'-':>9} {'-':>9}"
        line += f" {info['qp_rows_median']:8.0f} {figures[f'fallback_ticks_{rows}_{backend}']:8d}"
        lines.append(line)
    for rows in ROW_TARGETS:
        lines.append(
            f"{rows} rows: OSQP/DAQP median ratio {figures[f'osqp_daqp_ratio_{rows}']:.2f}, "
            f"filter active on {figures[f'intervened_fraction_{rows}']:.0%} of ticks"
        )
    emit(args, figures, "\n".join(lines))
    return 0
