"""The safety layer between the policy and the motors: every LowCmd the deploy loop sends comes from here.

Modes, in Unitree's order: ZERO_TORQUE (start: all gains and torques zero) -> `start()` -> STAND_UP
(leg targets move linearly from the angles read at its first step to the stand pose) -> POLICY (the
policy's targets, checked) -> DAMPING (kp 0, kd `damping_kd`, on any fault or `stop()`). ESTOP is
DAMPING latched: only `reset()` (back to ZERO_TORQUE) or a new layer leaves it.

What it guarantees, checked every step in this order:
  1. ESTOP and DAMPING send damping whatever the state or targets are.
  2. A stale state (none, or older than `stale_s`) -> DAMPING; in ZERO_TORQUE it stays there silently.
  3. A non-finite number anywhere in the state -> DAMPING.
  4. In POLICY, missing, misshapen or non-finite targets -> DAMPING.
  5. Targets are clamped: legs to robot.LEG_JOINT_RANGES, wheels to +-robot.NO_LOAD_SPEED.
  6. Then limited so the PD torque they imply at the latest state lies inside the DC-motor envelope
     the policy was trained with (`mujica.motor.torque_limits`), in STAND_UP and POLICY alike; the
     torque limit wins over the joint range when the two disagree. 5 and 6 are clamps, not faults.
Every mode change is logged as one line "t=... FROM -> TO: reason" and kept in `transitions`, t in
seconds since `epoch` (the program's start on a robot's monotonic clock).
"""

from __future__ import annotations

import enum
import logging
import threading
import time
from typing import Callable

import numpy as np
import torch

from mujica import robot
from mujica.deploy.types import LowCmd, LowState
from mujica.motor import torque_limits

N = robot.NUM_JOINTS
LEGS = robot.NUM_LEG_JOINTS
_RANGES = np.array(robot.LEG_JOINT_RANGES, dtype=np.float64)  # (12, 2)
_WHEEL_SPEED = np.array(robot.NO_LOAD_SPEED[LEGS:], dtype=np.float64)
_STATE_FIELDS = ("joint_pos", "joint_vel", "joint_torque", "imu_quat", "imu_gyro", "imu_acc")


class Mode(enum.Enum):
    ZERO_TORQUE = "zero torque"
    STAND_UP = "stand up"
    POLICY = "policy"
    DAMPING = "damping"
    ESTOP = "emergency stop"


