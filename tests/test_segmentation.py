"""Perceived segmentation: colour models, components, splitting, identity, the real scenes,
the tracker's switch and the benchmark."""

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from pss_drake.camera import NO_OBJECT, MujocoRgbdRenderer, RgbdFrame  # noqa: E402
from pss_drake.diagrams.bench_tracking import Figures, evaluate, scripted_views  # noqa: E402
from pss_drake.diagrams.episode import episode_scene  # noqa: E402
from pss_drake.mujoco_world import INTEGRATION  # noqa: E402
from pss_drake.object_parts import components  # noqa: E402
from pss_drake.scenarios import registry  # noqa: E402
from pss_drake.scenarios.base import SceneObject  # noqa: E402
from pss_drake.segmentation import (  # noqa: E402
    COLOUR_MODELS,
    Appearance,
    SegmentationConfig,
    StaticMap,
    object_models,
    perceive,
    perceived_frame,
    segment,
    update_appearance,
)
from pss_drake.systems.perception import ObjectTracker  # noqa: E402
from pss_drake.tracking import initial_tracks, shape_priors, track  # noqa: E402

ALBEDO = {
    "cardboard_box": [(0.72, 0.55, 0.36), (0.60, 0.44, 0.28)],
    "wood": [(0.78, 0.62, 0.40), (0.62, 0.45, 0.27)],
    "hollow_ball": [(0.85, 0.15, 0.12), (0.15, 0.35, 0.85)],
    "stone": [(0.35, 0.36, 0.40)],
    "ceiling_tile": [(0.95, 0.95, 0.92)],
}
"""The scenes' MJCF material colours (models/*.xml) by material class."""
FLOOR = (0.82, 0.82, 0.80)
SCENES_MATERIALS = {"stack": ("cardboard_box", "hollow_ball"), "dominoes": ("wood", "stone")}
"""Material classes that share a scene (and must not take each other's pixels)."""


def hsv_of(rgb: tuple[float, float, float], shade: float) -> np.ndarray:
    pixel = np.clip(np.round(255.0 * shade * np.asarray(rgb)), 0, 255).astype(np.uint8)
    return cv2.cvtColor(pixel.reshape(1, 1, 3), cv2.COLOR_RGB2HSV_FULL)


# -- colour models ------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(shade=st.floats(0.1, 1.0))
def test_each_class_sees_its_colours_lit_or_shaded_and_not_its_neighbours(shade):
    for material, colours in ALBEDO.items():
        for rgb in colours:
            assert COLOUR_MODELS[material].mask(hsv_of(rgb, shade))[0, 0], (material, rgb)
    for a, b in SCENES_MATERIALS.values():
        for rgb in ALBEDO[a]:
            assert not COLOUR_MODELS[b].mask(hsv_of(rgb, shade))[0, 0], (b, rgb)
        for rgb in ALBEDO[b]:
            assert not COLOUR_MODELS[a].mask(hsv_of(rgb, shade))[0, 0], (a, rgb)
    for material in ("cardboard_box", "wood", "hollow_ball", "stone"):
        assert not COLOUR_MODELS[material].mask(hsv_of(FLOOR, shade))[0, 0], material


# -- components -----------------------------------------------------------------------------
def test_a_depth_step_cuts_a_component_and_a_grazing_surface_does_not():
    config = SegmentationConfig()
    grazing = np.tile(np.geomspace(1.0, 6.0, 24)[:, None], (1, 8))  # steps of ~0.08 z
    mask = np.ones_like(grazing, dtype=bool)
    assert np.unique(components(mask, grazing, config)).tolist() == [1]
    stepped = grazing.copy()
    stepped[:, 4:] += 1.5  # a surface 1.5 m behind beside it
    labels = components(mask, stepped, config)
    assert len(np.unique(labels)) == 2
    assert len(np.unique(labels[:, :4])) == 1 and len(np.unique(labels[:, 4:])) == 1
    shade = np.full(mask.shape, 120, dtype=np.uint8)
    shade[12:, :] = 90  # another face (or another box of another shade)
    flat = np.full(mask.shape, 2.0)
    assert len(np.unique(components(mask, flat, config))) == 1
    assert len(np.unique(components(mask, flat, config, shade))) == 2
    off = mask.copy()
    off[:, 3] = False
    assert components(off, flat, config)[:, 3].max() == 0


# -- synthetic scenes -----------------------------------------------------------------------
CARDBOARD, DARK = "0.72 0.55 0.36 1", "0.60 0.44 0.28 1"


