"""Batch benchmark runs: many episodes, a local process pool or Ray, resumable rows.

Rows are appended to ``DIR/results.jsonl`` one whole JSON line each, with a single ``write``
on a file opened for appending. A run killed in the middle of a write can leave a torn last
line; the next run moves it to ``DIR/results.torn`` and truncates the file to its last whole
line before it appends anything (:func:`repair_results`), so no row is ever written onto a
fragment. A rerun skips every configuration that already has a row without error; an episode
that raises becomes an error row carrying its traceback (and is tried again on the next run).
One run at a time holds a folder (a lock on ``DIR/.lock``); a second is refused. Worker
processes end when the process that started them does, and a Ray cluster started here
listens on the loopback interface only.
"""

from __future__ import annotations

import fcntl
import json
import os
import sys
import threading
import traceback
from collections.abc import Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

from tqdm import tqdm

from pss_drake.scenarios.base import N_POSES, CaseSpec

from .methods import METHODS, MethodSpec, method, predictor_label

RESULTS_FILE = "results.jsonl"
TORN_FILE = "results.torn"
"""Where a torn last line of the results file is kept (never silently dropped)."""
LOCK_FILE = ".lock"
"""Held (``flock``) by the run that writes into a results folder."""
PARENT_POLL = 0.5
"""How often a worker process checks that the process that started it is alive, s."""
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


def repair_results(directory: Path) -> str | None:
    """If ``directory``'s results file ends in a torn line (a writer killed mid-row), move the
    fragment to :data:`TORN_FILE` and truncate the file after its last whole line; return
    the fragment (None if the file was whole)."""
    path = Path(directory) / RESULTS_FILE
    if not path.exists():
        return None
    with open(path, "rb+") as f:
        data = f.read()
        if not data or data.endswith(b"\n"):
            return None
        keep = data.rfind(b"\n") + 1
        fragment = data[keep:]
        with open(Path(directory) / TORN_FILE, "ab") as torn:
            torn.write(fragment + b"\n")
            torn.flush()
            os.fsync(torn.fileno())
        f.truncate(keep)
    return fragment.decode(errors="replace")


