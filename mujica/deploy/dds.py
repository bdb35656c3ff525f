"""Unitree SDK2's low-level DDS link to a Go2-W, and the emulator served over it.

The message types are Unitree's `unitree_go::msg::dds_` Go2 low-level types written as cyclonedds IDL
dataclasses: the same type names, field names, field order and array sizes, hence the same wire format
and type matching as unitree_sdk2 / unitree_sdk2_python on the robot. Topics: "rt/lowcmd" (to the
robot) and "rt/lowstate" (from it, 500 Hz). Motor slots 0..15 are the SDK order of mujica.robot.JOINTS;
slots 16..19 are unused on a Go2-W.

CRC: the robot drops a LowCmd whose `crc` does not match. Unitree's algorithm: lay the message out as
its C struct (little-endian, natural alignment: 812 bytes for LowCmd_, 1180 for LowState_), read it
as little-endian uint32 words, leave out the last word (the crc field itself), and run CRC-32 with
polynomial 0x04C11DB7, initial value 0xFFFFFFFF, no reflection and no final XOR over the words, most
significant bit first: CRC-32/MPEG-2 over each word's bytes taken from the most significant one.
Verified against the catalogue check value of CRC-32/MPEG-2 (0x0376E6E7 for "123456789") and, during
development, against crc32_core of Unitree's own libcrc (unitree_sdk2_python) on two LowCmd_ and one
LowState_: tests/test_dds.py holds those reference values.

`DdsLink` is the deploy side (subscribes rt/lowstate, publishes rt/lowcmd); `DdsEmulatorServer` the
robot side (an Emulator stepped in real time, rt/lowcmd in, rt/lowstate out at 500 Hz, in its own
thread). `python -m mujica.deploy.dds` runs a server: a simulated robot on loopback for the deploy loop.
"""

# No `from __future__ import annotations` here: cyclonedds reads the IDL classes' annotations as types,
# and would take the strings it makes for module paths.
import argparse
import dataclasses
import math
import os
import signal
import socket
import struct
import sys
import threading
import time
import zlib

import numpy as np

try:
    import cyclonedds.idl as idl
    import cyclonedds.idl.annotations as annotate
    import cyclonedds.idl.types as types
    from cyclonedds.core import (DDSException, GuardCondition, InstanceState, ReadCondition, SampleState, ViewState,
                                 WaitSet)
    from cyclonedds.domain import Domain, DomainParticipant
    from cyclonedds.pub import DataWriter
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic
except ImportError as err:  # one clear line instead of a traceback deep in an import
    raise ImportError("mujica.deploy.dds needs the 'cyclonedds' package: pip install cyclonedds") from err

from mujica import robot
from mujica.config import ConfigError
from mujica.deploy.emulator import Emulator
from mujica.deploy.types import LowCmd, LowState

LOWCMD_TOPIC, LOWSTATE_TOPIC = "rt/lowcmd", "rt/lowstate"
NUM_MOTOR_SLOTS = 20
N = robot.NUM_JOINTS
# Unitree's constants: the low-level header and level, "no position / velocity target" markers
HEAD = (0xFE, 0xEF)
LOWLEVEL = 0xFF
MODE_SERVO, MODE_OFF = 0x01, 0x00
POS_STOP_F, VEL_STOP_F = 2.146e9, 16000.0
STATE_RATE_HZ = 500.0
MAX_DOMAIN_ID = 232  # the DDS standard's port mapping: domain ids 0-232


# --- Unitree's message types (unitree_go::msg::dds_) -------------------------------------------------
@dataclasses.dataclass
@annotate.final
@annotate.autoid("sequential")
class MotorCmd_(idl.IdlStruct, typename="unitree_go.msg.dds_.MotorCmd_"):
    mode: types.uint8
    q: types.float32
    dq: types.float32
    tau: types.float32
    kp: types.float32
    kd: types.float32
    reserve: types.array[types.uint32, 3]


@dataclasses.dataclass
@annotate.final
@annotate.autoid("sequential")
class BmsCmd_(idl.IdlStruct, typename="unitree_go.msg.dds_.BmsCmd_"):
    off: types.uint8
    reserve: types.array[types.uint8, 3]


