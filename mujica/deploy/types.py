"""What the deploy loop and a robot exchange, in the Unitree SDK's joint order (mujica.robot.JOINTS):
legs FR, FL, RR, RL x (hip, thigh, calf), then the wheels FR, FL, RR, RL.

`LowState` and `LowCmd` carry the fields of Unitree SDK2's LowState / LowCmd the Go2-W uses; a
`RobotInterface` is anything that reads the one and writes the other: the MuJoCo emulator on a local
transport, or the DDS bridge to the real robot (or to the emulator over loopback DDS).
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np

from mujica import robot

N = robot.NUM_JOINTS


def _zeros() -> np.ndarray:
    return np.zeros(N, dtype=np.float64)


@dataclasses.dataclass
class LowState:
    """One reading of the robot (SDK2 LowState): joints and IMU."""

    stamp: float  # s, the receiver's monotonic clock when it arrived (time.monotonic())
    joint_pos: np.ndarray = dataclasses.field(default_factory=_zeros)  # (16,) rad
    joint_vel: np.ndarray = dataclasses.field(default_factory=_zeros)  # (16,) rad/s
    joint_torque: np.ndarray = dataclasses.field(default_factory=_zeros)  # (16,) N*m, estimated by the motors
    imu_quat: np.ndarray = dataclasses.field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))  # (4,) w, x, y, z
    imu_gyro: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))  # (3,) rad/s, body frame
    imu_acc: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))  # (3,) m/s^2, body frame


@dataclasses.dataclass
class LowCmd:
    """One command to every motor (SDK2 LowCmd's motor_cmd): tau = kp (q - q_m) + kd (dq - dq_m) + tau_ff."""

    q: np.ndarray = dataclasses.field(default_factory=_zeros)  # (16,) rad, position targets
    dq: np.ndarray = dataclasses.field(default_factory=_zeros)  # (16,) rad/s, velocity targets
    kp: np.ndarray = dataclasses.field(default_factory=_zeros)  # (16,) N*m/rad
    kd: np.ndarray = dataclasses.field(default_factory=_zeros)  # (16,) N*m*s/rad
    tau: np.ndarray = dataclasses.field(default_factory=_zeros)  # (16,) N*m, feed-forward

    @staticmethod
    def zero_torque() -> "LowCmd":
        """All gains and torques zero: the motors exert nothing."""
        return LowCmd()


class RobotInterface(Protocol):
    def read(self) -> LowState | None:
        """The newest reading, or None when none has arrived yet."""

    def write(self, cmd: LowCmd) -> None:
        """Send one command (the robot holds it until the next)."""

    def close(self) -> None: ...
