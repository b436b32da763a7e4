"""Safety filters as plain classes, callable from any loop.

- :class:`BackupCbfFilterCore`: PSS / Backup CBF. Rolls the brake backup out against the
  occupancy (predicted, or current geometry held constant for the Backup CBF baseline) and
  solves the QP on the rows of :mod:`pss_drake.cbf` plus the static-obstacle HOCBF rows.
- :class:`PlainCbfFilterCore`: Plain CBF baseline. HOCBF rows on the obstacle disks at the
  current time and the static obstacles; no backup rollout.

Both return a :class:`FilterResult`. On any failure (whole-plane or stale occupancy, NaN state
or nominal, infeasible/inaccurate/failed QP) ``u`` is the brake ``π_b(x)``, never ``u_nom``.
Wrong shapes or types raise ``ValueError`` at the call, before any row is built.
"""

from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass

import numpy as np

from pss_drake.cbf import (
    ROW_DISK,
    ROW_STATIC,
    FilterConfig,
    OccupancyGrid,
    backup_rows,
    occupancy_grid,
)
from pss_drake.dynamics import BackupFlow, DoubleIntegratorBrakeFlow, pi_b
from pss_drake.immutable import SharedOnCopy, read_only
from pss_drake.obstacles import (
    NO_OBSTACLES,
    StaticObstacles,
    disk_signed_distance,
    hocbf_rows,
    static_obstacle_rows,
)
from pss_drake.occupancy import Occupancy, interpolate
from pss_drake.qp import SafetyQp, SolveStatus


class FilterStatus(enum.Enum):
    """Why the filter returned what it returned."""

    OK = "ok"
    """QP solved and checked; ``u`` is the minimally modified nominal."""
    INFEASIBLE = "infeasible"
    """QP infeasible (e.g. outside the recoverable set); ``u = π_b(x)``."""
    INACCURATE = "inaccurate"
    """QP solution failed the post-solve check; ``u = π_b(x)``."""
    SOLVER_FAILED = "solver_failed"
    """QP solver failed; ``u = π_b(x)``."""
    WHOLE_PLANE = "whole_plane"
    """Invalid or missing prediction: the whole plane is occupied; ``u = π_b(x)``."""
    STALE_OCCUPANCY = "stale_occupancy"
    """The occupancy has no node after the current time; ``u = π_b(x)``."""
    INVALID_STATE = "invalid_state"
    """Non-finite state; ``u = π_b(x)`` if the velocity is finite, else zero acceleration."""
    INVALID_NOMINAL = "invalid_nominal"
    """Non-finite nominal input; ``u = π_b(x)``."""
    PENDING = "pending"
    """No tick has run yet (placeholder result, zero input)."""


_QP_STATUS = {
    SolveStatus.SOLVED: FilterStatus.OK,
    SolveStatus.INFEASIBLE: FilterStatus.INFEASIBLE,
    SolveStatus.INACCURATE: FilterStatus.INACCURATE,
    SolveStatus.FAILED: FilterStatus.SOLVER_FAILED,
}
_NO_ROWS = (np.zeros((0, 2)), np.zeros(0), np.zeros(0))
_INTERVENTION_TOLERANCE = 1e-6
"""``‖u − u_nom‖_∞`` above this [m/s²] counts as an intervention."""


_RESULT_ARRAYS = (
    "u",
    "u_nom",
    "u_backup",
    "active_rows",
    "active_kinds",
    "backup_times",
    "backup_positions",
)
"""The array fields of a :class:`FilterResult` (read-only)."""