@dataclasses.dataclass
@annotate.final
@annotate.autoid("sequential")
class LowCmd_(idl.IdlStruct, typename="unitree_go.msg.dds_.LowCmd_"):
    head: types.array[types.uint8, 2]
    level_flag: types.uint8
    frame_reserve: types.uint8
    sn: types.array[types.uint32, 2]
    version: types.array[types.uint32, 2]
    bandwidth: types.uint16
    motor_cmd: types.array[MotorCmd_, NUM_MOTOR_SLOTS]
    bms_cmd: BmsCmd_
    wireless_remote: types.array[types.uint8, 40]
    led: types.array[types.uint8, 12]
    fan: types.array[types.uint8, 2]
    gpio: types.uint8
    reserve: types.uint32
    crc: types.uint32


@dataclasses.dataclass
@annotate.final
@annotate.autoid("sequential")
class IMUState_(idl.IdlStruct, typename="unitree_go.msg.dds_.IMUState_"):
    quaternion: types.array[types.float32, 4]  # w, x, y, z
    gyroscope: types.array[types.float32, 3]
    accelerometer: types.array[types.float32, 3]
    rpy: types.array[types.float32, 3]
    temperature: types.uint8


@dataclasses.dataclass
@annotate.final
@annotate.autoid("sequential")
class MotorState_(idl.IdlStruct, typename="unitree_go.msg.dds_.MotorState_"):
    mode: types.uint8
    q: types.float32
    dq: types.float32
    ddq: types.float32
    tau_est: types.float32
    q_raw: types.float32
    dq_raw: types.float32
    ddq_raw: types.float32
    temperature: types.uint8
    lost: types.uint32
    reserve: types.array[types.uint32, 2]


@dataclasses.dataclass
@annotate.final
@annotate.autoid("sequential")
class BmsState_(idl.IdlStruct, typename="unitree_go.msg.dds_.BmsState_"):
    version_high: types.uint8
    version_low: types.uint8
    status: types.uint8
    soc: types.uint8
    current: types.int32
    cycle: types.uint16
    bq_ntc: types.array[types.uint8, 2]
    mcu_ntc: types.array[types.uint8, 2]
    cell_vol: types.array[types.uint16, 15]


@dataclasses.dataclass
@annotate.final
@annotate.autoid("sequential")
class LowState_(idl.IdlStruct, typename="unitree_go.msg.dds_.LowState_"):
    head: types.array[types.uint8, 2]
    level_flag: types.uint8
    frame_reserve: types.uint8
    sn: types.array[types.uint32, 2]
    version: types.array[types.uint32, 2]
    bandwidth: types.uint16
    imu_state: IMUState_
    motor_state: types.array[MotorState_, NUM_MOTOR_SLOTS]
    bms_state: BmsState_
    foot_force: types.array[types.int16, 4]
    foot_force_est: types.array[types.int16, 4]
    tick: types.uint32
    wireless_remote: types.array[types.uint8, 40]
    bit_flag: types.uint8
    adc_reel: types.float32
    temperature_ntc1: types.uint8
    temperature_ntc2: types.uint8
    power_v: types.float32
    power_a: types.float32
    fan_frequency: types.array[types.uint16, 4]
    reserve: types.uint32
    crc: types.uint32


# --- CRC -----------------------------------------------------------------------------------------------
# The C structs' layouts, little-endian with explicit padding ("x"): written from the field lists above.
_HEADER = "2BBB2I2IH2x"  # head, level_flag, frame_reserve, sn, version, bandwidth (+2 to align the next u32)
_LOWCMD = struct.Struct("<" + _HEADER + "B3x5f3I" * NUM_MOTOR_SLOTS + "B3B" + "40B12B2BBx" + "II")
_LOWSTATE = struct.Struct(
    "<" + _HEADER + "4f3f3f3fB3x" + "B3x7fB3xI2I" * NUM_MOTOR_SLOTS + "4BiH2B2B15H"
    + "4h4hI40BB3xfBB2xff4HII"
)
assert _LOWCMD.size == 812 and _LOWSTATE.size == 1180  # Unitree's sizes of the two C structs
_REVERSED_BITS = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))


def crc32_mpeg2(data: bytes) -> int:
    """CRC-32/MPEG-2 (poly 0x04C11DB7, init 0xFFFFFFFF, not reflected, no final XOR) of `data`.

    zlib's CRC-32 is the reflected variant of the same polynomial: fed bit-reversed bytes, its register
    is the bit reversal of this one's, and it XORs the result with 0xFFFFFFFF; both are undone here."""
    reflected = zlib.crc32(data.translate(_REVERSED_BITS)) ^ 0xFFFFFFFF
    return int(f"{reflected:032b}"[::-1], 2)


