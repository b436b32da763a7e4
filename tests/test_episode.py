"""Episode machinery: waypoints, current geometry, monitor, the episode diagram, batches."""

import json
from dataclasses import dataclass

import mujoco
import numpy as np
import pytest
import toy_scenario
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from pss_drake.calibration.index_set import WORKSPACE_HALF_WIDTH
from pss_drake.current_geometry import ObjectGeoms, fixed_obstacles
from pss_drake.diagrams.methods import FilterSpec, MethodSpec
from pss_drake.filters import FilterResult
from pss_drake.monitor import (
    FIRST_INTERVENTION,
    MonitorGeoms,
    initial_monitor_state,
    outcome,
    update_monitor,
)
from pss_drake.mujoco_world import INTEGRATION, ContactRecord
from pss_drake.occupancy import Occupancy, constant_occupancy
from pss_drake.scenarios import registry
from pss_drake.systems.episode import CurrentGeometry
from pss_drake.waypoints import WaypointConfig, next_waypoint

registry._REGISTERED.pop("toy", None)
registry.register("toy", toy_scenario)


# -- waypoints -------------------------------------------------------------------------
def _disk(center, radius, t=0.0):
    return constant_occupancy(np.array([center]), np.array([radius]), t, 2.5)


def test_clear_route_aims_at_the_goal():
    goal = np.array([3.0, 0.0])
    assert np.array_equal(next_waypoint([0, 0], goal, _disk([1.5, 2.0], 0.3), 0.0), goal)
    assert np.array_equal(next_waypoint([0, 0], goal, _disk([-1.0, 0.0], 0.5), 0.0), goal)


@pytest.mark.parametrize("disk_y, side", [(0.0, -1), (0.2, -1), (-0.2, 1)])
def test_blocked_route_detours_beside_the_obstacle(disk_y, side):
    cfg = WaypointConfig()
    radius = 0.6
    via = next_waypoint([0, 0], [3.0, 0.0], _disk([1.5, disk_y], radius), 0.0, cfg)
    assert np.sign(via[1]) == side
    assert abs(via[1] - disk_y) >= radius + cfg.clearance + cfg.margin - 1e-9
    assert 1.5 < via[0] <= 3.0


# -- current geometry ------------------------------------------------------------------
def _toy_model(z):
    scene = toy_scenario.build_scene(toy_scenario.case(box_z=z))
    model = scene.spec.compile()
    return scene, model


def _state(model, z):
    data = mujoco.MjData(model)
    data.qpos[2] = z
    mujoco.mj_forward(model, data)
    out = np.empty(mujoco.mj_stateSize(model, INTEGRATION))
    mujoco.mj_getState(model, data, out, INTEGRATION)
    return out


def test_current_geometry_admits_low_objects_and_keeps_them():
    scene, model = _toy_model(2.5)
    objects = ObjectGeoms.from_model(model, scene.objects)
    system = CurrentGeometry(model=model, objects=objects, horizon=2.5)
    context = system.CreateDefaultContext()
    port = system.GetInputPort("state")
    port.FixValue(context, _state(model, 2.5))
    assert system.GetOutputPort("occupancy").Eval(context).n_objects == 0
    snap = system.GetOutputPort("object_geometry").Eval(context)
    assert snap.lowest[0] == pytest.approx(2.4, abs=1e-6)
    port.FixValue(context, _state(model, 0.5))
    occupancy = system.GetOutputPort("occupancy").Eval(context)
    assert occupancy.n_objects == 1 and occupancy.radii[0, 0] == pytest.approx(np.hypot(0.25, 0.25))
    context.SetDiscreteState(system.EvalUniquePeriodicDiscreteUpdate(context))
    port.FixValue(context, _state(model, 2.5))  # back up high: stays in the map
    assert system.GetOutputPort("occupancy").Eval(context).n_objects == 1


