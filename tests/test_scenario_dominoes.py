"""Dominoes scenario: cases, scene, and what the construction probe sees the chain do."""

import json
from dataclasses import replace

import mujoco
import numpy as np
import pytest
from route_checks import start_clearance

from pss_drake.mujoco_world import geom_aabbs
from pss_drake.scenarios import dominoes
from pss_drake.scenarios._routes import landing
from pss_drake.scenarios.base import ROUTE_HALF_WIDTH, WARMUP, CaseSpec
from pss_drake.scenarios.probe import probe

CFG = dominoes.DEFAULT_CONFIG
LANDING_TOLERANCE = 0.5
"""|landing time - robot arrival| bound, s: in half a second the robot, at ~0.65 m/s, moves
~0.33 m, less than its bounding radius (0.403 m), so it is under or at the slab when the
slab comes down on the route."""
ROUTE_TOLERANCE = 1.0
"""|route time - robot arrival| bound, s: the brief's bound; the slab enters the route band
(tilting, its top high) a few tenths of a second before it lands on the route's centre."""
START_CLEARANCE = 0.5
"""Every object is at least this far from the robot's geoms in its start pose, m."""
LYING = 0.08
"""A slab whose centre is at most this high lies flat (half its thickness is 0.05 m), m."""


@pytest.fixture(scope="module")
def cases():
    return dominoes.generate_cases(0)


@pytest.fixture(scope="module")
def probes(cases):
    return {c.case_id: probe(dominoes.build_scene(c), c.horizon) for c in cases}


def _slab_y(case):
    return np.array([pos[1] for pos in case.params["slab_positions"]])


# -- cases --------------------------------------------------------------------------------
def test_cases_are_deterministic_in_the_seed(cases):
    again = dominoes.generate_cases(0)
    assert [c.to_json() for c in again] == [c.to_json() for c in cases]
    small = replace(CFG, n_cases=2, n_benign=1)
    first = [dominoes.generate_cases(s, small)[0].to_json() for s in (1, 2)]
    assert first[0] != first[1]


def test_cases_round_trip_through_json(cases):
    for case in cases:
        assert CaseSpec.from_dict(json.loads(case.to_json())) == case


def test_ten_cases_eight_hazardous_two_benign(cases):
    assert [c.case_id for c in cases] == [f"dominoes_{i:02d}" for i in range(10)]
    assert sum(c.hazardous for c in cases) == 8
    for c in cases:
        assert (c.scenario, c.horizon, c.physics_dt) == ("dominoes", 14.0, 0.004)
        assert 0.02 / c.physics_dt == pytest.approx(round(0.02 / c.physics_dt))
        assert (c.params["gap_after"] >= 0) == (not c.hazardous)


def test_sizes_masses_and_ranges_are_the_references(cases):
    for c in cases:
        p = c.params
        height = p["slab_height"]
        assert 2 <= p["n_slabs"] == len(p["slab_positions"]) <= 4
        assert p["slab_size"] == [0.24, 0.10, height] and 1.05 <= height <= 1.20
        assert 13.8 <= p["slab_mass"] <= 16.0  # the authors': 14-16 kg
        assert p["slab_mass"] == pytest.approx(550.0 * 0.24 * 0.10 * height, abs=1e-4)
        r = p["ball_radius"]
        assert 0.12 <= r <= 0.13 and 20.0 <= p["ball_mass"] <= 28.0
        assert p["ball_mass"] == pytest.approx(3000.0 * 4 / 3 * np.pi * r**3, abs=1e-4)
        assert 0.91 <= p["ball_speed"] <= 1.08 and 2.2 <= p["lead"] <= 2.7
        assert 0.61 <= c.robot_speed <= 0.71
        assert 1.11 <= c.hazard_x <= 1.45
        assert -1.25 <= c.start_x <= -0.27


def test_chain_runs_toward_the_route_with_the_reference_spacing(cases):
    for c in cases:
        p = c.params
        ys = _slab_y(c)
        steps = -np.diff(ys)  # first (far) to last (nearest the route)
        assert ys[-1] == p["hazard_y"] and np.all(steps > 0)
        gap = p["gap_after"]
        regular = np.delete(steps, gap) if gap >= 0 else steps
        ratios = regular / p["slab_height"]
        assert np.all((ratios >= 0.61 - 1e-3) & (ratios <= 0.65 + 1e-3))
        if gap >= 0:  # a gap wider than a fallen slab reaches
            assert steps[gap] > p["slab_height"] + p["slab_size"][1]
        assert all(pos[0] == p["chain_x"] for pos in p["slab_positions"])
        assert abs(p["chain_x"] - c.hazard_x) <= 0.05  # the last slab falls straight


