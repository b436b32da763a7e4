"""The ``world_model`` backend: ceiling classification, route rollouts, no hidden state."""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest

from pss_drake.calibration.occupancy import predicted_occupancy
from pss_drake.events import DISPLACEMENT_DT, ObjectTrack, Tracks
from pss_drake.knowledge import MATERIALS, ObjectKnowledge, SceneKnowledge
from pss_drake.predictors.base import PredictionRequest, Predictor
from pss_drake.predictors.observed import UNSEEN_MOTION
from pss_drake.predictors.release_prior import ReleasePrior, load_prior
from pss_drake.predictors.rollout import (
    RolloutConfig,
    _ages,
    _lagged_start,
    _landing,
    _poses,
    friction_range,
    mass_range,
)
from pss_drake.predictors.world_model import WorldModelConfig, WorldModelPredictor
from pss_drake.scenarios import ceiling, registry
from pss_drake.scenarios.base import SceneObject

PANEL = SceneObject("panel", "panel", radius=0.62, shape="box", size=(1.16, 0.46, 0.076))
LEVEL_EXTENT = np.array([0.46, 1.16, 0.07])
TILTED_EXTENT = np.array([0.46, 1.1, 0.42])


def make_track(object_id, times, centroids, extent, velocity) -> ObjectTrack:
    times = np.asarray(times, dtype=float)
    centroids = np.asarray(centroids, dtype=float).reshape(-1, 3)
    return ObjectTrack(
        object_id=object_id,
        times=times,
        centroids=centroids,
        extent=np.asarray(extent, dtype=float),
        velocity=np.asarray(velocity, dtype=float),
        seen=bool(times.size),
        last_seen=float(times[-1]) if times.size else float("nan"),
    )


def request(t_k, scenario, tracks, inventory) -> PredictionRequest:
    return PredictionRequest(
        t_k=t_k,
        scenario=scenario,
        frames=(),
        tracks=Tracks(t_k, tuple(tracks)),
        inventory=tuple(inventory),
    )


def panel_request(t_k, z_of_t, extent, velocity=(0.0, 0.0, 0.0), inventory=(PANEL,)):
    times = np.arange(t_k - 2.0, t_k + 1e-9, 0.05)
    centroids = np.column_stack([np.full_like(times, 1.2), np.zeros_like(times), z_of_t(times)])
    return request(
        t_k, "ceiling", [make_track("panel", times, centroids, extent, velocity)], inventory
    )


@pytest.fixture(scope="module")
def predictor() -> WorldModelPredictor:
    return WorldModelPredictor()


def test_constructor_takes_only_configuration_and_prior(predictor):
    params = inspect.signature(WorldModelPredictor).parameters
    assert set(params) == {"config", "prior"}
    assert all(p.kind is inspect.Parameter.KEYWORD_ONLY for p in params.values())
    assert set(vars(predictor)) == {"config", "prior"}
    assert isinstance(predictor, Predictor)
    assert predictor.name == "world_model"


def test_committed_prior_is_fitted_on_fresh_seeds():
    prior = load_prior()
    assert prior.seeds and registry.CASE_SEED not in prior.seeds
    assert len(prior.gaps) >= 10
    a, b = prior.interval
    assert a < min(prior.gaps) and max(prior.gaps) < b
    # The reference timeline: first release 3.0-3.6 s, second 5.8-6.8 s.
    assert 2.0 < a < b < 4.0


def test_committed_prior_level_window_covers_the_training_falls():
    prior = load_prior()
    lo, hi = prior.level_interval
    assert len(prior.fall_times) == len(prior.gaps)
    assert lo < min(prior.fall_times) and max(prior.fall_times) < hi
    # The reference timeline: second release 5.8-6.8 s.
    assert 5.0 < lo < hi < 7.5


def test_level_panel_inside_the_level_window_may_fall(predictor):
    lo, hi = predictor.prior.level_interval
    req = panel_request(3.0, lambda t: np.full_like(t, 2.0), LEVEL_EXTENT)
    e = predictor.predict(req).event("panel")
    assert (e.attachment_state, e.mechanism) == ("uncertain", "free_fall")
    assert e.release_interval == pytest.approx((lo - 3.0, hi - 3.0))
    late = predictor.predict(panel_request(lo + 0.5, lambda t: np.full_like(t, 2.0), LEVEL_EXTENT))
    assert late.event("panel").release_interval == pytest.approx((0.0, hi - lo - 0.5))


def test_level_panel_after_the_level_window_is_secure(predictor):
    t_k = predictor.prior.level_interval[1] + 0.5
    req = panel_request(t_k, lambda t: np.full_like(t, 2.0), LEVEL_EXTENT)
    e = predictor.predict(req).event("panel")
    assert (e.attachment_state, e.mechanism, e.release_interval) == ("secure", "supported", None)


def test_prior_without_level_window_answers_a_level_panel_secure():
    predictor = WorldModelPredictor(prior=ReleasePrior(interval=(2.3, 3.3)))
    req = panel_request(3.0, lambda t: np.full_like(t, 2.0), LEVEL_EXTENT)
    e = predictor.predict(req).event("panel")
    assert (e.attachment_state, e.release_interval) == ("secure", None)


def test_prior_round_trips_through_its_dict():
    prior = load_prior()
    assert ReleasePrior.from_dict(prior.to_dict()) == prior
    with pytest.raises(ValueError, match="level_interval"):
        ReleasePrior(interval=(2.0, 3.0), level_interval=(6.0, 5.0))


