"""The ``pss-drake`` command line: one subcommand per thing a user does.

Each subcommand is a module of this package with ``add_arguments(parser)`` and ``main(args)``;
only the chosen one is imported, so ``pss-drake --help`` starts without the simulator. A bad
argument, an unknown name or a missing file is one line on stderr and exit status 2; with
``--json`` a command prints exactly one JSON document on stdout (messages go to stderr).
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
from pathlib import Path

COMMANDS = {
    "assets": ("assets", "fetch and verify the Go1 model and policy"),
    "cases": ("cases", "list, regenerate and probe the base cases"),
    "walk": ("walk", "the Go1 walks a velocity profile; writes a replay and a plot"),
    "demo": ("demo", "the ceiling case with backup_cbf and pss: replays, speed trace, summary"),
    "episode": ("episode", "run one episode and print its row"),
    "benchmark": ("benchmark", "run many episodes into a resumable results folder"),
    "summarize": ("summarize", "safe rates with intervals, table and chart of a results folder"),
    "calibrate": ("calibrate", "conformal calibration from fresh-seed trajectories, and coverage"),
    "plot": ("plot", "plot an episode trace written by `episode --trace`"),
    "bench": (
        "bench",
        "benchmarks that print figures (locomotion, filter, startup, parser, resume, tracking)",
    ),
}
"""Subcommands: their module in this package and one line of help."""
USAGE_ERROR = 2
"""The exit status of a refused command line."""


class CliError(Exception):
    """A command line that cannot be carried out: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """Argument errors as one line (the usage is a ``--help`` away)."""

    def error(self, message: str):
        self.exit(USAGE_ERROR, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _whole_number_at_least(minimum: int):
    """An argparse type: a whole number ≥ ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {value}")
        return value

    return parse


positive_int = _whole_number_at_least(1)
"""An argparse type: a whole number ≥ 1."""
non_negative_int = _whole_number_at_least(0)
"""An argparse type: a whole number ≥ 0."""


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number above 0, got {text}")
    return value


def non_negative_float(text: str) -> float:
    """An argparse type: a finite number ≥ 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def probability(text: str) -> float:
    """An argparse type: a number strictly between 0 and 1."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"must lie strictly between 0 and 1, got {text}")
    return value


RESPONSES_FILE = "responses.jsonl"
"""Where ``--predictor vlm`` logs every raw answer in a command's output folder by default."""


def writable_folder(path: Path) -> Path:
    """``path`` as a folder this process can write into (made if missing); :class:`CliError`
    saying why not, before any work is done."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".pss-drake-write-check"
        probe.write_text("")
        probe.unlink()
    except OSError as error:
        raise CliError(f"cannot write to {path}: {error.strerror or error}") from None
    return path


def emit(args: argparse.Namespace, payload, text: str | None = None) -> None:
    """Print a command's result: ``payload`` as one JSON document with ``--json``, else
    ``text`` (or nothing)."""
    if getattr(args, "json", False):
        print(json.dumps(payload, indent=1, default=str))
    elif text:
        print(text)


def say(args: argparse.Namespace, text: str) -> None:
    """A message to the user: on stdout, or on stderr with ``--json`` (stdout holds only the
    JSON document)."""
    print(text, file=sys.stderr if getattr(args, "json", False) else sys.stdout)


def add_json(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--json", action="store_true", help="print only one JSON document on stdout"
    )


PREDICTORS = ("world_model", "vlm", "replay")
"""``--predictor``: the backend the PSS methods ask (the world model, the paper's VLM from a
local checkpoint, or the answers of a response log)."""


def add_predictor(parser: argparse.ArgumentParser) -> None:
    """``--predictor``, ``--checkpoint``, ``--responses`` and ``--max-new-tokens``."""
    from pss_drake.predictors.vlm import DEFAULT_MAX_NEW_TOKENS

    parser.add_argument(
        "--predictor",
        choices=PREDICTORS,
        default="world_model",
        help="the backend pss and pss_no_conformal ask: world_model (default), vlm (a local"
        " checkpoint, --checkpoint DIR) or replay (recorded answers, --responses FILE)",
    )
    parser.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        metavar="DIR",
        help="with --predictor vlm: the local checkpoint folder (e.g. Code-as-World-VL-9B);"
        " loaded offline, safetensors only",
    )
    parser.add_argument(
        "--responses",
        type=Path,
        default=None,
        metavar="FILE",
        help="with --predictor replay: the response log to replay; with --predictor vlm:"
        " append every raw answer to this log",
    )
    parser.add_argument(
        "--max-new-tokens",
        type=positive_int,
        default=None,
        help=f"with --predictor vlm: new tokens per model call (default {DEFAULT_MAX_NEW_TOKENS})",
    )


def predictor_spec(args: argparse.Namespace, *, default_log: Path | None = None):
    """The backend spec ``--predictor`` chooses (None: ``world_model``, each method's own);
    :class:`CliError` for a missing checkpoint folder or response log, or flags of another
    backend. ``default_log``: where ``vlm`` logs without ``--responses``."""
    from pss_drake.diagrams.methods import Replay, Vlm
    from pss_drake.predictors.vlm import CheckpointError, check_checkpoint

    chosen = args.predictor
    given = {
        "--checkpoint": args.checkpoint is not None,
        "--responses": args.responses is not None,
        "--max-new-tokens": args.max_new_tokens is not None,
    }
    fits = {
        "world_model": (),
        "vlm": ("--checkpoint", "--responses", "--max-new-tokens"),
        "replay": ("--responses",),
    }[chosen]
    stray = [flag for flag, on in given.items() if on and flag not in fits]
    if stray:
        raise CliError(f"{', '.join(stray)} does not go with --predictor {chosen}")
    if chosen == "world_model":
        return None
    if chosen == "vlm":
        if args.checkpoint is None:
            raise CliError("--predictor vlm needs --checkpoint DIR, a local checkpoint folder")
        checkpoint = args.checkpoint.expanduser().absolute()
        try:
            check_checkpoint(checkpoint)
        except (FileNotFoundError, CheckpointError) as error:
            raise CliError(str(error)) from None
        log = args.responses if args.responses is not None else default_log
        if log is not None:
            log = log.expanduser().absolute()
            writable_folder(log.parent)
        options = {} if args.max_new_tokens is None else {"max_new_tokens": args.max_new_tokens}
        return Vlm(str(checkpoint), log=None if log is None else str(log), **options)
    if args.responses is None:
        raise CliError("--predictor replay needs --responses FILE, a response log")
    from pss_drake.predictors.base import read_responses

    log = args.responses.expanduser().absolute()
    try:
        read_responses(log)
    except (FileNotFoundError, ValueError) as error:
        raise CliError(str(error)) from None
    return Replay(str(log))


def with_occupancy(specs: list, applies, refusal: str, **fields) -> list:
    """``specs`` (MethodSpecs) with ``fields`` replaced in the occupancy spec of every method
    ``applies(spec)`` is true of; :class:`CliError` with ``refusal`` if it is true of none."""
    from dataclasses import replace

    if not any(applies(s) for s in specs):
        raise CliError(refusal)
    return [
        replace(s, occupancy=replace(s.occupancy, **fields)) if applies(s) else s for s in specs
    ]


def with_predictor(specs: list, predictor) -> list:
    """``specs`` (MethodSpecs) with ``predictor`` in place of the backend of every method
    that asks an unprivileged one (pss, pss_no_conformal); ``predictor`` None leaves them as
    they are. :class:`CliError` if none asks one."""
    if predictor is None:
        return list(specs)
    from pss_drake.diagrams.methods import METHODS

    def asks(spec) -> bool:
        backend = getattr(spec.occupancy, "predictor", None)
        return backend is not None and not backend.privileged

    asking = ", ".join(n for n, s in METHODS.items() if asks(s))
    names = ", ".join(s.name for s in specs)
    refusal = f"--predictor: {names} ask(s) no predictor ({asking} do)"
    return with_occupancy(specs, asks, refusal, predictor=predictor)


def shipped_calibration_note(specs: list, predictor, calibration) -> str | None:
    """A note for a run of ``predictor`` with the shipped calibration (made from world-model
    answers, so its margin is not calibrated for another backend); None when there is none
    to give."""
    if predictor is None or calibration is not None:
        return None
    shipped = [s.name for s in specs if s.calibrated and s.occupancy.predictor == predictor]
    if not shipped:
        return None
    return (
        f"note: {', '.join(shipped)} use(s) the shipped calibration, made from world-model"
        " answers; for a margin calibrated to this backend, run `pss-drake calibrate"
        " --predictor ...` and pass its file with --calibration"
    )


def _chosen(argv: list[str]) -> str | None:
    """The subcommand named in ``argv`` (None if none is)."""
    return next((a for a in argv if not a.startswith("-")), None)


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; only the subcommand that ``argv`` names gets its arguments (and its
    module imported)."""
    from pss_drake import __version__

    parser = _Parser(
        prog="pss-drake",
        description="Predictive Semantic Safety for a Go1 in MuJoCo, as Drake systems.",
    )
    parser.add_argument("--version", action="version", version=f"pss-drake {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    chosen = _chosen(sys.argv[1:] if argv is None else argv)
    for name, (module, help_text) in COMMANDS.items():
        command = sub.add_parser(name, help=help_text, description=help_text)
        command.set_defaults(_module=module)
        if name == chosen:
            importlib.import_module(f"{__name__}.{module}").add_arguments(command)
    return parser


def main(argv: list[str] | None = None) -> int:
    from pss_drake import use_headless_gl

    use_headless_gl()  # before anything imports mujoco
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = build_parser(argv).parse_args(argv)
    except SystemExit as done:  # --help, --version, or a refused argument
        return int(done.code or 0)
    module = importlib.import_module(f"{__name__}.{args._module}")
    from pss_drake.assets import AssetError
    from pss_drake.calibration import CalibrationError
    from pss_drake.scenarios.base import CaseError

    try:
        return int(module.main(args) or 0)
    except (CliError, AssetError, CalibrationError, CaseError) as error:
        print(f"pss-drake {args.command}: error: {error}", file=sys.stderr)
        return USAGE_ERROR
    except KeyboardInterrupt:
        print(f"pss-drake {args.command}: interrupted", file=sys.stderr)
        return 130
