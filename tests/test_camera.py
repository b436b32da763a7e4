"""The head camera: intrinsics and mount, rendering a known scene, real cases, the system."""

import copy
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from pydrake.systems.analysis import Simulator  # noqa: E402
from pydrake.systems.framework import DiagramBuilder  # noqa: E402
from pydrake.systems.primitives import ConstantVectorSource  # noqa: E402

from pss_drake.camera import (  # noqa: E402
    NO_OBJECT,
    CameraConfig,
    CameraMount,
    MujocoRgbdRenderer,
    RgbdFrame,
    back_project,
    depth_and_ids,
    geom_labels,
    intrinsics,
    project,
)
from pss_drake.mujoco_world import INTEGRATION  # noqa: E402
from pss_drake.scenarios.base import SceneObject  # noqa: E402
from pss_drake.systems.perception import RgbdCamera  # noqa: E402
from pss_drake.tracking import TrackerConfig  # noqa: E402

TRUNK_HEIGHT = 0.3
BOX_CENTRE = np.array([2.0, 0.2, 0.6])
BOX_HALF = np.array([0.1, 0.15, 0.2])
BALL_CENTRE = np.array([2.5, -0.6, 0.3])

KNOWN_SCENE = f"""
<mujoco>
  <visual><quality shadowsize="0"/></visual>
  <worldbody>
    <light pos="0 0 4" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="0 0 0.05" rgba="0.5 0.5 0.5 1"/>
    <body name="go1/trunk" pos="0 0 {TRUNK_HEIGHT}">
      <freejoint/>
      <geom type="box" size="0.12 0.05 0.05" rgba="0.2 0.2 0.2 1"/>
      <body name="go1/leg" pos="0.2 0 -0.15"><geom type="capsule" size="0.02 0.1"/></body>
    </body>
    <body name="box" pos="{BOX_CENTRE[0]} {BOX_CENTRE[1]} {BOX_CENTRE[2]}">
      <freejoint/>
      <geom name="box" type="box" size="{BOX_HALF[0]} {BOX_HALF[1]} {BOX_HALF[2]}"
            rgba="0.9 0.1 0.1 1"/>
      <body name="box_handle" pos="0 0 0.25">
        <geom type="sphere" size="0.05" rgba="0.9 0.1 0.1 1" contype="0" conaffinity="0"/>
      </body>
    </body>
    <body name="ball" pos="{BALL_CENTRE[0]} {BALL_CENTRE[1]} {BALL_CENTRE[2]}">
      <freejoint/>
      <geom type="sphere" size="0.3" rgba="0.1 0.3 0.9 1"/>
    </body>
  </worldbody>
</mujoco>
"""
OBJECTS = (SceneObject("box", "box", radius=0.25, shape="box", size=tuple(2 * BOX_HALF)),)
"""The inventory of the known scene: the ball is not in it."""


def integration_state(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    state = np.empty(mujoco.mj_stateSize(model, INTEGRATION))
    mujoco.mj_getState(model, data, state, INTEGRATION)
    return state


def quat_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_euler2Quat(q, np.array([roll, pitch, yaw]), "XYZ")
    return q


@pytest.fixture(scope="module")
def known():
    model = mujoco.MjModel.from_xml_string(KNOWN_SCENE)
    return model, mujoco.MjData(model)


def known_state(model, data, trunk_quat=(1.0, 0.0, 0.0, 0.0), box=BOX_CENTRE):
    mujoco.mj_resetData(model, data)
    data.qpos[0:3] = (0.0, 0.0, TRUNK_HEIGHT)
    data.qpos[3:7] = trunk_quat
    data.qpos[7:10] = box
    mujoco.mj_forward(model, data)
    return integration_state(model, data)


# -- intrinsics and mount -----------------------------------------------------------------
def test_default_intrinsics():
    K = CameraConfig().K
    f = 60.0 / np.tan(np.radians(55.0))  # 110 deg vertical field of view
    np.testing.assert_allclose(K, [[f, 0, 79.5], [0, f, 59.5], [0, 0, 1]])
    np.testing.assert_allclose(intrinsics(320, 240, 90.0)[0, 0], 120.0)


def test_mount_is_a_pitched_optical_frame():
    mount = CameraMount(pitch=np.radians(30.0))
    X = mount.X_BC()
    R = X[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 0], [0.0, -1.0, 0.0], atol=1e-12)  # image right = body right
    np.testing.assert_allclose(R[:, 2], [np.cos(np.radians(30)), 0, np.sin(np.radians(30))])
    assert R[2, 1] < 0  # image down points (mostly) down
    np.testing.assert_allclose(X[:3, 3], mount.p_BC)


