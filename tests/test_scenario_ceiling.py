"""Ceiling-fixture scenario: cases, timeline, hidden process state, scene with the Go1."""

import dataclasses
import json

import mujoco
import numpy as np
import pytest

from pss_drake import go1
from pss_drake.locomotion import yaw_of
from pss_drake.mujoco_world import MujocoWorld, geom_aabbs
from pss_drake.scenarios import ceiling
from pss_drake.scenarios.base import ADMIT_HEIGHT, GOAL_OFFSET, POSE_DXY, POSE_YAW, WARMUP, CaseSpec
from pss_drake.scenes import attach_go1, go1_scene_from_spec

CFG = ceiling.DEFAULT_CONFIG
CORRIDOR_HALF_WIDTH = 0.8
"""The route corridor |y| <= this must be free of furniture, m."""
START_CLEARANCE = 0.3
"""A standing robot at any start pose keeps at least this distance to furniture, m."""


@pytest.fixture(scope="module")
def cases():
    return ceiling.generate_cases(0)


@pytest.fixture(scope="module")
def timelines(cases):
    """Each case re-simulated from its JSON form (what a batch worker would receive)."""
    out = {}
    for case in cases:
        again = CaseSpec.from_dict(json.loads(case.to_json()))
        out[case.case_id] = ceiling.timeline(again)
    return out


def _hazardous(cases):
    return [c for c in cases if c.hazardous]


# -- cases --------------------------------------------------------------------------------
def test_cases_are_deterministic_in_the_seed_and_round_trip_json(cases):
    for case in cases:
        assert CaseSpec.from_dict(json.loads(case.to_json())) == case
    small = dataclasses.replace(CFG, n_cases=2, n_benign=1)
    a = ceiling.generate_cases(0, small)
    assert ceiling.generate_cases(0, small) == a
    b = ceiling.generate_cases(1, small)
    assert a[0].params["lifetime_right"] != b[0].params["lifetime_right"]
    assert a[0].hazard_x != b[0].hazard_x


def test_case_contract_and_reference_ranges(cases):
    assert [c.case_id for c in cases] == [f"ceiling_{k:02d}" for k in range(10)]
    assert sum(c.hazardous for c in cases) == 8
    for c in cases:
        p = c.params
        assert c.scenario == ceiling.SCENARIO == "ceiling"
        assert c.horizon == 20.0 and c.physics_dt == 0.002
        assert 0.41 <= c.robot_speed <= 0.47
        assert 0.95 <= c.hazard_x <= 1.36
        assert -1.47 <= c.start_x <= -0.90
        assert 1.95 <= p["panel_height"] <= 2.05
        assert abs(p["panel_yaw"]) <= CFG.yaw_jitter
        assert 0.94 <= p["case_scale"] <= 1.12
        factor = 1.0 if c.hazardous else 1000.0
        for side, base, jitter in zip(
            ("left", "right"), (15.0, 3.0), p["lifetime_jitter"], strict=True
        ):
            assert 0.97 <= jitter <= 1.03
            assert p[f"lifetime_{side}"] == pytest.approx(base * jitter * p["case_scale"] * factor)


def test_robot_at_nominal_speed_is_under_the_panel_when_it_reaches_the_route(cases):
    for c in cases:
        route = c.params["probe_route_time"] if c.hazardous else c.params["twin_route_time"]
        walked = c.robot_speed * (route - WARMUP - CFG.nominal_lag)
        assert c.start_x + walked == pytest.approx(c.hazard_x, abs=1e-9)
        assert c.goal[0] == pytest.approx(c.hazard_x + GOAL_OFFSET)


# -- timeline -----------------------------------------------------------------------------
def test_hazardous_timeline_matches_the_reference_windows(cases, timelines):
    for c in _hazardous(cases):
        t = timelines[c.case_id]
        assert t.release_right is not None and t.release_left is not None, c.case_id
        assert t.release_right < t.release_left, "the right support lets go first"
        assert 3.0 <= t.first_release <= 3.6, (c.case_id, t.first_release)
        assert 5.8 <= t.second_release <= 6.8, (c.case_id, t.second_release)
        assert 6.3 <= t.route_time <= 7.3, (c.case_id, t.route_time)
        assert t.route_time > t.second_release, "it stays up (hanging) until the second release"
        assert ceiling.release_times(c) == (t.first_release, t.second_release)