def _valid(samples: list) -> list:
    """The samples that carry data: a writer going away arrives as an InvalidSample (state change only)."""
    return [s for s in samples if s.sample_info.valid_data]


def _header_values(msg) -> list:
    return [*msg.head, msg.level_flag, msg.frame_reserve, *msg.sn, *msg.version, msg.bandwidth]


def pack(msg: LowCmd_ | LowState_) -> bytes:
    """The message as Unitree's C struct (the bytes its CRC covers, and the crc field last)."""
    v = _header_values(msg)
    if isinstance(msg, LowCmd_):
        for m in msg.motor_cmd:
            v += [m.mode, m.q, m.dq, m.tau, m.kp, m.kd, *m.reserve]
        v += [msg.bms_cmd.off, *msg.bms_cmd.reserve, *msg.wireless_remote, *msg.led, *msg.fan, msg.gpio,
              msg.reserve, msg.crc]
        return _LOWCMD.pack(*v)
    imu = msg.imu_state
    v += [*imu.quaternion, *imu.gyroscope, *imu.accelerometer, *imu.rpy, imu.temperature]
    for m in msg.motor_state:
        v += [m.mode, m.q, m.dq, m.ddq, m.tau_est, m.q_raw, m.dq_raw, m.ddq_raw, m.temperature, m.lost, *m.reserve]
    b = msg.bms_state
    v += [b.version_high, b.version_low, b.status, b.soc, b.current, b.cycle, *b.bq_ntc, *b.mcu_ntc, *b.cell_vol]
    v += [*msg.foot_force, *msg.foot_force_est, msg.tick, *msg.wireless_remote, msg.bit_flag, msg.adc_reel,
          msg.temperature_ntc1, msg.temperature_ntc2, msg.power_v, msg.power_a, *msg.fan_frequency,
          msg.reserve, msg.crc]
    return _LOWSTATE.pack(*v)


def crc32(msg: LowCmd_ | LowState_) -> int:
    """Unitree's CRC of a LowCmd_ or LowState_ (the module docstring gives the algorithm)."""
    packed = pack(msg)
    words = np.frombuffer(packed[:-4], dtype="<u4")  # every word but the crc field
    return crc32_mpeg2(words.astype(">u4").tobytes())  # each word most significant byte first


# --- messages <-> mujica's LowCmd / LowState --------------------------------------------------------------
def _motor_cmd(mode=MODE_SERVO, q=POS_STOP_F, dq=VEL_STOP_F, tau=0.0, kp=0.0, kd=0.0) -> MotorCmd_:
    return MotorCmd_(mode=mode, q=float(q), dq=float(dq), tau=float(tau), kp=float(kp), kd=float(kd), reserve=[0, 0, 0])


def low_cmd_message(cmd: LowCmd) -> LowCmd_:
    """A LowCmd_ for the robot, crc set. Unused slots 16..19 are what Unitree's examples send: servo mode,
    the no-target markers and zero gains."""
    motors = [_motor_cmd(MODE_SERVO, cmd.q[i], cmd.dq[i], cmd.tau[i], cmd.kp[i], cmd.kd[i]) for i in range(N)]
    motors += [_motor_cmd() for _ in range(NUM_MOTOR_SLOTS - N)]
    msg = LowCmd_(
        head=list(HEAD), level_flag=LOWLEVEL, frame_reserve=0, sn=[0, 0], version=[0, 0], bandwidth=0,
        motor_cmd=motors, bms_cmd=BmsCmd_(off=0, reserve=[0, 0, 0]), wireless_remote=[0] * 40, led=[0] * 12,
        fan=[0, 0], gpio=0, reserve=0, crc=0,
    )
    msg.crc = crc32(msg)
    return msg


def low_cmd_from_message(msg: LowCmd_) -> LowCmd:
    """What the robot does with a LowCmd_: a motor in any mode but servo is off (no gains, no torque)."""
    m = msg.motor_cmd[:N]
    on = np.array([c.mode == MODE_SERVO for c in m])

    def field(name):
        return np.where(on, np.array([getattr(c, name) for c in m], dtype=np.float64), 0.0)

    return LowCmd(q=field("q"), dq=field("dq"), kp=field("kp"), kd=field("kd"), tau=field("tau"))