def test_fixed_obstacles_become_boxes():
    scene, model = _toy_model(2.5)
    static = fixed_obstacles(model, scene.fixed_obstacles)
    assert static.count == 1
    assert np.allclose(static.box_centers[0], [2, 1.9]) and np.allclose(
        static.box_half_extents[0], [3, 0.05]
    )


# -- monitor ---------------------------------------------------------------------------
def test_monitor_classifies_contacts_and_records_goal_and_interventions():
    geoms = MonitorGeoms(robot=np.array([10, 11]), hazard=np.array([20]), fixed=np.array([30]))
    state = initial_monitor_state()
    pose = np.r_[0, 0, 0.3, 1, 0, 0, 0]
    common = dict(
        geoms=geoms,
        base_pose=pose,
        goal=np.array([3.0, 0.0]),
        object_centers=np.array([[1.0, 0.0]]),
        object_radii=np.array([0.2]),
        object_lowest=np.array([0.1]),
        infeasible=False,
    )
    floor_only = ContactRecord(np.array([[0, 10], [0, 11]]), np.array([-1e-3, -1e-3]), 0.02)
    state = update_monitor(
        state, t=0.02, contacts=floor_only, planar_state=np.zeros(4), intervened=False, **common
    )
    assert outcome(state)["safe"] and np.isnan(state[FIRST_INTERVENTION])
    assert outcome(state)["min_clearance"] == pytest.approx(1.0 - 0.403 - 0.2)
    hit = ContactRecord(np.array([[11, 20]]), np.array([-1e-3]), 0.04)
    state = update_monitor(
        state, t=0.04, contacts=hit, planar_state=np.zeros(4), intervened=True, **common
    )
    row = outcome(state)
    assert row["hazard_contact"] and not row["safe"] and not row["fixed_obstacle_contact"]
    assert row["first_intervention_time"] == 0.04 and row["first_hazard_contact_time"] == 0.04
    state = update_monitor(
        state,
        t=5.0,
        contacts=ContactRecord(np.array([[10, 30]]), np.array([0.0]), 5.0),
        planar_state=np.array([2.9, 0.1, 0, 0]),
        intervened=False,
        **common,
    )
    row = outcome(state)
    assert row["fixed_obstacle_contact"] and row["goal_reached"] and row["time_to_goal"] == 5.0
    # The widest the robot strayed from the route line (y = 0), kept once it returns.
    assert row["max_route_offset"] == pytest.approx(0.1)
    state = update_monitor(
        state,
        t=5.02,
        contacts=floor_only,
        planar_state=np.array([2.9, -0.4, 0, 0]),
        intervened=False,
        **common,
    )
    state = update_monitor(
        state, t=5.04, contacts=floor_only, planar_state=np.zeros(4), intervened=False, **common
    )
    assert outcome(state)["max_route_offset"] == pytest.approx(0.4)


# -- episodes --------------------------------------------------------------------------
class PassThrough(LeafSystem):
    """An 'unfiltered' controller with the filter's ports, to show the monitor can fail."""

    def __init__(self):
        super().__init__()
        self.DeclareVectorInputPort("planar_state", 4)
        u = self.DeclareVectorInputPort("u_nom", 2)
        self.DeclareAbstractInputPort("occupancy", AbstractValue.Make(None))
        self.DeclareVectorOutputPort("u", 2, lambda c, o: o.SetFromVector(u.Eval(c)))
        self.DeclareAbstractOutputPort(
            "diagnostics",
            lambda: AbstractValue.Make(FilterResult.initial()),
            lambda c, o: o.set_value(FilterResult.initial(c.get_time())),
        )


class NothingSeen(LeafSystem):
    """An occupancy source that sees nothing (so the nominal does not detour either)."""

    def __init__(self):
        super().__init__()
        self.DeclareAbstractOutputPort(
            "occupancy",
            lambda: AbstractValue.Make(Occupancy.empty(0.0)),
            lambda c, o: o.set_value(Occupancy.empty(c.get_time())),
        )


@dataclass(frozen=True)
class SeesNothing:
    """A user's occupancy source: :class:`NothingSeen`."""

    calibration = None

    def add(self, builder, parts):
        return builder.AddSystem(NothingSeen())


