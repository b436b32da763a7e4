"""Object tracking: centre, extent and velocity from rendered frames; misses; the system."""

import dataclasses
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from pydrake.systems.analysis import Simulator  # noqa: E402
from pydrake.systems.framework import BasicVector, Context, DiagramBuilder, LeafSystem  # noqa: E402

from pss_drake.camera import (  # noqa: E402
    NO_OBJECT,
    CameraConfig,
    CameraMount,
    MujocoRgbdRenderer,
    RgbdFrame,
)
from pss_drake.events import Tracks  # noqa: E402
from pss_drake.mujoco_world import INTEGRATION  # noqa: E402
from pss_drake.scenarios.base import SceneObject  # noqa: E402
from pss_drake.systems.perception import ObjectTracker, RgbdCamera  # noqa: E402
from pss_drake.tracking import (  # noqa: E402
    Detections,
    ShapePrior,
    TrackerConfig,
    fit_sphere_centre,
    fit_velocity,
    initial_tracks,
    measure,
    shape_priors,
    track,
    update_tracks,
)

BOX_HALF = np.array([0.1, 0.15, 0.2])
BALL_RADIUS = 0.15
SCENE = f"""
<mujoco>
  <visual><quality shadowsize="0"/></visual>
  <worldbody>
    <light pos="0 0 4" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="0 0 0.05" rgba="0.5 0.5 0.5 1"/>
    <body name="go1/trunk" pos="0 0 0.3">
      <freejoint/><geom type="box" size="0.12 0.05 0.05"/>
    </body>
    <body name="box" pos="2 0 0.5">
      <freejoint/><geom type="box" size="{BOX_HALF[0]} {BOX_HALF[1]} {BOX_HALF[2]}"/>
    </body>
    <body name="ball" pos="2 1 1">
      <freejoint/><geom type="sphere" size="{BALL_RADIUS}"/>
    </body>
    <body name="wall" pos="-3 0 0.5">
      <freejoint/><geom type="box" size="0.02 0.6 0.6"/>
    </body>
  </worldbody>
</mujoco>
"""
OBJECTS = (
    SceneObject("box", "box", radius=0.2, shape="box", size=tuple(2 * BOX_HALF)),
    SceneObject("ball", "ball", radius=BALL_RADIUS, shape="sphere", size=(BALL_RADIUS,)),
)
BOX, BALL = 0, 1
BOX_START, BOX_VELOCITY = np.array([2.2, -0.3, 0.5]), np.array([-0.4, 0.3, 0.0])
BALL_START, BALL_VELOCITY = np.array([1.8, 0.6, 1.2]), np.array([0.0, 0.0, -0.5])
AWAY = np.array([-3.0, 0.0, 0.5])
"""Behind the camera: out of view."""


@pytest.fixture(scope="module")
def world():
    model = mujoco.MjModel.from_xml_string(SCENE)
    renderer = MujocoRgbdRenderer(model, OBJECTS)
    yield model, mujoco.MjData(model), renderer
    renderer.close()


def scene_state(model, data, box, ball, wall=AWAY):
    mujoco.mj_resetData(model, data)
    data.qpos[0:3] = (0.0, 0.0, 0.3)
    data.qpos[7:10] = box
    data.qpos[14:17] = ball
    data.qpos[21:24] = wall
    mujoco.mj_forward(model, data)
    state = np.empty(mujoco.mj_stateSize(model, INTEGRATION))
    mujoco.mj_getState(model, data, state, INTEGRATION)
    return state


def moving(t):
    return BOX_START + BOX_VELOCITY * t, BALL_START + BALL_VELOCITY * t


def run_motion(model, data, renderer, times):
    priors = shape_priors(OBJECTS)
    tracks = initial_tracks([o.object_id for o in OBJECTS])
    for t in times:
        box, ball = moving(t)
        frame = renderer.render(scene_state(model, data, box, ball), time=t, rgb=False)
        tracks = track(tracks, frame, priors)
    return tracks


