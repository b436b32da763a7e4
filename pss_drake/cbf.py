"""Backup CBF margins and constraint rows.

For every constraint node ``τ`` (absolute time) the backup trajectory from the current state is
``φ_b(x, τ − t)`` and the occupancy margin is

    h_C(φ, τ) = min_j ‖P φ − c_j(τ)‖ − (r_R + r_j + d_j(τ) + ρ_j(τ) + ε)

(one row per object ``j``). With ``ξ(t) = h_C(φ_b(x(t), τ − t), τ)`` and the flow identity
``∂φ_b/∂s = Φ_b(x, s) f_b(x)``, the drift cancels and

    d/dt ξ = ∇h_C · Φ_b(x, τ − t) g(x) (u − π_b(x)) =: A (u − π_b(x)),

so the rows are ``A (u − π_b(x)) ≥ −α(ξ)`` with ``α(h) = 3h``. ``u = π_b(x)`` satisfies every
row whose margin is ≥ 0, which is why the brake is always a feasible answer in the recoverable
set.

Constraint grid: the occupancy's time nodes together with ``t_k``, each interval subdivided
evenly to spacing ≤ 0.15 s. The nodes are fixed in absolute time (they do not move with ``t``),
so the identity above is exact; at each tick the nodes with ``τ > t`` are used. Between
nodes nothing is enforced: the margin ε absorbs the dip of the clearance between two nodes (for
objects up to 1.5 m/s, at most ~1.2 mm of its 5 cm). For constant (current-geometry) occupancy
refreshed every tick the nodes are ``t + j·spacing``.

Terminal margin ``h_S`` at ``t_f`` (the last node), certifying a safe continuation under
``π_b``. The brake ends at rest, so after ``t_f`` the robot only completes its stop. Two rows:

- speed (the authors' terminal set): ``h_S,v = (v_S² − ‖v_b(t_f)‖²) / (2 v_S) ≥ 0``,
  ``v_S = 0.12 m/s``; below ``v_S < a_max/k_b`` the brake is unsaturated, so the rest of the
  stop is a straight segment of length ``‖v_b(t_f)‖ / k_b ≤ v_S / k_b`` (4.8 cm).
- separation, per object, from its final occupancy (the disk at ``t_f``, assumed to persist:
  objects at the end of a forecast are at rest, e.g. debris on the floor):
  ``h_S,j = ‖p_b(t_f) − c_j(t_f)‖ − (r_R + R_j(t_f) + ε) − ‖v_b(t_f)‖ / k_b ≥ 0``,
  the clearance left after the remaining stopping distance.

Both ≥ 0 certify that the brake continued past ``t_f`` never enters the final occupancy.
With no objects only the speed row remains; an occupancy without time nodes gives no rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pss_drake.dynamics import BackupConfig, BackupFlow, BackupRollout
from pss_drake.obstacles import HocbfConfig
from pss_drake.occupancy import Occupancy, interpolate
from pss_drake.qp import QpConfig

_DISTANCE_FLOOR = 1e-12
"""Distances/speeds below this are treated as zero when normalising a gradient (gradient → 0)."""
_GRID_ROUNDING = 1e-9
"""Relative slack so an interval of exactly k·spacing is split into k, not k + 1, pieces."""

_ZERO_ROW = np.zeros((1, 2))
"""A zero position weight (the speed margin does not depend on position)."""

ROW_OCCUPANCY = 0
"""Row kind: occupancy margin h_C at a grid node."""
ROW_TERMINAL_SPEED = 1
"""Row kind: terminal speed margin h_S,v."""
ROW_TERMINAL_SEPARATION = 2
"""Row kind: terminal separation margin h_S,j."""
ROW_STATIC = 3
"""Row kind: static obstacle HOCBF row."""
ROW_DISK = 4
"""Row kind: Plain CBF HOCBF row on a current obstacle disk."""


@dataclass(frozen=True)
class FilterConfig:
    """Safety filter settings; defaults are the paper's values."""

    backup: BackupConfig = BackupConfig()
    """Brake backup, k_b = 2.5 s⁻¹ and a_max = 2.0 m/s² per axis (paper)."""
    robot_radius: float = 0.403
    """Robot disk radius r_R [m] (paper)."""
    epsilon: float = 0.05
    """Safety margin ε added to every clearance [m] (paper)."""
    alpha_C: float = 3.0
    """Class-K gain of the occupancy rows, α_C(h) = 3h [1/s] (paper)."""
    alpha_S: float = 3.0
    """Class-K gain of the terminal rows, α_S(h) = 3h [1/s] (paper)."""
    weight: tuple[tuple[float, float], tuple[float, float]] = ((1.0, 0.0), (0.0, 1.0))
    """QP weight W (paper: W = I)."""
    grid_spacing: float = 0.15
    """Largest spacing of the constraint grid [s] (paper: prediction nodes subdivided ≤ 0.15 s)."""
    terminal_speed: float = 0.12
    """Terminal speed bound v_S [m/s] (authors' terminal set |v_b(T)| ≤ 0.12 m/s)."""
    backup_horizon: float = 8.0
    """Horizon for constant (current-geometry) occupancy [s] (the authors': 8 s ceiling,
    2.5 s routes); used by callers of :func:`~pss_drake.occupancy.constant_occupancy`."""
    min_lookahead: float = 1e-6
    """Nodes closer than this to the current time are dropped [s]: there ``A → 0``."""
    hold_violated: bool = False
    """Backup rows of a *still* disk (:attr:`OccupancyGrid.still`: one that neither moves nor
    grows over the occupancy, debris predicted to lie where it is) that are already violated
    (margin ``h < 0``) ask ``ḣ ≥ 0`` (no worse than the backup) instead of ``ḣ ≥ −α h`` (back
    to safety at rate α|h|). The paper's filter (False) has no input that meets
    ``ḣ ≥ −α h > 0`` at standstill (the brake's stopping point does not depend on the input
    there), so a robot that a prediction update left inside the disk of a block that then
    came to rest beside it brakes and stands there to the horizon; held, it may step out,
    sideways or back, but not deeper. Rows of moving disks, and rows with ``h ≥ 0``, are
    unchanged: inside a disk that moves the robot still brakes (see docs/experiments.md)."""
    hocbf: HocbfConfig = HocbfConfig()
    """Static obstacle / Plain CBF HOCBF gains (α₁ = k_b, α₂ = 3)."""
    qp: QpConfig = field(default_factory=QpConfig)
    """QP backend and tolerances."""

    def __post_init__(self) -> None:
        for name in (
            "robot_radius",
            "epsilon",
            "alpha_C",
            "alpha_S",
            "grid_spacing",
            "terminal_speed",
            "backup_horizon",
        ):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0.0):
                raise ValueError(f"FilterConfig.{name} must be finite and ≥ 0, got {value}")
        if self.grid_spacing <= 0.0 or self.terminal_speed <= 0.0:
            raise ValueError("FilterConfig.grid_spacing and terminal_speed must be > 0")
        if self.terminal_speed >= self.backup.v_sat:
            raise ValueError(
                f"FilterConfig.terminal_speed {self.terminal_speed} must be below "
                f"a_max/k_b = {self.backup.v_sat} (the terminal stop must be unsaturated)"
            )

    @property
    def clearance(self) -> float:
        """``r_R + ε`` [m], added to every obstacle radius."""
        return self.robot_radius + self.epsilon

    @property
    def W(self) -> np.ndarray:
        return np.asarray(self.weight, dtype=float)