def _rpy(quat: np.ndarray) -> list[float]:
    """Roll, pitch, yaw (ZYX) of a w, x, y, z quaternion: the IMU's rpy field."""
    w, x, y, z = quat
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return [roll, pitch, yaw]


def low_state_message(state: LowState, tick: int) -> LowState_:
    """A LowState_ as the robot publishes it (tick in ms), crc set."""
    motors = [
        MotorState_(mode=MODE_SERVO, q=float(state.joint_pos[i]), dq=float(state.joint_vel[i]), ddq=0.0,
                    tau_est=float(state.joint_torque[i]), q_raw=float(state.joint_pos[i]),
                    dq_raw=float(state.joint_vel[i]), ddq_raw=0.0, temperature=0, lost=0, reserve=[0, 0])
        for i in range(N)
    ]
    motors += [MotorState_(mode=0, q=0.0, dq=0.0, ddq=0.0, tau_est=0.0, q_raw=0.0, dq_raw=0.0, ddq_raw=0.0,
                           temperature=0, lost=0, reserve=[0, 0]) for _ in range(NUM_MOTOR_SLOTS - N)]
    quat = np.asarray(state.imu_quat, dtype=np.float64)
    imu = IMUState_(quaternion=[float(v) for v in quat], gyroscope=[float(v) for v in state.imu_gyro],
                    accelerometer=[float(v) for v in state.imu_acc], rpy=_rpy(quat), temperature=0)
    bms = BmsState_(version_high=0, version_low=0, status=0, soc=100, current=0, cycle=0, bq_ntc=[0, 0],
                    mcu_ntc=[0, 0], cell_vol=[0] * 15)
    msg = LowState_(
        head=list(HEAD), level_flag=0, frame_reserve=0, sn=[0, 0], version=[0, 0], bandwidth=0, imu_state=imu,
        motor_state=motors, bms_state=bms, foot_force=[0] * 4, foot_force_est=[0] * 4, tick=tick & 0xFFFFFFFF,
        wireless_remote=[0] * 40, bit_flag=0, adc_reel=0.0, temperature_ntc1=0, temperature_ntc2=0, power_v=0.0,
        power_a=0.0, fan_frequency=[0] * 4, reserve=0, crc=0,
    )
    msg.crc = crc32(msg)
    return msg


def low_state_from_message(msg: LowState_, stamp: float) -> LowState:
    m = msg.motor_state[:N]
    imu = msg.imu_state
    return LowState(
        stamp=stamp,
        joint_pos=np.array([s.q for s in m], dtype=np.float64),
        joint_vel=np.array([s.dq for s in m], dtype=np.float64),
        joint_torque=np.array([s.tau_est for s in m], dtype=np.float64),
        imu_quat=np.array(imu.quaternion, dtype=np.float64),
        imu_gyro=np.array(imu.gyroscope, dtype=np.float64),
        imu_acc=np.array(imu.accelerometer, dtype=np.float64),
    )


# --- transport -----------------------------------------------------------------------------------------------
_domains: dict[int, tuple[Domain, str]] = {}
_domains_lock = threading.Lock()


def _config(interface: str) -> str:
    return ("<CycloneDDS><Domain Id=\"any\"><General><Interfaces>"
            f"<NetworkInterface name=\"{interface}\" priority=\"default\" multicast=\"default\"/>"
            "</Interfaces></General></Domain></CycloneDDS>")


def participant(domain_id: int, interface: str) -> DomainParticipant:
    """A participant in `domain_id` on network interface `interface`. A domain's configuration is
    fixed for the process on first use, so a second interface for the same domain id is refused.
    An interface this machine lacks, a domain id outside 0-232 or a domain DDS cannot join: ConfigError."""
    names = [name for _, name in socket.if_nameindex()]
    if interface not in names:
        raise ConfigError(f"--interface {interface!r}: no such network interface here ({', '.join(names)})")
    if not 0 <= domain_id <= MAX_DOMAIN_ID:
        raise ConfigError(f"--domain {domain_id}: a DDS domain id is 0-{MAX_DOMAIN_ID}")
    with _domains_lock:
        if domain_id not in _domains:
            try:
                _domains[domain_id] = (Domain(domain_id, _config(interface)), interface)
            except DDSException as err:
                raise ConfigError(f"DDS cannot join domain {domain_id} on interface {interface!r}: {err}") from None
        elif _domains[domain_id][1] != interface:
            raise ValueError(f"DDS domain {domain_id} already runs on interface {_domains[domain_id][1]!r} "
                             f"in this process, not {interface!r}")
    return DomainParticipant(domain_id)


