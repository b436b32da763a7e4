"""Looking for an object lost from view: the heading rule and the LookAtLost system."""

import math

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from pss_drake.events import ObjectTrack, Tracks
from pss_drake.looking import LookConfig, LookState, lost_objects_holding, next_look
from pss_drake.occupancy import Occupancy, whole_plane
from pss_drake.systems.heading import LookAtLost

CONFIG = LookConfig()


def _track(object_id, last_seen, seen=False, at=(2.0, 2.0, 0.2)):
    return ObjectTrack(
        object_id,
        np.array([last_seen]),
        np.array([at], dtype=float),
        np.ones(3),
        np.zeros(3),
        seen,
        last_seen,
    )


def _occupancy(centres, radii, ids, t=5.0, classes=None):
    """Disks held over [t - 1, t + 1], of class lost unless ``classes`` says otherwise."""
    centres = np.asarray(centres, dtype=float)
    c = np.repeat(centres[:, None, :], 2, axis=1)
    r = np.repeat(np.asarray(radii, dtype=float)[:, None], 2, axis=1)
    classes = ("lost",) * len(ids) if classes is None else classes
    return Occupancy(c, r, np.array([t - 1.0, t + 1.0]), t - 1.0, object_ids=ids, classes=classes)


STILL = np.array([0.0, 0.0, 0.0, 0.0])
ALONG_THE_ROUTE = LookState(0.0)


def _look(state=STILL, tracks=None, occupancy=None, t=5.0, look=ALONG_THE_ROUTE):
    tracks = tracks or Tracks(t, (_track("ball", 3.0),))
    occupancy = occupancy or _occupancy([[0.0, -1.0]], [2.0], ("ball",))
    return next_look(
        look,
        t=t,
        planar_state=state,
        tracks=tracks,
        occupancy=occupancy,
        route_heading=0.0,
        config=CONFIG,
    )


def test_a_robot_stopped_inside_a_lost_objects_disk_turns_toward_the_disk():
    look = _look()
    assert look.looking_for == "ball"
    assert look.heading == pytest.approx(-math.pi / 2), "toward the disk's centre, not the track"
    assert look.until == pytest.approx(5.0 + CONFIG.dwell)
    # The heading is held while the dwell lasts, whatever happens meanwhile ...
    assert _look(state=np.array([0, 0, 0.5, 0]), t=5.5, look=look) is look
    # ... and then it faces along the route again once nothing holds it.
    free = _occupancy([[0.0, -5.0]], [2.0], ("ball",))
    assert _look(occupancy=free, t=6.6, look=look) == LookState(0.0)


@pytest.mark.parametrize(
    "case",
    ["walking", "seen", "fresh", "outside", "whole plane", "never seen", "at rest", "no class"],
)
def test_it_faces_along_the_route_otherwise(case):
    kwargs = {}
    if case == "walking":
        kwargs["state"] = np.array([0.0, 0.0, 0.3, 0.0])
    elif case == "seen":
        kwargs["tracks"] = Tracks(5.0, (_track("ball", 3.0, seen=True),))
    elif case == "fresh":
        kwargs["tracks"] = Tracks(5.0, (_track("ball", 4.7),))
    elif case == "outside":
        kwargs["occupancy"] = _occupancy([[0.0, -3.0]], [2.0], ("ball",))
    elif case == "whole plane":
        kwargs["occupancy"] = whole_plane(4.0, ("ball",))
    elif case == "at rest":  # answered lying out of view: where the answer says
        kwargs["occupancy"] = _occupancy([[0.0, -1.0]], [2.0], ("ball",), classes=("grounded",))
    elif case == "no class":  # an occupancy that does not say (current geometry)
        kwargs["occupancy"] = _occupancy([[0.0, -1.0]], [2.0], ("ball",), classes=())
    else:
        empty = ObjectTrack(
            "ball", np.zeros(0), np.zeros((0, 3)), np.ones(3), np.zeros(3), False, np.nan
        )
        kwargs["tracks"] = Tracks(5.0, (empty,))
    assert _look(**kwargs) == LookState(0.0)


