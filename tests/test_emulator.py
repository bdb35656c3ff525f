"""The deploy loop's emulated Go2-W: its motors honour LowCmd, its state is in SDK order, LocalLink's
latency and stale-link options."""

from __future__ import annotations

import numpy as np
import pytest

from mujica import robot
from mujica.deploy.emulator import Emulator, LocalLink, stand_command
from mujica.deploy.types import LowCmd
from mujica.motor import GAIN_VMAX, MotorConfig

FR_THIGH, FL_THIGH, FR_WHEEL = 1, 4, 12


def test_stands_with_the_training_gains():
    emu = Emulator()
    cfg = MotorConfig()
    cmd = stand_command()
    assert cmd.kp[0] == cfg.kp and cmd.kd[0] == cfg.kd and cmd.kd[FR_WHEEL] == cfg.wheel_kd
    emu.apply(cmd)
    emu.step(400)  # 2 s
    assert emu.base_height > 0.3
    state = emu.state(emu.time)
    assert state.imu_acc[2] > 9.0  # upright: gravity along the body's z axis


def test_zero_gains_collapse():
    held, limp = Emulator(), Emulator()
    limp.apply(LowCmd.zero_torque())
    held.step(400)
    limp.step(400)
    assert limp.base_height < held.base_height - 0.1
    assert np.allclose(limp.state(0.0).joint_torque, 0.0)
    assert (limp.model.actuator_gainprm[:, GAIN_VMAX] == 0).all()  # no back-EMF braking either


def test_zero_gains_exert_nothing_even_past_the_no_load_speed():
    emu = Emulator(base_height=1.0)  # in the air
    emu.apply(LowCmd.zero_torque())
    emu.data.qvel[emu.model.joint("FR_wheel_joint").dofadr[0]] = 1.5 * robot.NO_LOAD_SPEED[FR_WHEEL]
    assert emu.state(0.0).joint_torque[FR_WHEEL] == 0.0


def test_state_is_in_sdk_order():
    emu = Emulator()
    m, d = emu.model, emu.data
    d.qpos[m.joint("FR_thigh_joint").qposadr[0]] = 1.234
    d.qvel[m.joint("FR_thigh_joint").dofadr[0]] = -0.5
    d.qpos[m.joint("RL_wheel_joint").qposadr[0]] = 0.75
    state = emu.state(0.0)
    assert state.joint_pos[1] == 1.234 and state.joint_vel[1] == -0.5 and state.joint_pos[15] == 0.75
    assert [m.actuator(i).name + "_joint" for i in range(m.nu)] == list(robot.JOINTS)  # torques too


def test_feed_forward_torque_moves_a_lifted_leg():
    runs = {}
    for tau in (0.0, 2.0):
        emu = Emulator(base_height=1.0)  # falls freely for ~0.35 s: no leg touches the ground
        cmd = LowCmd.zero_torque()
        cmd.tau[FR_THIGH] = tau
        emu.apply(cmd)
        emu.step(40)  # 0.2 s
        runs[tau] = emu.state(0.0)
    moved = runs[2.0].joint_pos - runs[0.0].joint_pos
    assert moved[FR_THIGH] > 0.1
    assert np.argmax(np.abs(moved[:12])) == FR_THIGH  # the limp calf and base only follow it
    assert runs[2.0].joint_torque[FR_THIGH] == pytest.approx(2.0)


def test_feed_forward_torque_is_clipped_to_the_peak():
    emu = Emulator(base_height=1.0)
    cmd = LowCmd.zero_torque()
    cmd.tau[:] = 1e3
    emu.apply(cmd)
    assert np.allclose(emu.state(0.0).joint_torque, robot.PEAK_TORQUE)


def test_velocity_and_position_terms_the_dcmotors_lack():
    emu = Emulator(base_height=1.0)
    cmd = LowCmd.zero_torque()
    cmd.dq[FR_WHEEL], cmd.kd[FR_WHEEL] = 5.0, 0.5  # wheel: velocity mode
    cmd.q[13], cmd.kp[13] = 1.0, 2.0  # FL wheel: position term only, via qfrc_applied
    cmd.dq[FL_THIGH], cmd.kd[FL_THIGH] = 1.0, 1.0  # leg: velocity target, via qfrc_applied
    emu.apply(cmd)
    emu.step(40)
    state = emu.state(0.0)
    assert state.joint_vel[FR_WHEEL] == pytest.approx(5.0, abs=0.5)
    assert state.joint_pos[13] > 0.3
    assert state.joint_vel[FL_THIGH] > 0.5


