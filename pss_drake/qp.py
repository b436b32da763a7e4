"""The safety filter's 2-variable QP.

    min_u ½ (u − u_nom)ᵀ W (u − u_nom)   s.t.   A u ≥ b,   |u_i| ≤ a_max.

Backends:

- OSQP (as in the paper): one workspace per row-capacity bucket (powers of two; unused rows
  are free), set up once, then only its data is updated; warm-started from a primal-dual guess
  (``u_nom`` projected onto its most violated row); tolerances 1e-6 and solution polishing.
  A backup rollout yields many nearly parallel, nearly active rows (successive nodes of one
  object), on which ADMM converges slowly and OSQP's polish often fails: when it fails, the
  iterate is polished exactly (:func:`_active_set_polish`, an active-set enumeration over
  the nearly active constraints, possible because the problem has two variables).
- DAQP (exact dual active set).

Both share an exact presolve: unit row normals; rows implied by the box dropped; rows no
input in the box can satisfy reported infeasible; a feasible ``u_nom`` returned as is (the
unique optimum); rows implied by another row on a region that holds the optimum dropped
(:func:`_drop_implied`). After every solve the residuals of *all* rows and of the box are
checked, and the stationarity of the multipliers. Any infeasible, inaccurate or failed solve
returns the caller's fallback input (the backup ``π_b(x)``), never ``u_nom``.
"""

from __future__ import annotations

import contextlib
import enum
import io
import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

_ROW_NORM_FLOOR = 1e-12
"""Rows with ‖A_i‖ below this carry no input dependence: they hold iff b_i ≤ 0."""
_DISCARD = io.StringIO()
"""Sink for OSQP's console messages (truncated after each solve)."""
_OSQP_INFINITY = 1e30
"""Stand-in for ±∞ bounds (OSQP clips to its OSQP_INFTY; DAQP treats ≥ 1e30 as unbounded)."""


class SolveStatus(enum.Enum):
    """Outcome of one QP solve."""

    SOLVED = "solved"
    """Solved and checked: rows, box and stationarity within tolerance."""
    INFEASIBLE = "infeasible"
    """No input satisfies the rows and the box (detected by presolve or the solver)."""
    INACCURATE = "inaccurate"
    """The solver reported an inaccurate solution, or the post-solve check failed."""
    FAILED = "failed"
    """The solver failed (iteration limit, error, non-finite data)."""


@dataclass(frozen=True)
class QpConfig:
    """QP backend and tolerances."""

    backend: str = "osqp"
    """``"osqp"`` (the paper's solver) or ``"daqp"`` (exact active set, faster)."""
    eps_abs: float = 1e-6
    """OSQP absolute tolerance; loose tolerances (1e-3) are off by ~2e-2 here, and 1e-8
    makes ADMM stall on nearly parallel rows; polishing then makes the answer exact."""
    eps_rel: float = 1e-6
    """OSQP relative tolerance."""
    max_iter: int = 1000
    """OSQP iteration limit; the iterate reached is then polished (or the solve fails)."""
    polish: bool = True
    """OSQP solution polishing (recovers the exact active-set solution)."""
    daqp_primal_tol: float = 1e-10
    """DAQP primal feasibility tolerance."""
    residual_tolerance: float = 1e-6
    """Largest accepted row or box violation after the solve [m/s² along a unit row normal]."""
    stationarity_tolerance: float = 1e-5
    """Largest accepted ‖W(u − u_nom) + Aᵀλ‖_∞ with the solver's multipliers λ [m/s²]."""
    active_tolerance: float = 1e-6
    """A row is reported active when its slack is below this [m/s² along the unit normal]."""
    min_capacity: int = 8
    """Smallest OSQP workspace (rows); workspaces come in powers of two above it."""
    presolve: bool = True
    """Drop rows implied on a region that holds the optimum (exact); see ``_drop_implied``."""
    dominance_rounds: int = 2
    """Candidate rows tried by that presolve when the projection shortcut does not apply."""
    warm_start_projection: bool = True
    """Warm-start OSQP from ``u_nom`` projected onto its most violated row (that row's
    multiplier set); otherwise OSQP warm-starts from its previous solution."""
    polish_slack: float = 1e-2
    """Exact polish: constraints with slack below this at OSQP's answer are candidates [m/s²]."""
    polish_candidates: int = 8
    """Exact polish: at most this many candidates (the least slack), so ≤ 36 active sets."""

    def __post_init__(self) -> None:
        if self.backend not in ("osqp", "daqp"):
            raise ValueError(f"QpConfig.backend must be 'osqp' or 'daqp', got {self.backend!r}")


