"""``pss-drake summarize DIR``: safe rates with intervals, a table and a chart of a results
folder (``pss-drake benchmark --out DIR``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from . import CliError, add_json, emit, say


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("directory", type=Path, help="a benchmark results folder")
    add_json(parser)


def main(args: argparse.Namespace) -> int:
    from pss_drake.diagrams.summary import summarize_folder

    if not args.directory.is_dir():
        raise CliError(f"no results folder {args.directory}")
    try:
        result = summarize_folder(args.directory)
    except ValueError as error:
        raise CliError(str(error)) from None
    if not args.json:
        print(result["table"])
    say(args, "wrote " + ", ".join(result["files"].values()))
    emit(args, {"summary": result["summary"], "files": result["files"]})
    return 0