def synthetic(bodies: str) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(f"""
<mujoco>
  <visual><quality shadowsize="0"/></visual>
  <worldbody>
    <light directional="true" pos="0 0 5" dir="0.2 0.3 -1" castshadow="false"/>
    <geom name="floor" type="plane" size="0 0 0.05" rgba="0.82 0.82 0.80 1"/>
    <body name="go1/trunk" pos="0 0 0.3"><freejoint/><geom type="box" size="0.1 0.05 0.05"/></body>
    {bodies}
  </worldbody>
</mujoco>""")


def box_body(name: str, pos, half, rgba: str, yaw: float = 0.0) -> str:
    q = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
    return (
        f'<body name="{name}" pos="{pos[0]} {pos[1]} {pos[2]}" quat="{q[0]} 0 0 {q[3]}">'
        f'<freejoint/><geom type="box" size="{half[0]} {half[1]} {half[2]}" rgba="{rgba}"/>'
        "</body>"
    )


def ball_body(name: str, pos, radius: float, rgba: str) -> str:
    return (
        f'<body name="{name}" pos="{pos[0]} {pos[1]} {pos[2]}"><freejoint/>'
        f'<geom type="sphere" size="{radius}" rgba="{rgba}"/></body>'
    )


def render(model, renderer, positions, time=0.0) -> RgbdFrame:
    data = mujoco.MjData(model)
    for body, pos in enumerate(positions, start=2):
        adr = model.jnt_qposadr[model.body_jntadr[body]]
        data.qpos[adr : adr + 3] = pos
        data.qpos[adr + 3 : adr + 7] = model.body_quat[body]
    data.qpos[:3] = (0.0, 0.0, 0.3)
    mujoco.mj_forward(model, data)
    state = np.empty(mujoco.mj_stateSize(model, INTEGRATION))
    mujoco.mj_getState(model, data, state, INTEGRATION)
    return renderer.render(state, time=time)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_two_boxes_of_one_colour_are_split_where_the_depth_jumps():
    """A box half hidden behind another of the same colour and size: one colour mask, two
    objects (which is which the inventory cannot tell)."""
    half = (0.15, 0.2, 0.2)
    positions = [(2.0, 0.0, 0.2), (2.7, 0.3, 0.2)]
    model = synthetic(
        box_body("near", positions[0], half, CARDBOARD)
        + box_body("far", positions[1], half, CARDBOARD)
    )
    size = tuple(2 * h for h in half)
    objects = tuple(
        SceneObject(n, n, 0.3, shape="box", size=size, material="cardboard_box")
        for n in ("near", "far")
    )
    renderer = MujocoRgbdRenderer(model, objects)
    frame = render(model, renderer, positions)
    renderer.close()
    truth = np.asarray(frame.segmentation)
    assert (truth == 0).sum() > 100 and (truth == 1).sum() > 30
    # One connected mask of one colour in the image.
    hsv = cv2.cvtColor(np.asarray(frame.rgb), cv2.COLOR_RGB2HSV_FULL)
    colour = COLOUR_MODELS["cardboard_box"].mask(hsv) & (truth >= 0)
    n, _ = cv2.connectedComponents(colour.astype(np.uint8), connectivity=4)
    assert n == 2
    labels = segment(frame, object_models(objects))
    straight = min(iou(labels == 0, truth == 0), iou(labels == 1, truth == 1))
    crossed = min(iou(labels == 0, truth == 1), iou(labels == 1, truth == 0))
    assert max(straight, crossed) > 0.85  # the far box's 36 pixels less a few by the floor


def test_two_touching_boxes_of_two_shades_are_split_by_their_faces():
    """Two boxes side by side, touching, their fronts in one plane: the shading tells them
    apart, and each is assigned by its size."""
    small, large = (0.15, 0.15, 0.15), (0.15, 0.25, 0.3)
    positions = [(2.0, -0.15, 0.15), (2.0, 0.25, 0.3)]
    model = synthetic(
        box_body("small", positions[0], small, CARDBOARD)
        + box_body("large", positions[1], large, DARK)
    )
    objects = (
        SceneObject(
            "small", "small", 0.3, shape="box", size=(0.3, 0.3, 0.3), material="cardboard_box"
        ),
        SceneObject(
            "large", "large", 0.4, shape="box", size=(0.3, 0.5, 0.6), material="cardboard_box"
        ),
    )
    renderer = MujocoRgbdRenderer(model, objects)
    frame = render(model, renderer, positions)
    truth = np.asarray(frame.segmentation)
    labels = segment(frame, object_models(objects))
    assert iou(labels == 0, truth == 0) > 0.9
    assert iou(labels == 1, truth == 1) > 0.9
    renderer.close()