@dataclass(frozen=True)
class QpResult:
    """Result of :meth:`SafetyQp.solve`.

    - ``u``: (2,) the filtered input (the fallback unless ``status`` is SOLVED).
    - ``status``: :class:`SolveStatus`.
    - ``active_rows``: (n_active,) indices of rows with slack below the active tolerance
      (empty unless solved).
    - ``n_rows_solver``: rows left after presolve (what the solver saw, box excluded).
    - ``max_residual``: largest row/box violation of the solver's answer [m/s²] (NaN if none).
    - ``iterations``: solver iterations.
    - ``solve_time_s``: wall time of presolve + solve + check [s].
    - ``refined``: the answer came from the exact active-set polish of OSQP's iterate.
    """

    u: np.ndarray
    status: SolveStatus
    active_rows: np.ndarray
    n_rows_solver: int
    max_residual: float
    iterations: int
    solve_time_s: float
    refined: bool = False


def _dense_csc(M: np.ndarray) -> sp.csc_matrix:
    """CSC matrix with every entry stored (explicit zeros kept) so data updates keep the
    sparsity pattern that OSQP factorised at setup."""
    rows, cols = M.shape
    return sp.csc_matrix(
        (M.ravel(order="F"), np.tile(np.arange(rows), cols), np.arange(0, rows * cols + 1, rows)),
        shape=M.shape,
    )


class _OsqpWorkspace:
    """One OSQP problem of fixed size: ``capacity`` rows plus the 2 box rows."""

    def __init__(self, capacity: int, W: np.ndarray, a_max: float, config: QpConfig) -> None:
        import osqp

        self.capacity = capacity
        self._rows_used = 0
        self.C = np.zeros((capacity + 2, 2))
        self.C[capacity:] = np.eye(2)
        self.lower = np.full(capacity + 2, -_OSQP_INFINITY)
        self.upper = np.full(capacity + 2, _OSQP_INFINITY)
        self.lower[capacity:], self.upper[capacity:] = -a_max, a_max
        self.solver = osqp.OSQP()
        self.solver.setup(
            sp.csc_matrix(np.triu(W)),
            np.zeros(2),
            _dense_csc(self.C),
            self.lower.copy(),
            self.upper.copy(),
            eps_abs=config.eps_abs,
            eps_rel=config.eps_rel,
            max_iter=config.max_iter,
            polishing=config.polish,
            warm_starting=True,
            verbose=False,
        )
        self.solved_status = osqp.SolverStatus.OSQP_SOLVED
        self.infeasible_status = (
            osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE,
            osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE,
        )
        # An approximate iterate worth polishing.
        self.approximate_status = (
            osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
            osqp.SolverStatus.OSQP_MAX_ITER_REACHED,
        )

    def solve(
        self,
        A: np.ndarray,
        b: np.ndarray,
        q: np.ndarray,
        x0: np.ndarray | None = None,
        y0_rows: np.ndarray | None = None,
    ):
        k = A.shape[0]
        self.C[:k] = A
        self.lower[:k] = b
        if k < self._rows_used:  # free the rows the previous problem used
            self.C[k : self._rows_used] = 0.0
            self.lower[k : self._rows_used] = -_OSQP_INFINITY
        self._rows_used = k
        self.solver.update(q=q, l=self.lower, Ax=self.C.ravel(order="F"))
        if x0 is not None:
            y0 = np.zeros(self.capacity + 2)
            y0[:k] = y0_rows
            self.solver.warm_start(x=x0, y=y0)
        # OSQP's polish writes "Polishing not needed" to sys.stdout even when not verbose.
        with contextlib.redirect_stdout(_DISCARD):
            result = self.solver.solve(raise_error=False)
        _DISCARD.seek(0)
        _DISCARD.truncate()
        status = result.info.status_val
        if status == self.solved_status:
            outcome = SolveStatus.SOLVED
        elif status in self.infeasible_status:
            outcome = SolveStatus.INFEASIBLE
        elif status in self.approximate_status:
            outcome = SolveStatus.INACCURATE
        else:
            outcome = SolveStatus.FAILED
        y = np.asarray(result.y)
        polished = result.info.status_polish == 1
        return (
            np.array(result.x),
            outcome,
            y[:k],
            y[self.capacity :],
            int(result.info.iter),
            polished,
        )


