"""``pss-drake plot TRACE``: plot an episode trace written by ``pss-drake episode --trace``."""

from __future__ import annotations

import argparse
from pathlib import Path

from . import CliError, add_json, emit


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("trace", type=Path, help="a trace written by `pss-drake episode --trace`")
    parser.add_argument("--out", type=Path, default=None, help="figure (default: TRACE.png)")
    add_json(parser)


def main(args: argparse.Namespace) -> int:
    import pandas as pd

    from pss_drake.diagrams.trace import plot_trace

    if not args.trace.is_file():
        raise CliError(f"no trace file {args.trace}")
    try:
        trace = pd.read_parquet(args.trace)
    except Exception as error:  # noqa: BLE001 - pyarrow raises several kinds
        raise CliError(f"{args.trace} is not a trace: {error}") from None
    out = plot_trace(trace, args.out or args.trace.with_suffix(".png"), title=args.trace.stem)
    emit(args, {"figure": str(out), "samples": len(trace)}, f"wrote {out}")
    return 0
