"""The Go2-W emulated for the deploy loop: one plain `mujoco.MjData` of the MJCF, its own `<dcmotor>`s
driven by what a LowCmd carries, read back as a LowState.

The motors are the training's (`configure_actuators(model, MotorConfig())`), so a policy meets the same
PD law, torque-speed envelope and calf limit it was trained with. A LowCmd maps onto them as follows
(SDK law per motor: tau = kp (q - q_m) + kd (dq - dq_m) + tau_ff):
  legs   (position mode): ctrl = q, gainprm kp = kp, kd = kd. The dcmotor's D term damps velocity
         (-kd dq_m), so the kd * dq part of a velocity target goes through `qfrc_applied`.
  wheels (velocity mode): ctrl = dq, gainprm kd = kd. The dcmotor has no position term in velocity
         mode, so a wheel's kp * (q - q_m) goes through `qfrc_applied`, recomputed every physics step.
  tau_ff: through `qfrc_applied` too. MuJoCo's dcmotor current limit (forcerange) and envelope do not
         see `qfrc_applied`: that sum (tau_ff + the two terms above) is clipped to +-robot.PEAK_TORQUE
         on its own, so a joint can get up to the dcmotor's limit plus PEAK_TORQUE in the worst case.
A motor whose own gains are zero (legs kp = kd = 0, wheels kd = 0) also gets Vmax 0, as `Motor.write`
does for motors that are off: with Vmax > 0 and no gains the back-EMF would still brake a joint spun
past its no-load speed, and a motor with zero gains must exert nothing. The calves' current limit
follows the calf angle every physics step (the linkage of Fig. 3), as the env does every policy step.

`LocalLink` puts the emulator behind `RobotInterface` in-process, with optional state latency and a
link that goes stale after a given time, for the deploy loop's and the safety layer's tests.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
from typing import Callable

import mujoco
import numpy as np

from mujica import robot
from mujica.deploy.types import LowCmd, LowState
from mujica.motor import (
    CALF_COS_AMPLITUDE, CALF_COS_CENTER, CALF_MIN_FACTOR, GAIN_KD, GAIN_KP, GAIN_R, GAIN_VMAX, NOMINAL_VOLTAGE,
    MotorConfig, actuator_constants, configure_actuators,
)
from mujica.sim.layout import layout
from mujica.sim.scene import build_model

N = robot.NUM_JOINTS
LEGS = robot.NUM_LEG_JOINTS
_IS_LEG = np.arange(N) < LEGS
_PEAK = np.array(robot.PEAK_TORQUE, dtype=np.float64)
_CALF = np.array(robot.CALF_IDS)
# The folded crouch a Go2-W lies down from: the first target of Unitree's Go2-W stand-up example.
LYING_LEG_POSE = (0.0, 1.36, -2.65)
# s holding the crouch (as the sport mode's stand-down leaves it); then every motor off until the legs
# have splayed and the robot rests on its belly and wheels: all speeds below LYING_REST_SPEED, which
# takes 2-3 s of stick-slip (checked every 0.1 s, at most LYING_SETTLE_MAX_S)
LYING_HOLD_S, LYING_SETTLE_MAX_S, LYING_REST_SPEED = 0.5, 5.0, 0.05
INITIAL_JITTER = 0.01  # rad, uniform, on the leg angles: a real start is never exactly symmetric


def stand_command(cfg: MotorConfig | None = None) -> LowCmd:
    """Hold the default pose with the training's gains (legs kp, kd; wheels kd at zero speed)."""
    cfg = cfg or MotorConfig()
    return LowCmd(
        q=np.array(robot.DEFAULT_JOINT_POS, dtype=np.float64),
        kp=np.where(_IS_LEG, cfg.kp, 0.0),
        kd=np.where(_IS_LEG, cfg.kd, cfg.wheel_kd),
    )


def _vector(value, name: str) -> np.ndarray:
    out = np.array(value, dtype=np.float64).reshape(-1)
    if out.shape != (N,):
        raise ValueError(f"LowCmd.{name} must hold {N} values (SDK order), got shape {np.shape(value)}")
    if not np.isfinite(out).all():
        raise ValueError(f"LowCmd.{name} is not finite: {out}")
    return out


