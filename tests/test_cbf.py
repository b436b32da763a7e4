"""Backup CBF margins and rows: the grid, the identity d/dt ξ = A(u − π_b), gradients, h_S."""

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from pss_drake.cbf import (
    ROW_OCCUPANCY,
    ROW_TERMINAL_SEPARATION,
    ROW_TERMINAL_SPEED,
    FilterConfig,
    backup_margins,
    backup_rows,
    constraint_grid,
    h_C,
    h_S,
    occupancy_grid,
    still_disks,
)
from pss_drake.dynamics import BackupConfig, DoubleIntegratorBrakeFlow, phi_b
from pss_drake.occupancy import Occupancy, constant_occupancy

CONFIG = FilterConfig()
FLOW = DoubleIntegratorBrakeFlow(CONFIG.backup)


def _moving_occupancy(rng, n_obj=2, horizon=3.0, node_step=0.1):
    """Disks moving along random piecewise-linear paths, with time-varying radii."""
    times = np.arange(node_step, horizon + 1e-9, node_step)
    knots = np.linspace(0.0, horizon, 5)
    centers = np.zeros((n_obj, times.size, 2))
    radii = np.zeros((n_obj, times.size))
    for j in range(n_obj):
        path = rng.uniform(-3.0, 3.0, size=(5, 2))
        for axis in range(2):
            centers[j, :, axis] = np.interp(times, knots, path[:, axis])
        radii[j] = np.interp(times, knots, rng.uniform(0.1, 0.6, size=5))
    return Occupancy(centers, radii, times, 0.0)


def _step(x, u, dt):
    """Exact double-integrator motion under a constant input."""
    return np.concatenate([x[:2] + x[2:] * dt + 0.5 * u * dt**2, x[2:] + u * dt])


@given(
    st.lists(st.floats(0.01, 1.0), min_size=1, max_size=10),
    st.floats(-2.0, 0.0),
    st.floats(0.02, 0.3),
)
@settings(max_examples=60, deadline=None)
def test_constraint_grid_keeps_nodes_and_spacing(gaps, t_k, spacing):
    times = t_k + np.cumsum(gaps)
    tau = constraint_grid(times, t_k, spacing)
    assert np.all(np.diff(tau) > 0)
    assert np.max(np.diff(tau)) <= spacing * (1 + 1e-9)
    assert tau[0] == t_k and tau[-1] == times[-1]
    for node in times:
        assert np.min(np.abs(tau - node)) < 1e-12
    # Each gap is split into the fewest equal pieces: no piece shorter than half the largest
    # allowed unless the gap itself is.
    assert tau.size <= times.size + 1 + int(np.sum(np.ceil(np.asarray(gaps) / spacing)))


def test_constraint_grid_subdivides_paper_knots():
    # Routes: five knots at 0.5 s → 0.125 s spacing (≤ 0.15), 20 intervals.
    tau = constraint_grid(np.arange(0.5, 2.51, 0.5), 0.0, 0.15)
    np.testing.assert_allclose(np.diff(tau), 0.125)
    # Ceiling: 0.1 s nodes stay as they are.
    tau = constraint_grid(np.arange(0.1, 8.01, 0.1), 0.0, 0.15)
    assert tau.size == 81