def test_tilted_panel_is_loose_with_prior_interval_minus_elapsed(predictor):
    onset = 3.6
    req = panel_request(4.0, lambda t: np.where(t < onset, 2.0, 1.82), TILTED_EXTENT)
    pred = predictor.predict(req)
    assert pred.valid, pred.reason
    e = pred.event("panel")
    assert (e.attachment_state, e.mechanism) == ("loose", "free_fall")  # a future release
    a, b = predictor.prior.interval
    lo, hi = e.release_interval
    elapsed = 4.0 - onset
    assert lo == pytest.approx(a - elapsed, abs=0.051)
    assert hi == pytest.approx(b - elapsed, abs=0.051)
    assert 0.0 <= lo <= hi <= b


def test_panel_tilted_over_the_whole_history_may_release_now(predictor):
    req = panel_request(6.0, lambda t: np.full_like(t, 1.82), TILTED_EXTENT)
    lo, hi = predictor.predict(req).event("panel").release_interval
    assert lo == 0.0
    assert hi == pytest.approx(predictor.prior.interval[1] - 2.0, abs=1e-6)


def test_swing_from_one_support_is_not_taken_for_the_onset(predictor):
    req = panel_request(5.5, lambda t: 1.82 + 0.06 * np.cos(2 * np.pi * t / 1.2), TILTED_EXTENT)
    e = predictor.predict(req).event("panel")
    assert e.attachment_state == "loose"
    assert e.release_interval == pytest.approx((0.0, predictor.prior.interval[1] - 2.0))


def test_custom_prior_is_used():
    prior = ReleasePrior(interval=(1.0, 1.5))
    req = panel_request(4.0, lambda t: np.where(t < 3.875, 2.0, 1.82), TILTED_EXTENT)
    lo, hi = WorldModelPredictor(prior=prior).predict(req).event("panel").release_interval
    assert (lo, hi) == pytest.approx((0.9, 1.4), abs=1e-6)


def test_falling_panel_is_free_fall(predictor):
    req = panel_request(6.6, lambda t: 2.0 - 0.5 * np.maximum(t - 6.3, 0) ** 2 * 9.81, LEVEL_EXTENT)
    req = dataclasses.replace(
        req,
        tracks=Tracks(
            6.6, (dataclasses.replace(req.tracks.get("panel"), velocity=np.array([0, 0, -2.5])),)
        ),
    )
    e = predictor.predict(req).event("panel")
    assert (e.attachment_state, e.mechanism, e.release_interval) == ("detached", "free_fall", None)


def test_panel_seen_last_below_any_hang_is_falling(predictor):
    """A stale track that last saw the panel in mid-air, lower than a support can hold it
    below the highest sample of its track (a sliver seen as it fell past the image), is
    answered falling however still the track looks; a panel hanging from one edge is not.
    (Where it was placed is not in the contract: a track of one sample has no hang to
    compare with.)"""
    t_k = predictor.prior.level_interval[1] + 0.5  # a level, still panel is secure by now
    hung, last = t_k - 1.5, t_k - 0.8
    history = make_track(
        "panel",
        [hung, last],
        [[1.2, 0.0, 2.0], [1.2, 0.1, 1.1]],
        [0.04, 0.2, 0.08],
        [0.0, 0.0, 0.0],
    )
    e = predictor.predict(request(t_k, "ceiling", [history], [PANEL])).event("panel")
    assert (e.attachment_state, e.mechanism) == ("detached", "free_fall")
    # Hanging from one edge drops the centre by at most half the longest side: not falling.
    hanging = make_track(
        "panel", [hung, last], [[1.2, 0.0, 2.0], [1.2, 0.1, 1.5]], TILTED_EXTENT, [0.0] * 3
    )
    e = predictor.predict(request(t_k, "ceiling", [hanging], [PANEL])).event("panel")
    assert (e.attachment_state, e.mechanism) == ("loose", "free_fall")
    assert e.release_interval is not None


def test_resting_panel_is_rest(predictor):
    req = panel_request(9.0, lambda t: np.full_like(t, 0.04), np.array([1.1, 0.5, 0.08]))
    e = predictor.predict(req).event("panel")
    assert (e.attachment_state, e.mechanism) == ("grounded", "rest")


def test_answers_do_not_depend_on_hidden_lifetimes(predictor):
    case = next(c for c in registry.load_cases() if c.scenario == "ceiling" and c.hazardous)
    params = dict(case.params)
    params["lifetime_left"] *= 1000.0
    params["lifetime_right"] *= 1000.0
    twin = dataclasses.replace(case, params=params)
    inventories = [ceiling.build_scene(c).objects for c in (case, twin)]
    assert inventories[0] == inventories[1]
    for z_of_t, extent in (
        (lambda t: np.full_like(t, 2.0), LEVEL_EXTENT),
        (lambda t: np.where(t < 3.5, 2.0, 1.8), TILTED_EXTENT),
    ):
        answers = [
            predictor.predict(panel_request(4.0, z_of_t, extent, inventory=inv))
            for inv in inventories
        ]
        a, b = (p.event("panel") for p in answers)
        assert answers[0].valid and answers[1].valid
        assert (a.attachment_state, a.mechanism, a.release_interval) == (
            b.attachment_state,
            b.mechanism,
            b.release_interval,
        )


def _static_stack_request(t_k=2.0, case=None):
    """Every object of a stack case tracked still where the case puts it."""
    if case is None:
        case = next(c for c in registry.load_cases() if c.scenario == "stack")
    scene = registry.scenario("stack").build_scene(case)
    p = case.params
    positions = {f"block{i}": pos for i, pos in enumerate(p["block_positions"])}
    positions["target"] = p["target_position"]
    positions["ball"] = p["ball_start"]
    times = np.arange(t_k - 1.0, t_k + 1e-9, 0.05)
    tracks = [
        make_track(
            obj.object_id,
            times,
            np.tile(positions[obj.object_id], (times.size, 1)),
            np.full(3, 0.2),
            np.zeros(3),
        )
        for obj in scene.objects
    ]
    return request(t_k, "stack", tracks, scene.objects)


