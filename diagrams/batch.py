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

from .methods import MethodSpec, method

RESULTS_FILE = "results.jsonl"
EPISODES_PER_WORKER = 25
"""A local worker process is replaced after this many episodes (bounded memory); with one
worker, up to this many episodes run in this process (:func:`runs_in_process`)."""


def runs_in_process(workers: int, pending: int, limit: int = EPISODES_PER_WORKER) -> bool:
    """Whether ``pending`` episodes with ``workers`` workers run in this process: only with
    one worker and at most ``limit`` of them. Every episode leaves ~100 MB behind (its
    diagram and MuJoCo models are not freed), so a long run with one worker still runs in a
    subprocess that is replaced: in one process, a few hundred episodes fill 24 GB."""
    return workers <= 1 and pending <= limit


@dataclass(frozen=True)
class Configuration:
    """One episode to run: a base case, a pose variation and a method
    (:class:`~pss_drake.diagrams.methods.MethodSpec`)."""

    case: CaseSpec
    pose_index: int
    method: MethodSpec

    @property
    def key(self) -> tuple[str, str]:
        return (f"{self.case.case_id}_p{self.pose_index}", self.method.name)


def configurations(
    cases: Iterable[CaseSpec],
    methods: Iterable[MethodSpec | str],
    poses: int = N_POSES,
    calibration: str | Path | None = None,
) -> list[Configuration]:
    """Every (case, pose, method), methods given as specs or registered names;
    ``calibration`` (a file) replaces the calibration of the methods that have one
    (:meth:`~pss_drake.diagrams.methods.MethodSpec.with_calibration`), the others need
    none."""
    specs = [method(m) for m in methods]
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ValueError(f"two methods share a name: {names}")
    if calibration is not None:
        specs = [s.with_calibration(str(calibration)) if s.calibrated else s for s in specs]
    return [Configuration(c, p, s) for c in cases for p in range(poses) for s in specs]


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
        "method": config.method.name,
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
        from pss_drake.diagrams.episode import build_episode, run_episode

        episode = build_episode(config.case, config.method, pose_index=config.pose_index)
        return _with_calibration(config, run_episode(episode))
    except Exception as error:  # noqa: BLE001 - every failure must become a row
        return _with_calibration(config, error_row(config, error))


def _with_calibration(config: Configuration, row: dict) -> dict:
    """``row`` with the calibration it was run with
    (:meth:`~pss_drake.diagrams.methods.MethodSpec.calibration_label`), for a calibrated
    method."""
    label = config.method.calibration_label()
    return row if label is None else {**row, "calibration": label}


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
    specs = {c.method.name: c.method for c in configs if c.method.calibrated}
    wanted = {name: spec.calibration_label() for name, spec in specs.items()}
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


def _base_case(row: dict) -> str | None:
    """The base case of a row (older rows only carry ``CASE_pN``)."""
    if row.get("base_case"):
        return row["base_case"]
    case_id = row.get("case_id") or ""
    return case_id.rsplit("_p", 1)[0] if "_p" in case_id else None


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
    :class:`ResultsFolderError` if ``out`` holds rows of one of these base case ids generated
    from another seed (base case ids repeat across seeds, so those rows would pass for these
    cases' own), or
    rows of a calibrated method run with another calibration (a row records its
    calibration's label)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = read_rows(out)
    seed_of = {c.case.case_id: c.case.seed for c in configs}
    held = {
        r["seed"]
        for r in rows
        if _base_case(r) in seed_of and r.get("seed") not in (None, seed_of[_base_case(r)])
    }
    if held:
        raise ResultsFolderError(
            f"{out} holds rows of cases generated from seed(s) {sorted(held)}, and this"
            f" run's come from {sorted(set(seed_of.values()))}; base case ids repeat across"
            " seeds, so use another --out"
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
    specs = {c.method.name: c.method for c in pending}
    reasons = {name: spec.unavailable() for name, spec in specs.items()}
    unavailable = [c for c in pending if reasons[c.method.name] is not None]
    for config in unavailable:  # recorded, never silently skipped; rerun once available
        append_row(out, unavailable_row(config, reasons[config.method.name]))
    pending = [c for c in pending if reasons[c.method.name] is None]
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


def fresh_seed_conflicts(case_seed: int) -> list[str]:
    """Why cases generated from ``case_seed`` would not be fresh (empty: they are): scenario
    ``k`` uses seed ``case_seed + k``, which must be none the calibration trajectories or the
    world model's timing prior drew cases from."""
    from pss_drake.calibration.trajectories import CALIBRATION_SEED, CALIBRATION_SEED_SPAN
    from pss_drake.predictors.release_prior import PRIOR_SEEDS
    from pss_drake.scenarios.registry import SCENARIOS

    calibration = range(CALIBRATION_SEED, CALIBRATION_SEED + CALIBRATION_SEED_SPAN)
    conflicts = []
    for k, name in enumerate(SCENARIOS):
        seed = case_seed + k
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


def benchmark_cases(case_seed: int | None = None) -> list[CaseSpec]:
    """The 30 committed base cases, or 30 fresh ones generated from ``case_seed`` (scenario
    ``k`` from seed ``case_seed + k``, as the committed ones come from
    :data:`~pss_drake.scenarios.registry.CASE_SEED`): a check that a figure holds beyond the
    cases a change was made while looking at. ``ValueError`` for a seed whose cases are not
    fresh (:func:`fresh_seed_conflicts`)."""
    from pss_drake.scenarios.registry import generate_all, load_cases

    if case_seed is None:
        return load_cases()
    conflicts = fresh_seed_conflicts(case_seed)
    if conflicts:
        raise ValueError(f"case seed {case_seed}: " + "; ".join(conflicts))
    return generate_all(case_seed)