@given(st.integers(0, 2**31 - 1), st.floats(0.05, 2.5))
@settings(max_examples=80, deadline=None)
def test_time_derivative_identity_against_finite_differences(seed, t):
    """d/dt ξ = A (u − π_b(x)) for ξ(t) = h(φ_b(x(t), τ − t), τ) at fixed absolute nodes τ."""
    rng = np.random.default_rng(seed)
    occ = _moving_occupancy(rng)
    grid = occupancy_grid(occ, CONFIG)
    delta = 1e-5
    gap = np.min(np.abs(grid.tau - t))
    assume(gap > 10 * delta)  # the same nodes lie ahead of t − δ and t + δ
    speed = rng.choice([0.3, 1.0, 2.5])  # unsaturated, partly and fully saturated brake
    x = np.concatenate([rng.uniform(-2, 2, 2), rng.uniform(-speed, speed, 2)])
    u = rng.uniform(-CONFIG.backup.a_max, CONFIG.backup.a_max, 2)
    rows = backup_rows(x, t, grid, FLOW, CONFIG)
    assume(rows.h.size > 0)
    predicted = rows.A @ (u - rows.u_backup)
    xi_plus = backup_margins(_step(x, u, delta), t + delta, grid, FLOW, CONFIG)
    xi_minus = backup_margins(_step(x, u, -delta), t - delta, grid, FLOW, CONFIG)
    fd = (xi_plus - xi_minus) / (2 * delta)
    np.testing.assert_allclose(predicted, fd, rtol=1e-4, atol=1e-5)


def test_identity_holds_in_saturated_and_unsaturated_phases():
    occ = constant_occupancy(np.array([[1.5, 0.4]]), np.array([0.3]), 0.0, 3.0)
    grid = occupancy_grid(occ, CONFIG)
    for v in ([0.3, 0.1], [2.4, -0.2], [2.0, 2.0]):
        x = np.array([0.0, 0.0, *v])
        t, delta = 0.0301, 1e-5
        u = np.array([0.7, -1.1])
        rows = backup_rows(x, t, grid, FLOW, CONFIG)
        fd = (
            backup_margins(_step(x, u, delta), t + delta, grid, FLOW, CONFIG)
            - backup_margins(_step(x, u, -delta), t - delta, grid, FLOW, CONFIG)
        ) / (2 * delta)
        np.testing.assert_allclose(rows.A @ (u - rows.u_backup), fd, rtol=1e-4, atol=1e-6)


@given(st.integers(0, 2**31 - 1))
@settings(max_examples=40, deadline=None)
def test_backup_input_satisfies_rows_exactly_when_margins_are_nonnegative(seed):
    rng = np.random.default_rng(seed)
    grid = occupancy_grid(_moving_occupancy(rng), CONFIG)
    x = np.concatenate([rng.uniform(-2, 2, 2), rng.uniform(-1.5, 1.5, 2)])
    rows = backup_rows(x, 0.3, grid, FLOW, CONFIG)
    alpha = np.where(rows.kind == ROW_OCCUPANCY, CONFIG.alpha_C, CONFIG.alpha_S)
    np.testing.assert_allclose(rows.A @ rows.u_backup - rows.b, alpha * rows.h, atol=1e-9)


def test_row_layout_and_kinds():
    occ = constant_occupancy(np.array([[2.0, 0.0], [0.0, 3.0]]), np.array([0.2, 0.4]), 0.0, 1.5)
    grid = occupancy_grid(occ, CONFIG)
    rows = backup_rows(np.array([0, 0, 0.5, 0.0]), 0.0, grid, FLOW, CONFIG)
    n_s = grid.tau.size - 1  # the node at t itself is dropped
    assert rows.n_occupancy == 2 * n_s
    assert list(rows.kind[-3:]) == [ROW_TERMINAL_SPEED] + [ROW_TERMINAL_SEPARATION] * 2
    # Occupancy margin against the first disk at the first node.
    p = phi_b(np.array([0, 0, 0.5, 0.0]), rows.rollout.s[:1], CONFIG.backup)[0, :2]
    expected = np.linalg.norm(p - [2.0, 0.0]) - (0.2 + CONFIG.robot_radius + CONFIG.epsilon)
    assert rows.h[0] == pytest.approx(expected)