@settings(max_examples=50, deadline=None)
@given(
    row=st.integers(0, 119),
    col=st.integers(0, 159),
    z=st.floats(0.1, 20.0),
    rpy=st.tuples(*[st.floats(-3.0, 3.0)] * 3),
    origin=st.tuples(*[st.floats(-5.0, 5.0)] * 3),
)
def test_back_projection_inverts_projection(row, col, z, rpy, origin):
    X_WC = np.eye(4)
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, quat_rpy(*rpy))
    X_WC[:3, :3] = R.reshape(3, 3)
    X_WC[:3, 3] = origin
    K = CameraConfig().K
    depth = np.full((120, 160), np.inf, np.float32)
    depth[row, col] = z
    p_W = back_project(depth, K, X_WC, np.array([row]), np.array([col]))
    uvz = project(p_W, K, X_WC)[0]
    np.testing.assert_allclose(uvz, [col, row, np.float32(z)], rtol=1e-9, atol=1e-7)
    # The point lies on the pixel's ray at the given depth along the optical axis.
    p_C = X_WC[:3, :3].T @ (p_W[0] - X_WC[:3, 3])
    assert p_C[2] == pytest.approx(np.float32(z))


def test_back_projection_of_a_known_point():
    # Camera at (1, 2, 3) looking along world +x (optical x = -y_W, y = -z_W, z = +x_W).
    X_WC = np.eye(4)
    X_WC[:3, :3] = np.column_stack([[0, -1, 0], [0, 0, -1], [1, 0, 0]])
    X_WC[:3, 3] = (1.0, 2.0, 3.0)
    K = np.array([[60.0, 0.0, 80.0], [0.0, 60.0, 60.0], [0.0, 0.0, 1.0]])
    depth = np.full((121, 161), 2.0, np.float32)
    # Pixel (row 30, col 110) is 30 px right of and 30 px above the principal point: at 2 m
    # along the axis that is 1 m to the right (-y) and 1 m up.
    p = back_project(depth, K, X_WC, np.array([30]), np.array([110]))
    np.testing.assert_allclose(p[0], [3.0, 1.0, 4.0])


# -- rendering a known scene --------------------------------------------------------------
def test_geom_labels_cover_the_body_subtree(known):
    model, _ = known
    labels = geom_labels(model, OBJECTS)
    box = model.body("box").id
    handle = model.body("box_handle").id
    assert set(np.flatnonzero(labels == 0)) == set(
        np.flatnonzero(np.isin(model.geom_bodyid, [box, handle]))
    )
    assert np.all(labels[model.geom_bodyid == model.body("ball").id] == NO_OBJECT)
    with pytest.raises(ValueError, match="no body 'crate'"):
        geom_labels(model, (SceneObject("crate", "crate", 0.1),))


def test_known_box_depth_segmentation_and_colour(known):
    model, data = known
    config = CameraConfig(mount=CameraMount(pitch=0.0))  # optical axis along world +x
    renderer = MujocoRgbdRenderer(model, OBJECTS, config)
    frame = renderer.render(known_state(model, data))
    # The camera sits at the trunk's origin + p_BC, looking along +x.
    p_WC = np.array([0.0, 0.0, TRUNK_HEIGHT]) + config.mount.p_BC
    np.testing.assert_allclose(frame.X_WC[:3, 3], p_WC, atol=1e-9)
    face = BOX_CENTRE - [BOX_HALF[0], 0.0, 0.0]
    u, v, z = project(face[None], frame.K, frame.X_WC)[0]
    assert z == pytest.approx(face[0] - p_WC[0])
    row, col = int(round(v)), int(round(u))
    window = (slice(row - 3, row + 4), slice(col - 3, col + 4))
    np.testing.assert_allclose(frame.depth[window], face[0] - p_WC[0], atol=5e-3)
    assert np.all(frame.segmentation[window] == 0)
    # Every box pixel back-projects onto the box (or its handle on top).
    rows, cols = np.nonzero(frame.segmentation == 0)
    f = frame.K[0, 0]
    face_pixels = (2 * BOX_HALF[1] * f / z) * (2 * BOX_HALF[2] * f / z)
    assert 0.85 * face_pixels < rows.size < 1.4 * face_pixels
    points = back_project(frame.depth, frame.K, frame.X_WC, rows, cols)
    local = np.abs(points - BOX_CENTRE)
    on_box = np.all(local <= BOX_HALF + 0.01, axis=1)
    on_handle = np.linalg.norm(points - (BOX_CENTRE + [0, 0, 0.25]), axis=1) <= 0.06
    assert np.all(on_box | on_handle)
    # The ball is not in the inventory: seen, with depth, but unlabelled.
    ub, vb, zb = project(BALL_CENTRE[None], frame.K, frame.X_WC)[0]
    ball_pixel = int(round(vb)), int(round(ub))
    assert frame.segmentation[ball_pixel] == NO_OBJECT
    assert zb - 0.3 - 0.02 < frame.depth[ball_pixel] < zb
    # Above the horizon of an open scene nothing is hit.
    assert np.isinf(frame.depth[0, 80])
    assert frame.segmentation[0, 80] == NO_OBJECT
    # Below it the floor: the bottom row's ray drops (v - c_y) / f per metre along the axis,
    # so it meets the floor at depth z = height * f / (v - c_y).
    drop = (frame.shape[0] - 1 - frame.K[1, 2]) / frame.K[1, 1]
    assert np.all(np.isfinite(frame.depth[-1]))
    assert frame.depth[-1, 80] == pytest.approx(p_WC[2] / drop, rel=0.02)
    # Colour: the box is red, the ball blue, the image not blank.
    red = frame.rgb[frame.segmentation == 0].astype(float).mean(axis=0)
    assert red[0] > 2.0 * red[1] and red[0] > 2.0 * red[2]
    blue = frame.rgb[ball_pixel].astype(float)
    assert blue[2] > blue[0]
    assert frame.rgb.std() > 10.0
    renderer.close()