def test_imu_reads_specific_force_and_orientation():
    emu = Emulator()
    assert np.linalg.norm(emu.state(0.0).imu_acc) < 1.0  # starts 1-2 cm up: free fall reads ~0
    emu.step(400)
    state = emu.state(0.0)
    assert np.linalg.norm(state.imu_acc) == pytest.approx(9.81, abs=0.3)
    assert np.abs(state.imu_gyro).max() < 0.1
    assert state.imu_quat[0] > 0.98 and np.linalg.norm(state.imu_quat) == pytest.approx(1.0)


def test_calf_limit_follows_the_calf_angle():
    from mujica.motor import calf_factor
    import torch

    emu = Emulator()
    emu.step(20)
    q = emu.state(0.0).joint_pos[2]
    assert emu.model.actuator_forcerange[2, 1] == pytest.approx(
        robot.PEAK_TORQUE[2] * float(calf_factor(torch.tensor(q, dtype=torch.float64))), rel=1e-4)


def test_lying_start():
    emu = Emulator(lying=True)
    state = emu.state(0.0)
    assert emu.base_height < 0.15 and emu.time == 0.0
    assert (state.joint_pos[list(robot.CALF_IDS)] < -2.3).all()  # calves folded
    assert np.linalg.norm(state.imu_acc) == pytest.approx(9.81, abs=0.5)  # at rest
    assert np.allclose(state.joint_torque, 0.0)  # motors off


def test_apply_refuses_bad_commands():
    emu = Emulator()
    for bad in (dict(q=np.full(16, np.nan)), dict(kp=np.zeros(12)), dict(kd=-np.ones(16))):
        with pytest.raises(ValueError):
            emu.apply(LowCmd(**bad))


def test_local_link_steps_the_control_period():
    link = LocalLink()
    assert link.read() is not None and link.read().stamp == 0.0
    cmd = stand_command()
    link.write(cmd)
    cmd.kp[:] = 0.0  # the link keeps its own copy
    link.advance(0.02)
    assert link.emulator.time == pytest.approx(0.02)
    assert link.read().stamp == pytest.approx(0.02) and link.model.actuator_gainprm[0, 4] == 40.0
    assert link.data is link.emulator.data  # what a video recorder renders
    with pytest.raises(ValueError):
        link.advance(0.012)


def test_local_link_latency_delivers_states_late():
    now, late = LocalLink(), LocalLink(latency_steps=4)
    delivered = []
    for link in (now, late):
        link.write(stand_command())
    for _ in range(5):
        for link in (now, late):
            link.advance(0.02)
        delivered.append(now.read().joint_pos)
        assert late.read().stamp == now.read().stamp  # stamped on arrival
    # 4 steps late = one 20 ms period late
    assert np.array_equal(late.read().joint_pos, delivered[-2])
    assert not np.array_equal(late.read().joint_pos, delivered[-1])


def test_local_link_goes_stale_after_drop():
    link = LocalLink(drop_after=0.1)
    for _ in range(10):
        link.advance(0.02)
    state = link.read()
    assert link.now() == pytest.approx(0.2)
    assert state.stamp == pytest.approx(0.1)  # the last state delivered, ageing
    assert not np.array_equal(state.joint_pos, link.emulator.state(0.0).joint_pos)


def test_stands_on_a_terrain_model():
    from mujica.sim.scene import build_model
    from mujica.terrain import HeightMap

    flat = HeightMap(np.zeros((41, 41)), 0.1, origin=(-2.0, -2.0))  # 4 m x 4 m around the robot
    emu = Emulator(build_model(flat))
    emu.step(200)
    assert emu.base_height > 0.3 and "ground" in [emu.model.geom(i).name for i in range(emu.model.ngeom)]


def test_state_does_not_change_the_trajectory():
    plain, read = Emulator(), Emulator()
    for _ in range(100):
        plain.step()
        read.step()
        read.state(0.0)
    assert np.array_equal(plain.data.qpos, read.data.qpos)