class Emulator:
    """The Go2-W in one MjData at the model's timestep (200 Hz for the MJCF).

    model: the MJCF on its plane (`build_model(None)`) by default, or any Go2-W scene (e.g. on
    terrain); the emulator owns it and writes the motor parameters into it. The robot starts standing
    at the default pose with the base at `base_height`, holding it (`stand_command()`), or with
    lying=True on its belly, calves folded, every motor off: a real Go2-W before stand-up. From there
    the training's kp 40 / kd 1 do not lift it (the rear calves stay on the ground, base ~0.28 m);
    Unitree's stand-up gains, kp 70 / kd 5, do.
    seed: the small random leg-angle jitter of the start.
    """

    def __init__(self, model: mujoco.MjModel | None = None, base_height: float = 0.42, lying: bool = False,
                 seed: int = 0, motor: MotorConfig | None = None):
        self.model = build_model(None) if model is None else model
        # the policy's own (its file's spec) in sim-to-sim, with the envelope on whatever the policy trained
        # with: these are the robot's motors (a no-dc-constraint policy meets them as the real robot would)
        self.cfg = dataclasses.replace(motor or MotorConfig(), envelope=True)
        configure_actuators(self.model, self.cfg)
        self.data = mujoco.MjData(self.model)
        self.dt = float(self.model.opt.timestep)
        ix = layout(self.model)  # also refuses a model whose actuators are not in SDK order
        self._qpos_adr = np.array(ix.qpos_adr)
        self._dof_adr = np.array(ix.dof_adr)
        c = actuator_constants(self.cfg)
        # the calves' winding resistance at factor 1: R scales as 1 / factor (as mujica.motor.Motor)
        self._calf_r_full = np.array([c["R"][i] * c["peak"][i] / robot.PEAK_TORQUE[i] for i in robot.CALF_IDS])
        self._sensors = self._imu_sensors()
        self._site = self.model.site("imu").id
        self._extra_q = np.zeros(N)  # the wheels' position targets for their qfrc_applied kp term
        self._extra_kp = np.zeros(N)
        self._extra_const = np.zeros(N)  # tau_ff + the legs' kd * dq, constant over a command
        self.reset(base_height, lying, seed)

    def _imu_sensors(self) -> dict[str, int]:
        """sensordata addresses of the MJCF's gyro, framequat and accelerometer at the imu site, if any."""
        m, site = self.model, self.model.site("imu").id
        kinds = {mujoco.mjtSensor.mjSENS_GYRO: "gyro", mujoco.mjtSensor.mjSENS_FRAMEQUAT: "quat",
                 mujoco.mjtSensor.mjSENS_ACCELEROMETER: "acc"}
        out = {}
        for i in range(m.nsensor):
            kind = kinds.get(mujoco.mjtSensor(m.sensor_type[i]))
            if kind and m.sensor_objtype[i] == mujoco.mjtObj.mjOBJ_SITE and m.sensor_objid[i] == site:
                out[kind] = int(m.sensor_adr[i])
        return out

    # --- state ---------------------------------------------------------------------------------
    def reset(self, base_height: float = 0.42, lying: bool = False, seed: int = 0) -> None:
        """Standing at the default pose and holding it, or lying with the motors off (simulated time 0
        at the end of the settle)."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        legs = np.array((LYING_LEG_POSE if lying else robot.DEFAULT_LEG_POSE) * 4)
        legs += np.random.default_rng(seed).uniform(-INITIAL_JITTER, INITIAL_JITTER, LEGS)
        d.qpos[0:3] = (0.0, 0.0, base_height)
        d.qpos[3:7] = (1.0, 0.0, 0.0, 0.0)
        d.qpos[self._qpos_adr[:LEGS]] = legs
        if lying:
            d.qpos[2] = self._resting_height()
            crouch = stand_command(self.cfg)
            crouch.q[:LEGS] = LYING_LEG_POSE * 4
            self.apply(crouch)
            self.step(round(LYING_HOLD_S / self.dt))
            self.apply(LowCmd.zero_torque())
            chunk = round(0.1 / self.dt)
            for _ in range(round(LYING_SETTLE_MAX_S / 0.1)):
                self.step(chunk)
                if np.abs(d.qvel).max() < LYING_REST_SPEED:
                    break
            d.time = 0.0
        else:
            self.apply(stand_command(self.cfg))

    def _resting_height(self) -> float:
        """Base height at which the folded robot's lowest collision geom just touches z = 0."""
        m, d = self.model, self.data
        mujoco.mj_kinematics(m, d)
        robot_geoms = np.flatnonzero(m.geom_bodyid > 0)
        lowest = np.inf
        for g in robot_geoms:
            if m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0:
                continue  # visual only
            # the lowest corner of the geom's bounding box: exact for boxes, a few mm low for round geoms
            half = m.geom_aabb[g, 3:]
            corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
            z = d.geom_xpos[g, 2] + (corners + m.geom_aabb[g, :3]) @ d.geom_xmat[g].reshape(3, 3)[2]
            lowest = min(lowest, float(z.min()))
        return float(d.qpos[2] - lowest + 1e-3)

    def state(self, now: float) -> LowState:
        """The robot's reading now, in SDK order, stamped `now`. joint_torque is what each motor exerts
        in the coming step: its dcmotor force plus its share of `qfrc_applied` (a real motor reports the
        total). IMU: base orientation (w, x, y, z), body-frame angular velocity, and body-frame specific
        force (acceleration minus gravity: +9.81 m/s^2 up when at rest), at the MJCF's imu site."""
        m, d = self.model, self.data
        # sensors and forces at this state, also after qpos was written by hand; mj_step keeps its own
        # warm start, so the trajectory does not change (tests check)
        self._pre_step()
        mujoco.mj_forward(m, d)
        s = self._sensors
        quat = d.sensordata[s["quat"]:s["quat"] + 4].copy() if "quat" in s else d.qpos[3:7].copy()
        gyro = d.sensordata[s["gyro"]:s["gyro"] + 3].copy() if "gyro" in s else d.qvel[3:6].copy()
        if "acc" in s:
            acc = d.sensordata[s["acc"]:s["acc"] + 3].copy()
        else:  # what an accelerometer sensor computes: the site's acceleration incl. -gravity, site frame
            mujoco.mj_rnePostConstraint(m, d)
            acc6 = np.zeros(6)
            mujoco.mj_objectAcceleration(m, d, mujoco.mjtObj.mjOBJ_SITE, self._site, acc6, 1)
            acc = acc6[3:].copy()
        return LowState(
            stamp=float(now),
            joint_pos=d.qpos[self._qpos_adr].copy(),
            joint_vel=d.qvel[self._dof_adr].copy(),
            joint_torque=d.actuator_force.copy() + d.qfrc_applied[self._dof_adr],
            imu_quat=quat, imu_gyro=gyro, imu_acc=acc,
        )

    # --- commands and physics ------------------------------------------------------------------
    def apply(self, cmd: LowCmd) -> None:
        """Drive the motors with `cmd` until the next apply (see the module docstring for the mapping).
        Raises ValueError on misshapen, non-finite values or negative gains."""
        q, dq, kp, kd, tau = (_vector(getattr(cmd, k), k) for k in ("q", "dq", "kp", "kd", "tau"))
        if (kp < 0).any() or (kd < 0).any():
            raise ValueError(f"LowCmd gains must be >= 0, got kp {kp}, kd {kd}")
        m = self.model
        self.data.ctrl[:] = np.where(_IS_LEG, q, dq)
        m.actuator_gainprm[:, GAIN_KP] = np.where(_IS_LEG, kp, 0.0)
        m.actuator_gainprm[:, GAIN_KD] = kd
        on = np.where(_IS_LEG, (kp != 0) | (kd != 0), kd != 0)  # the dcmotor's own gains
        m.actuator_gainprm[:, GAIN_VMAX] = np.where(on, NOMINAL_VOLTAGE, 0.0)
        self._extra_const = tau + np.where(_IS_LEG, kd * dq, 0.0)
        self._extra_kp = np.where(_IS_LEG, 0.0, kp)
        self._extra_q = np.where(_IS_LEG, 0.0, q)

    def _pre_step(self) -> None:
        """Per physics step: the calves' limit at their angle, and the torques the dcmotors cannot give."""
        m, d = self.model, self.data
        factor = np.clip(CALF_COS_AMPLITUDE * np.cos(d.qpos[self._qpos_adr[_CALF]] - CALF_COS_CENTER)
                         / _PEAK[_CALF], CALF_MIN_FACTOR, 1.0)
        m.actuator_gainprm[_CALF, GAIN_R] = self._calf_r_full / factor
        limit = _PEAK[_CALF] * factor
        m.actuator_forcerange[_CALF, 0] = -limit
        m.actuator_forcerange[_CALF, 1] = limit
        extra = self._extra_const + self._extra_kp * (self._extra_q - d.qpos[self._qpos_adr])
        d.qfrc_applied[self._dof_adr] = np.clip(extra, -_PEAK, _PEAK)

    def step(self, n: int = 1) -> None:
        """n physics steps (mj_step) at the model's timestep."""
        for _ in range(n):
            self._pre_step()
            mujoco.mj_step(self.model, self.data)

    @property
    def time(self) -> float:
        """Simulated seconds since the start (since the end of the settle when lying)."""
        return float(self.data.time)

    @property
    def base_height(self) -> float:
        return float(self.data.qpos[2])