@given(st.integers(0, 2**31 - 1))
@settings(max_examples=40, deadline=None)
def test_margin_gradients_match_finite_differences(seed):
    rng = np.random.default_rng(seed)
    positions = rng.uniform(-2, 2, size=(5, 2))
    centers = rng.uniform(-2, 2, size=(3, 5, 2))
    radii = rng.uniform(0.5, 1.0, size=(3, 5))
    h, normals = h_C(positions, centers, radii)
    delta = 1e-6
    for axis in range(2):
        e = np.zeros(2)
        e[axis] = delta
        fd = (h_C(positions + e, centers, radii)[0] - h_C(positions - e, centers, radii)[0]) / (
            2 * delta
        )
        np.testing.assert_allclose(normals[..., axis], fd, atol=1e-6)
    p, v = rng.uniform(-2, 2, 2), rng.uniform(-0.5, 0.5, 2)
    c_f, r_f = rng.uniform(-2, 2, (3, 2)), rng.uniform(0.5, 1.0, 3)
    term = h_S(p, v, c_f, r_f, CONFIG)
    for axis in range(2):
        e = np.zeros(2)
        e[axis] = delta
        dp = (
            h_S(p + e, v, c_f, r_f, CONFIG).h_separation
            - h_S(p - e, v, c_f, r_f, CONFIG).h_separation
        ) / (2 * delta)
        dv_sep = (
            h_S(p, v + e, c_f, r_f, CONFIG).h_separation
            - h_S(p, v - e, c_f, r_f, CONFIG).h_separation
        ) / (2 * delta)
        dv_speed = (
            h_S(p, v + e, c_f, r_f, CONFIG).h_speed - h_S(p, v - e, c_f, r_f, CONFIG).h_speed
        ) / (2 * delta)
        np.testing.assert_allclose(term.dsep_dp[:, axis], dp, atol=1e-6)
        np.testing.assert_allclose(np.broadcast_to(term.dsep_dv[:, axis], 3), dv_sep, atol=1e-6)
        assert term.dspeed_dv[0, axis] == pytest.approx(dv_speed, abs=1e-6)


@given(
    st.tuples(st.floats(-1, 1), st.floats(-1, 1)).map(np.array),
    st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3)).map(np.array),
    st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5)).map(np.array),
    st.floats(0.45, 1.0),
)
@settings(max_examples=200, deadline=None)
def test_terminal_margins_certify_the_rest_of_the_stop(p_f, v_f, c_f, radius):
    """h_S,v ≥ 0 and h_S,j ≥ 0 at t_f ⇒ the brake continued after t_f stays clear of the final
    occupancy (held after t_f) for all time."""
    term = h_S(p_f, v_f, c_f[None, :], np.array([radius]), CONFIG)
    assume(term.h_speed >= 0 and term.h_separation[0] >= 0)
    rest = phi_b(np.concatenate([p_f, v_f]), np.linspace(0, 6, 301), CONFIG.backup)
    assert np.min(np.linalg.norm(rest[:, :2] - c_f, axis=1)) >= radius - 1e-9


def test_terminal_speed_must_keep_the_stop_unsaturated():
    with pytest.raises(ValueError, match="unsaturated"):
        FilterConfig(terminal_speed=1.0)
    with pytest.raises(ValueError, match="unsaturated"):
        FilterConfig(backup=BackupConfig(k_b=10.0), terminal_speed=0.25)


def test_no_rows_after_the_last_node():
    occ = constant_occupancy(np.array([[2.0, 0.0]]), np.array([0.2]), 0.0, 1.0)
    rows = backup_rows(np.zeros(4), 1.5, occupancy_grid(occ, CONFIG), FLOW, CONFIG)
    assert rows.h.size == 0 and rows.A.shape == (0, 2)


def test_still_disks_are_those_that_neither_move_nor_grow():
    times = np.linspace(0.1, 2.0, 20)
    centers = np.zeros((4, times.size, 2))
    radii = np.full((4, times.size), 0.5)
    centers[1, :, 0] = np.linspace(0.0, 1.0, times.size)  # moves 1 m
    radii[2] = np.linspace(0.5, 0.9, times.size)  # grows
    radii[3, :5] = 0.0  # parked above the robot at first
    occ = Occupancy(centers, radii, times, 0.0)
    np.testing.assert_array_equal(still_disks(occ), [True, False, False, False])
    held = FilterConfig(hold_violated=True)
    assert occupancy_grid(occ, held).still.tolist() == [True, False, False, False]
    assert occupancy_grid(occ, CONFIG).still is None  # the paper's filter holds no rows


