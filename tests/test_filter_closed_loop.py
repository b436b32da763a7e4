"""Closed-loop safety of the filters, and their behaviour on bad input."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pss_drake.cbf import FilterConfig, backup_margins, constraint_grid, occupancy_grid
from pss_drake.dynamics import (
    BrakeBackup,
    DoubleIntegrator,
    DoubleIntegratorBrakeFlow,
    Rk4BackupFlow,
    pi_b,
)
from pss_drake.filters import (
    BackupCbfFilterCore,
    FilterStatus,
    PlainCbfFilterCore,
)
from pss_drake.obstacles import StaticObstacles, signed_distance
from pss_drake.occupancy import Occupancy, constant_occupancy, interpolate, whole_plane
from pss_drake.qp import QpConfig

CONFIG = FilterConfig()
DT = 0.02  # filter period (50 Hz)
EPISODE = 2.5  # s
SUBSTEPS = 4  # clearance samples per tick
MAX_OBJECT_SPEED = 1.5  # m/s (the authors' balls: 0.9–1.4 m/s)


@dataclasses.dataclass(frozen=True)
class Scene:
    x0: np.ndarray
    occupancy: Occupancy


def make_scene(rng: np.random.Generator, config: FilterConfig = CONFIG) -> Scene:
    """1–3 disks moving along known straight paths (≤ 1.5 m/s) and then resting; the robot
    starts moving toward them, in the recoverable set (every backup margin ≥ 0)."""
    flow = DoubleIntegratorBrakeFlow(config.backup)
    times = np.round(np.arange(0.1, EPISODE + 1.0 + 1e-9, 0.1), 10)
    while True:
        n_obj = int(rng.integers(1, 4))
        centers = np.zeros((n_obj, times.size, 2))
        radii = np.repeat(rng.uniform(0.1, 0.4, (n_obj, 1)), times.size, axis=1)
        for j in range(n_obj):
            start = rng.uniform([0.8, -2.0], [3.0, 2.0])
            end = rng.uniform([0.3, -1.0], [2.5, 1.0])
            t_move = rng.uniform(0.0, 1.0)
            t_rest = t_move + max(rng.uniform(0.5, 2.5), np.linalg.norm(end - start) / 1.5)
            knots = [0.0, t_move, t_rest, times[-1] + 1.0]
            for axis in range(2):
                path = [start[axis], start[axis], end[axis], end[axis]]
                centers[j, :, axis] = np.interp(times, knots, path)
        occupancy = Occupancy(centers, radii, times, 0.0)
        speed, heading = rng.uniform(0.2, 0.9), rng.uniform(-0.5, 0.5)
        x0 = np.array(
            [
                rng.uniform(-0.5, 0.0),
                rng.uniform(-0.5, 0.5),
                speed * np.cos(heading),
                speed * np.sin(heading),
            ]
        )
        grid = occupancy_grid(occupancy, config)
        c, r = interpolate(occupancy, np.array([0.0]))
        clear_now = np.linalg.norm(x0[:2] - c[:, 0], axis=1) - r[:, 0] - config.clearance
        if np.all(backup_margins(x0, 0.0, grid, flow, config) >= 0) and clear_now.min() >= 0:
            return Scene(x0, occupancy)


def adversarial_nominal(x: np.ndarray, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Full acceleration straight at the nearest disk (its current centre)."""
    d = centers - x[:2]
    j = np.argmin(np.linalg.norm(d, axis=1) - radii)
    return CONFIG.backup.a_max * d[j] / max(np.linalg.norm(d[j]), 1e-9)


@dataclasses.dataclass
class Outcome:
    clearance_min: float  # min over sampled times of distance − (r_R + r_j)  (contact if < 0)
    h_C_nodes_min: float  # min of h_C (with ε) at the constraint-grid node times
    h_C_min: float  # min of h_C (with ε) over all sampled times
    statuses: dict