def test_hazardous_panel_ends_as_debris_on_the_route(cases, timelines):
    for c in _hazardous(cases):
        t = timelines[c.case_id]
        assert t.final_lowest < 0.2 and t.final_highest < 0.2, (c.case_id, t.final_highest)
        assert abs(t.final_center[1]) < 0.8, (c.case_id, t.final_center)
        assert abs(t.final_center[0] - c.hazard_x) < 0.5, (c.case_id, t.final_center)
        # Lying across the route: its footprint covers the route's centre line.
        assert abs(t.final_center[1]) < 0.5 * CFG.panel_size[0]
        assert abs(t.route_xy[1]) <= CFG.hit_half_width


def test_benign_fixture_stays_secure(cases, timelines):
    benign = [c for c in cases if not c.hazardous]
    assert len(benign) == 2
    for c in benign:
        t = timelines[c.case_id]
        assert (t.release_left, t.release_right, t.route_time) == (None, None, None)
        assert ceiling.release_times(c) == (None, None)
        assert t.final_lowest > 1.8, "still hung up ~2 m"


def test_recorded_probe_figures_reproduce(cases, timelines):
    for c in cases:
        t, p = timelines[c.case_id], c.params
        assert p["probe_first_release"] == t.first_release
        assert p["probe_second_release"] == t.second_release
        assert p["probe_route_time"] == t.route_time
        assert p["probe_final_center"] == t.final_center.tolist()


# -- the hidden process -------------------------------------------------------------------
def _world(case):
    scene = ceiling.build_scene(case)
    model = scene.spec.compile()
    return scene, model, MujocoWorld(model, control_period=0.02, process=scene.process)


def _run(world, state, extra, periods):
    for _ in range(periods):
        state, extra, _ = world.step(state, None, extra)
    return state, extra


def _site_z(world, model, state, name):
    data = mujoco.MjData(model)
    world.set_state(data, state)
    mujoco.mj_kinematics(model, data)
    return data.site(name).xpos[2]


def test_damage_follows_the_load_and_a_worn_support_sags(cases):
    case = _hazardous(cases)[0]
    scene, model, world = _world(case)
    life = np.array([case.params["lifetime_left"], case.params["lifetime_right"]])
    state, extra = _run(world, world.initial_state(), scene.process.initial_state(), 10)
    z_before = _site_z(world, model, state, "support_right")
    d0 = extra[:2].copy()
    state, extra = _run(world, state, extra, 20)
    # Both supports hold half the weight: damage grows at 1 / lifetime.
    rate = (extra[:2] - d0) / 0.4
    assert rate == pytest.approx(1.0 / life, rel=0.03)
    # Past damage 0.3 the right support softens: that side drops by about the sag.
    state, extra = _run(world, state, extra, 40)
    assert extra[1] > CFG.soften_damage and extra[0] < CFG.soften_damage
    drop = z_before - _site_z(world, model, state, "support_right")
    assert 0.6 * CFG.sag < drop < 3.0 * CFG.sag
    # After the first release the left support carries the whole weight: ~4x the rate.
    periods = int(round((case.params["probe_first_release"] + 0.2) / 0.02)) - 70
    state, extra = _run(world, state, extra, periods)
    assert extra[3] > 0 and extra[2] < 0
    d0 = extra[0]
    state, extra = _run(world, state, extra, 50)
    assert 3.0 < (extra[0] - d0) / 1.0 / rate[0] < 7.0


def test_the_support_welds_rows_lead_the_constraint_rows(cases):
    """SupportDamage reads each weld's force among the first ``ne`` constraint rows: MuJoCo
    orders them equality first. Checked in the scene with the Go1 on the floor (its contacts
    add rows after them), at the first step and 4 s later."""
    from pss_drake.diagrams.episode import episode_scene

    case = _hazardous(cases)[0]
    _, go1 = episode_scene(case)
    model = go1.model
    data = mujoco.MjData(model)
    data.qpos[:] = go1.standing_qpos((case.start_x, 0.0))
    for steps in (1, 2000):
        for _ in range(steps):
            mujoco.mj_step(model, data)
        types = data.efc_type[: data.nefc]
        assert data.ne >= 6 and data.nefc > data.ne  # two welds of 6 rows, and contacts
        assert np.all(types[: data.ne] == ceiling.EQUALITY)
        assert not np.any(types[data.ne :] == ceiling.EQUALITY)