class LocalLink:
    """`RobotInterface` to an Emulator in-process: `write` stores the command, `advance(dt)` applies the
    newest and steps the physics dt, `read` returns the newest state delivered.

    latency_steps: a state reaches `read` that many physics steps after it was measured (the link
    starts with the initial state already delivered). drop_after: simulated seconds after which no new
    state is delivered (read keeps returning the last one, its stamp ageing): a stale link.
    clock: gives each delivered state its stamp, the receiver's clock at arrival. None: the simulated
    time (`now()`), so that a loop run faster or slower than real time sees the ages it would see on
    the robot; pass time.monotonic for a loop paced by the wall clock.
    """

    def __init__(self, emulator: Emulator | None = None, latency_steps: int = 0, drop_after: float | None = None,
                 clock: Callable[[], float] | None = None):
        if latency_steps < 0:
            raise ValueError(f"latency_steps must be >= 0, got {latency_steps}")
        self.emulator = emulator or Emulator()
        self.model, self.data = self.emulator.model, self.emulator.data
        self.latency_steps = latency_steps
        self.drop_after = drop_after
        self.clock = clock or self.now
        self._t0 = self.emulator.time
        self._cmd: LowCmd | None = None
        first = self.emulator.state(0.0)
        self._in_flight = collections.deque([first] * (latency_steps + 1), maxlen=latency_steps + 1)
        self._latest: LowState | None = None
        self._deliver()

    def now(self) -> float:
        """Simulated seconds since the link was made."""
        return self.emulator.time - self._t0

    def _deliver(self) -> None:
        if self.drop_after is not None and self.now() > self.drop_after + 1e-9:
            return
        state = copy.copy(self._in_flight[0])
        state.stamp = float(self.clock())
        self._latest = state

    def read(self) -> LowState | None:
        return self._latest

    def write(self, cmd: LowCmd) -> None:
        self._cmd = copy.deepcopy(cmd)  # the caller may reuse its arrays

    def advance(self, dt: float) -> None:
        """Apply the newest command (the last one holds if none came) and step the physics dt."""
        n = round(dt / self.emulator.dt)
        if n < 0 or abs(n * self.emulator.dt - dt) > 1e-9:
            raise ValueError(f"dt must be a whole number of {self.emulator.dt} s physics steps, got {dt}")
        if self._cmd is not None:
            self.emulator.apply(self._cmd)
            self._cmd = None
        for _ in range(n):
            self.emulator.step()
            self._in_flight.append(self.emulator.state(0.0))  # stamped when delivered
            self._deliver()

    def close(self) -> None:
        pass