def test_identity_is_kept_when_two_balls_of_one_size_cross():
    """A red and a blue ball of one size and class pass each other (one behind the other).
    Which is which the inventory cannot tell; each track keeps the ball it took first
    (positions, and colour while they overlap)."""
    radius = 0.15
    model = synthetic(
        ball_body("red", (2.0, 0.6, radius), radius, "0.85 0.15 0.12 1")
        + ball_body("blue", (2.6, -0.6, radius), radius, "0.15 0.35 0.85 1")
    )
    objects = tuple(
        SceneObject(n, n, radius, shape="sphere", size=(radius,), material="hollow_ball")
        for n in ("red", "blue")
    )
    renderer = MujocoRgbdRenderer(model, objects)
    models, priors = object_models(objects), shape_priors(objects)
    tracks, appearance = initial_tracks(["red", "blue"]), Appearance.initial(2)
    followed: list[set[int]] = [set(), set()]
    for t in np.arange(0.0, 1.6, 0.05):
        y = 0.6 - 0.75 * t
        frame = render(model, renderer, [(2.0, y, radius), (2.6, -y, radius)], time=t)
        tracks, appearance, labels = perceive(tracks, appearance, frame, models, priors)
        truth = np.asarray(frame.segmentation)
        for i in range(2):
            under = truth[labels == i]
            if under.size >= 6:
                followed[i].add(int(np.bincount(under + 1).argmax()) - 1)
    renderer.close()
    assert all(len(f) == 1 for f in followed) and followed[0] != followed[1], followed
    # Where it ends, each track is on its ball (both passed through the crossing).
    ends = {
        0: np.array([2.0, 0.6 - 0.75 * 1.55, radius]),
        1: np.array([2.6, -0.6 + 0.75 * 1.55, radius]),
    }
    for i, name in enumerate(("red", "blue")):
        assert np.linalg.norm(tracks.get(name).centroid - ends[followed[i].pop()]) < 0.05


def test_an_object_of_unknown_material_takes_what_the_known_classes_leave():
    positions = [(2.0, -0.4, 0.2), (2.2, 0.5, 0.2)]
    model = synthetic(
        box_body("box", positions[0], (0.15, 0.2, 0.2), CARDBOARD)
        + ball_body("thing", positions[1], 0.2, "0.3 0.8 0.3 1")
    )
    objects = (
        SceneObject("box", "box", 0.3, shape="box", size=(0.3, 0.4, 0.4), material="cardboard_box"),
        SceneObject("thing", "thing", 0.2, shape="sphere", size=(0.2,)),
    )
    renderer = MujocoRgbdRenderer(model, objects)
    frame = render(model, renderer, positions)
    renderer.close()
    truth, labels = np.asarray(frame.segmentation), segment(frame, object_models(objects))
    assert iou(labels == 0, truth == 0) > 0.9 and iou(labels == 1, truth == 1) > 0.9


def test_nothing_of_the_inventory_in_view_gives_no_labels_and_an_old_frame_changes_nothing():
    model = synthetic(box_body("box", (-3.0, 0.0, 0.2), (0.15, 0.2, 0.2), CARDBOARD))
    objects = (
        SceneObject("box", "box", 0.3, shape="box", size=(0.3, 0.4, 0.4), material="cardboard_box"),
    )
    renderer = MujocoRgbdRenderer(model, objects)
    frame = render(model, renderer, [(-3.0, 0.0, 0.2)], time=1.0)
    models, priors = object_models(objects), shape_priors(objects)
    assert np.all(segment(frame, models) == NO_OBJECT)
    tracks, appearance, labels = perceive(
        initial_tracks(["box"]), Appearance.initial(1), frame, models, priors
    )
    assert tracks.t == 1.0 and not tracks.get("box").seen and labels is not None
    again = perceive(tracks, appearance, frame, models, priors)
    assert again[0] is tracks and again[2] is None
    renderer.close()