def test_route_scene_at_rest_stays_put(predictor):
    pred = predictor.predict(_static_stack_request())
    assert pred.valid, pred.reason
    assert len(pred.events) >= 4
    for e in pred.events:
        assert e.mechanism == "displacement"
        np.testing.assert_allclose(e.displacements[:, 0], DISPLACEMENT_DT)
        assert np.abs(e.displacements[:, 1:]).max() < 0.03, e.object_id


def _ball_into_block(t_k=1.0):
    block = SceneObject("block", "block", radius=0.26, shape="box", size=(0.3, 0.3, 0.3))
    ball = SceneObject("ball", "ball", radius=0.15, shape="sphere", size=(0.15,))
    times = np.arange(t_k - 0.5, t_k + 1e-9, 0.05)
    v = np.array([-1.5, 0.0, 0.0])
    ball_path = np.array([1.2, 0.05, 0.15]) + (times - t_k)[:, None] * v
    tracks = [
        make_track("block", times, np.tile([0.0, 0.0, 0.15], (times.size, 1)), [0.3] * 3, [0] * 3),
        make_track("ball", times, ball_path, [0.3] * 3, v),
    ]
    return request(t_k, "dominoes", tracks, (block, ball))


def test_ball_pushes_block_away(predictor):
    pred = predictor.predict(_ball_into_block())
    assert pred.valid, pred.reason
    block = pred.event("block").displacements
    ball = pred.event("ball").displacements
    assert block[-1, 1] < -0.1  # pushed along the ball's motion (-x)
    assert abs(block[-1, 2]) < abs(block[-1, 1])
    assert abs(block[0, 1]) < 0.05  # the ball arrives after ~0.6 s
    assert ball[0, 1] < -0.3


def test_same_request_same_answer(predictor):
    req = _ball_into_block()
    first, second = predictor.predict(req), predictor.predict(req)
    for a in first.events:
        np.testing.assert_array_equal(a.displacements, second.event(a.object_id).displacements)


@pytest.mark.parametrize(
    ("case", "reason"),
    [
        ("missing", "no track"),
        ("nan", "non-finite"),
        ("shape", "boxes"),
    ],
)
def test_unusable_requests_are_invalid(predictor, case, reason):
    req = _ball_into_block()
    block, ball = req.tracks.tracks
    inventory = req.inventory
    if case == "missing":
        tracks = (ball,)
    elif case == "nan":
        centroids = block.centroids.copy()
        centroids[-1, 0] = np.nan
        tracks = (dataclasses.replace(block, centroids=centroids), ball)
    else:
        tracks = req.tracks.tracks
        cyl = SceneObject("block", "block", radius=0.2, shape="cylinder", size=(0.1, 0.3))
        inventory = (cyl, inventory[1])
    bad = dataclasses.replace(req, tracks=Tracks(req.t_k, tracks), inventory=inventory)
    pred = predictor.predict(bad)
    assert not pred.valid
    assert reason in pred.reason
    assert pred.source == "world_model"
    ceiling_bad = panel_request(3.0, lambda t: np.full_like(t, np.nan), LEVEL_EXTENT)
    assert not predictor.predict(ceiling_bad).valid


def test_fallen_slab_lies_still(predictor):
    slab = SceneObject("slab", "slab", radius=0.6, shape="box", size=(0.24, 0.10, 1.1))
    times = np.arange(1.0, 2.0 + 1e-9, 0.05)
    centre = np.tile([1.2, -0.1, 0.05], (times.size, 1))
    track = make_track("slab", times, centre, [0.24, 1.1, 0.1], [0.0, 0.0, 0.0])
    pred = predictor.predict(request(2.0, "dominoes", [track], [slab]))
    assert pred.valid, pred.reason
    assert np.abs(pred.event("slab").displacements[:, 1:]).max() < 0.03
    assert pred.event("slab").attachment_state == "grounded"  # nothing left to fall
    centres, quats, _ = _poses([slab], centre[-1:], np.zeros((1, 3)), RolloutConfig())
    assert centres[0, 2] == pytest.approx(0.05)  # lying on its broad face, not stood up
    assert not np.allclose(quats[0], [1.0, 0.0, 0.0, 0.0])


def test_a_standing_slab_is_secure_not_grounded(predictor):
    slab = SceneObject("slab", "slab", radius=0.6, shape="box", size=(0.24, 0.10, 1.1))
    times = np.arange(1.0, 2.0 + 1e-9, 0.05)
    track = make_track(
        "slab", times, np.tile([1.2, 0.6, 0.55], (times.size, 1)), [0.24, 0.1, 1.1], [0] * 3
    )
    pred = predictor.predict(request(2.0, "dominoes", [track], [slab]))
    assert pred.valid, pred.reason
    assert pred.event("slab").attachment_state == "secure"  # it may still topple


def _lost_falling_box(t_k=2.5):
    """A block last seen at 1.0 s tumbling off a stack (0.2 m up, 1.5 m/s sideways, slower
    than ``land_speed`` down), out of view since."""
    block = SceneObject(
        "block", "block", 0.3, shape="box", size=(0.43, 0.16, 0.24), material="cardboard_box"
    )
    times = np.arange(0.8, 1.0 + 1e-9, 0.05)
    v = np.array([0.0, -1.5, -0.3])
    path = np.array([1.0, 0.5, 0.2]) + (times - 1.0)[:, None] * v
    return request(t_k, "stack", [make_track("block", times, path, [0.4, 0.2, 0.3], v)], [block])


