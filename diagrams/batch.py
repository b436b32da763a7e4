"""Batch benchmark runs: many episodes, a local process pool or Ray, resumable rows.

Rows are appended to ``DIR/results.jsonl`` one JSON line each, with a single ``write`` on a
file opened for appending, so a crash never leaves a half row among whole ones (a torn last
line from a killed process is ignored on reading). A rerun skips every configuration that
already has a row without error; an episode that raises becomes an error row carrying its
traceback (and is tried again on the next run).
"""

from __future__ import annotations

import json
import os
import traceback
from collections.abc import Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

from tqdm import tqdm

from pss_drake.scenarios.base import N_POSES, CaseSpec

RESULTS_FILE = "results.jsonl"
EPISODES_PER_WORKER = 25
"""A local worker process is replaced after this many episodes (bounded memory); with one
worker, up to this many episodes run in this process (:func:`runs_in_process`)."""


def runs_in_process(workers: int, pending: int, limit: int = EPISODES_PER_WORKER) -> bool:
    """Whether ``pending`` episodes with ``workers`` workers run in this process: only with
    one worker and at most ``limit`` of them. Every episode leaves ~100 MB behind (its
    diagram and MuJoCo models are not freed), so a long run with one worker still runs in a
    subprocess that is replaced (a calibration run of 600 trajectories in its own process was
    killed at 24 GB after 280)."""
    return workers <= 1 and pending <= limit


@dataclass(frozen=True)
class Configuration:
    """One episode to run: a base case, a pose variation, a method, and for a calibrated
    method the calibration file to use instead of the shipped one (None: the shipped one)."""

    case: CaseSpec
    pose_index: int
    method: str
    calibration: str | None = None

    @property
    def key(self) -> tuple[str, str]:
        return (f"{self.case.case_id}_p{self.pose_index}", self.method)


def configurations(
    cases: Iterable[CaseSpec],
    methods: Iterable[str],
    poses: int = N_POSES,
    calibration: str | Path | None = None,
) -> list[Configuration]:
    """Every (case, pose, method); ``calibration`` (a file) goes to the calibrated methods
    (:data:`~pss_drake.diagrams.methods.CALIBRATED_METHODS`), the others need none."""
    from pss_drake.diagrams.methods import CALIBRATED_METHODS

    methods = list(methods)
    path = None if calibration is None else str(calibration)
    return [
        Configuration(c, p, m, path if m in CALIBRATED_METHODS else None)
        for c in cases
        for p in range(poses)
        for m in methods
    ]


def read_rows(directory: Path) -> list[dict]:
    """Every whole row in ``directory``'s results file, in file order."""
    path = Path(directory) / RESULTS_FILE
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a torn last line from a killed writer
    return rows


def latest_rows(directory: Path) -> dict[tuple[str, str], dict]:
    """The last row of each configuration key."""
    return _latest(read_rows(directory))


def _latest(rows: list[dict]) -> dict[tuple[str, str], dict]:
    return {(r["case_id"], r["method"]): r for r in rows}