def simulate(scene: Scene, core=None, config: FilterConfig = CONFIG) -> Outcome:
    """Exact zero-order-hold double integrator at 50 Hz, filtered by ``core`` (or not)."""
    occ = scene.occupancy
    n_ticks = int(round(EPISODE / DT))
    tick_times = np.arange(n_ticks) * DT
    c_ticks, r_ticks = interpolate(occ, tick_times)
    x = scene.x0.copy()
    xs, us, statuses = np.zeros((n_ticks, 4)), np.zeros((n_ticks, 2)), {}
    for k, t in enumerate(tick_times):
        u = adversarial_nominal(x, c_ticks[:, k], r_ticks[:, k])
        if core is not None:
            result = core.tick(x, u, occ, t)
            u = result.u
            statuses[result.status] = statuses.get(result.status, 0) + 1
        xs[k], us[k] = x, u
        x = np.concatenate([x[:2] + x[2:] * DT + 0.5 * u * DT**2, x[2:] + u * DT])

    def positions(times):
        k = np.clip(np.floor(times / DT + 1e-9).astype(int), 0, n_ticks - 1)
        h = (times - tick_times[k])[:, None]
        return xs[k, :2] + xs[k, 2:] * h + 0.5 * us[k] * h**2

    def clearance(times):
        c, r = interpolate(occ, times)
        dist = np.linalg.norm(positions(times)[None] - c, axis=2) - r - config.robot_radius
        return dist.min(axis=0)

    samples = (tick_times[:, None] + DT * np.arange(SUBSTEPS) / SUBSTEPS).ravel()
    nodes = constraint_grid(occ.times, occ.t_k, config.grid_spacing)
    nodes = nodes[nodes < EPISODE - 1e-9]
    sampled = clearance(samples)
    return Outcome(
        float(sampled.min()),
        float(clearance(nodes).min() - config.epsilon),
        float(sampled.min() - config.epsilon),
        statuses,
    )


def test_closed_loop_500_scenes_never_violate_margins_and_the_test_can_fail():
    """≥ 500 scenes, adversarial nominal: with the filter on no contact ever and h_C ≥ 0 at
    every constraint node; with it off most scenes collide."""
    rng = np.random.default_rng(2024)
    core = BackupCbfFilterCore(CONFIG)
    n_scenes, collisions_off, node_violations, contacts, worst = 500, 0, 0, 0, np.inf
    fallback_ticks = 0
    for _ in range(n_scenes):
        scene = make_scene(rng)
        on = simulate(scene, core)
        off = simulate(scene, None)
        contacts += on.clearance_min < 0.0
        node_violations += on.h_C_nodes_min < -1e-9
        worst = min(worst, on.h_C_min)
        collisions_off += off.clearance_min < 0.0
        fallback_ticks += sum(n for s, n in on.statuses.items() if s is not FilterStatus.OK)
    print(
        f"\nclosed loop: {n_scenes} scenes, contacts {contacts}, h_C<0 at nodes {node_violations},"
        f" worst h_C between nodes {worst:.4f} m, fallback ticks {fallback_ticks},"
        f" unfiltered collisions {collisions_off / n_scenes:.1%}"
    )
    assert contacts == 0
    assert node_violations == 0
    # ε = 5 cm absorbs what happens between nodes: never more than a fraction of it is used.
    assert worst > -0.2 * CONFIG.epsilon
    assert collisions_off >= n_scenes / 2


@given(st.integers(0, 2**31 - 1))
@settings(max_examples=25, deadline=None)
def test_closed_loop_property_daqp(seed):
    scene = make_scene(np.random.default_rng(seed))
    config = dataclasses.replace(CONFIG, qp=QpConfig(backend="daqp"))
    on = simulate(scene, BackupCbfFilterCore(config), config)
    assert on.clearance_min >= 0.0
    assert on.h_C_nodes_min >= -1e-9


def test_backup_cbf_with_constant_occupancy_stops_before_a_static_disk():
    core = BackupCbfFilterCore(CONFIG)
    x = np.array([0.0, 0.0, 0.7, 0.0])
    centers, radii = np.array([[2.0, 0.0]]), np.array([0.3])
    for k in range(300):
        t = k * DT
        occupancy = constant_occupancy(centers, radii, t, CONFIG.backup_horizon)
        u = core.tick(x, np.array([1.5, 0.0]), occupancy, t).u
        x = np.concatenate([x[:2] + x[2:] * DT + 0.5 * u * DT**2, x[2:] + u * DT])
        assert np.linalg.norm(x[:2] - centers[0]) - radii[0] - CONFIG.robot_radius >= 0
    assert np.linalg.norm(x[2:]) < 0.05  # it came to rest in front of the disk