def _inside_still_and_moving():
    """A robot at rest 0.3 m from the centre of a still disk (radius 0.4: inside it with its
    clearance), and a disk far off that moves."""
    times = np.linspace(0.1, 2.5, 25)
    centers = np.zeros((2, times.size, 2))
    centers[0] = [0.3, 0.0]
    centers[1, :, 0] = np.linspace(5.0, 4.0, times.size)
    centers[1, :, 1] = 3.0
    radii = np.full((2, times.size), 0.4)
    return Occupancy(centers, radii, times, 0.0), np.zeros(4)


def test_held_rows_ask_only_no_worse_than_the_backup():
    occ, x = _inside_still_and_moving()
    held = FilterConfig(hold_violated=True)
    paper_rows = backup_rows(x, 0.05, occupancy_grid(occ, CONFIG), FLOW, CONFIG)
    held_rows = backup_rows(x, 0.05, occupancy_grid(occ, held), FLOW, held)
    np.testing.assert_array_equal(held_rows.h, paper_rows.h)
    n_s = held_rows.n_occupancy // 2
    slack = held_rows.A @ held_rows.u_backup - held_rows.b  # = alpha * (held margin)
    violated = held_rows.h < 0
    still_rows = np.zeros(held_rows.h.size, dtype=bool)
    still_rows[:n_s] = True  # the still disk's occupancy rows
    still_rows[held_rows.n_occupancy + 1] = True  # and its terminal separation row
    assert violated[still_rows].all()
    np.testing.assert_allclose(slack[still_rows], 0.0, atol=1e-12)
    # Every other row is the paper's.
    others = ~still_rows
    np.testing.assert_allclose(
        slack[others], (paper_rows.A @ paper_rows.u_backup - paper_rows.b)[others]
    )


def test_a_robot_inside_a_still_disk_steps_out_but_never_deeper():
    from pss_drake.filters import BackupCbfFilterCore, FilterStatus

    occ, x0 = _inside_still_and_moving()
    paper = BackupCbfFilterCore(CONFIG)
    held = BackupCbfFilterCore(FilterConfig(hold_violated=True))
    away, toward = np.array([-1.0, 0.0]), np.array([1.0, 0.0])
    # The paper's filter has no feasible input at standstill inside the disk: it brakes.
    result = paper.tick(x0, away, occ, 0.05)
    assert result.status is FilterStatus.INFEASIBLE
    np.testing.assert_allclose(result.u, result.u_backup)
    # Held, the robot steps out when the nominal leads out ...
    x, dt = x0.copy(), 0.02
    for k in range(100):
        r = held.tick(x, away, occ, 0.05 + k * dt)
        assert r.status is FilterStatus.OK
        x = _step(x, r.u, dt)
    assert np.linalg.norm(x[:2] - [0.3, 0.0]) > 0.4 + CONFIG.clearance
    # ... and never goes deeper when it leads in.
    x = x0.copy()
    for k in range(100):
        r = held.tick(x, toward, occ, 0.05 + k * dt)
        x = _step(x, r.u, dt)
    assert np.linalg.norm(x[:2] - [0.3, 0.0]) >= 0.3 - 0.01


def test_inside_a_moving_disk_a_held_filter_still_brakes():
    from pss_drake.filters import BackupCbfFilterCore, FilterStatus

    times = np.linspace(0.1, 2.5, 25)
    centers = np.zeros((1, times.size, 2))
    centers[0, :, 0] = np.linspace(0.3, -0.5, times.size)  # comes on
    occ = Occupancy(centers, np.full((1, times.size), 0.4), times, 0.0)
    held = BackupCbfFilterCore(FilterConfig(hold_violated=True))
    result = held.tick(np.zeros(4), np.array([0.0, 1.0]), occ, 0.05)
    assert result.status is FilterStatus.INFEASIBLE
    np.testing.assert_allclose(result.u, result.u_backup)