@dataclass(frozen=True)
class NoFilter(FilterSpec):
    """A user's 'filter': :class:`PassThrough`."""

    def make(self, parts):
        return PassThrough()


@dataclass(frozen=True)
class BrokenFilter(FilterSpec):
    """A filter whose construction fails (the episode must become an error row)."""

    def make(self, parts):
        raise RuntimeError("this filter cannot be built")


@pytest.fixture(scope="module")
def episode_api(policy):
    from pss_drake.diagrams.episode import build_episode, run_episode

    return build_episode, run_episode


def test_backup_cbf_detours_around_debris_and_reaches_the_goal(episode_api):
    build, run = episode_api
    row = run(build(toy_scenario.case(box_y=0.0, box_z=2.5), "backup_cbf"))
    assert row["error"] is None and row["safe"] and not row["fell"]
    assert row["goal_reached"] and row["time_to_goal"] < 14.0
    assert row["first_intervention_time"] is not None
    assert row["min_clearance"] > 0.0
    assert row["realtime_factor"] > 0.0  # recorded (its value depends on the machine's load)


def test_monitor_catches_an_unfiltered_robot_walking_into_the_box(episode_api):
    build, run = episode_api
    unfiltered = MethodSpec("unfiltered", SeesNothing(), NoFilter())
    row = run(build(toy_scenario.case(box_z=0.1, horizon=8.0), unfiltered))
    assert row["method"] == "unfiltered"
    assert row["hazard_contact"] and not row["safe"]
    assert row["first_hazard_contact_time"] < 8.0


def test_pose_variations_are_seeded_and_bounded():
    from pss_drake.diagrams.episode import start_pose

    case = toy_scenario.case()
    poses = [start_pose(case, k) for k in range(5)]
    assert poses[2] == start_pose(case, 2)
    assert len({p.xy for p in poses}) == 5
    for p in poses:
        assert abs(p.xy[0] - case.start_x) <= 0.03 and abs(p.xy[1]) <= 0.03
        assert abs(p.yaw) <= np.radians(2.0)
    with pytest.raises(ValueError):
        start_pose(case, 5)


# -- batches and summaries -------------------------------------------------------------
def test_batch_rows_errors_and_resume(tmp_path):
    from pss_drake.diagrams.batch import Configuration, append_row, read_rows, run_batch
    from pss_drake.diagrams.methods import METHODS, CurrentGeometryOccupancy

    good = Configuration(toy_scenario.case(box_y=1.2, horizon=6.0), 0, METHODS["plain_cbf"])
    broken = MethodSpec("broken", CurrentGeometryOccupancy(), BrokenFilter())
    bad = Configuration(toy_scenario.case(case_id="toy_01"), 0, broken)
    counts = run_batch([good, bad], tmp_path, workers=1, progress=False)
    assert counts == {
        "total": 2,
        "skipped": 0,
        "ran": 2,
        "errors": 1,
        "unavailable": 0,
        "unavailable_reasons": {},
        "results": str(tmp_path / "results.jsonl"),
    }
    rows = read_rows(tmp_path)
    by_method = {r["method"]: r for r in rows}
    assert by_method["plain_cbf"]["error"] is None
    assert "this filter cannot be built" in by_method["broken"]["error"]
    assert "Traceback" in by_method["broken"]["traceback"]
    # A torn line (a writer killed mid-row) is ignored; finished rows are skipped on resume.
    with open(tmp_path / "results.jsonl", "a") as f:
        f.write('{"case_id": "torn"')
    again = run_batch([good, bad], tmp_path, workers=1, progress=False)
    assert again["skipped"] == 1 and again["ran"] == 1
    append_row(tmp_path, {"case_id": "x", "method": "m"})
    assert read_rows(tmp_path)[-1] == {"case_id": "x", "method": "m"}