# -- shape priors -------------------------------------------------------------------------
@settings(max_examples=60, deadline=None)
@given(
    size=st.tuples(*[st.floats(0.02, 1.5)] * 3),
    area=st.floats(1e-4, 5.0),
)
def test_box_prior_offset_is_half_the_depth_face_on_and_bounded(size, area):
    a, b, c = size
    prior = ShapePrior.from_object(SceneObject("b", "b", 1.0, shape="box", size=size))
    lo, hi = prior.offset_range
    assert 0.0 < lo <= hi == pytest.approx(0.5 * max(size))
    assert lo <= prior.offset(area) <= hi
    # Seen face-on along each axis, the shadow is that face: the centre is half the side
    # along the view behind the visible face.
    for depth, face in ((a, b * c), (b, a * c), (c, a * b)):
        assert prior.offset(face) == pytest.approx(0.5 * depth)


def test_sphere_and_unknown_priors():
    sphere = ShapePrior.from_object(SceneObject("s", "s", 0.3, shape="sphere", size=(0.3,)))
    assert sphere.offset(np.pi * 0.09) == pytest.approx(0.2)  # 2 r / 3
    assert sphere.offset(0.001) == pytest.approx(0.2)
    unknown = ShapePrior.from_object(SceneObject("c", "c", 0.3, shape="cylinder", size=(0.3,)))
    assert unknown.offset(0.5) == 0.0


# -- measuring and tracking rendered frames ----------------------------------------------
def test_moving_objects_centre_and_velocity(world):
    model, data, renderer = world
    times = np.arange(11) * 0.05
    tracks = run_motion(model, data, renderer, times)
    assert tracks.t == pytest.approx(times[-1])
    box_true, ball_true = moving(times[-1])
    for index, true, velocity in ((BOX, box_true, BOX_VELOCITY), (BALL, ball_true, BALL_VELOCITY)):
        object_track = tracks.tracks[index]
        assert object_track.seen and object_track.last_seen == pytest.approx(times[-1])
        np.testing.assert_allclose(object_track.times, times)
        assert np.linalg.norm(object_track.centroid - true) < 0.03, object_track.centroid - true
        assert np.linalg.norm(object_track.velocity - velocity) < 0.1, object_track.velocity
    # The ball's visible extent: about its diameter across the view (the robust percentiles
    # of its ~7 pixels across leave out the rim), less along it.
    ball = tracks.get("ball")
    assert ball.extent[1] == pytest.approx(2 * BALL_RADIUS, abs=0.08)
    assert np.all(ball.extent <= 2 * BALL_RADIUS + 0.02)


def test_centre_correction_moves_the_visible_face_to_the_centre(world):
    model, data, _ = world
    renderer = MujocoRgbdRenderer(model, OBJECTS, CameraConfig(mount=CameraMount(pitch=0.0)))
    box = np.array([2.0, 0.0, 0.35])  # face-on, at the camera's height
    frame = renderer.render(scene_state(model, data, box, AWAY + [0, 2, 0]), time=0.0)
    priors = shape_priors(OBJECTS)
    corrected = measure(frame, priors)
    surface = measure(frame, (ShapePrior(), priors[BALL]))  # no shape: the visible face
    assert corrected.seen[BOX] and not corrected.seen[BALL]
    assert np.linalg.norm(corrected.centroids[BOX] - box) < 0.015
    assert surface.centroids[BOX][0] == pytest.approx(box[0] - BOX_HALF[0], abs=0.01)
    # The shadow of a face-on box is its face.
    assert corrected.areas[BOX] == pytest.approx(4 * BOX_HALF[1] * BOX_HALF[2], rel=0.1)
    renderer.close()