def test_camera_follows_the_trunk_in_roll_pitch_and_yaw(known):
    model, data = known
    renderer = MujocoRgbdRenderer(model, OBJECTS)
    quat = quat_rpy(np.radians(15.0), np.radians(-8.0), np.radians(35.0))
    # Put the box 2 m along the rotated optical axis, 0.3 m right of it, so that it is in
    # view only if the render uses the full trunk pose.
    R_WB = np.empty(9)
    mujoco.mju_quat2Mat(R_WB, quat)
    X_WB = np.eye(4)
    X_WB[:3, :3] = R_WB.reshape(3, 3)
    X_WB[:3, 3] = (0.0, 0.0, TRUNK_HEIGHT)
    X_WC = X_WB @ renderer.config.mount.X_BC()
    target = X_WC[:3, :3] @ [0.3, 0.0, 2.0] + X_WC[:3, 3]
    frame = renderer.render(known_state(model, data, trunk_quat=quat, box=target))
    np.testing.assert_allclose(frame.X_WC, X_WC, atol=1e-9)
    rows, cols = np.nonzero(frame.segmentation == 0)
    u, v, _ = project(target[None], frame.K, frame.X_WC)[0]
    # The box's pixels surround the projection of its centre (a 3-D box's pixel centroid
    # is within a few pixels of it).
    assert abs(cols.mean() - u) < 4.0 and abs(rows.mean() - v) < 6.0
    assert frame.segmentation[int(round(v)), int(round(u))] == 0
    renderer.close()


def test_frame_is_immutable_and_copies_are_itself(known):
    model, data = known
    renderer = MujocoRgbdRenderer(model, OBJECTS)
    frame = renderer.render(known_state(model, data), time=1.25)
    assert frame.time == 1.25
    assert frame.rgb.dtype == np.uint8 and frame.rgb.shape == (120, 160, 3)
    assert frame.depth.dtype == np.float32 and frame.segmentation.dtype == np.int16
    with pytest.raises(ValueError):
        frame.depth[0, 0] = 1.0
    assert copy.deepcopy(frame) is frame
    with pytest.raises(ValueError, match="must be"):
        RgbdFrame(0.0, frame.rgb[:10], frame.depth, frame.segmentation, frame.K, frame.X_WC)
    renderer.close()


def test_missing_mount_body_is_reported():
    model = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
    with pytest.raises(ValueError, match="no body 'go1/trunk'"):
        MujocoRgbdRenderer(model, ())


# -- real cases ---------------------------------------------------------------------------
def _start_state(case_id: str):
    from pss_drake.diagrams.episode import episode_scene
    from pss_drake.scenarios import registry

    case = registry.case_by_id(case_id)
    scene, go1 = episode_scene(case)
    model = go1.model
    data = mujoco.MjData(model)
    data.qpos[:] = go1.standing_qpos((case.start_x, 0.0))
    mujoco.mj_forward(model, data)
    return scene, model, integration_state(model, data)


def test_ceiling_panel_in_view_from_the_start_and_robot_never_in_view():
    scene, model, state = _start_state("ceiling_03")
    renderer = MujocoRgbdRenderer(model, scene.objects)
    frame = renderer.render(state)
    panel = frame.segmentation == 0
    assert panel.sum() >= 50
    # The panel is ~2 m up: its pixels are in the upper half and back-project up there.
    rows, cols = np.nonzero(panel)
    assert rows.mean() < 60
    points = back_project(frame.depth, frame.K, frame.X_WC, rows, cols)
    assert np.all(points[:, 2] > 1.85)
    # Drawing the robot changes nothing: from its mount the camera does not see it.
    shown = MujocoRgbdRenderer(model, scene.objects, CameraConfig(hide_robot=False))
    with_robot = shown.render(state)
    np.testing.assert_array_equal(with_robot.segmentation, frame.segmentation)
    np.testing.assert_allclose(with_robot.depth, frame.depth, rtol=1e-5)
    renderer.close()
    shown.close()