def test_a_box_last_seen_falling_long_ago_has_come_to_rest():
    # Restarted at every later t_k with the velocity it fell with, it would be answered
    # "moving" while it lies still. Taken at rest, dropped where the carry-on left it, it is still,
    # and the answer says its pose is assumed (uncertain).
    answer = WorldModelPredictor().predict(_lost_falling_box())
    assert answer.valid, answer.reason
    event = answer.event("block")
    assert np.linalg.norm(event.displacements[:, 1:3], axis=1).max() < 0.05
    assert event.attachment_state == "uncertain"
    # Seen 0.3 s ago it is not lost: the rollout carries it on through its fall.
    recent = WorldModelPredictor().predict(_lost_falling_box(t_k=1.3))
    assert recent.event("block").attachment_state == "uncertain"
    assert np.linalg.norm(recent.event("block").displacements[-1, 1:3]) > 0.05


def _toppling_slab():
    """Two dominoes toppling onto the floor and the ball that struck them, their tracks at
    ``t_k`` = 4 s replayed from a calibration trajectory: the second slab last seen 0.1 s
    before, 0.25 m up, its centroid swinging down and sideways at 2.8 m/s."""
    slab = {"shape": "box", "size": (0.24, 0.1, 1.071), "material": "wood"}
    slab0 = SceneObject("slab0", "slab0", 0.55, **slab)
    slab1 = SceneObject("slab", "slab", 0.55, **slab)
    ball = SceneObject("ball", "ball", 0.13, shape="sphere", size=(0.127,), material="stone")
    tracks = [
        make_track(
            "slab",
            [3.3, 3.35, 3.8, 3.9],
            [
                [1.385, 0.635, 0.534], [1.385, 0.62, 0.536],
                [1.39, 0.315, 0.529], [1.365, 0.036, 0.252],
            ],
            [0.174, 0.434, 0.138],
            [-0.247, -2.792, -2.770],
        ),
        make_track(
            "slab0",
            [3.6, 3.7, 3.75, 3.9],
            [
                [1.363, 1.042, 0.678], [1.351, 0.946, 0.617],
                [1.345, 0.882, 0.572], [1.379, 0.726, 0.237],
            ],
            [0.077, 0.017, 0.094],
            [0.059, -1.06, -1.509],
        ),
        make_track(
            "ball",
            [2.75, 2.8, 2.85, 2.9],
            [
                [1.384, 1.47, 0.127], [1.384, 1.472, 0.127],
                [1.384, 1.475, 0.127], [1.384, 1.478, 0.127],
            ],
            [0.073, 0.129, 0.2],
            [0.0, -0.37, 0.0],
        ),
    ]  # fmt: skip
    return request(4.0, "dominoes", tracks, [slab0, slab1, ball])


def test_a_box_seen_falling_comes_to_rest_where_it_lands():
    # Restarted with its toppling velocity it would slide on; it comes to rest where it lands.
    answer = WorldModelPredictor().predict(_toppling_slab())
    assert answer.valid, answer.reason
    event = answer.event("slab")
    assert np.linalg.norm(event.displacements[:, 1:3], axis=1).max() < 0.05
    assert event.attachment_state == "uncertain"  # where it came to rest is assumed
    # The landing point: carried on at its planar velocity until its centre is 0.05 m up.
    req = _toppling_slab()
    latest = np.array([[1.365, 0.036, 0.252]])
    v = np.array([[-0.247, -2.792, -2.770]])
    slab = req.inventory[1:2]
    landing, where = _landing(slab, latest, v, np.zeros(1, bool), RolloutConfig())
    fall = (-2.77 + np.sqrt(2.77**2 + 2 * 9.81 * 0.202)) / 9.81
    assert landing[0]
    np.testing.assert_allclose(where[0, :2], latest[0, :2] + v[0, :2] * fall, atol=2e-3)
    # Not a sphere (it rolls on), nor a box falling slower than land_speed.
    ball = SceneObject("ball", "ball", 0.1, shape="sphere", size=(0.1,))
    slow = np.array([[-0.247, -2.792, -0.3]])
    assert not _landing([ball], latest, v, np.zeros(1, bool), RolloutConfig())[0][0]
    assert not _landing(slab, latest, slow, np.zeros(1, bool), RolloutConfig())[0][0]
    unsized = SceneObject("box", "box", 0.3, shape="box", size=(0.3,))
    assert not _landing([unsized], latest, v, np.zeros(1, bool), RolloutConfig())[0][0]


def test_a_dropped_box_lies_on_its_largest_face_on_the_support_below():
    block = SceneObject("block", "block", 0.3, shape="box", size=(0.43, 0.16, 0.24))
    centres, _, half = _poses(
        [block], np.array([[1.0, 0.0, 0.7]]), np.zeros((1, 3)), RolloutConfig(), dropped=[True]
    )
    assert half[0, 2] == pytest.approx(0.08)
    assert centres[0, 2] == pytest.approx(0.08)  # on the floor, however far it was above