def test_appearance_starts_at_the_first_view_and_then_moves_by_the_rate():
    config = SegmentationConfig()
    rgb = np.zeros((4, 4, 3), np.uint8)
    rgb[:2] = (200, 40, 30)
    rgb[2:] = (30, 60, 200)
    frame = RgbdFrame(0.0, rgb, np.ones((4, 4)), np.full((4, 4), -1), np.eye(3), np.eye(4))
    labels = np.full((4, 4), NO_OBJECT, np.int16)
    labels[:2] = 0
    labels[2:] = 1
    first = update_appearance(Appearance.initial(3), frame, labels, config)
    assert first.frames.tolist() == [1, 1, 0] and np.isnan(first.chroma[2]).all()
    assert first.chroma[0, 0] > 0.5 and first.chroma[1, 0] < -0.3  # red right, blue left
    swapped = np.where(labels >= 0, 1 - labels, labels)
    second = update_appearance(first, frame, swapped, config)
    rate = config.appearance_rate
    np.testing.assert_allclose(
        second.chroma[0], (1 - rate) * first.chroma[0] + rate * first.chroma[1]
    )


# -- the room's map -------------------------------------------------------------------------
def test_the_map_of_the_ceiling_room_holds_its_walls_and_furniture_not_the_panel():
    case = registry.case_by_id("ceiling_03")
    scene, go1 = episode_scene(case)
    room = StaticMap.from_model(go1.model, scene.objects)
    data = mujoco.MjData(go1.model)
    mujoco.mj_forward(go1.model, data)
    panel = data.xpos[go1.model.body("panel").id]
    points = np.array([[1.5, 1.9, 1.0], [5.6, 0.0, 2.0], [3.7, 1.3, 0.5], panel, [1.0, 0.0, 0.3]])
    assert room.contains(points, 0.03).tolist() == [True, True, True, False, False]


# -- the real scenes ------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("case_id", "duration", "median", "p10"),
    [
        ("ceiling_03", 12.0, 0.95, 0.9),
        ("stack_00", 8.0, 0.95, 0.5),
        ("dominoes_00", 6.0, 0.95, 0.6),
    ],
)
def test_perceived_masks_agree_with_the_labels_in_each_scenario(case_id, duration, median, p10):
    """Over a scripted walk (the event included), per object-frame with at least 30 true
    pixels: the perceived mask's IoU with the true one (bars below what was measured:
    medians 1.00, 0.98, 0.99; 10th percentiles 0.93, 0.61, 0.75), how often the object has
    no mask (measured: 0, 3.6 % (a box's sliver beside another after the stack's fall), 0)
    and how often the majority under its mask is another object (0, 0.4 %, 1.1 %)."""
    case = registry.case_by_id(case_id)
    scene, go1 = episode_scene(case)
    room = StaticMap.from_model(go1.model, scene.objects)
    models, priors = object_models(scene.objects), shape_priors(scene.objects)
    tracks = initial_tracks([o.object_id for o in scene.objects])
    appearance = Appearance.initial(len(models))
    ious, missed, wrong = [], 0, 0
    for view in scripted_views(case, duration=duration):
        tracks, appearance, labels = perceive(tracks, appearance, view.frame, models, priors, room)
        truth = np.asarray(view.frame.segmentation)
        for i in range(len(models)):
            if (truth == i).sum() >= 30:
                ious.append(iou(labels == i, truth == i))
                under = truth[labels == i]
                missed += under.size == 0
                wrong += under.size > 0 and np.bincount(under + 1).argmax() - 1 != i
    assert len(ious) > 200
    assert np.median(ious) >= median and np.percentile(ious, 10) >= p10
    assert missed <= 0.05 * len(ious) and wrong <= 0.02 * len(ious)


def test_with_the_rooms_map_nothing_but_the_panel_is_taken_for_it():
    """A benign ceiling case: the robot walks under the panel and on toward the far wall.
    Once the panel is behind it, the wall's white (grey in its shade) would be the panel
    without the map; with it, no pixel of the room is."""
    case = registry.case_by_id("ceiling_01")
    scene, go1 = episode_scene(case)
    models, priors = object_models(scene.objects), shape_priors(scene.objects)
    room = StaticMap.from_model(go1.model, scene.objects)
    false = {}
    for name, static_map in (("map", room), ("none", None)):
        tracks, appearance = initial_tracks(["panel"]), Appearance.initial(1)
        false[name] = 0
        for view in scripted_views(case, duration=6.5):
            tracks, appearance, labels = perceive(
                tracks, appearance, view.frame, models, priors, static_map
            )
            false[name] += int(np.sum((labels == 0) & (np.asarray(view.frame.segmentation) != 0)))
    assert false["map"] == 0 and false["none"] > 100, false


