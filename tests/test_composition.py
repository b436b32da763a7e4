"""Episodes are made of parts a user rewires: the built-in methods by rewiring one episode's
ports give the rows the registry's methods give, and a user's own filter, or a system inserted
between the nominal controller and the filter, runs in their place."""

import dataclasses

import numpy as np
import pytest
from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import Gain

from pss_drake.calibration import shipped_calibration, workspace
from pss_drake.diagrams.episode import Episode, add_episode, build_episode, run_episode
from pss_drake.diagrams.methods import METHODS, MethodSpec
from pss_drake.diagrams.perception import PssPerception
from pss_drake.occupancy import disks_now
from pss_drake.predictors.world_model import WorldModelPredictor
from pss_drake.scenarios.registry import case_by_id
from pss_drake.systems.filters import BackupCbfFilter, PlainCbfFilter

OUTCOME = ("safe", "hazard_contact", "goal_reached", "min_clearance", "first_hazard_contact_time")
HORIZON = 4.0
"""Long enough for the first predictions (1 Hz from 1 s) to move the robot."""


@pytest.fixture(scope="module")
def case():
    return dataclasses.replace(case_by_id("stack_00"), horizon=HORIZON)


def _outcome(row: dict) -> dict:
    return {k: row[k] for k in OUTCOME}


class KeepAway(LeafSystem):
    """A user's filter: the nominal acceleration, except a brake (``-k v``) while any disk of
    the occupancy is nearer than ``margin`` to the robot's centre."""

    def __init__(self, margin: float = 1.0, gain: float = 2.5):
        super().__init__()
        self._margin, self._gain = margin, gain
        self._x = self.DeclareVectorInputPort("planar_state", 4)
        self._u_nom = self.DeclareVectorInputPort("u_nom", 2)
        self._occupancy = self.DeclareAbstractInputPort("occupancy", _occupancy_value())
        self.DeclareVectorOutputPort("u", 2, self._calc)
        self.braked = 0

    def _calc(self, context, output: BasicVector) -> None:
        x = self._x.Eval(context)
        occupancy = self._occupancy.Eval(context)
        near = occupancy.is_whole_plane
        if not near and occupancy.n_objects:
            _, _, clearance = disks_now(occupancy, context.get_time(), x[:2])
            near = bool(np.min(clearance) < self._margin)
        self.braked += near
        output.SetFromVector(-self._gain * x[2:] if near else self._u_nom.Eval(context))


def _occupancy_value():
    from pydrake.common.value import AbstractValue

    from pss_drake.occupancy import whole_plane

    return AbstractValue.Make(whole_plane(0.0))


def test_plain_and_backup_cbf_by_swapping_the_filter(case, policy):
    reference = run_episode(build_episode(case, "plain_cbf", policy=policy))
    builder = DiagramBuilder()
    parts = add_episode(builder, case, "backup_cbf", policy=policy)
    plain = PlainCbfFilter(config=parts.filter_config, static_obstacles=parts.static_obstacles)
    assert parts.replace_filter(builder, plain) is plain
    row = run_episode(Episode.from_builder(builder, parts))
    assert row["method"] == "backup_cbf", "the row is named by the spec the episode was built from"
    assert _outcome(row) == _outcome(reference)
    assert isinstance(parts.safety_filter, PlainCbfFilter)


def test_pss_by_swapping_the_occupancy_source_is_the_benchmarks_pss(case, policy):
    reference = run_episode(build_episode(case, "pss", policy=policy))
    builder = DiagramBuilder()
    parts = add_episode(builder, case, "backup_cbf", policy=policy)
    model = parts.station.world.model
    pss_config = METHODS["pss"].filter_config(case)
    perception = PssPerception(
        model=model,
        inventory=parts.scene.objects,
        scenario=case.scenario,
        predictor=WorldModelPredictor(),
        calibration=shipped_calibration().part(case.scenario),
        region=workspace(case),
        filter_config=pss_config,
    )
    parts.replace_occupancy(builder, perception)
    parts.filter_config = pss_config
    parts.replace_filter(
        builder, BackupCbfFilter(config=pss_config, static_obstacles=parts.static_obstacles)
    )
    assert parts.perception is perception and parts.object_geometry is not perception
    row = run_episode(Episode.from_builder(builder, parts))
    assert _outcome(row) == _outcome(reference)
    assert row["first_intervention_time"] == reference["first_intervention_time"]


def test_a_users_filter_wired_by_hand(case, policy):
    builder = DiagramBuilder()
    parts = add_episode(builder, case, "backup_cbf", policy=policy)
    builder.RemoveSystem(parts.safety_filter)
    mine = builder.AddNamedSystem("keep_away", KeepAway(margin=5.0))
    navigator, occupancy = parts.navigator, parts.occupancy
    builder.Connect(navigator.GetOutputPort("planar_state"), mine.GetInputPort("planar_state"))
    builder.Connect(navigator.GetOutputPort("u_nom"), mine.GetInputPort("u_nom"))
    builder.Connect(occupancy.GetOutputPort("occupancy"), mine.GetInputPort("occupancy"))
    builder.Connect(mine.GetOutputPort("u"), navigator.GetInputPort("u"))
    parts.safety_filter = mine
    row = run_episode(Episode.from_builder(builder, parts))
    assert row["error"] is None and row["sim_time"] == pytest.approx(HORIZON)
    assert mine.braked > 0, "the stack's disks are within 5 m: the user's filter brakes"
    assert row["first_intervention_time"] is None, "no diagnostics port: the monitor sees none"


def test_a_system_inserted_between_the_nominal_and_the_filter(case, policy):
    from pydrake.systems.analysis import Simulator

    builder = DiagramBuilder()
    parts = add_episode(builder, case, "backup_cbf", policy=policy)
    nominal = parts.navigator.GetOutputPort("u_nom")
    builder.Disconnect(nominal, parts.safety_filter.GetInputPort("u_nom"))
    half = builder.AddNamedSystem("half_nominal", Gain(0.5, 2))
    builder.Connect(nominal, half.get_input_port())
    builder.Connect(half.get_output_port(), parts.safety_filter.GetInputPort("u_nom"))
    episode = Episode.from_builder(builder, parts)
    simulator = Simulator(episode.diagram)
    simulator.AdvanceTo(1.5)  # past the warm-up: the nominal accelerates the robot
    root = simulator.get_context()
    u_nom = nominal.Eval(parts.navigator.GetMyContextFromRoot(root))
    seen = parts.safety_filter.GetInputPort("u_nom").Eval(
        parts.safety_filter.GetMyContextFromRoot(root)
    )
    assert np.linalg.norm(u_nom) > 0.1
    np.testing.assert_allclose(seen, 0.5 * u_nom)


def test_a_users_spec_runs_under_its_own_name(case, policy):
    from pss_drake.diagrams.methods import FilterSpec

    @dataclasses.dataclass(frozen=True)
    class KeepAwaySpec(FilterSpec):
        margin: float = 5.0

        def make(self, parts):
            return KeepAway(margin=self.margin)

    spec = MethodSpec("keep_away", METHODS["backup_cbf"].occupancy, KeepAwaySpec())
    row = run_episode(build_episode(case, spec, policy=policy))
    assert row["method"] == "keep_away" and row["error"] is None
    assert "calibration" not in row