def test_an_object_never_seen_is_answered_uncertain_without_a_disk(predictor):
    # The contract gives no pose: an object never seen by t_k is answered uncertain with no
    # motion, not rebuilt (the others' rollout is the one without it), and gets no disk.
    box = SceneObject("box", "box", 0.3, shape="box", size=(0.4, 0.4, 0.4), material="wood")
    ball = SceneObject("ball", "ball", 0.15, shape="sphere", size=(0.15,), material="stone")
    seen = make_track("box", [0.9, 1.0], [[1.0, 0.5, 0.2]] * 2, (0.4, 0.4, 0.4), (0, 0, 0))
    alone = predictor.predict(request(1.0, "stack", [seen], [box]))
    for unseen in (
        make_track("ball", [], [], (np.nan,) * 3, (0, 0, 0)),
        make_track("ball", [1.5], [[0.5, 0.5, 0.15]], [0.3] * 3, (0, 0, 0)),  # seen later
    ):
        req = request(1.0, "stack", [seen, unseen], [box, ball])
        answer = predictor.predict(req)
        assert answer.valid, answer.reason
        event = answer.event("ball")
        assert (event.attachment_state, event.mechanism) == ("uncertain", "displacement")
        assert event.description == UNSEEN_MOTION and event.hypotheses is None
        np.testing.assert_array_equal(event.displacements[:, 1:], 0.0)
        np.testing.assert_array_equal(answer.event("box").hypotheses, alone.event("box").hypotheses)
        occupancy = predicted_occupancy(answer, req.tracks, req.inventory)
        ball_radii = occupancy.radii[req.object_ids.index("ball")]
        box_radii = occupancy.radii[req.object_ids.index("box")]
        np.testing.assert_array_equal(ball_radii, 0.0)  # no disk ...
        assert np.all(box_radii >= box.radius)  # ... while the box seen has its own
    # The ceiling's panel likewise.
    blind = panel_request(3.0, lambda t: np.full_like(t, 2.0), LEVEL_EXTENT)
    empty = make_track("panel", [], [], (np.nan,) * 3, (0, 0, 0))
    blind = dataclasses.replace(blind, tracks=Tracks(3.0, (empty,)))
    answer = predictor.predict(blind)
    assert answer.valid, answer.reason
    event = answer.event("panel")
    assert (event.attachment_state, event.description) == ("uncertain", UNSEEN_MOTION)
    assert event.mechanism == "displacement"
    np.testing.assert_array_equal(event.displacements[:, 1:], 0.0)
    occupancy = predicted_occupancy(answer, blind.tracks, blind.inventory)
    np.testing.assert_array_equal(occupancy.radii, 0.0)


@pytest.mark.parametrize("scenario", ["stack", "dominoes", "ceiling"])
def test_the_request_is_the_information_contract_only(scenario):
    # A request reduces its inventory to ObjectKnowledge: nothing of the simulator (the
    # scene's body names; a mass or a pose an object might carry) reaches a predictor.
    case = next(c for c in registry.load_cases() if c.scenario == scenario)
    objects = registry.scenario(scenario).build_scene(case).objects
    assert {f.name for f in dataclasses.fields(ObjectKnowledge)} == {
        "object_id",
        "shape",
        "size",
        "radius",
        "material",
        "hazard",
    }
    assert all(o.material in MATERIALS for o in objects)  # every scene object has a class
    req = request(2.0, scenario, [], objects)
    assert all(type(o) is ObjectKnowledge for o in req.inventory)
    assert req.object_ids == tuple(o.object_id for o in objects)
    renamed = [dataclasses.replace(o, body=o.body + "_sim") for o in objects]
    assert request(2.0, scenario, [], renamed).inventory == req.inventory

    @dataclasses.dataclass(frozen=True)
    class SimulatorObject(SceneObject):
        mass: float = 1.0
        placed: tuple[float, float, float] = (0.0, 0.0, 0.0)

    rich = [SimulatorObject(**dataclasses.asdict(o), mass=9.0, placed=(1, 2, 3)) for o in objects]
    inventory = request(2.0, scenario, [], rich).inventory
    assert inventory == req.inventory
    assert not any(hasattr(o, "mass") or hasattr(o, "placed") for o in inventory)
    assert req.knowledge == SceneKnowledge.of(scenario, objects)
    again = PredictionRequest.of(req.t_k, req.knowledge, req.frames, req.tracks)
    assert again.inventory == req.inventory and again.scenario == scenario
    with pytest.raises(ValueError, match="material"):
        request(2.0, scenario, [], [dataclasses.replace(objects[0], material="jelly")])


def test_answers_do_not_depend_on_hidden_masses_and_frictions(predictor):
    # The case's masses and frictions are the simulator's: the inventory and the answer are
    # the same whatever they are.
    case = next(c for c in registry.load_cases() if c.scenario == "stack")
    params = dict(case.params)
    params["block_masses"] = [10.0 * m for m in params["block_masses"]]
    params["target_mass"] *= 10.0
    params["block_friction"] = 0.5 * params["block_friction"]
    twin = dataclasses.replace(case, params=params)
    stack = registry.scenario("stack")
    assert stack.build_scene(case).objects == stack.build_scene(twin).objects
    a, b = (predictor.predict(_static_stack_request(case=c)) for c in (case, twin))
    assert a.valid and b.valid
    for e in a.events:
        np.testing.assert_array_equal(e.hypotheses, b.event(e.object_id).hypotheses)


# -- objects at rest sleep until something touches them; the material classes' masses -------
LOWER = SceneObject("lower", "lower", radius=0.26, shape="box", size=(0.3, 0.3, 0.3))
UPPER = SceneObject("upper", "upper", radius=0.26, shape="box", size=(0.3, 0.3, 0.3))


def _overhanging_stack(t_k=1.0, ball_velocity=None):
    """A box resting on another with 0.12 m of its 0.3 m overhanging on -y: left to physics,
    its centre of mass (0.03 m past the edge) tips it over. With ``ball_velocity``, a ball
    rolls into the lower box along x."""
    times = np.arange(t_k - 0.5, t_k + 1e-9, 0.05)
    n = times.size
    tracks = [
        make_track("lower", times, np.tile([0.0, 0.0, 0.15], (n, 1)), [0.3] * 3, [0] * 3),
        make_track("upper", times, np.tile([0.0, -0.18, 0.45], (n, 1)), [0.3] * 3, [0] * 3),
    ]
    inventory = [LOWER, UPPER]
    if ball_velocity is not None:
        v = np.asarray(ball_velocity, dtype=float)
        path = np.array([1.0, 0.0, 0.15]) + (times - t_k)[:, None] * v
        tracks.append(make_track("ball", times, path, [0.3] * 3, v))
        inventory.append(SceneObject("ball", "ball", 0.15, shape="sphere", size=(0.15,)))
    return request(t_k, "stack", tracks, inventory)