def constraint_grid(times: np.ndarray, t_k: float, spacing: float) -> np.ndarray:
    """Absolute constraint nodes (n_tau,): ``{t_k} ∪ times``, each gap split evenly ≤ spacing."""
    knots = np.unique(np.concatenate([[float(t_k)], np.asarray(times, dtype=float)]))
    if knots.size < 2:
        return knots
    gaps = np.diff(knots)
    pieces = np.maximum(np.ceil(gaps / spacing * (1.0 - _GRID_ROUNDING)), 1).astype(int)
    start = np.repeat(knots[:-1], pieces)
    step = np.repeat(gaps / pieces, pieces)
    offsets = np.arange(pieces.sum()) - np.repeat(np.cumsum(pieces) - pieces, pieces)
    return np.append(start + step * offsets, knots[-1])


STILL_TOLERANCE = 0.02
"""How far a disk's centre or radius may change over an occupancy and still count as still
[m] (:func:`still_disks`)."""


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    """An occupancy interpolated onto its constraint grid.

    - ``tau``: (n_tau,) absolute nodes [s]; ``tau[-1]`` is the terminal time ``t_f``.
    - ``centers``: (n_obj, n_tau, 2) disk centres at the nodes [m].
    - ``radii``: (n_obj, n_tau) occupancy radii plus ``r_R + ε`` [m] (the full clearance).
    - ``still``: (n_obj,) bool, the object's disk neither moves nor changes its radius by more
      than :data:`STILL_TOLERANCE` over all the occupancy's nodes (and is on the plane at
      each); None: not computed (the filter holds no rows,
      :attr:`FilterConfig.hold_violated` False).
    """

    tau: np.ndarray
    centers: np.ndarray
    radii: np.ndarray
    still: np.ndarray | None = None

    @property
    def n_objects(self) -> int:
        return self.centers.shape[0]