@dataclass(frozen=True, eq=False)
class FilterResult(SharedOnCopy):
    """One filter tick.

    - ``u``: (2,) filtered acceleration [m/s²]; ``status``: :class:`FilterStatus`.
    - ``u_nom``: (2,) nominal received; ``u_backup``: (2,) ``π_b(x)`` (zeros if unknown).
    - ``t``: tick time [s].
    - ``h_C_min``: smallest occupancy margin along the backup (Plain CBF: current disks) [m];
      ``h_S_min``: smallest terminal margin; ``h_static_min``: smallest static barrier [m].
      ``+inf`` where there is no such row, ``nan`` where not computed.
    - ``n_rows``: rows assembled; ``n_rows_solver``: rows left after the QP presolve.
    - ``active_rows``: (n_active,) indices of active rows; ``active_kinds``: (n_active,) their
      ``ROW_*`` kinds (see :mod:`pss_drake.cbf`).
    - ``solve_time_s``: QP time; ``tick_time_s``: whole tick (rows + QP) [s].
    - ``backup_times``: (n_s,) absolute node times; ``backup_positions``: (n_s, 2) the backup
      rollout, for drawing.
    - ``qp_iterations``: solver iterations (0 when no solve was needed); ``qp_refined``: the
      answer came from the exact polish of OSQP's iterate.

    The arrays are read-only copies, so a result is immutable and copying it returns it.
    """

    u: np.ndarray
    status: FilterStatus
    u_nom: np.ndarray
    u_backup: np.ndarray
    t: float
    h_C_min: float
    h_S_min: float
    h_static_min: float
    n_rows: int
    n_rows_solver: int
    active_rows: np.ndarray
    active_kinds: np.ndarray
    solve_time_s: float
    tick_time_s: float
    backup_times: np.ndarray
    backup_positions: np.ndarray
    qp_iterations: int = 0
    qp_refined: bool = False

    def __post_init__(self) -> None:
        for name in _RESULT_ARRAYS:
            object.__setattr__(self, name, read_only(getattr(self, name)))

    @property
    def ok(self) -> bool:
        return self.status is FilterStatus.OK

    @property
    def intervened(self) -> bool:
        """True when ``u`` differs from ``u_nom`` (filter active or fallback)."""
        if not np.all(np.isfinite(self.u_nom)):
            return True
        return bool(np.max(np.abs(self.u - self.u_nom)) > _INTERVENTION_TOLERANCE)

    @classmethod
    def initial(cls, t: float = 0.0) -> FilterResult:
        """Placeholder before the first tick (zero input, no rows)."""
        start = time.perf_counter()
        return _result(np.zeros(2), FilterStatus.PENDING, np.zeros(2), np.zeros(2), t, start)


def _min(values: np.ndarray) -> float:
    return float(np.min(values)) if values.size else float("inf")


def _result(
    u: np.ndarray,
    status: FilterStatus,
    u_nom: np.ndarray,
    u_backup: np.ndarray,
    t: float,
    start: float,
    *,
    h_C_min: float = float("nan"),
    h_S_min: float = float("nan"),
    h_static_min: float = float("nan"),
    n_rows: int = 0,
    n_rows_solver: int = 0,
    active_rows: np.ndarray | None = None,
    active_kinds: np.ndarray | None = None,
    solve_time_s: float = 0.0,
    backup_times: np.ndarray | None = None,
    backup_positions: np.ndarray | None = None,
    qp=None,
) -> FilterResult:
    return FilterResult(
        u=u,
        status=status,
        u_nom=u_nom,
        u_backup=u_backup,
        t=float(t),
        h_C_min=h_C_min,
        h_S_min=h_S_min,
        h_static_min=h_static_min,
        n_rows=n_rows,
        n_rows_solver=n_rows_solver,
        active_rows=active_rows if active_rows is not None else np.zeros(0, dtype=int),
        active_kinds=active_kinds if active_kinds is not None else np.zeros(0, dtype=np.int8),
        solve_time_s=solve_time_s,
        tick_time_s=time.perf_counter() - start,
        backup_times=backup_times if backup_times is not None else np.zeros(0),
        backup_positions=backup_positions if backup_positions is not None else np.zeros((0, 2)),
        qp_iterations=qp.iterations if qp is not None else 0,
        qp_refined=qp.refined if qp is not None else False,
    )