def test_a_stack_seen_at_rest_stays_put_until_something_touches_it(predictor):
    # The rebuilt world is not the real one (yaw, centroids): a stack standing still in the
    # real world may stand badly in it. It does not move until touched, and the answer is
    # sure of it.
    still = predictor.predict(_overhanging_stack())
    assert still.valid, still.reason
    # The lower box stands on the floor on a face no lower than its others: grounded; the
    # upper one could still fall: secure.
    for object_id, state in (("lower", "grounded"), ("upper", "secure")):
        event = still.event(object_id)
        assert np.abs(event.displacements[:, 1:]).max() < 1e-6, object_id
        assert event.attachment_state == state, object_id
    # A ball rolling away, never near, leaves it so.
    passing = predictor.predict(_overhanging_stack(ball_velocity=(1.0, 0.0, 0.0)))
    assert np.abs(passing.event("upper").displacements[:, 1:]).max() < 1e-6
    assert passing.event("upper").attachment_state == "secure"
    assert passing.event("ball").attachment_state == "uncertain"  # it moves
    # Left awake (nothing counts as at rest), the same start topples the upper box.
    awake = WorldModelPredictor(config=WorldModelConfig(rollout=RolloutConfig(rest_speed=0.0)))
    toppled = awake.predict(_overhanging_stack()).event("upper").displacements
    assert np.linalg.norm(toppled[-1, 1:3]) > 0.1


def test_a_struck_stack_wakes_as_a_whole(predictor):
    struck = predictor.predict(_overhanging_stack(ball_velocity=(-2.0, 0.0, 0.0)))
    assert struck.valid, struck.reason
    lower = struck.event("lower").displacements
    assert lower[-1, 1] < -0.05  # pushed along the ball's motion
    # The whole touching group is disturbed, the box the ball never reaches too.
    assert {struck.event(i).attachment_state for i in ("lower", "upper", "ball")} == {"uncertain"}


def _rollout_parameters(monkeypatch, req, cfg=None):
    """The masses and sliding frictions (each (calls, n)) of the rebuilt bodies at every
    reset of the rebuilt world while ``req`` is answered (the last ``n_hypotheses`` are the
    hypotheses'), and the floor's friction."""
    import mujoco

    cfg = cfg if cfg is not None else RolloutConfig()
    seen = {"mass": [], "friction": [], "floor": []}
    reset = mujoco.mj_resetData

    def spy(model, data):
        bodies = [model.body(o.object_id).id for o in req.inventory]
        seen["mass"].append(model.body_mass[bodies].copy())
        seen["friction"].append(model.geom_friction[model.body_geomadr[bodies], 0].copy())
        seen["floor"].append(float(model.geom("floor").friction[0]))
        reset(model, data)

    monkeypatch.setattr(mujoco, "mj_resetData", spy)
    answer = WorldModelPredictor(config=WorldModelConfig(rollout=cfg)).predict(req)
    assert answer.valid, answer.reason
    n = cfg.n_hypotheses
    return np.array(seen["mass"][-n:]), np.array(seen["friction"][-n:]), set(seen["floor"])


def test_the_material_classes_set_the_rollout_masses_and_frictions(monkeypatch):
    req = _ball_into_block()
    block, ball = (
        dataclasses.replace(o, material=m)
        for o, m in zip(req.inventory, ("cardboard_box", "stone"), strict=True)
    )
    req = dataclasses.replace(req, inventory=(block, ball))
    cfg = RolloutConfig()
    masses, frictions, floor = _rollout_parameters(monkeypatch, req, cfg)
    # A shell's mass from its walls' areal density, a solid's from its density.
    cardboard, stone = MATERIALS["cardboard_box"], MATERIALS["stone"]
    assert mass_range(block, cfg) == pytest.approx(
        (cardboard.density[0] * 0.54, cardboard.density[1] * 0.54)
    )
    ball_volume = 4.0 / 3.0 * np.pi * 0.15**3
    assert mass_range(ball, cfg) == pytest.approx(
        (stone.density[0] * ball_volume, stone.density[1] * ball_volume)
    )
    for i, obj in enumerate(req.inventory):
        lo, hi = mass_range(obj, cfg)
        assert np.all((lo <= masses[:, i]) & (masses[:, i] <= hi)), obj.object_id
        lo, hi = friction_range(obj, cfg)
        assert np.all((lo <= frictions[:, i]) & (frictions[:, i] <= hi)), obj.object_id
        assert np.ptp(masses[1:, i]) > 0.0 and np.ptp(frictions[1:, i]) > 0.0  # drawn
    # The first hypothesis at the middle of each range; the floor lets each own friction act.
    np.testing.assert_allclose(
        masses[0], [MATERIALS[o.material].nominal_mass(o.shape, o.size) for o in req.inventory]
    )
    np.testing.assert_allclose(
        frictions[0], [np.mean(friction_range(o, cfg)) for o in (block, ball)]
    )
    assert floor == {cfg.floor_friction} and cfg.floor_friction < min(frictions.min(), 0.05)