def _active_set_polish(
    A_k: np.ndarray,
    b_k: np.ndarray,
    u_nom: np.ndarray,
    u_approx: np.ndarray,
    W: np.ndarray,
    a_max: float,
    config: QpConfig,
):
    """Exact polish of an approximate solution of the 2-variable QP.

    The constraints (rows and the four box sides) nearly active at ``u_approx`` are the
    candidates; each single candidate and each pair is taken as the active set (projection of
    ``u_nom`` onto a line, or a vertex), and the cheapest candidate point that is feasible for
    every constraint with non-negative multipliers is returned, with multipliers in the OSQP
    sign convention. A feasible KKT point of a convex QP is its optimum. Returns None when no
    candidate qualifies. Like OSQP's own polish, but it does not fail on the nearly parallel,
    nearly active rows of a backup rollout.
    """
    tol = config.residual_tolerance
    N = np.concatenate([A_k, np.eye(2), -np.eye(2)])
    d = np.concatenate([b_k, np.full(4, -a_max)])
    slack = N @ u_approx - d
    near = np.flatnonzero(slack <= config.polish_slack)
    if near.size == 0:
        return None
    if near.size > config.polish_candidates:
        near = near[np.argsort(slack[near])[: config.polish_candidates]]
    Winv = np.linalg.inv(W)
    Nc, dc = N[near], d[near]
    k = near.size
    points, multipliers, actives = [], [], []
    # Single active constraint: u = u_nom + λ W⁻¹ n, n·u = d.
    g = Nc @ Winv
    lam1 = (dc - Nc @ u_nom) / np.einsum("ij,ij->i", g, Nc)
    points.append(u_nom + lam1[:, None] * g)
    multipliers.append(np.stack([lam1, np.zeros(k)], axis=1))
    actives.append(np.stack([np.arange(k), np.arange(k)], axis=1))
    # Two active constraints: the vertex n_i·u = d_i, n_j·u = d_j.
    if k >= 2:
        i, j = np.triu_indices(k, 1)
        M = np.stack([Nc[i], Nc[j]], axis=1)  # (p, 2, 2), rows n_i, n_j
        det = M[:, 0, 0] * M[:, 1, 1] - M[:, 0, 1] * M[:, 1, 0]
        ok = np.abs(det) > _ROW_NORM_FLOOR
        if np.any(ok):
            M, i, j = M[ok], i[ok], j[ok]
            V = np.linalg.solve(M, np.stack([dc[i], dc[j]], axis=1)[:, :, None])[:, :, 0]
            # W (u − u_nom) = λ_i n_i + λ_j n_j  ⇔  Mᵀ λ = W (u − u_nom).
            rhs = (V - u_nom) @ W.T
            lam2 = np.linalg.solve(np.transpose(M, (0, 2, 1)), rhs[:, :, None])[:, :, 0]
            points.append(V)
            multipliers.append(lam2)
            actives.append(np.stack([i, j], axis=1))
    U = np.concatenate(points)
    lam = np.concatenate(multipliers)
    act = np.concatenate(actives)
    feasible = np.all(U @ N.T - d >= -tol, axis=1) & np.all(lam >= -tol, axis=1)
    if not np.any(feasible):
        return None
    cost = np.einsum("ij,jk,ik->i", U - u_nom, W, U - u_nom)
    best = np.flatnonzero(feasible)[np.argmin(cost[feasible])]
    lam_full = np.zeros(N.shape[0])
    np.add.at(lam_full, near[act[best]], lam[best])  # a single constraint carries (λ, 0)
    # OSQP convention: W(u − u_nom) + Aᵀ y = 0 with y ≤ 0 on active lower bounds.
    y_rows = -lam_full[: b_k.size]
    y_box = -lam_full[b_k.size : b_k.size + 2] + lam_full[b_k.size + 2 :]
    return U[best], y_rows, y_box