def _check_inputs(
    x: np.ndarray, u_nom: np.ndarray, occupancy: Occupancy, t: float, who: str
) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(x, dtype=float)
    u_nom = np.asarray(u_nom, dtype=float)
    if x.shape != (4,):
        raise ValueError(f"{who}: state x must have shape (4,) [px, py, vx, vy], got {x.shape}")
    if u_nom.shape != (2,):
        raise ValueError(f"{who}: u_nom must have shape (2,) [ax, ay], got {u_nom.shape}")
    if not isinstance(occupancy, Occupancy):
        raise ValueError(
            f"{who}: occupancy must be a pss_drake.occupancy.Occupancy, got "
            f"{type(occupancy).__name__}; use whole_plane(t) when there is no prediction"
        )
    if not np.isfinite(t):
        raise ValueError(f"{who}: time t must be finite, got {t}")
    return x, u_nom


class _FilterCoreBase:
    """Shared input checks, fallbacks and QP call."""

    name = "filter"

    def __init__(
        self,
        config: FilterConfig | None = None,
        *,
        static_obstacles: StaticObstacles = NO_OBSTACLES,
    ) -> None:
        self.config = config if config is not None else FilterConfig()
        if not isinstance(static_obstacles, StaticObstacles):
            raise ValueError("static_obstacles must be a pss_drake.obstacles.StaticObstacles")
        self.static_obstacles = static_obstacles
        self._qp = SafetyQp(self.config.W, self.config.backup.a_max, self.config.qp)

    def _brake(self, x: np.ndarray) -> np.ndarray:
        v = x[2:4]
        return pi_b(x, self.config.backup) if np.all(np.isfinite(v)) else np.zeros(2)

    def _precheck(self, x, u_nom, occupancy, t, start) -> FilterResult | None:
        """A fallback result for bad state / nominal / occupancy, or None to go on."""
        # A sum is non-finite iff an entry is NaN/inf (or it overflows, also rejected).
        if not math.isfinite(float(x.sum())):
            u = self._brake(x)
            return _result(u, FilterStatus.INVALID_STATE, u_nom, u, t, start)
        if not math.isfinite(float(u_nom.sum())):
            u = pi_b(x, self.config.backup)
            return _result(u, FilterStatus.INVALID_NOMINAL, u_nom, u, t, start)
        if not occupancy.valid:
            u = pi_b(x, self.config.backup)
            return _result(u, FilterStatus.WHOLE_PLANE, u_nom, u, t, start)
        return None

    def _static_rows(self, x, static_obstacles: StaticObstacles | None):
        obstacles = static_obstacles if static_obstacles is not None else self.static_obstacles
        if not isinstance(obstacles, StaticObstacles):
            raise ValueError("static_obstacles must be a pss_drake.obstacles.StaticObstacles")
        if obstacles.count == 0:
            return _NO_ROWS
        return static_obstacle_rows(obstacles, x, self.config.clearance, self.config.hocbf)


