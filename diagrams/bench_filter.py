"""Per-tick latency of the Backup CBF filter (rows + QP).

For 20, 80 and 160 rows, OSQP and DAQP, in the core (:class:`BackupCbfFilterCore.tick`) and
through the Drake system (:class:`BackupCbfFilter`: inputs set, forced update, output read).

Each row count is a scene where the robot drives at 0.6 m/s toward a goal across the path of
disks that move in and come to rest in its way, so the filter intervenes. Predictions are
issued at 1 Hz (as in PSS) on 0.1 s nodes; the horizon is chosen so the rows over each 1 s
window average the target (they fall by 10 per object and second as nodes expire). The ticks
are recorded once and replayed identically for every backend and for the system, after one
untimed warm-up pass (first OSQP workspace setups); each case is timed ``--repeat`` times and
the pass with the lowest median is kept (other load on a shared machine only adds time).

``pss-drake bench filter`` prints a table of medians and p99s, or with ``--json`` the figures
(``core_us_median_80``, ``core_us_p99_80``, ``system_us_median_80``, ``osqp_daqp_ratio_80``
and the rest; ``core_*``/``system_*`` without a backend suffix are the default backend).
"""

from __future__ import annotations

import platform
import sys
import time
from dataclasses import dataclass

import numpy as np

from pss_drake.cbf import FilterConfig
from pss_drake.filters import BackupCbfFilterCore, FilterStatus
from pss_drake.nominal import NominalConfig, nominal_acceleration
from pss_drake.occupancy import Occupancy
from pss_drake.qp import QpConfig

ROW_TARGETS = (20, 80, 160)
"""Rows per tick benchmarked."""
BACKENDS = ("osqp", "daqp")
DEFAULT_BACKEND = QpConfig().backend
PERIOD = 0.02
"""Filter period [s] (50 Hz)."""
PREDICTION_PERIOD = 1.0
"""Predictions are requested at 1 Hz (the paper)."""
NODE_STEP = 0.1
"""Prediction node spacing [s] (the paper's ceiling forecasts, at 0.1 s)."""
EPISODE = 5.0
"""Length of one recorded episode [s]."""
GOAL = np.array([4.0, 0.0])
"""Goal of the nominal controller [m]."""


@dataclass(frozen=True)
class Tick:
    x: np.ndarray
    u_nom: np.ndarray
    occupancy: Occupancy
    t: float


def _objects_and_horizon(rows: int) -> tuple[int, float]:
    """Objects and horizon H whose rows average ``rows`` over a 1 s prediction window:
    n_obj·(10 H − 5) occupancy rows on average, plus 1 + n_obj terminal rows."""
    n_obj = 1 if rows <= 100 else 2
    per_object = (rows - 1 - n_obj) / n_obj
    return n_obj, (per_object + 0.5 / NODE_STEP * PREDICTION_PERIOD) * NODE_STEP


@dataclass(frozen=True)
class _Paths:
    """Disks entering the route from the side and resting on it (like a fallen panel or a
    ball stopped by the stack): rest x, start y, start and rest times, each (n_obj,)."""

    x_rest: np.ndarray
    y_start: np.ndarray
    t_start: np.ndarray
    t_rest: np.ndarray

    @classmethod
    def draw(cls, rng: np.random.Generator, n_obj: int) -> _Paths:
        return cls(
            rng.uniform(1.2, 2.0, n_obj) + 0.9 * np.arange(n_obj),
            rng.choice([-1.0, 1.0], n_obj) * rng.uniform(1.2, 2.0, n_obj),
            rng.uniform(0.3, 1.0, n_obj),
            rng.uniform(1.8, 2.6, n_obj),
        )

    def centers(self, times: np.ndarray) -> np.ndarray:
        """(n_obj, n_times, 2) disk centres at absolute ``times``."""
        n_obj = self.x_rest.size
        c = np.zeros((n_obj, times.size, 2))
        for j in range(n_obj):
            c[j, :, 0] = self.x_rest[j]
            c[j, :, 1] = np.interp(times, [self.t_start[j], self.t_rest[j]], [self.y_start[j], 0.0])
        return c