def envelope(q: np.ndarray, qd: np.ndarray, knee_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """(tau_min, tau_max), each (16,), of the training's DC-motor envelope at one joint state."""
    q, qd = (torch.from_numpy(np.ascontiguousarray(x, dtype=np.float64)[None]) for x in (q, qd))
    lo, hi = torque_limits(q, qd, knee_fraction, envelope=True)
    return lo[0].numpy(), hi[0].numpy()


def _first_non_finite(state: LowState) -> str | None:
    """Name of the first non-finite number in the state ("joint_vel[4]"), or None."""
    if not np.isfinite(state.stamp):
        return "stamp"
    norm = float(np.linalg.norm(np.asarray(state.imu_quat, dtype=np.float64)))
    if np.isfinite(norm) and abs(norm - 1.0) > 0.05:  # an IMU not yet initialised reads zeros
        return f"imu_quat (norm {norm:.3f}, not a rotation)"
    for name in _STATE_FIELDS:
        bad = np.flatnonzero(~np.isfinite(np.asarray(getattr(state, name), dtype=np.float64)))
        if bad.size:
            return f"{name}[{bad[0]}]"
    return None


class SafetyLayer:
    """Turns the policy's targets (legs rad, wheels rad/s; SDK order) into a LowCmd that is safe to send.

    spec: the policy's spec (`mujica.learn.policy.policy_spec`): action.kp, kd, wheel_kd,
    default_joint_pos and motor.knee_fraction are read. auto_engage: go to POLICY by itself when the
    stand-up ends; False holds the stand pose until `engage_policy()`.
    """

    def __init__(self, spec: dict, stand_s: float = 2.0, stale_s: float = 0.05, damping_kd: float = 2.0,
                 log: Callable[[str], None] | None = None, *, auto_engage: bool = True, stand_kp: float = 70.0,
                 stand_kd: float = 5.0, epoch: float = 0.0):
        if stand_s < 0 or stale_s <= 0 or damping_kd < 0:
            raise ValueError(f"need stand_s >= 0, stale_s > 0, damping_kd >= 0: got {stand_s}, {stale_s}, {damping_kd}")
        action = spec["action"]
        self.kp, self.kd, self.wheel_kd = float(action["kp"]), float(action["kd"]), float(action["wheel_kd"])
        self.stand_pose = np.asarray(action["default_joint_pos"], dtype=np.float64)[:LEGS]
        self.knee_fraction = float(spec["motor"]["knee_fraction"])
        self.stand_s, self.stale_s, self.auto_engage = stand_s, stale_s, auto_engage
        # 2 N*m*s/rad: twice the policy's leg kd; a leg folding at 5 rad/s meets 10 N*m, a slowed fall, no stiff pose
        self.damping_kd = damping_kd
        # the stand-up's own gains: from lying, the policy's kp 40 / kd 1 leave the emulated robot at 0.28 m
        # on its rear calves; Unitree's Go2-W stand-up example uses kp 70 / kd 5 (0.38 m, upright)
        self.stand_kp, self.stand_kd = stand_kp, stand_kd
        self._log = log or logging.getLogger("mujica.deploy.safety").info
        self.epoch = epoch  # the clock's reading at the program's start: logs and transitions count from it
        self._lock = threading.RLock()  # emergency_stop may come from another thread; ESTOP must not be overwritten
        self._mode = Mode.ZERO_TORQUE
        self.transitions: list[tuple[float, Mode, Mode, str]] = []
        self.limited = 0  # joints whose target the torque limit moved, last step
        self.limited_total = 0
        self.clamped = 0  # joints whose target the joint range / wheel speed clamp moved, last step
        self._last_stamp: float | None = None
        self._stand_t0: float | None = None
        self._stand_q0: np.ndarray | None = None

    @property
    def mode(self) -> Mode:
        return self._mode

    # --- operator commands ------------------------------------------------------------------------
    def start(self, now: float) -> bool:
        """ZERO_TORQUE (or DAMPING, after a fault or stop) -> STAND_UP; refused in any other mode."""
        if self._mode not in (Mode.ZERO_TORQUE, Mode.DAMPING):
            self._log(f"t={now - self.epoch:.3f} start refused: in {self._mode.name}")
            return False
        self._stand_t0 = self._stand_q0 = None  # taken at the first step, from the angles read then
        return self._transition(now, Mode.STAND_UP, "start")

    def engage_policy(self, now: float) -> bool:
        """STAND_UP -> POLICY, only once the stand-up has ended."""
        if self._mode is Mode.POLICY:
            return True
        if self._mode is not Mode.STAND_UP or not self._stand_done(now):
            why = "stand-up not finished" if self._mode is Mode.STAND_UP else f"in {self._mode.name}, not STAND_UP"
            self._log(f"t={now - self.epoch:.3f} engage_policy refused: {why}")
            return False
        return self._transition(now, Mode.POLICY, "policy engaged", expect=Mode.STAND_UP)

    def stop(self, now: float) -> None:
        """-> DAMPING (an ESTOP stays latched)."""
        self._transition(now, Mode.DAMPING, "stop")

    def emergency_stop(self, now: float | None = None, reason: str = "emergency stop") -> None:
        """-> ESTOP at once: every later command is damping until `reset()`."""
        self._transition(time.monotonic() if now is None else now, Mode.ESTOP, reason)

    def reset(self, now: float | None = None) -> None:
        """Back to ZERO_TORQUE from any mode, ESTOP included: the only way out of ESTOP."""
        self._stand_t0 = self._stand_q0 = None
        self._transition(time.monotonic() if now is None else now, Mode.ZERO_TORQUE, "reset", force=True)

    # --- the control step -------------------------------------------------------------------------
    def command(self, now: float, state: LowState | None, targets: np.ndarray | None = None) -> LowCmd:
        """The LowCmd to send this step (call it once per control step, with the newest state)."""
        self.limited = self.clamped = 0
        stale = self._stale(now, state)
        if state is not None and not stale:
            self._last_stamp = state.stamp
        if self._mode in (Mode.ESTOP, Mode.DAMPING):
            return self._damping()
        if stale:
            if self._mode is Mode.ZERO_TORQUE:
                return LowCmd.zero_torque()  # nothing is commanded yet: waiting for the robot is no fault
            return self._fault(now, stale)
        if (bad := _first_non_finite(state)) is not None:
            return self._fault(now, f"non-finite state ({bad})")
        if self._mode is Mode.ZERO_TORQUE:
            return LowCmd.zero_torque()
        if self._mode is Mode.STAND_UP:
            goal = np.concatenate([self._stand_targets(now, state), np.zeros(N - LEGS)])
        else:
            if (why := _target_fault(targets)) is not None:
                return self._fault(now, why)
            goal = np.asarray(targets, dtype=np.float64)
        standing_up = self._mode is Mode.STAND_UP
        cmd = self._checked(goal, state, *((self.stand_kp, self.stand_kd) if standing_up else (self.kp, self.kd)))
        if self._mode is Mode.STAND_UP and self.auto_engage and self._stand_done(now):
            self._transition(now, Mode.POLICY, "stand-up done", expect=Mode.STAND_UP)
        if not (np.isfinite(cmd.q).all() and np.isfinite(cmd.dq).all()):
            return self._fault(now, "non-finite command")
        # a stop or an emergency stop from another thread during this step wins over what was computed
        return self._damping() if self._mode in (Mode.ESTOP, Mode.DAMPING) else cmd

    # --- helpers ------------------------------------------------------------------------------------
    def _transition(self, now: float, to: Mode, reason: str, force: bool = False, expect: Mode | None = None) -> bool:
        """expect: only from this mode (compare and set: a stop from another thread is never undone)."""
        with self._lock:
            frm = self._mode
            if frm is to or (frm is Mode.ESTOP and not force) or (expect is not None and frm is not expect):
                return frm is to
            self._mode = to
            self.transitions.append((now - self.epoch, frm, to, reason))
            self._log(f"t={now - self.epoch:.3f} {frm.name} -> {to.name}: {reason}")
            return True

    def _fault(self, now: float, reason: str) -> LowCmd:
        self._transition(now, Mode.DAMPING, reason)
        return self._damping()

    def _stale(self, now: float, state: LowState | None) -> str | None:
        """Why the state is stale, or None when it is fresh."""
        if state is not None:
            age = now - state.stamp
            return f"stale state ({age * 1e3:.0f} ms without LowState)" if age > self.stale_s else None
        if self._last_stamp is None:
            return "stale state (no LowState yet)"
        return f"stale state ({(now - self._last_stamp) * 1e3:.0f} ms without LowState)"

    def _damping(self) -> LowCmd:
        """Unitree's damping mode: no stiffness, zero velocity targets, no feed-forward; the wheels at
        their own velocity gain (the legs' damping kd on a rolling wheel would brake it hard)."""
        return LowCmd(kd=np.concatenate([np.full(LEGS, self.damping_kd), np.full(N - LEGS, self.wheel_kd)]))

    def _stand_done(self, now: float) -> bool:
        return self._stand_t0 is not None and now - self._stand_t0 >= self.stand_s

    def _stand_targets(self, now: float, state: LowState) -> np.ndarray:
        """Leg position targets (12,) on the line from the first angles read to the stand pose."""
        if self._stand_t0 is None:
            self._stand_t0, self._stand_q0 = now, np.array(state.joint_pos[:LEGS], dtype=np.float64)
        alpha = 1.0 if self.stand_s == 0 else min(max((now - self._stand_t0) / self.stand_s, 0.0), 1.0)
        return self._stand_q0 + alpha * (self.stand_pose - self._stand_q0)

    def _checked(self, goal: np.ndarray, state: LowState, kp: float, kd: float) -> LowCmd:
        """Clamp the targets (16,) to the joint ranges and wheel speeds, then to the torque envelope."""
        q = np.asarray(state.joint_pos, dtype=np.float64)
        qd = np.asarray(state.joint_vel, dtype=np.float64)
        lo_range = np.concatenate([_RANGES[:, 0], -_WHEEL_SPEED])
        hi_range = np.concatenate([_RANGES[:, 1], _WHEEL_SPEED])
        clamped = np.clip(goal, lo_range, hi_range)
        self.clamped = int(np.count_nonzero(clamped != goal))
        tau_min, tau_max = envelope(q, qd, self.knee_fraction)
        # legs: kp (q* - q) - kd qd in [tau_min, tau_max]; wheels: kd_w (qd* - qd) in [tau_min, tau_max]
        lo = np.concatenate([q[:LEGS] + (tau_min[:LEGS] + kd * qd[:LEGS]) / kp,
                             qd[LEGS:] + tau_min[LEGS:] / self.wheel_kd])
        hi = np.concatenate([q[:LEGS] + (tau_max[:LEGS] + kd * qd[:LEGS]) / kp,
                             qd[LEGS:] + tau_max[LEGS:] / self.wheel_kd])
        safe = np.clip(clamped, lo, hi)
        self.limited = int(np.count_nonzero(safe != clamped))
        self.limited_total += self.limited
        cmd = LowCmd()
        cmd.q[:LEGS], cmd.kp[:LEGS], cmd.kd[:LEGS] = safe[:LEGS], kp, kd
        cmd.dq[LEGS:], cmd.kd[LEGS:] = safe[LEGS:], self.wheel_kd
        return cmd


def _target_fault(targets: np.ndarray | None) -> str | None:
    """Why the policy's targets cannot be used, or None."""
    if targets is None:
        return "no policy targets"
    t = np.asarray(targets, dtype=np.float64)
    if t.shape != (N,):
        return f"policy targets of shape {t.shape}, not ({N},)"
    bad = np.flatnonzero(~np.isfinite(t))
    return f"non-finite policy target (joint {bad[0]}, {robot.JOINTS[bad[0]]})" if bad.size else None
