"""MujocoPlant: state, outputs, forced updates, per-substep contacts, world processes."""

import mujoco
import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from pss_drake.mujoco_world import ContactRecord, MujocoWorld
from pss_drake.systems.mujoco_plant import MujocoPlant

BOUNCE_XML = """
<mujoco>
  <option timestep="0.001" gravity="0 0 0"/>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1"/>
    <body name="ball" pos="0 0 0.5">
      <freejoint/>
      <geom name="ball" type="sphere" size="0.05" mass="1" solref="-20000 -5"/>
    </body>
  </worldbody>
</mujoco>
"""


def _update(system, context):
    """Apply the system's one periodic discrete update to ``context``."""
    context.SetDiscreteState(system.EvalUniquePeriodicDiscreteUpdate(context))


def _bounce_world(period=0.1):
    model = mujoco.MjModel.from_xml_string(BOUNCE_XML)
    return MujocoWorld(model, control_period=period)


def test_outputs_are_read_from_the_state():
    world = _bounce_world()
    qpos = np.array([0.3, -0.2, 0.5, 1, 0, 0, 0])
    qvel = np.array([0.1, 0.2, -3.0, 0, 0, 0.5])
    plant = MujocoPlant(world=world, initial_state=world.initial_state(qpos, qvel))
    context = plant.CreateDefaultContext()
    assert plant.num_input_ports() == 0  # no PD, no joint_targets input
    assert np.allclose(plant.GetOutputPort("qpos").Eval(context), qpos)
    assert np.allclose(plant.GetOutputPort("qvel").Eval(context), qvel)
    assert np.allclose(plant.GetOutputPort("base_pose").Eval(context), qpos)
    assert np.allclose(plant.GetOutputPort("base_twist").Eval(context), qvel)
    assert np.allclose(plant.GetOutputPort("planar_state").Eval(context), [0.3, -0.2, 0.1, 0.2])
    assert plant.GetOutputPort("state").size() == world.state_size
    record = plant.GetOutputPort("contacts").Eval(context)
    assert isinstance(record, ContactRecord) and record.pairs.shape == (0, 2)


def test_forced_update_steps_one_period_and_sees_contacts_between_updates():
    world = _bounce_world(period=0.1)
    # Falls at 5 m/s onto the floor, bounces and is airborne again at the update time.
    start = world.initial_state(np.array([0, 0, 0.2, 1, 0, 0, 0]), np.array([0, 0, -5.0, 0, 0, 0]))
    plant = MujocoPlant(world=world, initial_state=start)
    context = plant.CreateDefaultContext()
    _update(plant, context)
    q = plant.GetOutputPort("qpos").Eval(context)
    v = plant.GetOutputPort("qvel").Eval(context)
    assert q[2] > 0.06 and v[2] > 0, "the ball should be airborne and rising after the bounce"
    record = plant.GetOutputPort("contacts").Eval(context)
    ball, floor = world.model.geom("ball").id, world.model.geom("floor").id
    assert [min(ball, floor), max(ball, floor)] in record.pairs.tolist()
    assert record.min_distance[0] < 0
    assert record.time == pytest.approx(0.1)
    # The same step as the core world function.
    expected, _, _ = world.step(start)
    assert np.allclose(plant.mujoco_state(context), expected)


def test_contact_record_round_trips_and_overflows_loudly():
    record = ContactRecord(np.array([[0, 3], [1, 2]]), np.array([-0.01, -0.002]), 1.5)
    back = ContactRecord.decode(record.encode(4))
    assert np.array_equal(back.pairs, record.pairs)
    assert np.allclose(back.min_distance, record.min_distance) and back.time == 1.5
    assert np.array_equal(record.involving(np.array([3])), [[0, 3]])
    assert np.array_equal(record.involving(np.array([1]), np.array([2])), [[1, 2]])
    with pytest.raises(ValueError, match="contact_capacity"):
        record.encode(1)


class CountingProcess:
    """Counts substeps and pushes the ball along +x with 1 N."""

    state_size = 1

    def initial_state(self):
        return np.zeros(1)

    def before_step(self, model, data, state, dt):
        data.xfrc_applied[1, 0] = 1.0
        return state + 1


def test_world_process_state_lives_in_the_context():
    model = mujoco.MjModel.from_xml_string(BOUNCE_XML)
    world = MujocoWorld(model, control_period=0.02, process=CountingProcess())
    plant = MujocoPlant(world=world)
    context = plant.CreateDefaultContext()
    for _ in range(3):
        _update(plant, context)
    assert plant.process_state(context)[0] == 3 * world.substeps
    vx = plant.GetOutputPort("qvel").Eval(context)[0]
    assert vx == pytest.approx(1.0 * 0.06, rel=1e-6)  # F/m * t
    clone = context.Clone()
    _update(plant, context)
    assert plant.process_state(clone)[0] == 3 * world.substeps


def test_go1_plant_rejects_bad_targets(go1_scene):
    world = go1_scene.world()
    plant = MujocoPlant(world=world, initial_state=world.initial_state(go1_scene.standing_qpos()))
    context = plant.CreateDefaultContext()
    plant.GetInputPort("joint_targets").FixValue(context, np.full(12, np.nan))
    with pytest.raises(ValueError, match="NaN"):
        _update(plant, context)


def test_initial_state_size_is_checked():
    world = _bounce_world()
    with pytest.raises(ValueError, match="integration state"):
        MujocoPlant(world=world, initial_state=np.zeros(3))


def test_plant_in_a_diagram_has_no_algebraic_loop(go1_scene, policy):
    from pydrake.systems.primitives import ConstantVectorSource

    from pss_drake.diagrams.station import Go1Station

    builder = DiagramBuilder()
    station = builder.AddSystem(Go1Station(go1_scene, policy=policy))
    v = builder.AddSystem(ConstantVectorSource(np.zeros(2)))
    builder.Connect(v.get_output_port(), station.GetInputPort("velocity_command"))
    diagram = builder.Build()  # raises on an algebraic loop
    assert not station.plant.HasAnyDirectFeedthrough()
    assert not station.HasAnyDirectFeedthrough(), "the station's outputs are its state"
    simulator = Simulator(diagram)
    simulator.AdvanceTo(0.5)
    station_context = station.GetMyContextFromRoot(simulator.get_context())
    pose = station.GetOutputPort("base_pose").Eval(station_context)
    assert 0.2 < pose[2] < 0.4, "standing on zero command (heading_reference unconnected)"


def test_a_user_can_set_the_mujoco_state_in_a_context():
    world = _bounce_world()
    plant = MujocoPlant(world=world)
    context = plant.CreateDefaultContext()
    state = world.initial_state(np.array([1.0, 2.0, 0.3, 1, 0, 0, 0]))
    plant.set_mujoco_state(context, state)
    assert np.allclose(plant.GetOutputPort("qpos").Eval(context)[:3], [1.0, 2.0, 0.3])
    assert np.array_equal(plant.mujoco_state(context), state)
    with pytest.raises(ValueError, match="size"):
        plant.set_mujoco_state(context, state[:-1])
