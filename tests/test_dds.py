"""Unitree SDK2's DDS link: the message types, the CRC, and an emulated Go2-W served over loopback DDS
(in this process, and as `python -m mujica.deploy.dds` in another). Skipped without cyclonedds."""

from __future__ import annotations

import dataclasses
import os
import re
import time

import numpy as np
import pytest

try:
    from mujica.deploy import dds
except ImportError as err:  # mujica.deploy.dds raises one ImportError naming the missing package
    pytest.skip(f"DDS unavailable: {err}", allow_module_level=True)

from mujica import robot  # noqa: E402
from mujica.deploy.emulator import Emulator, stand_command  # noqa: E402
from mujica.deploy.types import LowCmd, LowState  # noqa: E402
from conftest import EmulatorProcess  # noqa: E402

DOMAIN = 100 + os.getpid() % 100  # away from the robot's domain 0 and from other test runs


def _loopback_reason() -> str | None:
    """None when one LowCmd_ goes through DDS on loopback here, else why not."""
    try:
        dp = dds.participant(DOMAIN, "lo")
        topic = dds.Topic(dp, "mujica/probe", dds.LowCmd_)
        reader, writer = dds.DataReader(dp, topic), dds.DataWriter(dp, topic)
        end = time.monotonic() + 5.0
        while time.monotonic() < end:
            writer.write(dds.low_cmd_message(LowCmd()))
            if reader.take(N=1):
                return None
            time.sleep(0.05)
        return "DDS unavailable: no sample came back on loopback within 5 s"
    except Exception as err:  # the exact error is the reason
        return f"DDS unavailable on loopback: {err!r}"


@pytest.fixture(scope="module")
def loopback():
    reason = _loopback_reason()
    if reason:
        pytest.skip(reason)


# --- types and CRC (no network) ---------------------------------------------------------------------------
# Field lists of unitree_go::msg::dds_ (unitree_sdk2 IDL), in order.
UNITREE_FIELDS = {
    "MotorCmd_": "mode q dq tau kp kd reserve",
    "BmsCmd_": "off reserve",
    "LowCmd_": "head level_flag frame_reserve sn version bandwidth motor_cmd bms_cmd wireless_remote led fan gpio "
               "reserve crc",
    "IMUState_": "quaternion gyroscope accelerometer rpy temperature",
    "MotorState_": "mode q dq ddq tau_est q_raw dq_raw ddq_raw temperature lost reserve",
    "BmsState_": "version_high version_low status soc current cycle bq_ntc mcu_ntc cell_vol",
    "LowState_": "head level_flag frame_reserve sn version bandwidth imu_state motor_state bms_state foot_force "
                 "foot_force_est tick wireless_remote bit_flag adc_reel temperature_ntc1 temperature_ntc2 power_v "
                 "power_a fan_frequency reserve crc",
}


def test_message_types_are_unitrees():
    for name, fields in UNITREE_FIELDS.items():
        cls = getattr(dds, name)
        assert cls.__idl_typename__ == f"unitree_go.msg.dds_.{name}"
        assert [f.name for f in dataclasses.fields(cls)] == fields.split()
    assert dds.LOWCMD_TOPIC == "rt/lowcmd" and dds.LOWSTATE_TOPIC == "rt/lowstate"
    msg = dds.low_cmd_message(LowCmd())
    assert len(msg.motor_cmd) == 20 and len(msg.wireless_remote) == 40 and len(msg.led) == 12
    assert len(dds.pack(msg)) == 812 and len(dds.pack(dds.low_state_message(LowState(0.0), 0))) == 1180


def _documented_crc(words: list[int]) -> int:
    """Unitree's CRC as documented, bit by bit: per 32-bit word, most significant bit first."""
    crc = 0xFFFFFFFF
    for word in words:
        for bit in range(31, -1, -1):
            top = crc & 0x80000000
            crc = (crc << 1) & 0xFFFFFFFF
            if top:
                crc ^= 0x04C11DB7
            if (word >> bit) & 1:
                crc ^= 0x04C11DB7
    return crc


def test_crc_of_known_messages():
    assert dds.crc32_mpeg2(b"123456789") == 0x0376E6E7  # the CRC-32/MPEG-2 catalogue check value
    zero, stand = dds.low_cmd_message(LowCmd.zero_torque()), dds.low_cmd_message(stand_command())
    # reference values: equal to crc32_core of Unitree's own libcrc (unitree_sdk2_python) on these bytes
    assert zero.crc == 930195770 and stand.crc == 470318261
    state = dds.low_state_message(LowState(0.0, joint_pos=np.arange(16) * 0.1, imu_acc=np.array([0, 0, 9.81])), 1234)
    assert state.crc == 1999818503
    words = np.frombuffer(dds.pack(stand)[:-4], dtype="<u4").tolist()
    assert _documented_crc(words) == stand.crc
    stand.motor_cmd[3].kp += 1.0
    assert dds.crc32(stand) != stand.crc  # one field changed: the robot would drop it