def test_stack_objects_in_view_from_the_start():
    scene, model, state = _start_state("stack_00")
    renderer = MujocoRgbdRenderer(model, scene.objects)
    frame = renderer.render(state)
    counts = np.bincount(frame.segmentation[frame.segmentation >= 0], minlength=len(scene.objects))
    stack = [i for i, o in enumerate(scene.objects) if o.object_id != "ball"]
    assert len(stack) >= 3
    seen = {o.object_id: int(c) for o, c in zip(scene.objects, counts, strict=True)}
    # Enough pixels that the tracker detects each one with room to spare.
    assert np.all(counts[stack] >= 2 * TrackerConfig().min_pixels), seen
    renderer.close()


# -- the system ---------------------------------------------------------------------------
def test_rgbd_camera_forced_update_renders_the_input_state(known):
    model, data = known
    camera = RgbdCamera(model=model, objects=OBJECTS)
    context = camera.CreateDefaultContext()
    camera.GetInputPort("state").FixValue(context, known_state(model, data))
    before = camera.GetOutputPort("rgbd").Eval(context)
    assert np.isnan(before.time) and np.all(before.segmentation == NO_OBJECT)
    context.SetTime(0.35)
    scratch = context.Clone()
    camera.CalcForcedUnrestrictedUpdate(context, scratch.get_mutable_state())
    assert np.isnan(camera.GetOutputPort("rgbd").Eval(context).time)  # context untouched
    context.SetStateAndParametersFrom(scratch)
    frame = camera.GetOutputPort("rgbd").Eval(context)
    assert frame.time == pytest.approx(0.35)
    assert (frame.segmentation == 0).sum() > 50
    np.testing.assert_allclose(frame.K, camera.config.K)


def test_rgbd_camera_renders_at_20_hz_in_a_diagram(known):
    model, data = known
    builder = DiagramBuilder()
    source = builder.AddSystem(ConstantVectorSource(known_state(model, data)))
    camera = builder.AddSystem(RgbdCamera(model=model, objects=OBJECTS))
    builder.Connect(source.get_output_port(), camera.GetInputPort("state"))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.Initialize()
    context = camera.GetMyContextFromRoot(simulator.get_context())
    assert camera.GetOutputPort("rgbd").Eval(context).time == 0.0  # initialization event
    simulator.AdvanceTo(0.12)
    frame = camera.GetOutputPort("rgbd").Eval(context)
    assert frame.time == pytest.approx(0.10)
    assert (frame.segmentation == 0).sum() > 50


def test_a_missing_opengl_context_is_a_clear_error(known, monkeypatch):
    """Where MuJoCo cannot make a context (GLFW on a machine without a display), the first
    frame says how to fix it instead of MuJoCo's bare FatalError."""
    model, data = known

    def no_context(*args, **kwargs):
        raise mujoco.FatalError("an OpenGL platform library has not been loaded")

    monkeypatch.setattr(mujoco, "Renderer", no_context)
    renderer = MujocoRgbdRenderer(model, OBJECTS)
    with pytest.raises(RuntimeError, match="MUJOCO_GL=egl") as raised:
        renderer.render(known_state(model, data), time=0.0)
    assert isinstance(raised.value.__cause__, mujoco.FatalError)


@pytest.mark.parametrize("case_id", ["ceiling_03", "stack_00"])
def test_one_pass_depth_and_ids_equal_mujocos_two_passes(case_id):
    """The frame's depth and segmentation come from one render; they must be exactly what
    mujoco.Renderer's separate depth and segmentation passes give."""
    scene, model, state = _start_state(case_id)
    renderer = MujocoRgbdRenderer(model, scene.objects)
    frame = renderer.render(state)
    assert (frame.segmentation >= 0).sum() > 50  # the scene's objects are in view
    mj = renderer._renderer
    mj.enable_depth_rendering()
    depth = mj.render()
    mj.enable_segmentation_rendering()
    ids = mj.render()
    mj.disable_segmentation_rendering()
    one_depth, one_ids = depth_and_ids(mj)
    assert one_depth.dtype == depth.dtype and one_ids.dtype == ids.dtype
    np.testing.assert_array_equal(one_depth, depth)
    np.testing.assert_array_equal(one_ids, ids)
    renderer.close()