def occupancy_grid(occupancy: Occupancy, config: FilterConfig) -> OccupancyGrid:
    """Interpolate a valid occupancy onto its constraint grid (computed once per occupancy)."""
    if occupancy.n_times == 0:
        return OccupancyGrid(
            np.zeros(0), np.zeros((occupancy.n_objects, 0, 2)), np.zeros((occupancy.n_objects, 0))
        )
    tau = constraint_grid(occupancy.times, occupancy.t_k, config.grid_spacing)
    centers, radii = interpolate(occupancy, tau)
    still = still_disks(occupancy) if config.hold_violated else None
    return OccupancyGrid(tau, centers, radii + config.clearance, still)


def still_disks(occupancy: Occupancy) -> np.ndarray:
    """Which objects' disks (n_obj,) bool stay put over all of ``occupancy``'s nodes: radius
    positive at every node (never parked above the robot) and centre and radius within
    :data:`STILL_TOLERANCE` of the first node's."""
    c, r = np.asarray(occupancy.centers, float), np.asarray(occupancy.radii, float)
    if r.size == 0:
        return np.zeros(occupancy.n_objects, dtype=bool)
    moved = np.max(np.linalg.norm(c - c[:, :1], axis=-1), axis=1)
    grew = np.max(np.abs(r - r[:, :1]), axis=1)
    return (np.min(r, axis=1) > 0.0) & (moved <= STILL_TOLERANCE) & (grew <= STILL_TOLERANCE)


def first_node(grid: OccupancyGrid, t: float, config: FilterConfig) -> int:
    """Index of the first node with ``τ > t + min_lookahead`` (``len(tau)`` if none)."""
    return int(np.searchsorted(grid.tau, t + config.min_lookahead, side="right"))