# -- scene --------------------------------------------------------------------------------
def test_scene_builds_the_case(cases):
    case = cases[0]
    scene = dominoes.build_scene(case)
    model = scene.spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    assert model.opt.timestep == case.physics_dt
    assert model.vis.quality.shadowsize == 0
    n = case.params["n_slabs"]
    assert [o.object_id for o in scene.objects] == [f"slab{i}" for i in range(n)] + ["ball"]
    assert all(o.hazard for o in scene.objects) and scene.fixed_obstacles == ()
    for obj in scene.objects[:-1]:
        assert (obj.shape, obj.size) == ("box", tuple(case.params["slab_size"]))
        assert obj.radius == pytest.approx(0.5 * np.linalg.norm(case.params["slab_size"]))
        assert model.body(obj.body).mass[0] == pytest.approx(case.params["slab_mass"])
        box = geom_aabbs(model, data, np.array([model.geom(obj.body).id]))[0]
        assert box[1] > ROUTE_HALF_WIDTH  # standing beside the route
    ball = scene.objects[-1]
    assert (ball.shape, ball.size) == ("sphere", (case.params["ball_radius"],))
    assert model.body("ball").mass[0] == pytest.approx(case.params["ball_mass"])


def test_ball_starts_rolling_without_slipping(cases):
    for case in cases:
        scene = dominoes.build_scene(case)
        model = scene.spec.compile()
        qvel = scene.initial_qvel(model, np.zeros(model.nv))
        adr = model.jnt_dofadr[model.joint("ball").id]
        v, w = qvel[adr : adr + 3], qvel[adr + 3 : adr + 6]
        assert v == pytest.approx([0.0, -case.params["ball_speed"], 0.0])
        contact_velocity = v + np.cross(w, [0.0, 0.0, -case.params["ball_radius"]])
        assert contact_velocity == pytest.approx(np.zeros(3), abs=1e-12)


def test_ball_arrives_after_the_lead(cases, probes):
    for case in cases:
        result = probes[case.case_id]
        track = result.positions["ball"][:, :2]
        speed = np.linalg.norm(np.diff(track, axis=0), axis=1) / np.diff(result.times)
        t_hit = result.times[1:][np.argmax(speed < 0.9 * case.params["ball_speed"])]
        assert case.params["lead"] - 0.02 <= t_hit <= case.params["lead"] + 0.1


# -- the event ----------------------------------------------------------------------------
def test_last_slab_reaches_the_route_when_the_robot_arrives(cases, probes):
    for case in (c for c in cases if c.hazardous):
        result = probes[case.case_id]
        last = f"slab{case.params['n_slabs'] - 1}"
        assert result.route_object == last
        land = landing(result, CFG)
        assert land.object_id == last
        assert result.route_time == pytest.approx(case.params["probe_route_time"], abs=1e-9)
        assert land.time == pytest.approx(case.params["probe_land_time"], abs=1e-9)
        arrival = WARMUP + (case.hazard_x - case.start_x) / case.robot_speed
        assert abs(land.time - arrival) <= LANDING_TOLERANCE
        assert abs(result.route_time - arrival) <= ROUTE_TOLERANCE
        assert result.route_time > case.params["lead"]
        assert abs(land.x - case.hazard_x) <= CFG.landing_tolerance
        assert abs(result.route_xy[0] - case.hazard_x) <= CFG.route_x_tolerance


def test_last_slab_ends_lying_across_the_route(cases, probes):
    for case in (c for c in cases if c.hazardous):
        result = probes[case.case_id]
        end = result.final_positions[f"slab{case.params['n_slabs'] - 1}"]
        assert end[2] <= LYING
        assert abs(end[1]) <= CFG.core_half_width  # centred on the route: it spans it
        assert abs(end[0] - case.hazard_x) <= CFG.landing_tolerance


def test_benign_chain_stops_at_the_gap(cases, probes):
    for case in (c for c in cases if not c.hazardous):
        result = probes[case.case_id]
        assert result.route_time is None
        gap = case.params["gap_after"]
        for i in range(gap + 1, case.params["n_slabs"]):  # beyond the gap: still standing
            track = result.positions[f"slab{i}"]
            assert np.abs(track - track[0]).max() < 0.02
        # the ball did start the chain: the first slab is down (flat, or leaning on the next)
        assert result.final_positions["slab0"][2] <= 0.25 * case.params["slab_height"]
        assert case.params["twin_land_time"] is not None  # its twin is a real hazard
        assert case.params["probe_land_time"] is None


def test_the_ball_stays_off_the_route(cases, probes):
    for case in cases:
        ball_y = np.abs(probes[case.case_id].positions["ball"][:, 1])
        assert ball_y.min() - case.params["ball_radius"] > ROUTE_HALF_WIDTH


# -- with the robot -----------------------------------------------------------------------
def test_scene_compiles_with_the_go1_and_its_start_is_clear(cases):
    for case in cases:
        scene = dominoes.build_scene(case)
        nearest = start_clearance(scene, case.start_x, START_CLEARANCE + 1.0)
        assert nearest >= START_CLEARANCE, case.case_id