class _Receiver:
    """Keeps the newest sample of one reader, stamped with time.monotonic() when it arrived, from a
    thread that blocks in a WaitSet (ctypes releases the GIL there)."""

    def __init__(self, dp: DomainParticipant, reader: DataReader, accept=None):
        self._reader = reader
        self._accept = accept
        self._condition = ReadCondition(reader, SampleState.Any | ViewState.Any | InstanceState.Any)
        self._wake = GuardCondition(dp)
        self._waitset = WaitSet(dp)
        self._waitset.attach(self._condition)
        self._waitset.attach(self._wake)
        self._lock = threading.Lock()
        self._stop = False
        self.latest = None  # (sample, stamp, count)
        self.received = 0
        self.rejected = 0
        self._thread = threading.Thread(target=self._run, name="dds-receive", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop:
            self._waitset.wait(100_000_000)  # ns: wakes for data, close, or to re-check the stop flag
            samples = _valid(self._reader.take(N=64))
            if not samples:
                continue
            stamp = time.monotonic()
            good = [s for s in samples if self._accept is None or self._accept(s)]
            with self._lock:
                self.rejected += len(samples) - len(good)
                if good:
                    self.received += len(good)
                    self.latest = (good[-1], stamp, self.received)

    def newest(self):
        with self._lock:
            return self.latest

    def close(self) -> None:
        if self._wake is None:
            return  # closed already
        self._stop = True
        self._wake.set(True)
        self._thread.join(timeout=2.0)
        if not self._thread.is_alive():  # dropping the last references deletes the DDS entities
            self._waitset = self._condition = self._wake = self._reader = None


class DdsLink:
    """`RobotInterface` over Unitree's DDS topics: the deploy loop's side of a real Go2-W (or of a
    DdsEmulatorServer). read() returns the newest rt/lowstate, stamped on arrival; write() publishes
    one rt/lowcmd with its CRC. check_crc: drop states whose CRC does not match (counted in `rejected`).
    """

    def __init__(self, domain_id: int = 0, interface: str = "lo", check_crc: bool = False):
        self._dp = participant(domain_id, interface)
        self._writer = DataWriter(self._dp, Topic(self._dp, LOWCMD_TOPIC, LowCmd_))
        reader = DataReader(self._dp, Topic(self._dp, LOWSTATE_TOPIC, LowState_))
        self._receiver = _Receiver(self._dp, reader, (lambda s: crc32(s) == s.crc) if check_crc else None)
        self._cache: tuple[int, LowState] | None = None

    @property
    def received(self) -> int:
        """States taken from the reader so far (the reader keeps only the newest: one overwritten before
        the receive thread ran is not counted)."""
        return self._receiver.received

    @property
    def rejected(self) -> int:
        return self._receiver.rejected

    def last_tick(self) -> int | None:
        """The robot's tick (ms) of the newest state."""
        newest = self._receiver.newest()
        return None if newest is None else int(newest[0].tick)

    def read(self) -> LowState | None:
        newest = self._receiver.newest()
        if newest is None:
            return None
        msg, stamp, count = newest
        if self._cache is None or self._cache[0] != count:  # convert each sample once
            self._cache = (count, low_state_from_message(msg, stamp))
        return self._cache[1]

    def write(self, cmd: LowCmd) -> None:
        self.publish(low_cmd_message(cmd))

    def publish(self, msg: LowCmd_) -> None:
        """Publish a LowCmd_ as it is, crc included (e.g. one with other header fields, or a bad crc)."""
        self._writer.write(msg)

    def close(self) -> None:
        self._receiver.close()
        self._writer = None
        self._dp = None


class DdsEmulatorServer:
    """The robot's side on DDS: an Emulator stepped in real time, commands from rt/lowcmd (CRC checked,
    the newest applied before each physics step, mismatches counted in `crc_errors` and dropped, ones
    Emulator.apply refuses counted in `refused`),
    states on rt/lowstate at `rate_hz` (500 Hz like the Go2-W; between physics steps the state
    repeats, as the physics runs at 200 Hz). start() runs it in its own thread; stop() ends it.
    """

    MAX_CATCH_UP = 10  # physics steps per tick at most: a stalled host slips time instead of racing

    def __init__(self, emulator: Emulator | None = None, domain_id: int = 0, interface: str = "lo",
                 rate_hz: float = STATE_RATE_HZ):
        self.emulator = emulator or Emulator(lying=True)
        self.rate_hz = rate_hz
        self._dp = participant(domain_id, interface)
        self._writer = DataWriter(self._dp, Topic(self._dp, LOWSTATE_TOPIC, LowState_))
        self._reader = DataReader(self._dp, Topic(self._dp, LOWCMD_TOPIC, LowCmd_))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.published = 0
        self.commands = 0
        self.crc_errors = 0
        self.refused = 0  # commands the emulator refused (see Emulator.apply)
        self.slips = 0  # ticks on which the physics fell more than MAX_CATCH_UP steps behind real time
        self.error: BaseException | None = None

    def start(self) -> "DdsEmulatorServer":
        self._thread = threading.Thread(target=self._run_guarded, name="dds-emulator", daemon=True)
        self._thread.start()
        return self

    def _run_guarded(self) -> None:
        try:
            self._run()
        except BaseException as err:  # kept for the owner: a dead robot must not look like a silent one
            self.error = err
            raise

    def _run(self) -> None:
        emu, dt, period = self.emulator, self.emulator.dt, 1.0 / self.rate_hz
        start = time.monotonic()  # real time that physics step 0 stands for (moves on a slip)
        first, steps, state, next_tick = start, 0, None, start
        while not self._stop.is_set():
            now = time.monotonic()
            newest = None
            for msg in _valid(self._reader.take(N=64)):
                if crc32(msg) == msg.crc:
                    newest = msg
                else:
                    self.crc_errors += 1
            if newest is not None:
                try:
                    emu.apply(low_cmd_from_message(newest))
                    self.commands += 1
                except ValueError:  # non-finite numbers or negative gains: the previous command holds
                    self.refused += 1
            due = int((now - start) / dt) - steps
            if due > self.MAX_CATCH_UP:
                self.slips += 1
                start += (due - self.MAX_CATCH_UP) * dt
                due = self.MAX_CATCH_UP
            if due > 0:
                emu.step(due)
                steps += due
            if due > 0 or state is None:
                state = emu.state(now)
            self._writer.write(low_state_message(state, int((now - first) * 1e3)))
            self.published += 1
            next_tick += period
            pause = next_tick - time.monotonic()
            if pause > 0:
                time.sleep(pause)
            elif pause < -period:  # late by more than a tick: start counting again from now
                next_tick = time.monotonic()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            if not self._thread.is_alive():  # leave the DDS domain: no reader or writer left behind
                self._reader = self._writer = self._dp = None

    close = stop

    def __enter__(self) -> "DdsEmulatorServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> None:
    """Serve an emulated Go2-W on DDS until interrupted (or for --seconds)."""
    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("--domain", type=int, default=0)
    p.add_argument("--interface", default="lo")
    p.add_argument("--standing", action="store_true", help="start standing (default: lying, motors off)")
    p.add_argument("--seconds", type=float, default=None)
    a = p.parse_args(argv)
    # Ctrl-C or a kill ends the loop and prints the summary, even where the parent left SIGINT ignored
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        server = DdsEmulatorServer(Emulator(lying=not a.standing), a.domain, a.interface).start()
    except ConfigError as err:  # a missing interface, a domain DDS cannot join: one line
        raise SystemExit(f"python -m mujica.deploy.dds: {err}") from None
    print(f"emulated Go2-W on DDS domain {a.domain}, interface {a.interface}", flush=True)
    try:
        end = None if a.seconds is None else time.monotonic() + a.seconds
        while end is None or time.monotonic() < end:
            time.sleep(0.1)
            if server.error is not None:
                raise SystemExit(f"server failed: {server.error!r}")
    except KeyboardInterrupt:
        pass
    finally:
        # the summary first: stopping the DDS thread can stall for seconds on a cold start
        print(f"published {server.published} states, applied {server.commands} commands, "
              f"{server.crc_errors} CRC errors, {server.slips} slips, base at {server.emulator.base_height:.3f} m, "
              f"x {server.emulator.data.qpos[0]:.3f} m",
              flush=True)
        server.stop()


if __name__ == "__main__":
    main()
    # the summary is out; skip the interpreter's teardown of DDS entities, which can stall for seconds
    sys.stdout.flush()
    os._exit(0)