def h_C(
    positions: np.ndarray, centers: np.ndarray, radii: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Occupancy margins (n_obj, n_s) and their position gradients (n_obj, n_s, 2).

    ``positions`` (n_s, 2) backup positions, ``centers`` (n_obj, n_s, 2), ``radii`` (n_obj, n_s)
    full clearances (occupancy radius + r_R + ε) at the same nodes.
    """
    diff = positions[None, :, :] - centers
    dist = np.hypot(diff[..., 0], diff[..., 1])
    normals = diff / np.maximum(dist, _DISTANCE_FLOOR)[..., None]
    return dist - radii, normals


@dataclass(frozen=True)
class TerminalMargins:
    """Terminal margins at ``t_f`` and their gradients.

    - ``h_speed``: float, ``(v_S² − ‖v‖²)/(2 v_S)`` [m/s]; ``dspeed_dv``: (1, 2).
    - ``h_separation``: (n_obj,) clearance after the remaining stop [m];
      ``dsep_dp``: (n_obj, 2); ``dsep_dv``: (1, 2), the same for every object.
    """

    h_speed: float
    dspeed_dv: np.ndarray
    h_separation: np.ndarray
    dsep_dp: np.ndarray
    dsep_dv: np.ndarray


def h_S(
    position: np.ndarray,
    velocity: np.ndarray,
    centers_f: np.ndarray,
    radii_f: np.ndarray,
    config: FilterConfig,
) -> TerminalMargins:
    """Terminal margins of the backup state ``(position (2,), velocity (2,))`` at ``t_f``.

    ``centers_f`` (n_obj, 2) and ``radii_f`` (n_obj,) (full clearances) are the final occupancy.
    The stopping-distance term ``‖v‖/k_b`` has gradient ``v/(k_b‖v‖)``, taken as 0 at rest.
    """
    v_S, k_b = config.terminal_speed, config.backup.k_b
    vx, vy = float(velocity[0]), float(velocity[1])
    speed = math.hypot(vx, vy)
    h_speed = (v_S * v_S - speed * speed) / (2.0 * v_S)
    dspeed_dv = np.array([[-vx / v_S, -vy / v_S]])
    diff = position - centers_f
    dist = np.hypot(diff[:, 0], diff[:, 1])
    dsep_dp = diff / np.maximum(dist, _DISTANCE_FLOOR)[:, None]
    h_sep = dist - radii_f - speed / k_b
    scale = -1.0 / (k_b * max(speed, _DISTANCE_FLOOR))
    dsep_dv = np.array([[vx * scale, vy * scale]])
    return TerminalMargins(h_speed, dspeed_dv, h_sep, dsep_dp, dsep_dv)


@dataclass(frozen=True, eq=False)
class BackupRows:
    """Rows ``A u ≥ b`` of the Backup CBF, i.e. ``A (u − π_b) ≥ −α(h)``.

    - ``A``: (n, 2), ``b``: (n,) = ``A π_b − α h``, ``h``: (n,) margins ξ.
    - ``kind``: (n,) int8, one of the ``ROW_*`` kinds.
    - ``n_occupancy``: number of occupancy rows (they come first).
    - ``rollout``: the backup rollout at the nodes after ``t``; ``u_backup``: (2,) ``π_b(x)``.

    Order: occupancy rows object-major (object 0 at every node, then object 1, ...), the
    terminal speed row, then one terminal separation row per object.
    """

    A: np.ndarray
    b: np.ndarray
    h: np.ndarray
    kind: np.ndarray
    n_occupancy: int
    rollout: BackupRollout
    u_backup: np.ndarray


def backup_rows(
    x: np.ndarray,
    t: float,
    grid: OccupancyGrid,
    flow: BackupFlow,
    config: FilterConfig,
) -> BackupRows:
    """Backup CBF rows at state ``x`` (4,) and time ``t`` for the nodes of ``grid`` after ``t``.

    Returns no rows when the grid has no node after ``t`` (the caller treats a non-empty grid
    without future nodes as a stale occupancy).
    """
    i0 = first_node(grid, t, config)
    tau = grid.tau[i0:]
    u_backup = flow.pi_b(x)
    rollout = flow.rollout(x, tau - t)
    n_obj, n_s = grid.n_objects, tau.size
    if n_s == 0:
        empty = np.zeros(0)
        return BackupRows(
            np.zeros((0, 2)), empty, empty, np.zeros(0, np.int8), 0, rollout, u_backup
        )
    n_occ = n_obj * n_s
    n = n_occ + 1 + n_obj
    A = np.empty((n, 2))
    h = np.empty(n)
    # Occupancy rows: A = n_j · P Φ_b g, one per object and node.
    h_occ, normals = h_C(rollout.positions, grid.centers[:, i0:], grid.radii[:, i0:])
    A[:n_occ] = rollout.position_rows(normals).reshape(n_occ, 2)
    h[:n_occ] = h_occ.ravel()
    # Terminal rows at t_f = tau[-1]: speed, then separation per object.
    term = h_S(
        rollout.positions[-1],
        rollout.velocities[-1],
        grid.centers[:, -1],
        grid.radii[:, -1],
        config,
    )
    A[n_occ : n_occ + 1] = rollout.terminal_rows(_ZERO_ROW, term.dspeed_dv)
    A[n_occ + 1 :] = rollout.terminal_rows(term.dsep_dp, term.dsep_dv)
    h[n_occ] = term.h_speed
    h[n_occ + 1 :] = term.h_separation
    held = h
    if config.hold_violated and grid.still is not None and grid.still.any():
        held = h.copy()
        occ = held[:n_occ].reshape(n_obj, n_s)
        occ[grid.still] = np.maximum(occ[grid.still], 0.0)
        sep = held[n_occ + 1 :]
        sep[grid.still] = np.maximum(sep[grid.still], 0.0)
    alpha_h = held * config.alpha_S
    alpha_h[:n_occ] = held[:n_occ] * config.alpha_C
    b = A @ u_backup - alpha_h
    kind = np.full(n, ROW_TERMINAL_SEPARATION, dtype=np.int8)
    kind[:n_occ] = ROW_OCCUPANCY
    kind[n_occ] = ROW_TERMINAL_SPEED
    return BackupRows(A, b, h, kind, n_occ, rollout, u_backup)


def backup_margins(
    x: np.ndarray, t: float, grid: OccupancyGrid, flow: BackupFlow, config: FilterConfig
) -> np.ndarray:
    """The margins ξ (n,) of :func:`backup_rows` alone (same order), e.g. for finite differences
    or to test whether a state is in the recoverable set (all ≥ 0)."""
    return backup_rows(x, t, grid, flow, config).h