@pytest.mark.parametrize("core_type", [BackupCbfFilterCore, PlainCbfFilterCore])
def test_static_obstacles_are_never_hit(core_type):
    walls = StaticObstacles.from_lists(
        segments=[((1.5, -3.0), (1.5, 3.0), 0.05)], boxes=[((0.0, 1.6), (0.5, 0.3), 0.4)]
    )
    rng = np.random.default_rng(5)
    for _ in range(20):
        core = core_type(CONFIG, static_obstacles=walls)
        x = np.array([rng.uniform(-0.8, 0.2), rng.uniform(-0.5, 0.5), 0.0, 0.0])
        target = rng.choice([np.array([1.0, 0.0]), np.array([0.0, 1.0])])
        for k in range(200):
            result = core.tick(x, 2.0 * target, Occupancy.empty(0.0), k * DT)
            u = result.u
            assert result.status is FilterStatus.OK
            for h in np.linspace(0, DT, 3):
                p = x[:2] + x[2:] * h + 0.5 * u * h**2
                assert signed_distance(walls, p)[0].min() >= CONFIG.robot_radius
            x = np.concatenate([x[:2] + x[2:] * DT + 0.5 * u * DT**2, x[2:] + u * DT])


def test_plain_cbf_avoids_static_disks_but_ignores_motion():
    core = PlainCbfFilterCore(CONFIG)
    x = np.array([0.0, 0.0, 0.0, 0.0])
    occ = constant_occupancy(np.array([[1.5, 0.0]]), np.array([0.3]), 0.0, 1.0)
    for k in range(250):
        u = core.tick(x, np.array([2.0, 0.0]), occ, k * DT).u
        x = np.concatenate([x[:2] + x[2:] * DT + 0.5 * u * DT**2, x[2:] + u * DT])
        assert x[0] <= 1.5 - 0.3 - CONFIG.robot_radius
    # The current disk only: a disk about to arrive is invisible to it.
    arriving = Occupancy(np.array([[[5.0, 0.0], [0.3, 0.0]]]), np.full((1, 2), 0.3), [0.0, 0.5], 0)
    result = core.tick(np.zeros(4), np.array([2.0, 0.0]), arriving, 0.0)
    np.testing.assert_allclose(result.u, [2.0, 0.0])


def test_rk4_backup_flow_gives_the_same_filter():
    occ = constant_occupancy(np.array([[1.6, 0.3]]), np.array([0.3]), 0.0, 2.5)
    closed = BackupCbfFilterCore(CONFIG)
    rk4 = BackupCbfFilterCore(CONFIG, flow=Rk4BackupFlow(DoubleIntegrator(), BrakeBackup()))
    # Unsaturated and saturated brakes, both in the recoverable set and the filter active.
    for x in ([0.4, -0.1, 0.6, 0.0], [-0.8, -0.1, 1.6, 0.4]):
        a = closed.tick(np.array(x), np.array([1.5, 0.0]), occ, 0.0)
        b = rk4.tick(np.array(x), np.array([1.5, 0.0]), occ, 0.0)
        assert a.status is b.status is FilterStatus.OK
        assert a.intervened
        np.testing.assert_allclose(a.u, b.u, atol=1e-5)


# --- Bad input --------------------------------------------------------------------------------

X = np.array([0.0, 0.0, 0.5, -0.2])
U_NOM = np.array([1.5, 0.5])
OCC = constant_occupancy(np.array([[2.0, 0.0]]), np.array([0.3]), 0.0, 2.5)


