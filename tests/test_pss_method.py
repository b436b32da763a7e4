"""The calibrated ``pss`` method: the shipped calibration, the margin in the episode's
occupancy, and the demo's trace helpers."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from pss_drake.calibration import (
    CalibrationError,
    CalibrationSet,
    predicted_occupancy,
    q_hat,
    scenario_index_set,
    shipped_calibration,
    workspace,
)
from pss_drake.calibration.index_set import WORKSPACE_HALF_WIDTH
from pss_drake.calibration.trajectories import N_CAL_IN_LOOP
from pss_drake.diagrams.episode import build_episode
from pss_drake.diagrams.methods import METHODS
from pss_drake.scenarios.registry import SCENARIOS, case_by_id


def _calibration(sigma=0.05) -> CalibrationSet:
    parts = {s: scenario_index_set(s) for s in SCENARIOS}
    scores = np.linspace(0.0, 2.0, 100)
    return CalibrationSet(
        index_sets=parts,
        sigma={s: np.full(ix.shape, sigma) for s, ix in parts.items()},
        scores={"ceiling": scores, "stack": np.array([]), "dominoes": np.array([])},
        q_hat=q_hat(scores),
        delta=0.05,
        n_train={s: 1 for s in parts},
    )


def test_shipped_calibration_is_a_full_calibration_of_every_scenario():
    cal = shipped_calibration()
    assert cal.n_cal == N_CAL_IN_LOOP and cal.delta == 0.05
    assert cal.parts == SCENARIOS
    assert np.isfinite(cal.q_hat), "the shipped calibration must give finite margins"
    assert cal.settings["predictor"] == "world_model"
    assert cal.settings["first_seed"] >= 100
    # Made in pss's own closed loop, with the file of the round before in it.
    assert cal.settings["data_policy"] == "pss"
    assert cal.settings["in_loop_calibration"] is not None
    assert cal.settings["fixed_point"]["stopped"]
    assert cal.settings["workspace_half_width"] == WORKSPACE_HALF_WIDTH
    for s in SCENARIOS:
        # The shipped normaliser: sigma per object and event class, pooled over its times.
        assert cal.index_sets[s].object_ids == scenario_index_set(s).object_ids
        sigma = cal.sigma[s]
        assert np.all(sigma >= 0.05)
        assert np.all(sigma == sigma[:, :1, :1]), "one sigma per row"


def test_pss_episode_adds_the_calibrated_margin():
    cal = _calibration()
    episode = build_episode(case_by_id("ceiling_03"), METHODS["pss"].with_calibration(cal))
    simulator = Simulator(episode.diagram)
    simulator.AdvanceTo(2.05)
    root = simulator.get_context()
    perception = episode.parts.perception
    occupancy_system = perception.occupancy
    assert occupancy_system.calibration is cal.part("ceiling")
    # Answers that keep an object out of the calibrated workspace are looked up as away.
    assert occupancy_system.region == workspace(case_by_id("ceiling_03"))
    context = occupancy_system.GetMyContextFromRoot(root)
    occupancy = occupancy_system.GetOutputPort("occupancy").Eval(context)
    prediction = occupancy_system.GetInputPort("prediction").Eval(context)
    tracks = occupancy_system.GetInputPort("tracks").Eval(context)
    assert prediction.valid and not occupancy.is_whole_plane
    bare = predicted_occupancy(prediction, tracks, occupancy_system.inventory)
    disk = occupancy.radii > 0
    assert disk.any(), "a level panel in the fall window carries disks"
    np.testing.assert_allclose(
        occupancy.radii[disk] - bare.radii[disk], cal.q_hat * 0.05, rtol=1e-9
    )
    assert perception.predictor.predictor.name == "world_model"


def test_pss_methods_hold_violated_rows_and_the_baselines_do_not():
    from pss_drake.cbf import FilterConfig
    from pss_drake.diagrams.methods import backup_horizon

    case = case_by_id("stack_02")
    assert METHODS["pss"].filter_config(case) == FilterConfig(
        backup_horizon=backup_horizon(case), hold_violated=True
    )
    specs = {
        "pss": METHODS["pss"].with_calibration(_calibration()),
        **{m: METHODS[m] for m in ("pss_no_conformal", "backup_cbf")},
    }
    held = {
        m: build_episode(case, spec).parts.safety_filter.core.config.hold_violated
        for m, spec in specs.items()
    }
    assert held == {"pss": True, "pss_no_conformal": True, "backup_cbf": False}


def test_pss_needs_a_calibration_of_the_case_scenario():
    parts = {"ceiling": scenario_index_set("ceiling")}
    scores = np.linspace(0.0, 1.0, 40)
    ceiling_only = CalibrationSet(
        index_sets=parts,
        sigma={"ceiling": np.full(parts["ceiling"].shape, 0.1)},
        scores={"ceiling": scores},
        q_hat=q_hat(scores),
        delta=0.05,
        n_train={"ceiling": 1},
    )
    with pytest.raises(CalibrationError, match="no part for scenario 'stack'"):
        build_episode(case_by_id("stack_00"), METHODS["pss"].with_calibration(ceiling_only))


def test_demo_trace_finds_the_first_braking_after_the_warm_up():
    from pss_drake.diagrams.demo import Trace, summary_rows

    times = [0.5, 1.0, 1.5, 2.0, 2.2, 2.4, 3.0]
    speed = [0.0, 0.3, 0.4, 0.4, 0.3, 0.2, 0.1]
    # Braking at rest (0.5 s) and for a single tick (1.5 s) is not the brake; from 2.0 s on
    # it holds for 0.3 s or more.
    braking = [True, False, True, False, True, True, True]
    trace = Trace(times, speed, braking)
    assert trace.braking_start(cruise=0.45) == 2.2
    assert Trace([1.0], [0.2], [False]).braking_start(cruise=0.45) is None
    row = {
        "safe": True,
        "goal_reached": True,
        "time_to_goal": 12.0,
        "min_clearance": 0.3,
        "first_hazard_contact_time": None,
    }
    [summary] = summary_rows({"pss": row}, {"pss": trace}, detached=6.0, cruise=0.45)
    assert summary["braking_start"] == 2.2 and summary["brakes_before_detachment"] is True