def test_an_object_of_no_known_material_takes_the_nominal_density_range(monkeypatch):
    req = _ball_into_block()  # neither object has a material class
    cfg = RolloutConfig()
    block, ball = req.inventory
    nominal = (cfg.box_density * 0.3**3, cfg.sphere_density * 4.0 / 3.0 * np.pi * 0.15**3)
    for obj, m in zip((block, ball), nominal, strict=True):
        lo, hi = mass_range(obj, cfg)
        assert (lo, hi) == pytest.approx((m / cfg.unknown_mass_factor, m * cfg.unknown_mass_factor))
        assert friction_range(obj, cfg) == cfg.friction
    masses, frictions, _ = _rollout_parameters(monkeypatch, req, cfg)
    np.testing.assert_allclose(masses[0], nominal)  # the geometric mean of the range
    np.testing.assert_allclose(frictions[0], np.mean(cfg.friction))
    for i, obj in enumerate(req.inventory):
        lo, hi = mass_range(obj, cfg)
        assert np.all((lo <= masses[:, i]) & (masses[:, i] <= hi))


def test_the_material_class_decides_how_far_a_strike_pushes(predictor):
    # The same ball into the same box: an empty cardboard box flies, a wooden block of the
    # size (some thirty times heavier at the middle of the ranges) moves far less.
    req = _ball_into_block()
    _, ball = req.inventory

    def pushed(material):
        block = dataclasses.replace(req.inventory[0], material=material)
        ball_of = dataclasses.replace(ball, material="stone")
        answer = predictor.predict(dataclasses.replace(req, inventory=(block, ball_of)))
        assert answer.valid, answer.reason
        return -answer.event("block").displacements[-1, 1]

    light, heavy = pushed("cardboard_box"), pushed("wood")
    assert light > 0.3 and light > 3 * heavy, (light, heavy)


def _struck_stack_with_a_gap(t_k=1.0, gap=0.07):
    """A light 0.3 m box on a narrow base box, its centroid seen ``gap`` above where it rests
    (a partial view from below its top), and a heavy ball rolling into the base box along -x
    fast enough to knock it out from under the top box."""
    box = {"shape": "box", "material": "cardboard_box"}
    base = SceneObject("base", "base", 0.3, size=(0.3, 0.16, 0.3), **box)
    top = SceneObject("top", "top", 0.3, size=(0.3, 0.3, 0.3), **box)
    ball = SceneObject("ball", "ball", 0.15, shape="sphere", size=(0.15,), material="stone")
    times = np.arange(t_k - 0.5, t_k + 1e-9, 0.05)
    n = times.size
    v = np.array([-2.0, 0.0, 0.0])
    tracks = [
        make_track("base", times, np.tile([0.0, 0.0, 0.15], (n, 1)), [0.3] * 3, [0] * 3),
        make_track("top", times, np.tile([0.0, 0.0, 0.45 + gap], (n, 1)), [0.3] * 3, [0] * 3),
        make_track(
            "ball", times, np.array([0.6, 0.0, 0.15]) + (times - t_k)[:, None] * v, [0.3] * 3, v
        ),
    ]
    return request(t_k, "stack", tracks, (base, top, ball))


def test_a_box_seen_above_its_support_wakes_and_falls_with_it(predictor):
    # Its gap (0.07 m) is beyond snap_tolerance, so it starts in mid-air, not touching the
    # base box. It is one group with the base all the same (stack_gap), so the strike on the
    # base wakes it: it falls, and is not answered secure.
    answer = predictor.predict(_struck_stack_with_a_gap())
    assert answer.valid, answer.reason
    top = answer.event("top")
    assert top.attachment_state == "uncertain"
    assert top.displacements[-1, 3] < -0.1  # it fell ...
    assert np.linalg.norm(top.displacements[-1, 1:3]) > 0.3  # ... and was carried along
    assert answer.event("base").attachment_state == "uncertain"
    # Left a group of its own, it hung asleep in mid-air while the base was struck away
    # (touched, at most, by the base tipping on its way out).
    apart = WorldModelPredictor(config=WorldModelConfig(rollout=RolloutConfig(stack_gap=0.0)))
    alone = apart.predict(_struck_stack_with_a_gap()).event("top")
    assert np.linalg.norm(alone.displacements[-1, 1:3]) < 0.1