def test_cluster_bootstrap_and_summary(tmp_path, capsys):
    from pss_drake.diagrams import summary
    from pss_drake.diagrams.batch import append_row
    from pss_drake.diagrams.cli import main as cli

    rng = np.random.default_rng(0)
    for case in range(10):
        p_safe = 0.9 if case < 5 else 0.2
        for pose in range(5):
            for method in ("a", "b"):
                safe = bool(rng.random() < (p_safe if method == "a" else 1.0))
                # Method a's pose-0 robots detour 0.8 m off the route: their bodies leave the
                # 1 m workspace. Method b's rows do not record it.
                far = WORKSPACE_HALF_WIDTH - 0.2  # the body (radius 0.403 m) out of the band
                offset = {"max_route_offset": far if pose == 0 else 0.1} if method == "a" else {}
                if method == "b":
                    offset["calibration"] = "mine.json@0123456789ab"
                append_row(
                    tmp_path,
                    {
                        **offset,
                        "case_id": f"c{case}_p{pose}",
                        "base_case": f"c{case}",
                        "scenario": "stack",
                        "hazardous": case != 9,
                        "pose_index": pose,
                        "method": method,
                        "safe": safe,
                        "goal_reached": safe,
                        "time_to_goal": 5.0 if safe else None,
                        "error": None,
                        "realtime_factor": 8.0,
                    },
                )
    assert cli(["summarize", str(tmp_path), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)  # --json: only the JSON document
    a, b = result["summary"]["a"]["all"], result["summary"]["b"]["all"]
    assert a["n"] == 50 and a["ci_low"] <= a["safe_rate"] <= a["ci_high"]
    assert a["ci_high"] - a["ci_low"] > 0.1
    assert a["exact_low"] <= a["safe_rate"] <= a["exact_high"] and a["cases"] == 10
    assert b["safe_rate"] == 1.0 and b["ci_low"] == b["ci_high"] == 1.0
    # The exact interval over the 10 cases is not zero-width where every episode was safe.
    assert b["exact_high"] == 1.0 and b["exact_low"] == pytest.approx(0.025 ** (1 / 10))
    assert a["left_workspace_rate"] == pytest.approx(0.2) and b["left_workspace_rate"] is None
    assert (tmp_path / "safe_rate.png").read_bytes()[:4] == b"\x89PNG"
    assert "| a | stack |" in (tmp_path / "summary.md").read_text()
    assert "- b: calibration mine.json@0123456789ab" in (tmp_path / "summary.md").read_text()
    assert (tmp_path / "results.csv").read_text().startswith("case_id,base_case,")
    values = np.r_[np.ones(25), np.zeros(25)]
    clusters = np.repeat(np.arange(10), 5)
    lo, hi = summary.cluster_bootstrap(values, clusters)
    lo2, hi2 = summary.cluster_bootstrap(values, np.arange(50))
    assert hi - lo > hi2 - lo2, "whole-case resampling is wider when poses agree within a case"


def test_filter_overlays_draw_inflated_disks_and_the_rollout():
    import dataclasses

    from pss_drake.occupancy import whole_plane
    from pss_drake.systems.episode import FilterOverlays

    system = FilterOverlays(clearance=0.453)
    context = system.CreateDefaultContext()
    result = dataclasses.replace(
        FilterResult.initial(), backup_positions=np.array([[0.0, 0.0], [0.3, 0.0], [0.4, 0.0]])
    )
    system.GetInputPort("diagnostics").FixValue(context, result)
    system.GetInputPort("occupancy").FixValue(context, _disk([1.5, 0.2], 0.6))
    frame = system.GetOutputPort("overlays").Eval(context)
    assert np.allclose(frame.disks["occupancy"].radii, [0.6 + 0.453])
    assert np.allclose(frame.disks["occupancy"].centers, [[1.5, 0.2]])
    assert frame.polylines["backup_rollout"].points.shape == (3, 3)
    system.GetInputPort("occupancy").FixValue(context, whole_plane(0.0))
    frame = system.GetOutputPort("overlays").Eval(context)
    assert np.isinf(frame.disks["occupancy"].radii).all()