class FolderLock:
    """An exclusive lock on a results folder for one run (``flock`` on :data:`LOCK_FILE`,
    released when the process ends, however it ends); :class:`ResultsFolderError` if another
    process holds it."""

    def __init__(self, directory: Path) -> None:
        self.path = Path(directory) / LOCK_FILE
        self._fd: int | None = None

    def __enter__(self) -> FolderLock:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 32).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise ResultsFolderError(
                f"{self.path.parent} is in use by another run (pid {holder}); wait for it or"
                " use another --out"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self._fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def _exit_with_parent(parent: int) -> None:
    """Worker initializer: end this process once ``parent`` (the process that started it)
    is gone, so a killed benchmark leaves no workers behind."""

    def watch() -> None:
        while os.getppid() == parent:
            threading.Event().wait(PARENT_POLL)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def process_pool(workers: int, **kwargs) -> ProcessPoolExecutor:
    """A pool of fresh (spawned) worker processes that end with this one."""
    return ProcessPoolExecutor(
        max_workers=workers,
        mp_context=get_context("spawn"),
        initializer=_exit_with_parent,
        initargs=(os.getpid(),),
        **kwargs,
    )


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
    row = {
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
    predictor = _predictor_of(config.method)
    return row if predictor is None else {**row, "predictor": predictor}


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
        return run_episode(episode)  # the row names its calibration itself
    except Exception as error:  # noqa: BLE001 - every failure must become a row
        return _with_calibration(config, error_row(config, error))


def _with_calibration(config: Configuration, row: dict) -> dict:
    """An error ``row`` with the calibration it was run with
    (:meth:`~pss_drake.diagrams.methods.MethodSpec.calibration_label`), for a calibrated
    method, as :func:`~pss_drake.diagrams.episode.run_episode` names it in an episode's row."""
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
        with process_pool(workers) as pool:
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
        if address is None:
            _ray_on_loopback()
        ray.init(
            address=address,
            num_cpus=None if address else workers,
            include_dashboard=False,
            log_to_driver=False,
        )
        node = ray.util.get_node_ip_address()
        if address is None and node not in ("127.0.0.1", "::1"):
            ray.shutdown()
            raise RuntimeError(
                f"the local Ray cluster would listen on {node}, not the loopback interface;"
                " start Ray yourself and pass its --ray-address"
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


def _ray_on_loopback() -> None:
    """Make a Ray cluster started by this process listen on the loopback interface only.
    Ray takes its node address from the network unless clusters are "not enabled" (its
    setting for Windows and macOS), in which case it uses, and binds, the loopback address."""
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    import ray._private.ray_constants as constants  # read once, when Ray was imported

    constants.ENABLE_RAY_CLUSTER = False


def _predictor_of(spec: MethodSpec) -> str | None:
    """The ``predictor`` a row of ``spec`` records (None for a method without a backend)."""
    return predictor_label(getattr(spec.occupancy, "predictor", None))


def _row_settings(configs: list[Configuration]) -> dict[str, dict]:
    """Per setting a row records and a folder must not mix (``calibration``, ``predictor``,
    ``latency``): what these configurations' rows will record, per method (methods without
    the setting left out)."""
    return {
        "calibration": {
            c.method.name: c.method.calibration_label() for c in configs if c.method.calibrated
        },
        "predictor": {
            c.method.name: _predictor_of(c.method)
            for c in configs
            if _predictor_of(c.method) is not None
        },
        "latency": {
            c.method.name: float(c.method.occupancy.latency)
            for c in configs
            if hasattr(c.method.occupancy, "latency")
        },
    }


def _recorded(row: dict, setting: str):
    """What ``row`` records of ``setting``; a row of an older version without the field ran
    the registered method's backend (``predictor``) and is not judged otherwise (None)."""
    if setting == "predictor" and "predictor" not in row and row.get("method") in METHODS:
        return _predictor_of(METHODS[row["method"]])
    return row.get(setting)


def _same(setting: str, a, b) -> bool:
    return abs(float(a) - float(b)) <= 1e-9 if setting == "latency" else a == b


def setting_conflicts(rows: list[dict], configs: list[Configuration]) -> dict[str, list[str]]:
    """Per setting (:func:`_row_settings`), the methods whose rows in a folder were run with
    another value of it than these configurations' rows will be, each as
    ``"METHOD rows with VALUE, this run's VALUE"``; settings without a conflict left out."""
    out = {}
    for setting, wanted in _row_settings(configs).items():
        held = set()
        for r in rows:
            name = r.get("method")
            value = _recorded(r, setting) if name in wanted else None
            if value is not None and not _same(setting, value, wanted[name]):
                held.add((name, value))
        if held:
            unit = " s" if setting == "latency" else ""
            out[setting] = sorted(
                f"{m} rows with {setting} {v}{unit}, this run's {wanted[m]}{unit}" for m, v in held
            )
    return out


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
    :class:`ResultsFolderError` if another run holds ``out``, if ``out`` holds rows of one of
    these base case ids generated from another seed (base case ids repeat across seeds, so
    those rows would pass for these cases' own), rows of a calibrated method run with
    another calibration (a row records its calibration's label), or rows of a method run with
    another predictor backend (a row records its ``predictor``)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with FolderLock(out):
        return _run_locked(configs, out, workers, executor, ray_address, progress)


def _run_locked(configs, out: Path, workers, executor, ray_address, progress) -> dict:
    torn = repair_results(out)
    if torn is not None:
        print(
            f"{out / RESULTS_FILE}: a torn last line ({len(torn)} characters) moved to"
            f" {out / TORN_FILE}; its configuration runs again",
            file=sys.stderr,
        )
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
    for what, conflicts in setting_conflicts(rows, configs).items():
        raise ResultsFolderError(
            f"{out} holds rows run with another {what} ({'; '.join(conflicts)}); use another --out"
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


def check_calibrations(configs: Iterable[Configuration]) -> None:
    """Check, before any episode runs, that the calibration of every calibrated method covers
    the objects of every case it is run on
    (:func:`~pss_drake.calibration.files.part_for_scene`);
    :class:`~pss_drake.calibration.CalibrationError` saying which does not."""
    from pss_drake.calibration import part_for_scene
    from pss_drake.scenarios import registry

    objects: dict[str, list[str]] = {}
    loaded: dict[str, object] = {}
    for config in configs:
        spec = config.method
        if not spec.calibrated:
            continue
        case = config.case
        if case.case_id not in objects:
            scene = registry.scenario(case.scenario).build_scene(case)
            objects[case.case_id] = [o.object_id for o in scene.objects]
        if spec.name not in loaded:
            loaded[spec.name] = spec.occupancy.calibration_set()
        source = spec.occupancy.calibration_name()
        part_for_scene(loaded[spec.name], case.scenario, objects[case.case_id], source)