def _drop_implied(
    A_k: np.ndarray,
    b_k: np.ndarray,
    keep: np.ndarray,
    violation: np.ndarray,
    u_nom: np.ndarray,
    fallback: np.ndarray,
    W: np.ndarray,
    Winv: np.ndarray,
    a_max: float,
    config: QpConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact presolve: drop rows implied, on a region known to hold the optimum, by another
    row. Unit rows ``Â u ≥ b̂`` with ``violation = b̂ − Â u_nom``.

    The optimum lies in the box and in the cost sublevel set through any feasible point
    ``u_f``: the ball ``‖u − u_nom‖_W ≤ R = ‖u_f − u_nom‖_W``, so dropping rows that hold on
    that region changes neither the optimum nor its value.

    - If ``u_p``, ``u_nom`` projected onto its most violated row ``i``, is feasible, it is the
      optimum (optimal for row ``i`` alone and feasible for all); only row ``i`` is kept.
    - Otherwise, one round per candidate ``i`` (the most violated rows), row ``j`` is implied
      by row ``i`` when ``b̂_i − b̂_j ≥ a_max‖Â_j − Â_i‖₁`` (on the box) or
      ``violation_i − violation_j ≥ R‖Â_j − Â_i‖_{W⁻¹}`` (on the ball, with ``u_f`` the
      fallback when it is feasible).

    A backup rollout yields many nearly parallel rows (successive nodes), on which OSQP's
    ADMM converges slowly and its polish fails; this removes most of them.
    """
    i = int(np.argmax(violation))
    direction = Winv @ A_k[i]
    u_p = u_nom + (violation[i] / float(A_k[i] @ direction)) * direction
    if abs(u_p[0]) <= a_max and abs(u_p[1]) <= a_max and (A_k @ u_p - b_k).min() >= 0.0:
        return A_k[i : i + 1], b_k[i : i + 1], keep[i : i + 1], violation[i : i + 1]
    radius = np.inf
    if abs(fallback[0]) <= a_max and abs(fallback[1]) <= a_max:
        if (A_k @ fallback - b_k).min() >= 0.0:
            d = fallback - u_nom
            radius = math.sqrt(float(d @ W @ d))
    alive = np.ones(keep.size, dtype=bool)
    v = violation.copy()
    for _ in range(config.dominance_rounds):
        i = int(np.argmax(v))
        if not v[i] > 0.0:
            break
        dA = A_k - A_k[i]
        implied = (b_k[i] - b_k) >= a_max * np.abs(dA).sum(axis=1)
        if radius < np.inf:
            ball = radius * np.sqrt(np.einsum("ij,jk,ik->i", dA, Winv, dA))
            implied |= (violation[i] - violation) >= ball
        implied[i] = False
        alive &= ~implied
        v[i] = -np.inf  # stays, and is not picked again
        v[implied] = -np.inf
    return A_k[alive], b_k[alive], keep[alive], violation[alive]


class SafetyQp:
    """The filter's QP with a chosen backend; OSQP workspaces are cached per row capacity.

    The cache only speeds up solves (setup reuse, warm start); with polishing and the
    post-solve check the returned input does not depend on it beyond the tolerances.
    """

    def __init__(self, weight: np.ndarray, a_max: float, config: QpConfig | None = None) -> None:
        self.config = config if config is not None else QpConfig()
        W = np.asarray(weight, dtype=float)
        if W.shape != (2, 2) or not np.allclose(W, W.T):
            raise ValueError(f"QP weight W must be a symmetric (2, 2) matrix, got {W!r}")
        if np.linalg.eigvalsh(W).min() <= 0.0:
            raise ValueError("QP weight W must be positive definite")
        if not (np.isfinite(a_max) and a_max > 0.0):
            raise ValueError(f"a_max must be positive and finite, got {a_max}")
        self.W, self.a_max = W, float(a_max)
        self._Winv = np.linalg.inv(W)
        self._workspaces: dict[int, _OsqpWorkspace] = {}

    def _capacity(self, k: int) -> int:
        capacity = self.config.min_capacity
        while capacity < k:
            capacity *= 2
        return capacity

    def solve(
        self, A: np.ndarray, b: np.ndarray, u_nom: np.ndarray, fallback: np.ndarray
    ) -> QpResult:
        """Solve for ``u``; ``A`` (n, 2), ``b`` (n,), ``u_nom`` (2,), ``fallback`` (2,).

        Raises ``ValueError`` on mismatched shapes; non-finite data is a FAILED solve.
        """
        start = time.perf_counter()
        A = np.asarray(A, dtype=float)
        b = np.asarray(b, dtype=float)
        u_nom = np.asarray(u_nom, dtype=float)
        fallback = np.asarray(fallback, dtype=float)
        if A.ndim != 2 or A.shape[1] != 2:
            raise ValueError(f"QP rows A must have shape (n_rows, 2), got {A.shape}")
        if b.shape != (A.shape[0],):
            raise ValueError(f"QP bounds b must have shape ({A.shape[0]},), got {b.shape}")
        if u_nom.shape != (2,) or fallback.shape != (2,):
            raise ValueError(
                f"u_nom and fallback must have shape (2,), got {u_nom.shape}, {fallback.shape}"
            )
        config, a_max = self.config, self.a_max

        def done(
            u, status, active=None, k=0, residual=np.nan, iterations=0, refined=False
        ) -> QpResult:
            return QpResult(
                u if status is SolveStatus.SOLVED else fallback.copy(),
                status,
                active if active is not None else np.zeros(0, dtype=int),
                k,
                float(residual),
                iterations,
                time.perf_counter() - start,
                refined,
            )

        # A sum is non-finite iff some entry is NaN/inf (or it overflows, also rejected).
        if not math.isfinite(float(A.sum()) + float(b.sum()) + float(u_nom.sum())):
            return done(None, SolveStatus.FAILED)

        # Presolve 1: a row is implied by the box iff b_i ≤ −a_max‖A_i‖₁ (dropped); a row that
        # no input in the box satisfies (b_i > a_max‖A_i‖₁, input-free rows with b_i > 0
        # included) makes the QP infeasible. Kept rows get unit normals.
        tol = config.residual_tolerance
        norms = np.hypot(A[:, 0], A[:, 1])
        reach = a_max * np.abs(A).sum(axis=1)
        excess = b - reach
        if b.size and excess.max() > 0.0 and np.any(excess > tol * norms):
            return done(None, SolveStatus.INFEASIBLE)
        keep = np.flatnonzero((b > -reach) & (norms >= _ROW_NORM_FLOOR))
        n_k = norms[keep]
        A_k = A[keep] / n_k[:, None]
        b_k = b[keep] / n_k
        # A feasible nominal is the unique optimum (strictly convex objective): no solve.
        violation = b_k - A_k @ u_nom
        if keep.size == 0 or violation.max() <= 0.0:
            if abs(u_nom[0]) <= a_max and abs(u_nom[1]) <= a_max:
                active = keep[violation >= -config.active_tolerance]
                return done(u_nom.copy(), SolveStatus.SOLVED, active, keep.size, 0.0)
        elif config.presolve:
            A_k, b_k, keep, violation = _drop_implied(
                A_k, b_k, keep, violation, u_nom, fallback, self.W, self._Winv, a_max, config
            )
        q = -self.W @ u_nom

        try:
            if config.backend == "daqp":
                u, status, lam_rows, lam_box, iterations = self._solve_daqp(A_k, b_k, q)
                refined = False
            else:
                u, status, lam_rows, lam_box, iterations, refined = self._solve_osqp(
                    A_k, b_k, q, u_nom, violation
                )
        except (ValueError, RuntimeError, ArithmeticError):
            return done(None, SolveStatus.FAILED, k=keep.size)
        if status is not SolveStatus.SOLVED:
            return done(None, status, k=keep.size, iterations=iterations)
        if not math.isfinite(float(u[0]) + float(u[1])):
            return done(None, SolveStatus.FAILED, k=keep.size, iterations=iterations)

        # Post-solve check on every row (in unit-normal units), the box and stationarity.
        slack = (A @ u - b) / np.maximum(norms, _ROW_NORM_FLOOR)
        residual = max(-float(slack.min(initial=0.0)), abs(u[0]) - a_max, abs(u[1]) - a_max)
        stationarity = self.W @ (u - u_nom) + A_k.T @ lam_rows + lam_box
        if residual > tol or np.abs(stationarity).max() > config.stationarity_tolerance:
            return done(None, SolveStatus.INACCURATE, k=keep.size, residual=residual)
        active = np.flatnonzero(slack <= config.active_tolerance)
        return done(
            u, SolveStatus.SOLVED, active, keep.size, max(residual, 0.0), iterations, refined
        )

    def _solve_osqp(
        self,
        A_k: np.ndarray,
        b_k: np.ndarray,
        q: np.ndarray,
        u_nom: np.ndarray,
        violation: np.ndarray,
    ):
        """OSQP in the workspace for this row count; polish exactly if OSQP's polish failed.

        ``violation`` (k,) is ``b_k − A_k u_nom``."""
        capacity = self._capacity(b_k.size)
        workspace = self._workspaces.get(capacity)
        if workspace is None:
            workspace = _OsqpWorkspace(capacity, self.W, self.a_max, self.config)
            self._workspaces[capacity] = workspace
        x0 = y0 = None
        if self.config.warm_start_projection and b_k.size:
            # Primal-dual guess: u_nom projected onto its most violated row, that row active.
            i = int(np.argmax(violation))
            direction = self._Winv @ A_k[i]
            lam = violation[i] / float(A_k[i] @ direction)
            x0 = np.clip(u_nom + lam * direction, -self.a_max, self.a_max)
            y0 = np.zeros(b_k.size)
            y0[i] = -lam
        u, status, y_rows, y_box, iterations, polished = workspace.solve(A_k, b_k, q, x0, y0)
        refined = False
        if self.config.polish and (
            (status is SolveStatus.SOLVED and not polished) or status is SolveStatus.INACCURATE
        ):
            exact = _active_set_polish(A_k, b_k, u_nom, u, self.W, self.a_max, self.config)
            if exact is not None:
                (u, y_rows, y_box), status, refined = exact, SolveStatus.SOLVED, True
        return u, status, y_rows, y_box, iterations, refined

    def _solve_daqp(self, A_k: np.ndarray, b_k: np.ndarray, q: np.ndarray):
        import daqp

        k = A_k.shape[0]
        upper = np.empty(k + 2)
        lower = np.empty(k + 2)
        upper[:2], lower[:2] = self.a_max, -self.a_max
        upper[2:], lower[2:] = _OSQP_INFINITY, b_k
        x, _, exitflag, info = daqp.solve(
            self.W,
            q,
            np.ascontiguousarray(A_k),
            upper,
            lower,
            primal_tol=self.config.daqp_primal_tol,
        )
        if exitflag == 1:
            status = SolveStatus.SOLVED
        elif exitflag == -1:
            status = SolveStatus.INFEASIBLE
        else:
            status = SolveStatus.FAILED
        lam = np.asarray(info["lam"])
        return np.array(x), status, lam[2:], lam[:2], int(info["iterations"])