def record_ticks(rows: int, n_ticks: int, seed: int) -> list[Tick]:
    """Closed-loop ticks (DAQP filter, exact double integrator) for a scene of ``rows`` rows."""
    rng = np.random.default_rng(seed)
    n_obj, horizon = _objects_and_horizon(rows)
    nominal = NominalConfig(speed=0.6)
    recorder = BackupCbfFilterCore(FilterConfig(qp=QpConfig(backend="daqp")))
    ticks: list[Tick] = []
    n_nodes = int(round(horizon / NODE_STEP))
    per_prediction = int(round(PREDICTION_PERIOD / PERIOD))
    while len(ticks) < n_ticks:
        paths = _Paths.draw(rng, n_obj)
        radius = rng.uniform(0.2, 0.4, n_obj)
        x = np.array([rng.uniform(-1.2, -0.8), rng.uniform(-0.1, 0.1), 0.5, 0.0])
        occupancy = None
        for k in range(int(round(EPISODE / PERIOD))):
            t = k * PERIOD
            if k % per_prediction == 0:
                times = t + NODE_STEP * np.arange(1, n_nodes + 1)
                radii = np.repeat(radius[:, None], times.size, axis=1)
                occupancy = Occupancy(paths.centers(times), radii, times, t)
            u_nom = nominal_acceleration(x[:2], x[2:], GOAL, nominal)
            ticks.append(Tick(x.copy(), u_nom, occupancy, t))
            u = recorder.tick(x, u_nom, occupancy, t).u
            x = np.concatenate([x[:2] + x[2:] * PERIOD + 0.5 * u * PERIOD**2, x[2:] + u * PERIOD])
    return ticks[:n_ticks]


def _quietest(passes: list[np.ndarray]) -> np.ndarray:
    """The pass with the lowest median: other load on the machine only ever adds time."""
    return min(passes, key=lambda p: float(np.median(p)))


def time_core(ticks: list[Tick], backend: str, repeat: int = 1) -> tuple[np.ndarray, dict]:
    """Per-tick wall time [µs] of ``BackupCbfFilterCore.tick`` (quietest of ``repeat``
    passes) and outcome counts."""
    core = BackupCbfFilterCore(FilterConfig(qp=QpConfig(backend=backend)))
    for tick in ticks:  # warm-up: OSQP workspaces, caches
        core.tick(tick.x, tick.u_nom, tick.occupancy, tick.t)
    passes = []
    for _ in range(repeat):
        times, rows, solver_rows, statuses, qp_ticks = [], [], [], {}, 0
        for tick in ticks:
            start = time.perf_counter()
            result = core.tick(tick.x, tick.u_nom, tick.occupancy, tick.t)
            times.append(time.perf_counter() - start)
            rows.append(result.n_rows)
            solver_rows.append(result.n_rows_solver)
            statuses[result.status.value] = statuses.get(result.status.value, 0) + 1
            qp_ticks += result.intervened
        passes.append(np.asarray(times) * 1e6)
    info = {
        "rows_mean": float(np.mean(rows)),
        "rows_min": int(np.min(rows)),
        "rows_max": int(np.max(rows)),
        "qp_rows_median": float(np.median(solver_rows)),
        "statuses": statuses,
        "intervened_fraction": qp_ticks / len(ticks),
    }
    return _quietest(passes), info