def append_row(directory: Path, row: dict) -> None:
    """Append one row with a single write (atomic against other appenders)."""
    line = (json.dumps(row, sort_keys=True) + "\n").encode()
    fd = os.open(Path(directory) / RESULTS_FILE, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        os.write(fd, line)
    finally:
        os.close(fd)


def _row_without_result(config: Configuration, **fields) -> dict:
    """A row that identifies its configuration but carries no episode result."""
    case = config.case
    return {
        "case_id": config.key[0],
        "base_case": case.case_id,
        "scenario": case.scenario,
        "hazardous": case.hazardous,
        "pose_index": config.pose_index,
        "method": config.method,
        "seed": case.seed,
        "safe": None,
        **fields,
    }


def error_row(config: Configuration, error: BaseException) -> dict:
    """The row of an episode that raised: the error and its traceback."""
    return _row_without_result(
        config,
        error=f"{type(error).__name__}: {error}",
        traceback="".join(traceback.format_exception(error)),
    )


def unavailable_row(config: Configuration, reason: str) -> dict:
    """The row of a configuration whose method cannot run here (no result, no error)."""
    return _row_without_result(config, error=None, unavailable=reason)


def run_configuration(config: Configuration) -> dict:
    """Run one episode in this process; any exception becomes an error row."""
    try:
        from pss_drake.diagrams.episode import run_episode
        from pss_drake.diagrams.methods import build_method_episode

        episode = build_method_episode(
            config.case,
            config.method,
            pose_index=config.pose_index,
            calibration=config.calibration,
        )
        return _with_calibration(config, run_episode(episode))
    except Exception as error:  # noqa: BLE001 - every failure must become a row
        return _with_calibration(config, error_row(config, error))


def _with_calibration(config: Configuration, row: dict) -> dict:
    """``row`` with the calibration it was run with (:func:`calibration_label`), for a
    calibrated method."""
    from pss_drake.diagrams.methods import CALIBRATED_METHODS, calibration_label

    if config.method in CALIBRATED_METHODS:
        row = {**row, "calibration": calibration_label(config.calibration)}
    return row


def _local(pending: list[Configuration], workers: int) -> Iterator[dict]:
    if runs_in_process(workers, len(pending)):
        for config in pending:
            yield run_configuration(config)
        return
    workers = max(workers, 1)
    # A fresh pool for every EPISODES_PER_WORKER episodes per worker: each episode leaves
    # ~100 MB behind (its diagram and MuJoCo models are not freed). (The pool's own
    # max_tasks_per_child hung after the first renewal on Python 3.11.)
    chunk = workers * EPISODES_PER_WORKER
    for first in range(0, len(pending), chunk):
        part = pending[first : first + chunk]
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
            futures = {pool.submit(run_configuration, c): c for c in part}
            for future in as_completed(futures):
                try:
                    yield future.result()
                except Exception as error:  # noqa: BLE001 - a dead worker is an error row too
                    yield error_row(futures[future], error)


def _ray(pending: list[Configuration], workers: int, address: str | None) -> Iterator[dict]:
    try:
        import ray
    except ImportError as error:
        raise RuntimeError(
            "the ray executor needs Ray: pip install -e '.[ray]' (or use --executor local)"
        ) from error
    started = not ray.is_initialized()
    if started:
        ray.init(
            address=address,
            num_cpus=None if address else workers,
            include_dashboard=False,
            log_to_driver=False,
        )
    try:
        remote = ray.remote(num_cpus=1)(run_configuration)
        refs = {remote.remote(c): c for c in pending}
        remaining = list(refs)
        while remaining:
            done, remaining = ray.wait(remaining, num_returns=1)
            try:
                yield ray.get(done[0])
            except Exception as error:  # noqa: BLE001
                yield error_row(refs[done[0]], error)
    finally:
        if started:
            ray.shutdown()


def _calibration_conflicts(rows: list[dict], configs: list[Configuration]) -> list[str]:
    """The calibrated methods whose rows in a folder were run with another calibration than
    these configurations' (rows of older versions, without the field, are not judged)."""
    from pss_drake.diagrams.methods import CALIBRATED_METHODS, calibration_label

    paths = {c.method: c.calibration for c in configs if c.method in CALIBRATED_METHODS}
    wanted = {method: calibration_label(path) for method, path in paths.items()}
    held = {
        (r["method"], r["calibration"])
        for r in rows
        if r.get("method") in wanted and "calibration" in r
    }
    return sorted(
        f"{method} rows with {label}, this run's {wanted[method]}"
        for method, label in held
        if label != wanted[method]
    )


class ResultsFolderError(ValueError):
    """A results folder that cannot take these configurations' rows."""


def run_batch(
    configs: list[Configuration],
    out: Path,
    *,
    workers: int = 1,
    executor: str = "local",
    ray_address: str | None = None,
    progress: bool = True,
) -> dict:
    """Run every configuration without a finished row; return counts. Raises
    :class:`ResultsFolderError` if ``out`` holds rows of cases generated from another seed
    (base case ids repeat across seeds, so those rows would pass for these cases' own), or
    rows of a calibrated method run with another calibration (a row records its
    calibration's :func:`~pss_drake.diagrams.methods.calibration_label`)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = read_rows(out)
    seeds = {c.case.seed for c in configs}
    held = {r.get("seed") for r in rows} - seeds - {None}
    if held:
        raise ResultsFolderError(
            f"{out} holds rows of cases generated from seed(s) {sorted(held)}, and this"
            f" run's come from {sorted(seeds)}; base case ids repeat across seeds, so use"
            " another --out"
        )
    conflicts = _calibration_conflicts(rows, configs)
    if conflicts:
        raise ResultsFolderError(
            f"{out} holds rows run with another calibration ({'; '.join(conflicts)}); use"
            " another --out"
        )
    done = {
        k
        for k, r in _latest(rows).items()
        if r.get("error") is None and r.get("unavailable") is None
    }
    pending = [c for c in configs if c.key not in done]
    from pss_drake.diagrams.methods import unavailable_reason

    reasons = {m: unavailable_reason(m) for m in {c.method for c in pending}}
    unavailable = [c for c in pending if reasons[c.method] is not None]
    for config in unavailable:  # recorded, never silently skipped; rerun once available
        append_row(out, unavailable_row(config, reasons[config.method]))
    pending = [c for c in pending if reasons[c.method] is None]
    if executor == "local":
        rows = _local(pending, workers)
    elif executor == "ray":
        rows = _ray(pending, workers, ray_address)
    else:
        raise ValueError(f"unknown executor {executor!r}; choose local or ray")
    errors = 0
    for row in tqdm(rows, total=len(pending), desc="episodes", disable=not progress):
        append_row(out, row)
        errors += row.get("error") is not None
    return {
        "total": len(configs),
        "skipped": len(configs) - len(pending) - len(unavailable),
        "ran": len(pending),
        "unavailable": len(unavailable),
        "unavailable_reasons": {m: r for m, r in sorted(reasons.items()) if r is not None},
        "errors": errors,
        "results": str(out / RESULTS_FILE),
    }