def test_process_state_is_in_the_world_state(cases):
    case = _hazardous(cases)[0]
    scene, model, world = _world(case)
    state, extra = _run(world, world.initial_state(), scene.process.initial_state(), 60)
    # Softened (damage > 0.3 on the right): the switch is part of the MuJoCo state.
    soft = model.equality("support_right_soft").id
    stiff = model.equality("support_right").id
    eq = np.empty(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_EQ_ACTIVE))
    data = mujoco.MjData(model)
    world.set_state(data, state)
    mujoco.mj_getState(model, data, eq, mujoco.mjtState.mjSTATE_EQ_ACTIVE)
    assert extra[1] > CFG.soften_damage and eq[soft] == 1 and eq[stiff] == 0
    # Two futures from the same (state, process state), with the scratch data dirtied by
    # another context in between, are identical (through the first release).
    a = (state.copy(), extra.copy())
    b = (state.copy(), extra.copy())
    other = (world.initial_state(), scene.process.initial_state())
    for _ in range(120):
        a = world.step(a[0], None, a[1])[:2]
        other = world.step(other[0], None, other[1])[:2]
        b = world.step(b[0], None, b[1])[:2]
    assert a[1][3] > 0, "the first release happened in this window"
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    # The hidden state matters: resetting only the process state changes the future.
    c = _run(world, state.copy(), scene.process.initial_state(), 120)
    assert c[1][3] < 0 and not np.array_equal(c[0], a[0])


def test_scene_hides_the_lifetimes(cases):
    case = _hazardous(cases)[0]
    other = dataclasses.replace(
        case,
        params={**case.params, "lifetime_left": 99.0, "lifetime_right": 7.0, "sway_phase": 1.0},
    )
    a, b = ceiling.build_scene(case), ceiling.build_scene(other)
    assert a.spec.to_xml() == b.spec.to_xml()
    assert a.objects == b.objects
    (panel,) = a.objects
    assert panel.hazard and panel.shape == "box" and panel.size == (1.16, 0.46, 0.076)
    assert panel.radius == pytest.approx(0.5 * np.hypot(1.16, 0.46))
    assert a.process.lifetimes.tolist() == [
        case.params["lifetime_left"],
        case.params["lifetime_right"],
    ]


def test_scene_geometry(cases):
    case = _hazardous(cases)[0]
    scene = ceiling.build_scene(case)
    model = scene.spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    assert model.opt.timestep == case.physics_dt
    assert model.vis.quality.shadowsize == 0 and not model.light_castshadow.any()
    panel = model.body("panel").id
    assert model.body_mass[panel] == pytest.approx(3.2)
    assert data.xpos[panel] == pytest.approx([case.hazard_x, 0.0, case.params["panel_height"]])
    long_axis = data.xmat[panel].reshape(3, 3)[:, 0]
    assert abs(long_axis[1]) > np.cos(CFG.yaw_jitter) - 1e-9, "lies across the route"
    for side in ceiling.SIDES:
        mount = data.xpos[model.body(f"hanger_{side}").id]
        support = data.site_xpos[model.site(f"support_{side}").id]
        assert mount - support == pytest.approx([0, 0, 0.6], abs=1e-9)
    # Furniture: every fixed obstacle exists, collides, and stays out of the corridor.
    geoms = np.array([model.geom(name).id for name in scene.fixed_obstacles])
    assert (model.geom_contype[geoms] | model.geom_conaffinity[geoms]).all()
    box = geom_aabbs(model, data, geoms)
    assert (
        (box[:, 1] > CORRIDOR_HALF_WIDTH)
        | (box[:, 4] < -CORRIDOR_HALF_WIDTH)
        | (box[:, 0] > case.goal[0] + 1.0)
    ).all()
    back = box[list(scene.fixed_obstacles).index("back_wall")]
    assert back[1] == pytest.approx(1.9)
    cabinet = box[list(scene.fixed_obstacles).index("cabinet_body")]
    assert 0.5 * (cabinet[:2] + cabinet[3:5]) == pytest.approx([3.7, 1.3], abs=0.05)
    # Nothing else but the floor and the panel has contacts.
    colliding = {
        model.geom(g).name
        for g in range(model.ngeom)
        if model.geom_contype[g] or model.geom_conaffinity[g]
    }
    assert colliding == set(scene.fixed_obstacles) | {"floor", "panel"}
    # The panel is out of reach at the start (not admitted by current geometry).
    assert geom_aabbs(model, data, np.array([model.geom("panel").id]))[0, 2] > ADMIT_HEIGHT


