"""The Go2-W MJCF against docs/robot_facts.md."""

import math

import mujoco
import numpy as np
import pytest
import torch

from mujica import robot
from mujica.motor import Motor, MotorConfig, actuator_constants, configure_actuators
from mujica.sim import ResetState, make_simulator


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_path(robot.model_path())


def test_loads_standalone_with_physics_rates(model):
    assert model.opt.timestep == pytest.approx(0.005)  # 200 Hz physics
    assert model.nu == 16


def test_total_mass(model):
    assert model.body_subtreemass[model.body("base").id] == pytest.approx(19.5, abs=0.2)


def test_joint_and_actuator_order_is_sdk(model):
    assert [model.actuator(i).name + "_joint" for i in range(model.nu)] == list(robot.JOINTS)
    for i in range(model.nu):
        assert model.joint(model.actuator_trnid[i, 0]).name == robot.JOINTS[i]


@pytest.mark.parametrize(
    "joint,lo,hi",
    [
        ("FR_hip_joint", -1.0472, 1.0472),
        ("FL_thigh_joint", -1.5708, 3.4907),
        ("RR_thigh_joint", -0.5236, 4.5379),
        ("RL_calf_joint", -2.7227, -0.83776),
    ],
)
def test_joint_ranges(model, joint, lo, hi):
    assert tuple(model.joint(joint).range) == pytest.approx((lo, hi))


def test_wheels_are_continuous_and_sized(model):
    for name in robot.WHEEL_JOINTS:
        assert not model.jnt_limited[model.joint(name).id]
    for leg in robot.LEGS:
        geom = model.geom(f"{leg}_wheel")
        assert geom.type[0] == mujoco.mjtGeom.mjGEOM_CYLINDER
        assert geom.size[0] == pytest.approx(robot.WHEEL_RADIUS)


def test_the_mjcf_motors_are_the_codes(model):
    """The file and mujica.motor cannot disagree: every dcmotor constant as actuator_constants says."""
    c = actuator_constants(MotorConfig())
    assert list(model.actuator_gaintype) == [mujoco.mjtGain.mjGAIN_DCMOTOR] * 16
    assert list(model.actuator_ctrlspec) == [1] * 12 + [2] * 4  # legs: position input, wheels: velocity
    g = model.actuator_gainprm
    for key, slot in (("R", 0), ("K", 1), ("kp", 4), ("kd", 6), ("vmax", 7)):
        assert list(g[:, slot]) == pytest.approx(list(c[key]), rel=1e-8), key
    assert list(model.actuator_forcerange[:, 1]) == pytest.approx(list(c["peak"]), rel=1e-8)
    # the calves hold the limit at the default calf angle, the others their URDF effort limit
    assert [c["peak"][i] for i in robot.CALF_IDS] == pytest.approx([34.774] * 4, abs=1e-3)
    assert [c["peak"][i] for i in robot.HIP_IDS + robot.THIGH_IDS + robot.WHEEL_IDS] == [23.7] * 12
    # a config with other gains changes the model, not the file
    other = mujoco.MjModel.from_xml_path(robot.model_path())
    configure_actuators(other, MotorConfig(kp=25.0, envelope=False))
    assert list(other.actuator_gainprm[:12, 4]) == [25.0] * 12 and list(other.actuator_gainprm[:, 7]) == [0.0] * 16
    assert list(other.actuator_forcerange[:, 1]) == pytest.approx(list(robot.PEAK_TORQUE))


def test_segments_and_imu_exist(model):
    for name in robot.SEGMENTS:
        body = model.body(name).id
        assert model.body_geomnum[body] >= 1, name
        assert model.sensor(f"contact_{name}") is not None
    assert model.site("imu").pos == pytest.approx([-0.02557, 0, 0.04232])


def test_leg_geometry_from_urdf(model):
    assert model.body("FL_hip").pos == pytest.approx([0.1934, 0.0465, 0])
    assert model.body("RR_thigh").pos == pytest.approx([0, -0.0955, 0])
    assert model.body("FR_calf").pos == pytest.approx([0, 0, -0.213])
    assert model.body("RL_wheel").pos == pytest.approx([0, 0, -0.2264])


def test_stands_at_default_pose():
    """Held at the default pose by a stiff PD (Kp 80, Kd 2, wheels braked), the robot settles
    standing on its four wheels at about 0.39 m, level."""
    n = 1
    pose = torch.tensor([robot.DEFAULT_JOINT_POS])
    model_cfg = MotorConfig(kp=80.0, kd=2.0)
    model = mujoco.MjModel.from_xml_path(robot.model_path())
    configure_actuators(model, model_cfg)
    sim = make_simulator("cpu", model, n, num_threads=1)
    sim.reset(torch.arange(n), ResetState(
        torch.tensor([[0.0, 0.0, 0.42]]), torch.tensor([[1.0, 0, 0, 0]]), pose,
        torch.zeros(n, 16), torch.zeros(n, 3), torch.zeros(n, 3)))
    target = Motor(model_cfg, n).targets(torch.zeros(n, 16))
    sim.step(target, 600)  # 3 s, the model's own motors
    assert 0.37 < float(sim.base_pos[0, 2]) < 0.42
    wheel_contacts = sim.contact[0, list(robot.SEGMENT_GROUPS["wheel"])]
    assert bool(wheel_contacts.all())
    assert not bool(sim.contact[0, :14].any())  # nothing but the wheels touches the ground
    assert float(sim.base_lin_vel_w.norm()) < 0.05
    w, x, y, z = sim.base_quat[0].tolist()
    tilt = math.degrees(2 * math.asin(min(1.0, math.hypot(x, y))))
    assert tilt < 5.0
