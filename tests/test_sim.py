"""The mujoco.batch simulator: resets, per-environment parameters, divergence handling."""

import dataclasses
import importlib.util
import math
from pathlib import Path

import mujoco
import pytest
import torch

from mujica import robot
from mujica.motor import Motor, MotorConfig
from mujica.sim import ResetState, make_simulator
from mujica.sim.layout import layout


def standing_state(n: int, height: float = 0.42) -> ResetState:
    return ResetState(
        base_pos=torch.tensor([[0.0, 0.0, height]]).repeat(n, 1),
        base_quat=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1),
        joint_pos=torch.tensor([robot.DEFAULT_JOINT_POS]).repeat(n, 1),
        joint_vel=torch.zeros(n, 16),
        base_lin_vel=torch.zeros(n, 3),
        base_ang_vel=torch.zeros(n, 3),
    )


def hold(sim, substeps: int) -> None:
    """Hold the default pose with a stiff PD (the robot stands on its wheels): the model's motors,
    with their gains set as mujica.motor sets them."""
    motor = Motor(MotorConfig(kp=80.0, kd=2.0), sim.num_envs)
    motor.write(sim, sim.motor_gain, torch.ones(sim.num_envs, dtype=torch.bool), sim.joint_pos)
    sim.step(motor.targets(torch.zeros(sim.num_envs, 16)), substeps)


@pytest.fixture
def sim():
    s = make_simulator("cpu", robot.model_path(), 4, num_threads=1)
    s.reset(torch.arange(4), standing_state(4))
    return s


def test_unknown_backend_is_refused():
    with pytest.raises(ValueError, match="unknown simulator backend 'gpu'"):
        make_simulator("gpu", robot.model_path(), 1)