@pytest.mark.parametrize("core_type", [BackupCbfFilterCore, PlainCbfFilterCore])
def test_nan_state_brakes_with_status(core_type):
    core = core_type(CONFIG)
    result = core.tick(np.array([np.nan, 0.0, 0.5, -0.2]), U_NOM, OCC, 0.0)
    assert result.status is FilterStatus.INVALID_STATE
    np.testing.assert_allclose(result.u, pi_b(X, CONFIG.backup))  # velocity known: brake
    result = core.tick(np.array([0.0, 0.0, np.nan, 0.0]), U_NOM, OCC, 0.0)
    assert result.status is FilterStatus.INVALID_STATE
    np.testing.assert_array_equal(result.u, [0.0, 0.0])  # velocity unknown: no input
    assert result.intervened


@pytest.mark.parametrize("core_type", [BackupCbfFilterCore, PlainCbfFilterCore])
def test_whole_plane_occupancy_brakes(core_type):
    result = core_type(CONFIG).tick(X, U_NOM, whole_plane(0.0, ("panel",)), 0.0)
    assert result.status is FilterStatus.WHOLE_PLANE
    np.testing.assert_allclose(result.u, pi_b(X, CONFIG.backup))


@pytest.mark.parametrize("core_type", [BackupCbfFilterCore, PlainCbfFilterCore])
def test_empty_occupancy_passes_the_nominal_through(core_type):
    result = core_type(CONFIG).tick(X, U_NOM, Occupancy.empty(0.0), 0.0)
    assert result.status is FilterStatus.OK
    np.testing.assert_allclose(result.u, U_NOM)
    assert result.h_C_min == np.inf and not result.intervened


def test_stale_occupancy_brakes():
    result = BackupCbfFilterCore(CONFIG).tick(X, U_NOM, OCC, 3.0)
    assert result.status is FilterStatus.STALE_OCCUPANCY
    np.testing.assert_allclose(result.u, pi_b(X, CONFIG.backup))


def test_nan_nominal_brakes():
    result = BackupCbfFilterCore(CONFIG).tick(X, np.array([np.nan, 0.0]), OCC, 0.0)
    assert result.status is FilterStatus.INVALID_NOMINAL
    np.testing.assert_allclose(result.u, pi_b(X, CONFIG.backup))


def test_outside_the_recoverable_set_is_infeasible_and_brakes():
    inside = Occupancy(np.array([[[0.1, 0.0]] * 2]), np.full((1, 2), 0.3), [0.0, 2.0], 0.0)
    result = BackupCbfFilterCore(CONFIG).tick(X, U_NOM, inside, 0.0)
    assert result.status is FilterStatus.INFEASIBLE
    np.testing.assert_allclose(result.u, pi_b(X, CONFIG.backup))
    assert result.h_C_min < 0


@pytest.mark.parametrize("core_type", [BackupCbfFilterCore, PlainCbfFilterCore])
def test_mismatched_shapes_raise_at_the_boundary(core_type):
    core = core_type(CONFIG)
    with pytest.raises(ValueError, match=r"state x must have shape \(4,\)"):
        core.tick(np.zeros(3), U_NOM, OCC, 0.0)
    with pytest.raises(ValueError, match=r"u_nom must have shape \(2,\)"):
        core.tick(X, np.zeros(3), OCC, 0.0)
    with pytest.raises(ValueError, match="must be a pss_drake.occupancy.Occupancy"):
        core.tick(X, U_NOM, {"centers": []}, 0.0)
    with pytest.raises(ValueError, match="time t must be finite"):
        core.tick(X, U_NOM, OCC, np.nan)
    with pytest.raises(ValueError, match="static_obstacles"):
        core.tick(X, U_NOM, OCC, 0.0, static_obstacles=[(0, 0)])
    with pytest.raises(ValueError, match="Occupancy.radii"):
        Occupancy(np.zeros((1, 2, 2)), np.zeros((2, 2)), [0.0, 1.0], 0.0)


def test_results_report_the_backup_rollout_and_margins():
    result = BackupCbfFilterCore(CONFIG).tick(X, U_NOM, OCC, 0.0)
    assert result.backup_positions.shape == (result.backup_times.size, 2)
    assert result.backup_times[0] > 0.0 and result.backup_times[-1] == pytest.approx(2.5)
    assert np.isfinite(result.h_C_min) and np.isfinite(result.h_S_min)
    assert result.n_rows == result.backup_times.size + 2
    assert result.tick_time_s >= result.solve_time_s > 0.0