class BackupCbfFilterCore(_FilterCoreBase):
    """PSS / Backup CBF filter: brake backup rolled out against the occupancy.

    ``flow`` is the backup rollout (default: closed form for the double integrator; an
    :class:`~pss_drake.dynamics.Rk4BackupFlow` works too). The occupancy's constraint grid is
    cached for the last occupancy seen (a pure function of it).
    """

    name = "BackupCbfFilterCore"

    def __init__(
        self,
        config: FilterConfig | None = None,
        *,
        flow: BackupFlow | None = None,
        static_obstacles: StaticObstacles = NO_OBSTACLES,
    ) -> None:
        super().__init__(config, static_obstacles=static_obstacles)
        self.flow = flow if flow is not None else DoubleIntegratorBrakeFlow(self.config.backup)
        self._grid_cache: tuple[Occupancy, OccupancyGrid] | None = None

    def _grid(self, occupancy: Occupancy) -> OccupancyGrid:
        cached = self._grid_cache
        if cached is not None and cached[0] is occupancy:
            return cached[1]
        grid = occupancy_grid(occupancy, self.config)
        self._grid_cache = (occupancy, grid)
        return grid

    def tick(
        self,
        x: np.ndarray,
        u_nom: np.ndarray,
        occupancy: Occupancy,
        t: float,
        static_obstacles: StaticObstacles | None = None,
    ) -> FilterResult:
        """Filter ``u_nom`` (2,) at state ``x`` (4,) and time ``t`` against ``occupancy``.

        ``static_obstacles`` overrides the constructor's for this tick.
        """
        start = time.perf_counter()
        x, u_nom = _check_inputs(x, u_nom, occupancy, t, self.name)
        fallback = self._precheck(x, u_nom, occupancy, t, start)
        if fallback is not None:
            return fallback
        grid = self._grid(occupancy)
        rows = backup_rows(x, t, grid, self.flow, self.config)
        u_backup = rows.u_backup
        if grid.tau.size and rows.h.size == 0:
            return _result(u_backup, FilterStatus.STALE_OCCUPANCY, u_nom, u_backup, t, start)
        A_st, b_st, h_st = self._static_rows(x, static_obstacles)
        n_occ = rows.n_occupancy
        h_C_min = float(rows.h[:n_occ].min()) if n_occ else float("inf")
        h_S_min = float(rows.h[n_occ:].min()) if rows.h.size > n_occ else float("inf")
        if h_st.size:
            A = np.concatenate([rows.A, A_st])
            b = np.concatenate([rows.b, b_st])
            kinds = np.concatenate([rows.kind, np.full(h_st.size, ROW_STATIC, np.int8)])
        else:
            A, b, kinds = rows.A, rows.b, rows.kind
        qp = self._qp.solve(A, b, u_nom, u_backup)
        return _result(
            qp.u,
            _QP_STATUS[qp.status],
            u_nom,
            u_backup,
            t,
            start,
            h_C_min=h_C_min,
            h_S_min=h_S_min,
            h_static_min=_min(h_st),
            n_rows=b.size,
            n_rows_solver=qp.n_rows_solver,
            active_rows=qp.active_rows,
            active_kinds=kinds[qp.active_rows],
            solve_time_s=qp.solve_time_s,
            backup_times=rows.rollout.s + t,
            backup_positions=rows.rollout.positions,
            qp=qp,
        )


class PlainCbfFilterCore(_FilterCoreBase):
    """Plain CBF baseline: HOCBF rows on the current obstacle disks and the static obstacles.

    The disks are the occupancy at the tick time (interpolated, held beyond its nodes), with
    clearance ``r_R + ε``; no backup, no prediction of motion.
    """

    name = "PlainCbfFilterCore"

    def tick(
        self,
        x: np.ndarray,
        u_nom: np.ndarray,
        occupancy: Occupancy,
        t: float,
        static_obstacles: StaticObstacles | None = None,
    ) -> FilterResult:
        """Filter ``u_nom`` (2,) at state ``x`` (4,) and time ``t``; see the class docstring."""
        start = time.perf_counter()
        x, u_nom = _check_inputs(x, u_nom, occupancy, t, self.name)
        fallback = self._precheck(x, u_nom, occupancy, t, start)
        if fallback is not None:
            return fallback
        u_backup = pi_b(x, self.config.backup)
        centers, radii = interpolate(occupancy, np.array([t]))
        d, grad, hess = disk_signed_distance(centers[:, 0], radii[:, 0], x[:2])
        A_d, b_d, h_d = hocbf_rows(d, grad, hess, x, self.config.clearance, self.config.hocbf)
        A_st, b_st, h_st = self._static_rows(x, static_obstacles)
        A = np.concatenate([A_d, A_st])
        b = np.concatenate([b_d, b_st])
        qp = self._qp.solve(A, b, u_nom, u_backup)
        kinds = np.concatenate(
            [np.full(h_d.size, ROW_DISK, np.int8), np.full(h_st.size, ROW_STATIC, np.int8)]
        )
        return _result(
            qp.u,
            _QP_STATUS[qp.status],
            u_nom,
            u_backup,
            t,
            start,
            h_C_min=_min(h_d),
            h_S_min=float("inf"),
            h_static_min=_min(h_st),
            n_rows=h_d.size + h_st.size,
            n_rows_solver=qp.n_rows_solver,
            active_rows=qp.active_rows,
            active_kinds=kinds[qp.active_rows],
            solve_time_s=qp.solve_time_s,
            qp=qp,
        )