def test_messages_carry_lowcmd_and_lowstate():
    cmd = stand_command()
    cmd.tau[5], cmd.dq[12] = 1.5, -3.0
    back = dds.low_cmd_from_message(dds.LowCmd_.deserialize(dds.low_cmd_message(cmd).serialize()))
    for name in ("q", "dq", "kp", "kd", "tau"):
        assert np.allclose(getattr(back, name), getattr(cmd, name), atol=1e-6), name
    off = dds.low_cmd_message(cmd)
    off.motor_cmd[0].mode = dds.MODE_OFF
    assert dds.low_cmd_from_message(off).kp[0] == 0.0  # a motor not in servo mode is off
    state = Emulator().state(0.0)
    got = dds.low_state_from_message(dds.LowState_.deserialize(dds.low_state_message(state, 7).serialize()), 3.0)
    assert got.stamp == 3.0
    for name in ("joint_pos", "joint_vel", "joint_torque", "imu_quat", "imu_gyro", "imu_acc"):
        assert np.allclose(getattr(got, name), getattr(state, name), atol=1e-5), name


# --- on loopback -------------------------------------------------------------------------------------------------
def _stand_up(link, seconds: float, ramp_s: float = 0.5) -> list[float]:
    """Leg targets from the angles read to the stand pose over ramp_s, then held; kp 70 / kd 5 as in
    Unitree's Go2-W stand-up example (the training's kp 40 leaves the rear calves on the ground from lying).
    Returns the stamps read, one per 20 ms."""
    q0 = link.read().joint_pos.copy()
    cmd = stand_command()
    cmd.kp[: robot.NUM_LEG_JOINTS], cmd.kd[: robot.NUM_LEG_JOINTS] = 70.0, 5.0
    target, stamps, start = cmd.q.copy(), [], time.monotonic()
    while (elapsed := time.monotonic() - start) < seconds:
        a = min(elapsed / ramp_s, 1.0)
        cmd.q[: robot.NUM_LEG_JOINTS] = ((1 - a) * q0 + a * target)[: robot.NUM_LEG_JOINTS]
        link.write(cmd)
        time.sleep(0.02)
        stamps.append(link.read().stamp)
    return stamps


def _first_state(link, timeout: float):
    end = time.monotonic() + timeout
    while link.read() is None:
        if time.monotonic() > end:
            raise AssertionError(f"no rt/lowstate within {timeout} s")
        time.sleep(0.01)
    return link.read()


def test_server_and_link_in_one_process(loopback):
    server = dds.DdsEmulatorServer(Emulator(lying=True), domain_id=DOMAIN).start()
    link = dds.DdsLink(domain_id=DOMAIN)
    try:
        lying = _first_state(link, 5.0)
        assert server.emulator.base_height < 0.15 and lying.joint_pos[2] < -2.3
        n0, t0 = link.received, time.monotonic()
        stamps = _stand_up(link, 1.2)
        rate = (link.received - n0) / (time.monotonic() - t0)
        standing = link.read()
    finally:
        link.close()
        server.stop()
    assert server.error is None and server.crc_errors == 0 and server.commands > 30
    assert server.emulator.base_height > 0.3  # the commands reached the emulator: it stood up
    assert np.abs(standing.joint_pos[:12] - np.array(robot.DEFAULT_JOINT_POS[:12])).max() < 0.3
    assert standing.imu_acc[2] > 9.0
    assert np.all(np.diff(stamps) >= 0) and stamps[-1] > stamps[0]
    assert rate > 200.0, f"{rate:.0f} states/s"


def test_server_in_another_process(loopback):
    with EmulatorProcess(DOMAIN + 1, seconds=20) as server:
        link = dds.DdsLink(domain_id=DOMAIN + 1, check_crc=True)
        try:
            _first_state(link, 15.0)
            n0, t0, tick0 = link.received, time.monotonic(), link.last_tick()
            stamps = _stand_up(link, 1.2)
            rate = (link.received - n0) / (time.monotonic() - t0)
            bad = dds.low_cmd_message(LowCmd.zero_torque())
            bad.crc ^= 1  # must be dropped: the robot stays up
            link.publish(bad)
            time.sleep(0.2)
            tick1 = link.last_tick()
        finally:
            link.close()
    out = server.output
    summary = re.search(r"(\d+) CRC errors, \d+ slips, base at ([\d.]+) m", out)
    assert summary, out
    assert int(summary.group(1)) == 1 and float(summary.group(2)) > 0.3, out
    assert link.rejected == 0 and tick1 > tick0 and np.all(np.diff(stamps) >= 0)
    assert rate > 200.0, f"{rate:.0f} states/s"