def test_reset_writes_only_the_selected_envs(sim):
    for _ in range(20):
        sim.step(torch.zeros(4, 16))
    before = sim.base_pos.clone()
    state = standing_state(2, height=0.6)
    state.base_pos[:, 0] = torch.tensor([1.0, -2.0])
    yaw = 0.7
    state.base_quat[:] = torch.tensor([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    state.joint_pos[0, 1] = 1.1
    state.joint_vel[1, 12] = 3.0
    state.base_lin_vel[0] = torch.tensor([0.5, 0.0, 0.0])
    state.base_ang_vel[1] = torch.tensor([0.0, 0.0, 0.4])
    sim.reset(torch.tensor([1, 3]), state)
    assert torch.allclose(sim.base_pos[[1, 3]], state.base_pos)
    assert torch.allclose(sim.base_quat[[1, 3]], state.base_quat)
    assert torch.allclose(sim.joint_pos[[1, 3]], state.joint_pos)
    assert torch.allclose(sim.joint_vel[[1, 3]], state.joint_vel)
    assert torch.allclose(sim.base_lin_vel_w[[1, 3]], state.base_lin_vel)
    assert torch.allclose(sim.base_ang_vel_b[[1, 3]], state.base_ang_vel)
    assert torch.equal(sim.base_pos[[0, 2]], before[[0, 2]])
    # derived fields follow the reset at once: wheel positions hang below the new base
    wheels = sim.segment_pos[[1, 3], -4:]
    assert torch.all(wheels[..., 2] < 0.6) and torch.all(wheels[..., 2] > 0.6 - 0.45)
    assert not bool(sim.contact[[1, 3]].any())  # 0.6 m up: nothing touches


def test_actuator_state_is_the_state_before_the_last_substep(sim):
    hold(sim, 10)
    q, qd = sim.joint_pos, sim.joint_vel
    hold(sim, 1)
    length, velocity = sim.actuator_state
    assert torch.allclose(length, q, atol=1e-6) and torch.allclose(velocity, qd, atol=1e-5)
    assert not torch.allclose(sim.joint_vel, qd, atol=1e-5)  # the state moved on


def test_segment_positions_and_contacts(sim):
    hold(sim, 200)
    wheel_z = sim.segment_pos[:, -4:, 2]
    assert torch.allclose(wheel_z, torch.full_like(wheel_z, robot.WHEEL_RADIUS), atol=0.01)
    assert bool(sim.contact[:, -4:].all())
    # the four wheels carry the robot's weight
    assert float(sim.contact_force[0, -4:].sum()) == pytest.approx(19.5 * 9.81, rel=0.2)


def test_diverging_env_is_reported_alone(sim):
    sim._qvel[2, 8] = float("nan")  # poison one simulation
    for _ in range(4):
        sim.step(torch.zeros(4, 16))
    failed = sim.take_failed()
    assert failed.tolist() == [False, False, True, False]
    assert sim.diverged_total == 1
    assert not bool(sim.take_failed().any())  # flags are cleared once taken


@pytest.mark.parametrize("where, value, caught", [
    ("base_lin", 25.0, True), ("base_lin", 15.0, False),  # MAX_BASE_SPEED 20 m/s
    ("base_ang", 120.0, True), ("base_ang", 80.0, False),  # MAX_BASE_SPIN 100 rad/s
    ("joint", 1.5e3, True), ("joint", 500.0, False),  # MAX_JOINT_SPEED 1e3 rad/s
])
def test_a_finite_runaway_is_a_divergence(sim, where, value, caught):
    """A contact blow-up can launch a robot far faster than anything physical while every value stays
    finite and MuJoCo warns of nothing: speeds past the bounds count as diverged, only in that robot."""
    columns = {"base_lin": [2], "base_ang": [3], "joint": [6 + 2]}[where]  # qvel: free joint (lin, ang), joints
    sim._qvel[1, columns] = value
    assert sim.take_failed().tolist() == [False, caught, False, False]


def test_divergence_after_a_reset_is_caught_again(sim):
    for _ in range(2):
        sim._qvel[1, 8] = float("nan")
        sim.step(torch.zeros(4, 16))
        assert sim.take_failed().tolist() == [False, True, False, False]
        sim.reset(torch.tensor([1]), standing_state(1))
        sim.step(torch.zeros(4, 16))
        assert not bool(sim.take_failed().any())
    assert sim.diverged_total == 2


def test_per_env_params(sim):
    sim.set_params(
        torch.tensor([1]),
        friction=torch.tensor([0.3]),
        base_mass_offset=torch.tensor([2.0]),
        base_com_offset=torch.tensor([[0.01, 0.0, 0.0]]),
        motor_gain=torch.full((1, 16), 0.9),
    )
    base = sim.model.body("base").id
    assert sim._body_mass[1, base] == pytest.approx(6.921 + 2.0)
    assert sim._body_mass[0, base] == pytest.approx(6.921)
    assert sim._body_ipos[1, base, 0] == pytest.approx(0.021112 + 0.01)
    ground, wheel = sim.model.geom("ground").id, sim.model.geom("FR_wheel").id
    assert torch.allclose(sim._friction[1, :, 0], torch.tensor(0.3, dtype=torch.float64))
    assert sim._friction[0, ground, 0] == pytest.approx(0.8) and sim._friction[0, wheel, 0] == pytest.approx(0.8)
    assert torch.allclose(sim.motor_gain[1], torch.full((16,), 0.9))
    # the heavier robot presses harder on the ground
    hold(sim, 200)
    assert float(sim.contact_force[1, -4:].sum()) > float(sim.contact_force[0, -4:].sum()) + 10.0


def swapped_actuators_model() -> mujoco.MjModel:
    """The Go2-W with FR_thigh and FR_calf's motors listed the other way round."""
    xml = Path(robot.model_path()).read_text()
    thigh = next(line for line in xml.splitlines() if '<dcmotor name="FR_thigh"' in line)
    calf = next(line for line in xml.splitlines() if '<dcmotor name="FR_calf"' in line)
    assert xml.count(thigh) == 1 and xml.count(calf) == 1
    xml = xml.replace(thigh, "@").replace(calf, thigh).replace("@", calf)
    return mujoco.MjModel.from_xml_string(xml)


def test_actuators_out_of_sdk_order_are_refused():
    model = swapped_actuators_model()
    message = r"actuators must be listed in SDK joint order .*'FR_hip', 'FR_calf', 'FR_thigh', 'FL_hip'"
    with pytest.raises(ValueError, match=message):
        layout(model)
    with pytest.raises(ValueError, match=message):
        make_simulator("cpu", model, 1, num_threads=1)
    if importlib.util.find_spec("mujoco_warp"):  # refused before the model goes on the device
        with pytest.raises(ValueError, match=message):
            make_simulator("warp", model, 1, device="cpu")
    # names in order, but two motors drive each other's joint
    xml = Path(robot.model_path()).read_text()
    xml = xml.replace('"FR_hip" joint="FR_hip_joint"', '"FR_hip" joint="FL_hip_joint"', 1)
    xml = xml.replace('"FL_hip" joint="FL_hip_joint"', '"FL_hip" joint="FR_hip_joint"', 1)
    with pytest.raises(ValueError, match=r"must drive the joints .* got \['FL_hip_joint', 'FR_thigh_joint'"):
        layout(mujoco.MjModel.from_xml_string(xml))


def test_layout_tables_and_both_backends_hold_them():
    model = mujoco.MjModel.from_xml_path(robot.model_path())
    lay = layout(model)
    # the MJCF's tree lists each leg's wheel after its calf: the tables put the joints in SDK order
    qpos_joint = {int(model.jnt_qposadr[j]): model.joint(j).name for j in range(model.njnt)}
    dof_joint = {int(model.jnt_dofadr[j]): model.joint(j).name for j in range(model.njnt)}
    assert [qpos_joint[a] for a in lay.qpos_adr] == [dof_joint[a] for a in lay.dof_adr] == list(robot.JOINTS)
    assert [model.body(i).name for i in lay.segment_bodies] == list(robot.SEGMENTS)
    assert lay.base_body == model.body("base").id and lay.nominal_base_mass == pytest.approx(6.921)
    adr_sensor = {int(model.sensor_adr[i]): model.sensor(i).name for i in range(model.nsensor)}
    assert [adr_sensor[a] for a in lay.contact_found] == [f"contact_{name}" for name in robot.SEGMENTS]
    # each contact sensor holds found, then the net force (3)
    assert all(force == (found + 1, found + 2, found + 3) for found, force in zip(lay.contact_found, lay.contact_force))
    with pytest.raises(dataclasses.FrozenInstanceError):
        lay.base_body = 0
    assert not lay.nominal_friction.flags.writeable  # and the model's own array is untouched
    assert model.geom_friction.flags.writeable

    sims = [make_simulator("cpu", model, 2, num_threads=1)]
    if importlib.util.find_spec("mujoco_warp"):
        sims.append(make_simulator("warp", model, 2, device="cpu"))
    for sim in sims:
        for field in dataclasses.fields(lay):
            ours, theirs = getattr(lay, field.name), getattr(sim.layout, field.name)
            assert (ours == theirs).all() if hasattr(ours, "shape") else ours == theirs, field.name
        for field in dataclasses.fields(sim._ix):
            expected = torch.tensor(getattr(lay, field.name))
            assert torch.equal(getattr(sim._ix, field.name).cpu(), expected), field.name