def test_of_several_lost_objects_it_looks_for_the_deepest_disk():
    tracks = Tracks(5.0, (_track("a", 2.0), _track("b", 2.0), _track("c", 2.0, seen=True)))
    occupancy = _occupancy([[1.0, 0.0], [0.0, 1.0], [0.0, -0.1]], [1.5, 3.0, 3.0], ("a", "b", "c"))
    holding = lost_objects_holding(5.0, np.zeros(2), tracks, occupancy, CONFIG)
    assert [object_id for _, object_id, _ in holding] == ["b", "a"]
    look = _look(tracks=tracks, occupancy=occupancy)
    assert look.looking_for == "b" and look.heading == pytest.approx(math.pi / 2)


def test_look_config_rejects_nonsense():
    with pytest.raises(ValueError, match="dwell"):
        LookConfig(dwell=0.0)
    with pytest.raises(ValueError, match="inside"):
        LookConfig(inside=math.nan)


def test_the_system_outputs_the_heading_of_its_rule():
    system = LookAtLost(route_heading=0.25)
    context = system.CreateDefaultContext()
    assert system.GetOutputPort("heading_reference").Eval(context)[0] == pytest.approx(0.25)
    system.GetInputPort("planar_state").FixValue(context, STILL)
    system.GetInputPort("tracks").FixValue(context, Tracks(0.0, (_track("ball", -3.0),)))
    occupancy = _occupancy([[-1.0, 0.0]], [2.0], ("ball",), t=0.5)
    system.GetInputPort("occupancy").FixValue(context, occupancy)
    simulator = Simulator(system, context)
    simulator.AdvanceTo(0.11)
    look = system.look(simulator.get_context())
    assert look.looking_for == "ball"
    heading = system.GetOutputPort("heading_reference").Eval(simulator.get_context())[0]
    assert heading == pytest.approx(math.pi)


def test_the_rule_is_opt_in_and_the_methods_face_the_route():
    from pss_drake.diagrams.episode import build_episode
    from pss_drake.diagrams.methods import build_method_episode
    from pss_drake.diagrams.pss import oracle_predictor, pss_perception
    from pss_drake.scenarios.registry import case_by_id

    case = case_by_id("stack_00")
    for method in ("pss", "backup_cbf"):
        episode = build_method_episode(case, method)
        assert episode.diagram.GetSubsystemByName("heading_reference") is not None  # constant
        with pytest.raises(RuntimeError):
            episode.diagram.GetSubsystemByName("look_at_lost")
    looking = build_episode(
        case, "pss_looking", perception=pss_perception(oracle_predictor, look_at_lost=True)
    )
    assert isinstance(looking.diagram.GetSubsystemByName("look_at_lost"), LookAtLost)
    with pytest.raises(RuntimeError):
        looking.diagram.GetSubsystemByName("heading_reference")


def test_look_for_names_the_spheres_or_any_object_and_refuses_anything_else():
    from pss_drake.diagrams.episode import build_episode
    from pss_drake.diagrams.pss import LOOK_FOR, oracle_predictor, pss_perception
    from pss_drake.scenarios.registry import case_by_id

    case = case_by_id("stack_00")
    expected = {"rolling": frozenset({"target", "ball"}), "any": None}
    assert set(expected) == set(LOOK_FOR)
    for look_for, ids in expected.items():
        perception = pss_perception(oracle_predictor, look_at_lost=True, look_for=look_for)
        episode = build_episode(case, "pss_looking", perception=perception)
        assert episode.diagram.GetSubsystemByName("look_at_lost").look_for == ids
    with pytest.raises(ValueError, match="look_for must be one of"):
        pss_perception(oracle_predictor, look_at_lost=True, look_for="boxes")