def test_a_seen_object_is_rebuilt_upright_at_yaw_0_at_its_tracked_centre():
    # No orientation is measured and the layout is not in the contract: a box (however it was
    # turned in the scene) is rebuilt upright at yaw 0 where it is tracked, set onto the floor
    # if its bottom is within snap_tolerance of it.
    box = SceneObject("box", "box", 0.3, shape="box", size=(0.42, 0.16, 0.24))
    cfg = RolloutConfig()
    still = np.zeros((1, 3))
    # Seen at rest 4 cm above where it stands (a partial view): set down, upright, yaw 0.
    centres, quats, half = _poses([box], np.array([[1.01, 0.49, 0.16]]), still, cfg)
    np.testing.assert_allclose(centres[0], [1.01, 0.49, 0.12])
    np.testing.assert_allclose(quats[0], [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(half[0], [0.21, 0.08, 0.12])
    # Elsewhere, or moving, likewise where it is tracked.
    for centre, velocity in (([1.4, 0.5, 0.12], still), ([1.01, 0.5, 0.12], [[0.3, 0, 0]])):
        centres, quats, _ = _poses([box], np.array([centre]), np.array(velocity), cfg)
        np.testing.assert_allclose(centres[0], centre)
        np.testing.assert_allclose(quats[0], [1.0, 0.0, 0.0, 0.0])
    # Seen 0.2 m too high, it is not set down (nothing says it rests).
    centres, _, _ = _poses([box], np.array([[1.0, 0.5, 0.32]]), still, cfg)
    assert centres[0, 2] == pytest.approx(0.32)


def test_a_ball_out_of_view_rolls_through_its_lag_in_the_world():
    # Last seen 0.5 s ago, 0.5 m short of a block, rolling into it at 2 m/s: the forecast
    # carries it on 1 m, to the block's far side. The rollout starts it where it was seen
    # and rolls it through those 0.5 s, so it strikes the block, as it did.
    block = SceneObject(
        "block", "block", 0.26, shape="box", size=(0.3, 0.3, 0.3), material="cardboard_box"
    )
    ball = SceneObject("ball", "ball", 0.15, shape="sphere", size=(0.15,), material="stone")
    t_k, seen_at = 1.5, np.arange(0.5, 1.0 + 1e-9, 0.05)
    v = np.array([-2.0, 0.0, 0.0])
    tracks = [
        make_track("block", [t_k], [[0.0, 0.0, 0.15]], [0.3] * 3, [0] * 3),
        make_track(
            "ball", seen_at, np.array([0.5, 0.0, 0.15]) + (seen_at - 1.0)[:, None] * v, [0.3] * 3, v
        ),
    ]
    req = request(t_k, "dominoes", tracks, (block, ball))
    start, lag = _lagged_start(
        _ages(req, req.inventory),
        np.array([[0.0, 0.0, 0.15], [-0.5, 0.0, 0.15]]),  # where the forecast takes them
        np.array([[0.0, 0.0, 0.15], [0.5, 0.0, 0.15]]),  # their latest samples
        np.array([[0.0] * 3, v]),
        RolloutConfig(),
    )
    assert lag == pytest.approx(0.5)
    np.testing.assert_allclose(start[1], [0.5, 0.0, 0.15])  # where it was last seen
    np.testing.assert_allclose(start[0], [0.0, 0.0, 0.15])  # at rest: where it is
    answer = WorldModelPredictor().predict(req)
    assert answer.valid, answer.reason
    struck = answer.event("block")
    assert struck.attachment_state == "uncertain"
    assert struck.displacements[-1, 1] < -0.2


def _ball_started_inside_a_block():
    # A ball rolling at 0.3 m/s, its latest sample 0.15 m inside a box at rest (tracks are
    # sampled at different times and carried on, so rebuilt objects can start overlapping).
    block = SceneObject(
        "block", "block", 0.35, shape="box", size=(0.4, 0.4, 0.4), material="cardboard_box"
    )
    ball = SceneObject("ball", "ball", 0.15, shape="sphere", size=(0.15,), material="hollow_ball")
    t_k, times = 2.0, np.arange(1.5, 2.0 + 1e-9, 0.05)
    v = np.array([0.3, 0.0, 0.0])
    path = np.array([-0.2, 0.0, 0.15]) + (times - t_k)[:, None] * v
    tracks = [
        make_track("block", times, np.tile([0.0, 0.0, 0.2], (times.size, 1)), [0.4] * 3, [0] * 3),
        make_track("ball", times, path, [0.3] * 3, v),
    ]
    answer = WorldModelPredictor().predict(request(t_k, "stack", tracks, (block, ball)))
    assert answer.valid, answer.reason
    return answer.event("ball").displacements, answer.event("block").displacements


def test_objects_started_inside_each_other_are_pushed_apart_not_thrown():
    ball, block = _ball_started_inside_a_block()
    # The moving ball gives way to the box at rest: pushed out of it (0.15 m), then it
    # bumps the box; nothing leaves faster than the 0.3 m/s measured (left to the contact
    # solver, the overlap would throw the ball back and shove the box).
    assert np.abs(ball[0, 1] + 0.15) < 0.05
    assert np.linalg.norm(ball[-1, 1:3] - ball[0, 1:3]) < 0.3 * 2.0
    assert np.abs(block[-1, 1:3]).max() < 0.05


def test_the_world_model_gives_the_hypotheses_its_answer_is_the_mean_of():
    with_them = WorldModelPredictor().predict(_ball_into_block())
    assert with_them.valid, with_them.reason
    for event in with_them.events:
        assert event.hypotheses.shape == (RolloutConfig().n_hypotheses, 5, 4)
        np.testing.assert_allclose(event.hypotheses.mean(axis=0), event.displacements, atol=1e-3)
    # The hypotheses differ (masses, friction, speeds): the struck block's spread is real.
    block = with_them.event("block").hypotheses
    assert np.ptp(block[:, -1, 1]) > 0.01


def test_the_first_hypothesis_is_at_the_middle_of_the_ranges_as_measured(monkeypatch):
    # Collapse every range to its middle and the perturbations to none: every hypothesis is
    # then the first one of the real ranges (mass: the geometric mean; friction: the mean).
    req = _ball_into_block()
    block = dataclasses.replace(req.inventory[0], material="cardboard_box")
    req = dataclasses.replace(req, inventory=(block, req.inventory[1]))  # the ball: no class

    def hypotheses(**changes):
        rollout = dataclasses.replace(RolloutConfig(), **changes)
        answer = WorldModelPredictor(config=WorldModelConfig(rollout=rollout)).predict(req)
        assert answer.valid, answer.reason
        return answer.event("block").hypotheses

    nominal = hypotheses()
    cardboard = MATERIALS["cardboard_box"]
    middle = dataclasses.replace(
        cardboard,
        density=(float(np.sqrt(np.prod(cardboard.density))),) * 2,
        friction=(float(np.mean(cardboard.friction)),) * 2,
    )
    monkeypatch.setitem(MATERIALS, "cardboard_box", middle)
    exact = hypotheses(
        unknown_mass_factor=1.0,
        friction=(float(np.mean(RolloutConfig().friction)),) * 2,
        speed_sigma=0.0,
        heading_sigma=0.0,
    )
    for h in range(len(exact)):
        np.testing.assert_allclose(exact[h], nominal[0], atol=1e-6)
    assert not np.allclose(nominal[1:], nominal[0])  # the others perturbed