def time_system(ticks: list[Tick], backend: str, repeat: int = 1) -> np.ndarray:
    """Per-tick wall time [µs] through the Drake system: fix the inputs, run the forced
    update (the same handler as the periodic event), read ``u`` (quietest of ``repeat``)."""
    from pydrake.common.value import AbstractValue

    from pss_drake.systems.filters import BackupCbfFilter

    system = BackupCbfFilter(config=FilterConfig(qp=QpConfig(backend=backend)))
    context = system.CreateDefaultContext()
    state_port = system.GetInputPort("planar_state")
    u_nom_port = system.GetInputPort("u_nom")
    occupancy_port = system.GetInputPort("occupancy")
    u_port = system.GetOutputPort("u")

    def run(tick: Tick, last: Occupancy | None) -> None:
        context.SetTime(tick.t)
        state_port.FixValue(context, tick.x)
        u_nom_port.FixValue(context, tick.u_nom)
        if tick.occupancy is not last:  # a new prediction (1 Hz), as an upstream would
            occupancy_port.FixValue(context, AbstractValue.Make(tick.occupancy))
        system.ExecuteForcedEvents(context, publish=False)
        u_port.Eval(context)

    last = None
    for tick in ticks:
        run(tick, last)
        last = tick.occupancy
    passes = []
    for _ in range(repeat):
        times, last = [], None
        for tick in ticks:
            start = time.perf_counter()
            run(tick, last)
            times.append(time.perf_counter() - start)
            last = tick.occupancy
        passes.append(np.asarray(times) * 1e6)
    return _quietest(passes)


def _versions() -> dict:
    import daqp  # noqa: F401
    import osqp

    versions = {"python": platform.python_version(), "numpy": np.__version__}
    versions["osqp"] = getattr(osqp, "__version__", "?")
    try:
        from importlib.metadata import version

        versions["daqp"] = version("daqp")
        versions["drake"] = version("drake")
    except Exception:  # metadata is informative only
        pass
    return versions


def bench(ticks: int, repeat: int, seed: int = 0, system: bool = True) -> tuple[dict, list]:
    """Time the filter for every row target and backend (module docstring): the figures, and
    per case ``(rows, backend, core_us, system_us, info)`` for a table."""
    from tqdm import tqdm

    if ticks < 10 or repeat < 1:
        raise ValueError(f"ticks must be >= 10 and repeat >= 1, got {ticks}, {repeat}")
    figures: dict = {"ticks": ticks, "repeat": repeat, "default_backend": DEFAULT_BACKEND}
    table = []
    cases = [(rows, backend) for rows in ROW_TARGETS for backend in BACKENDS]
    recorded = {rows: record_ticks(rows, ticks, seed + rows) for rows in ROW_TARGETS}
    for rows, backend in tqdm(cases, desc="bench filter", file=sys.stderr):
        core_us, info = time_core(recorded[rows], backend, repeat)
        system_us = time_system(recorded[rows], backend, repeat) if system else None
        key = f"{rows}_{backend}"
        figures[f"core_us_median_{key}"] = float(np.median(core_us))
        figures[f"core_us_p99_{key}"] = float(np.percentile(core_us, 99))
        if system_us is not None:
            figures[f"system_us_median_{key}"] = float(np.median(system_us))
            figures[f"system_us_p99_{key}"] = float(np.percentile(system_us, 99))
        figures[f"rows_mean_{rows}"] = info["rows_mean"]
        figures[f"rows_range_{rows}"] = [info["rows_min"], info["rows_max"]]
        figures[f"qp_rows_median_{key}"] = info["qp_rows_median"]
        figures[f"intervened_fraction_{rows}"] = info["intervened_fraction"]
        solved = sum(n for s, n in info["statuses"].items() if s == FilterStatus.OK.value)
        figures[f"fallback_ticks_{key}"] = ticks - solved
        table.append((rows, backend, core_us, system_us, info))
    for rows in ROW_TARGETS:
        for stat in ("median", "p99"):
            figures[f"core_us_{stat}_{rows}"] = figures[f"core_us_{stat}_{rows}_{DEFAULT_BACKEND}"]
            if system:
                figures[f"system_us_{stat}_{rows}"] = figures[
                    f"system_us_{stat}_{rows}_{DEFAULT_BACKEND}"
                ]
        figures[f"osqp_daqp_ratio_{rows}"] = (
            figures[f"core_us_median_{rows}_osqp"] / figures[f"core_us_median_{rows}_daqp"]
        )
    figures["machine"] = f"{platform.machine()} {platform.processor() or ''}".strip()
    figures["versions"] = _versions()
    return figures, table