def test_a_ball_partly_hidden_is_fitted_to_its_centre(world):
    # The box hides the ball's near side in -y: the visible surface's centroid, moved back
    # along the view, lies off the centre toward +y; the sphere fitted to the points does not.
    model, data, renderer = world
    box, ball = np.array([1.6, 0.0, 0.45]), np.array([2.2, 0.25, 0.45])
    frame = renderer.render(scene_state(model, data, box, ball), time=0.0, rgb=False)
    priors = shape_priors(OBJECTS)
    fitted = measure(frame, priors)
    surface = measure(frame, (priors[BOX], dataclasses.replace(priors[BALL], sphere_radius=0.0)))
    assert fitted.seen[BALL]
    assert np.linalg.norm(fitted.centroids[BALL] - ball) < 0.015, fitted.centroids[BALL] - ball
    assert np.linalg.norm(surface.centroids[BALL] - ball) > 0.03, surface.centroids[BALL] - ball
    # Partly hidden behind another object is still a whole view (it moves the track).
    assert not fitted.partial.any()


@settings(max_examples=40, deadline=None)
@given(
    centre=st.tuples(*[st.floats(-2.0, 2.0)] * 3),
    radius=st.floats(0.05, 0.5),
    azimuth=st.floats(0.0, 2 * np.pi),
)
def test_fit_sphere_centre_on_a_cap_and_where_it_cannot(centre, radius, azimuth):
    rng = np.random.default_rng(0)
    c = np.array(centre)
    # A quarter of the sphere's surface about one direction: what a camera sees of a ball
    # half hidden.
    direction = np.array([np.cos(azimuth), np.sin(azimuth), 0.3])
    direction /= np.linalg.norm(direction)
    u = rng.normal(size=(400, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    cap = u[u @ direction > 0.5]
    start = c + 0.6 * radius * rng.normal(size=3) / np.sqrt(3)
    np.testing.assert_allclose(fit_sphere_centre(c + radius * cap, radius, start), c, atol=1e-6)
    # Too few points, or a start too far for the fit to stay within the radius: the start.
    np.testing.assert_array_equal(fit_sphere_centre(c + radius * cap[:3], radius, start), start)
    same = np.tile(c + radius * direction, (10, 1))  # one point: the normal matrix is singular
    np.testing.assert_array_equal(fit_sphere_centre(same, radius, start), start)


def test_missed_detection_keeps_the_last_track(world):
    model, data, renderer = world
    times = np.arange(6) * 0.05
    tracks = run_motion(model, data, renderer, times)
    before = tracks.get("box")
    priors = shape_priors(OBJECTS)
    # The box leaves the view; a wall (not in the inventory) hides the ball.
    _, ball = moving(0.3)
    wall = np.array([0.9, ball[1] * 0.5, 0.5 + 0.5 * ball[2]])
    hidden = renderer.render(scene_state(model, data, AWAY, ball, wall=wall), time=0.3)
    assert not np.any(hidden.segmentation == BOX) and not np.any(hidden.segmentation == BALL)
    missed = track(tracks, hidden, priors)
    assert missed.t == pytest.approx(0.3)
    for index in (BOX, BALL):
        old, new = tracks.tracks[index], missed.tracks[index]
        assert not new.seen and old.seen
        assert new.last_seen == pytest.approx(0.25)
        np.testing.assert_array_equal(new.times, old.times)
        np.testing.assert_array_equal(new.centroids, old.centroids)
        np.testing.assert_array_equal(new.velocity, old.velocity)
        np.testing.assert_array_equal(new.extent, old.extent)
    # Back in view: a new sample, seen again.
    box, ball = moving(0.35)
    again = track(missed, renderer.render(scene_state(model, data, box, ball), time=0.35), priors)
    assert again.get("box").seen and again.get("box").times.shape == (7,)
    assert np.linalg.norm(again.get("box").centroid - box) < 0.03
    assert before.times.shape == (6,)


def test_frames_not_newer_are_skipped(world):
    model, data, renderer = world
    priors = shape_priors(OBJECTS)
    box, ball = moving(0.0)
    frame = renderer.render(scene_state(model, data, box, ball), time=0.5)
    tracks = track(initial_tracks(["box", "ball"]), frame, priors)
    assert track(tracks, frame, priors) is tracks
    assert track(tracks, RgbdFrame.empty(), priors) is tracks  # time NaN: no frame yet
    older = renderer.render(scene_state(model, data, box, ball), time=0.45)
    assert track(tracks, older, priors) is tracks


def test_too_few_pixels_is_not_seen():
    frame = RgbdFrame.empty()
    config = TrackerConfig(min_pixels=6)
    priors = (ShapePrior(),)
    for count, expected in ((5, False), (6, True)):
        depth = np.array(frame.depth)
        seg = np.array(frame.segmentation)
        depth[60, 70 : 70 + count] = 2.0
        seg[60, 70 : 70 + count] = 0
        sparse = RgbdFrame(1.0, frame.rgb, depth, seg, frame.K, np.eye(4))
        detections = measure(sparse, priors, config)
        assert detections.seen[0] == expected and detections.pixels[0] == count
    # Pixels with no depth (nothing hit) never count.
    seg = np.full(frame.depth.shape, 0, np.int16)
    blind = RgbdFrame(1.0, frame.rgb, frame.depth, seg, frame.K, np.eye(4))
    assert not measure(blind, priors, config).seen[0]
    assert NO_OBJECT == -1


# -- the track history --------------------------------------------------------------------
@settings(max_examples=50, deadline=None)
@given(
    velocity=st.tuples(*[st.floats(-5.0, 5.0)] * 3),
    start=st.tuples(*[st.floats(-3.0, 3.0)] * 3),
    n=st.integers(2, 30),
)
def test_fit_velocity_recovers_a_linear_motion(velocity, start, n):
    times = 10.0 + 0.05 * np.arange(n)
    positions = np.asarray(start) + np.outer(times - 10.0, velocity)
    np.testing.assert_allclose(fit_velocity(times, positions), velocity, atol=1e-8)
    assert np.all(fit_velocity(times[:1], positions[:1]) == 0.0)


@settings(max_examples=60, deadline=None)
@given(seen=st.lists(st.booleans(), min_size=1, max_size=80))
def test_history_invariants(seen):
    config = TrackerConfig(history=1.0, velocity_window=0.5)
    tracks = initial_tracks(["a"])
    rng = np.random.default_rng(len(seen))
    last_seen, last_centroid = np.nan, None
    for k, flag in enumerate(seen):
        t = 0.05 * k
        centroid = rng.normal(size=3)
        detections = Detections(
            time=t,
            seen=np.array([flag]),
            centroids=centroid[None] if flag else np.full((1, 3), np.nan),
            extents=np.ones((1, 3)) if flag else np.full((1, 3), np.nan),
            areas=np.ones(1),
            pixels=np.array([10 if flag else 0]),
        )
        tracks = update_tracks(tracks, detections, config)
        if flag:
            last_seen, last_centroid = t, centroid
        a = tracks.get("a")
        assert tracks.t == pytest.approx(t) and a.seen == flag
        if last_centroid is None:
            assert a.times.shape == (0,) and np.isnan(a.last_seen) and np.isnan(a.centroid).all()
            continue
        assert a.last_seen == pytest.approx(last_seen)
        np.testing.assert_array_equal(a.centroid, last_centroid)
        assert np.all(np.diff(a.times) > 0)
        assert a.times[0] >= last_seen - config.history - 1e-9 and a.times[-1] == last_seen
        assert a.centroids.shape == (a.times.shape[0], 3)


def test_cut_off_and_close_views_are_partial(world):
    model, data, renderer = world
    priors = shape_priors(OBJECTS)

    def box_at(centre, config=None):
        frame = renderer.render(scene_state(model, data, centre, AWAY), time=0.0, rgb=False)
        return frame, measure(frame, priors, config)

    # The box far ahead and whole in view; the ball out of view.
    _, whole = box_at([2.2, 0.0, 0.5])
    assert whole.seen[BOX] and not whole.partial[BOX] and not whole.seen[BALL]
    # The box on the image's right edge (1.9 m ahead of the lens): only part of it is drawn.
    edge = 1.9 * 80.0 / CameraConfig().K[0, 0]
    frame, cut = box_at([2.2, -edge, 0.5])
    cols = np.nonzero(frame.segmentation == BOX)[1]
    assert cols.max() == frame.shape[1] - 1 and cut.seen[BOX] and cut.partial[BOX]
    # The box close ahead, whole in view: partial only within the close range.
    _, near = box_at([1.0, 0.0, 0.5])
    assert near.seen[BOX] and near.partial[BOX]  # ~0.7 m from the lens
    _, far_enough = box_at([1.0, 0.0, 0.5], TrackerConfig(close_range=0.5))
    assert not far_enough.partial[BOX]
    # The reach: the radius of the ball about the centre that holds the whole object.
    assert whole.reach[BOX] == pytest.approx(np.linalg.norm(BOX_HALF))
    assert whole.reach[BALL] == pytest.approx(BALL_RADIUS)


def _one(t, centroid, partial):
    return Detections(
        time=t,
        seen=np.array([True]),
        centroids=np.asarray(centroid, dtype=float)[None],
        extents=np.ones((1, 3)),
        areas=np.ones(1),
        pixels=np.array([50]),
        partial=np.array([partial]),
        reach=np.array([0.25]),
    )


def test_a_partial_view_moves_a_track_only_beyond_its_reach():
    tracks = update_tracks(initial_tracks(["a"]), _one(0.0, [1.0, 0.0, 0.2], partial=False))
    # Seen cut off, within reach of the last sample: no new sample, not seen.
    after = update_tracks(tracks, _one(0.05, [1.2, 0.0, 0.2], partial=True)).get("a")
    assert not after.seen and after.times.tolist() == [0.0] and after.last_seen == 0.0
    np.testing.assert_array_equal(after.centroid, [1.0, 0.0, 0.2])
    # Beyond reach the object has moved: the sample is kept.
    moved = update_tracks(tracks, _one(0.05, [1.3, 0.0, 0.2], partial=True)).get("a")
    assert moved.seen and moved.times.tolist() == [0.0, 0.05]
    np.testing.assert_array_equal(moved.centroid, [1.3, 0.0, 0.2])
    # A first detection is kept however it was seen, and a whole view always is.
    first = update_tracks(initial_tracks(["a"]), _one(0.0, [1.0, 0.0, 0.2], partial=True))
    assert first.get("a").seen
    whole = update_tracks(tracks, _one(0.05, [1.01, 0.0, 0.2], partial=False)).get("a")
    assert whole.seen and whole.times.tolist() == [0.0, 0.05]


def test_a_partial_view_that_moves_a_track_gives_the_nearest_centre_it_allows():
    tracks = update_tracks(initial_tracks(["a"]), _one(0.0, [1.0, 0.0, 2.0], partial=False))

    def sliver(t, centroid):
        d = _one(t, centroid, partial=True)
        return Detections(
            d.time,
            d.seen,
            d.centroids,
            np.array([[0.06, 0.08, 0.05]]),
            d.areas,
            d.pixels,
            d.partial,
            np.array([0.6]),
        )

    # A sliver of the lower edge seen as the object fell: beyond reach (it dropped 0.9 m),
    # but the centre may lie anywhere within 0.6 - 0.05 m of it in the plane, the last
    # sample's planar centre included: the sample keeps that and takes the sliver's height.
    fell = update_tracks(tracks, sliver(0.05, [1.2, -0.4, 1.1])).get("a")
    assert fell.seen and fell.times.tolist() == [0.0, 0.05]
    np.testing.assert_allclose(fell.centroid, [1.0, 0.0, 1.1])
    # Farther off in the plane: the point of that disk nearest the last sample.
    far = update_tracks(tracks, sliver(0.05, [2.0, 0.0, 1.1])).get("a")
    np.testing.assert_allclose(far.centroid, [2.0 - 0.55, 0.0, 1.1])
    # A whole view is taken as it is.
    whole = update_tracks(tracks, _one(0.05, [2.0, 0.0, 1.1], partial=False)).get("a")
    np.testing.assert_allclose(whole.centroid, [2.0, 0.0, 1.1])


def test_detections_of_another_inventory_are_rejected():
    detections = Detections(
        1.0,
        np.ones(2, bool),
        np.zeros((2, 3)),
        np.ones((2, 3)),
        *(
            np.ones(2),
            np.ones(2, int),
        ),
    )
    with pytest.raises(ValueError, match="same inventory"):
        update_tracks(initial_tracks(["a"]), detections)


# -- the systems --------------------------------------------------------------------------
def test_object_tracker_forced_update(world):
    model, data, renderer = world
    box, ball = moving(0.0)
    frame = renderer.render(scene_state(model, data, box, ball), time=0.2)
    tracker = ObjectTracker(objects=OBJECTS)
    context = tracker.CreateDefaultContext()
    tracker.GetInputPort("rgbd").FixValue(context, frame)
    initial: Tracks = tracker.GetOutputPort("tracks").Eval(context)
    assert np.isnan(initial.t) and not any(t.seen for t in initial.tracks)
    tracker.ExecuteForcedEvents(context)
    tracks: Tracks = tracker.GetOutputPort("tracks").Eval(context)
    assert tracks.t == pytest.approx(0.2)
    assert [t.object_id for t in tracks.tracks] == ["box", "ball"]
    assert tracks.get("box").seen and tracks.get("ball").seen
    assert np.linalg.norm(tracks.get("box").centroid - box) < 0.03
    tracker.ExecuteForcedEvents(context)  # the same frame again: nothing new
    assert tracker.GetOutputPort("tracks").Eval(context).get("box").times.shape == (1,)


class ScriptedState(LeafSystem):
    """The MuJoCo state of the test scene with the objects moving at constant velocity."""

    def __init__(self, model, data):
        super().__init__()
        self._model, self._data = model, data
        size = mujoco.mj_stateSize(model, INTEGRATION)
        self.DeclareVectorOutputPort("state", size, self._calc)

    def _calc(self, context: Context, output: BasicVector) -> None:
        t = context.get_time()
        box, ball = moving(t)
        state = scene_state(self._model, self._data, box, ball)
        state[0] = t
        output.SetFromVector(state)


def test_camera_and_tracker_in_a_diagram(world):
    model, data, _ = world
    builder = DiagramBuilder()
    source = builder.AddSystem(ScriptedState(model, data))
    camera = builder.AddSystem(RgbdCamera(model=model, objects=OBJECTS))
    tracker = builder.AddSystem(ObjectTracker(objects=OBJECTS))
    builder.Connect(source.GetOutputPort("state"), camera.GetInputPort("state"))
    builder.Connect(camera.GetOutputPort("rgbd"), tracker.GetInputPort("rgbd"))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.AdvanceTo(0.62)
    context = tracker.GetMyContextFromRoot(simulator.get_context())
    tracks: Tracks = tracker.GetOutputPort("tracks").Eval(context)
    # The tracker measures, at each 20 Hz tick, the frame the camera rendered one tick
    # earlier (the initialization frame at the first tick).
    assert tracks.t == pytest.approx(0.55)
    np.testing.assert_allclose(tracks.get("box").times, np.arange(12) * 0.05, atol=1e-9)
    box, ball = moving(0.55)
    assert np.linalg.norm(tracks.get("box").centroid - box) < 0.03
    assert np.linalg.norm(tracks.get("box").velocity - BOX_VELOCITY) < 0.1
    assert np.linalg.norm(tracks.get("ball").velocity - BALL_VELOCITY) < 0.1