# -- the tracker's switch -------------------------------------------------------------------
def test_the_tracker_perceives_by_default_and_reads_the_labels_only_when_told():
    half = (0.15, 0.2, 0.2)
    model = synthetic(box_body("box", (2.0, 0.0, 0.2), half, CARDBOARD))
    objects = (
        SceneObject("box", "box", 0.3, shape="box", size=(0.3, 0.4, 0.4), material="cardboard_box"),
    )
    renderer = MujocoRgbdRenderer(model, objects)
    rendered = render(model, renderer, [(2.0, 0.0, 0.2)], time=0.1)
    renderer.close()
    no_labels = perceived_frame(rendered, np.full(rendered.shape, NO_OBJECT, np.int16))
    black = RgbdFrame(
        0.1,
        np.zeros_like(rendered.rgb),
        rendered.depth,
        rendered.segmentation,
        rendered.K,
        rendered.X_WC,
    )
    seen = {}
    for labels, frame in (("perceived", no_labels), ("simulator", black)):
        tracker = ObjectTracker(objects=objects, labels=labels)
        assert tracker.labels == labels
        context = tracker.CreateDefaultContext()
        tracker.GetInputPort("rgbd").FixValue(context, frame)
        tracker.ExecuteForcedEvents(context)
        seen[labels] = tracker.GetOutputPort("tracks").Eval(context).get("box")
    # Each reads only what it is told to: the perceived one the image, the other the labels.
    assert seen["perceived"].seen and seen["simulator"].seen
    np.testing.assert_allclose(seen["perceived"].centroid, seen["simulator"].centroid, atol=0.02)
    assert ObjectTracker(objects=objects).labels == "perceived"
    for labels, frame in (("perceived", black), ("simulator", no_labels)):
        tracker = ObjectTracker(objects=objects, labels=labels)
        context = tracker.CreateDefaultContext()
        tracker.GetInputPort("rgbd").FixValue(context, frame)
        tracker.ExecuteForcedEvents(context)
        assert not tracker.GetOutputPort("tracks").Eval(context).get("box").seen
    with pytest.raises(ValueError, match="labels must be one of"):
        ObjectTracker(objects=objects, labels="exact")


def test_perceive_is_segment_then_track():
    case = registry.case_by_id("stack_00")
    scene, go1 = episode_scene(case)
    models, priors = object_models(scene.objects), shape_priors(scene.objects)
    tracks = initial_tracks([o.object_id for o in scene.objects])
    appearance = Appearance.initial(len(models))
    for view in scripted_views(case, duration=0.3):
        labels = segment(view.frame, models, tracks, appearance)
        expected = track(tracks, perceived_frame(view.frame, labels), priors)
        tracks, appearance, perceived = perceive(tracks, appearance, view.frame, models, priors)
        np.testing.assert_array_equal(perceived, labels)
        for a, b in zip(tracks.tracks, expected.tracks, strict=True):
            np.testing.assert_array_equal(a.centroids, b.centroids)


# -- the benchmark --------------------------------------------------------------------------
def test_the_benchmark_counts_nothing_against_the_labels_and_compares_the_same_frames():
    case = registry.case_by_id("stack_00")
    scene, go1 = episode_scene(case)
    figures = {label: Figures() for label in ("perceived", "simulator")}
    evaluate(
        scene.objects, scripted_views(case, duration=2.0), StaticMap.from_model(go1.model), figures
    )
    simulator, perceived = figures["simulator"].summary(), figures["perceived"].summary()
    assert simulator["switches"] == 0 and simulator["wrong"] == 0.0
    assert simulator["iou_median"] == 1.0 and simulator["samples"] > 100
    assert figures["perceived"].visible == figures["simulator"].visible
    assert len(figures["perceived"].segment_ms) == 40
    assert perceived["error_median_m"] < 0.05 and perceived["iou_median"] > 0.9


def test_bench_tracking_prints_both_segmentations_per_scenario(capsys):
    from pss_drake.diagrams.cli import main as cli

    assert cli(["bench", "tracking", "--cases", "1", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["cases"] == ["ceiling_00", "stack_00", "dominoes_00"]
    for scenario, by_labels in result["scenarios"].items():
        assert set(by_labels) == {"perceived", "simulator"}, scenario
        assert by_labels["simulator"]["switches"] == 0
        assert by_labels["perceived"]["samples"] > 0
        assert by_labels["perceived"]["segment_ms_median"] > 0.0