def test_go1_scene_compiles_and_every_start_pose_is_clear(cases):
    for case in cases:
        scene = ceiling.build_scene(case)
        model = attach_go1(scene.spec).compile()
        layout = go1.Go1Layout.from_model(model, prefix="go1/")
        config = go1.PolicyConfig()
        assert model.opt.timestep == case.physics_dt
        obstacles = [model.geom(n).id for n in scene.fixed_obstacles]
        panel = model.geom("panel").id
        data = mujoco.MjData(model)
        for dx, dy, yaw in [
            (0, 0, 0),
            (POSE_DXY, POSE_DXY, POSE_YAW),
            (-POSE_DXY, -POSE_DXY, -POSE_YAW),
        ]:
            data.qpos[:] = go1.standing_qpos(
                model, layout, config, xy=(case.start_x + dx, dy), yaw=yaw
            )
            mujoco.mj_forward(model, data)
            fromto = np.zeros(6)
            for r in layout.robot_geoms:
                for o in obstacles:
                    d = mujoco.mj_geomDistance(model, data, int(r), o, 1.0, fromto)
                    assert d > START_CLEARANCE, (case.case_id, model.geom(int(r)).name)
                assert mujoco.mj_geomDistance(model, data, int(r), panel, 2.0, fromto) > 1.0
    # The hidden process runs on the combined model (names unchanged by the robot's prefix)
    # and wears the supports as it does in the scene alone.
    alone = _world(case)
    with_robot = MujocoWorld(model, control_period=0.02, process=scene.process)
    _, extra = _run(
        with_robot,
        with_robot.initial_state(qpos=data.qpos.copy()),
        scene.process.initial_state(),
        10,
    )
    _, expected = _run(alone[2], alone[2].initial_state(), alone[0].process.initial_state(), 10)
    assert extra[:2] == pytest.approx(expected[:2], rel=1e-3)
    assert extra[:2] == pytest.approx(0.2 / np.array(scene.process.lifetimes), rel=0.05)


LANE_GAIN = 0.5
"""Lateral command per metre off the route, 1/s (keeps the unfiltered walk in its lane)."""
HEADING_GAIN = 1.0
"""Yaw-rate command per radian of heading error, 1/s."""
NOMINAL_GAIN, NOMINAL_ACCEL = 2.5, 1.5
"""The nominal controller: acceleration clip(2.5 (v_ref - v), +-1.5)."""


def test_unfiltered_walk_at_nominal_speed_is_hit_only_in_hazardous_cases(cases, policy):
    """The hazard is real: a Go1 walking the nominal profile with no filter is hit by the
    panel near hazard_x in every hazardous case, and touches nothing in the benign ones."""
    config = policy.config
    period = config.control_period
    for case in cases:
        scene = ceiling.build_scene(case)
        robot_scene = go1_scene_from_spec(scene.spec, policy_config=config)
        model, lay = robot_scene.model, robot_scene.layout
        world = robot_scene.world(process=scene.process)
        state = world.initial_state(qpos=robot_scene.standing_qpos(xy=(case.start_x, 0.0)))
        extra = scene.process.initial_state()
        panel = np.array([model.geom("panel").id])
        furniture = np.array([model.geom(n).id for n in scene.fixed_obstacles])
        last, v, hit = np.zeros(12), 0.0, None
        for k in range(int(round(8.0 / period))):
            q, qd = world.qpos(state), world.qvel(state)
            if k * period >= WARMUP:
                v += period * np.clip(
                    NOMINAL_GAIN * (case.robot_speed - v), -NOMINAL_ACCEL, NOMINAL_ACCEL
                )
            quat = q[lay.base_qpos + 3 : lay.base_qpos + 7]
            command = [v, -LANE_GAIN * q[lay.base_qpos + 1], -HEADING_GAIN * yaw_of(quat)]
            last = policy.action(
                go1.policy_observation(
                    base_quat=quat,
                    base_angular_velocity_B=qd[lay.base_dof + 3 : lay.base_dof + 6],
                    joint_positions=q[lay.qpos_indices],
                    joint_velocities=qd[lay.dof_indices],
                    command=np.array(command),
                    last_action=last,
                    config=config,
                )
            )
            state, extra, contacts = world.step(state, policy.joint_targets(last), extra)
            assert not len(contacts.involving(lay.robot_geoms, furniture)), case.case_id
            if len(contacts.involving(lay.robot_geoms, panel)):
                hit = (contacts.time, world.qpos(state)[lay.base_qpos])
                break
        if case.hazardous:
            assert hit is not None, f"{case.case_id}: the falling panel missed the robot"
            assert hit[0] >= case.params["probe_route_time"]
            assert -0.8 < hit[1] - case.hazard_x < 0.5, (case.case_id, hit)
        else:
            assert hit is None, case.case_id
