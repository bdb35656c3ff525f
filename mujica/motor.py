"""Go2-W motors: the DC-motor torque-speed envelope and the PD law.

Pure tensor functions of batched joint state (N, 16) in SDK order, so the same code serves the
simulation, the DC-motor constraint of P3O and the deploy safety layer.

The simulated motors are MuJoCo's own `<dcmotor>` actuators in the MJCF (position mode for the legs,
velocity mode for the wheels): the PD law runs inside every physics substep, the voltage limit with
back-EMF gives this envelope, the current limit its flat part. `actuator_constants` is the one place
their parameters come from; tests hold the MJCF to it and the model's torques to `Motor` point by
point. `Motor` keeps the per-robot parameters current (randomized gains, motors off during a passive
fall, the calf's angle-dependent limit) and reads back where the last substep sat on the envelope.

The envelope is a DC motor's: below the knee speed the driver's current limit holds the torque at
its peak; above it the back-EMF eats the voltage headroom and the torque falls linearly to zero at
the no-load speed. That is the line tau_stall * (1 - qd / w0) with tau_stall = peak * w0 / (w0 - knee),
clamped to +-peak, for torque in the direction of motion. Braking (torque against the motion,
the second and fourth quadrants) has the back-EMF helping the drive voltage, so the full peak torque
is available at any speed. Past the no-load speed even zero torque is out of reach: the motor brakes.
MuJoCo's <dcmotor> with a current-limited driver has exactly this curve (see tests).
"""

from __future__ import annotations

import functools

import dataclasses
from typing import NamedTuple

import torch

from mujica import robot
from mujica.config import Config, param

# Calf peak torque vs calf angle: tau = A cos(theta - theta0), least-squares fit to the low-speed
# limits read off the paper's Fig. 3 (15, 30, 35, 35, 25 N*m at -2.72, -2.09, -1.78, -1.47,
# -0.84 rad; docs/robot_facts.md); RMS residual 0.5 N*m.
CALF_COS_AMPLITUDE = 34.93
CALF_COS_CENTER = -1.5945
CALF_MIN_FACTOR = 0.1  # keeps some torque if the calf is ever pushed past its joint range
# V; the envelope depends only on stall torque and no-load speed, so any positive voltage gives the
# same torques (back-EMF constant K = V / w0, winding resistance R = K V / stall)
NOMINAL_VOLTAGE = 24.0
# gainprm slots of MuJoCo's dcmotor (te = 0): R, K, -, -, kp, ki, kd, Vmax
GAIN_R, GAIN_K, GAIN_KP, GAIN_KD, GAIN_VMAX = 0, 1, 4, 6, 7


@dataclasses.dataclass
class MotorConfig(Config):
    """PD gains, action scales and the envelope. The paper gives no gains: see each line."""

    kp: float = param(40.0, gt=0, doc="leg stiffness, N*m/rad: HIMLoco-for-Go2W; robot_lab's 25 sags more under load")
    kd: float = param(1.0, ge=0, doc="leg damping, N*m*s/rad: HIMLoco-for-Go2W, well damped at Kp 40")
    wheel_kd: float = param(0.5, gt=0, doc="wheel velocity gain: both Go2-W references use 0.5")
    leg_action_scale: float = param(0.25, gt=0, doc="rad per unit action: legged_gym / robot_lab standard")
    wheel_action_scale: float = param(10.0, gt=0, doc="rad/s per unit action: HIMLoco; 1 m/s is ~11.6 rad/s")
    knee_fraction: float = param(0.5, gt=0, lt=1, doc="end of the flat region, fraction of no-load speed (Fig. 3)")
    envelope: bool = param(True, doc="False: the 'without DC-motor constraint' ablation, a constant cap only")
    torque_cap: float = param(0.0, ge=0, doc="N*m, envelope=False only: every motor's constant limit; 0 keeps each "
                              "motor's peak torque (23.7 / 35.55). The paper's unconstrained thighs pass 100 "
                              "(Fig. 5): no-dc-constraint sets it (docs/decisions.md)")


def calf_factor(calf_pos: torch.Tensor) -> torch.Tensor:
    """Fraction of the calf's peak torque available at this calf angle (Fig. 3 b)."""
    peak = robot.PEAK_TORQUE[robot.CALF_IDS[0]]
    factor = CALF_COS_AMPLITUDE * torch.cos(calf_pos - CALF_COS_CENTER) / peak
    return factor.clamp(CALF_MIN_FACTOR, 1.0)


@functools.lru_cache(maxsize=None)
def _constants(device: torch.device, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Peak torques, no-load speeds and the calf mask on `device`: made once, not every substep."""
    is_calf = torch.zeros(robot.NUM_JOINTS, dtype=torch.bool)
    is_calf[list(robot.CALF_IDS)] = True
    return (torch.tensor(robot.PEAK_TORQUE, dtype=dtype).to(device),
            torch.tensor(robot.NO_LOAD_SPEED, dtype=dtype).to(device), is_calf.to(device))


def torque_limits(
    q: torch.Tensor, qd: torch.Tensor, knee_fraction: float = 0.5, envelope: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """Torque bounds (tau_min, tau_max), each (N, 16) in SDK order, at joint state (q, qd).

    With envelope=False only the constant peak torque remains (the ablation's generous cap).
    """
    peak, no_load, is_calf = _constants(qd.device, qd.dtype)
    if not envelope:
        return (-peak).expand_as(qd), peak.expand_as(qd)
    peak = torch.where(is_calf, peak * calf_factor(q), peak)
    stall = peak / (1.0 - knee_fraction)  # = peak * w0 / (w0 - knee)
    speed = qd / no_load
    tau_max = torch.minimum(torch.maximum(stall * (1.0 - speed), -peak), peak)
    tau_min = torch.minimum(torch.maximum(stall * (-1.0 - speed), -peak), peak)
    return tau_min, tau_max


def model_peak_torque() -> tuple[float, ...]:
    """The MJCF's fixed current limits: the calves' at the default calf angle (the mid-range value
    the plain model holds; `Motor.write` follows the calf angle every policy step)."""
    calf = float(calf_factor(torch.tensor(robot.DEFAULT_LEG_POSE[2]))) * robot.PEAK_TORQUE[robot.CALF_IDS[0]]
    return tuple(calf if i in robot.CALF_IDS else p for i, p in enumerate(robot.PEAK_TORQUE))


def free_torque_limit(cfg: MotorConfig) -> tuple[float, ...]:
    """envelope=False: each motor's constant torque limit (N*m), `torque_cap` or else its peak torque."""
    return (cfg.torque_cap,) * robot.NUM_JOINTS if cfg.torque_cap > 0 else robot.PEAK_TORQUE


def actuator_constants(cfg: MotorConfig) -> dict[str, tuple[float, ...]]:
    """Per actuator (SDK order): the dcmotor's R, K, kp, kd, Vmax and current-limit torque `peak`.
    envelope=False (the ablation) leaves the voltage unclamped: only the constant cap
    (`free_torque_limit`) remains; R and K stay the motor's (without a voltage limit they cancel)."""
    peak = model_peak_torque() if cfg.envelope else robot.PEAK_TORQUE
    limit = peak if cfg.envelope else free_torque_limit(cfg)
    legs = robot.NUM_LEG_JOINTS
    out: dict[str, list[float]] = {k: [] for k in ("R", "K", "kp", "kd", "vmax", "peak")}
    for i in range(robot.NUM_JOINTS):
        stall = peak[i] / (1.0 - cfg.knee_fraction)
        k = NOMINAL_VOLTAGE / robot.NO_LOAD_SPEED[i]
        out["R"].append(k * NOMINAL_VOLTAGE / stall)
        out["K"].append(k)
        out["kp"].append(cfg.kp if i < legs else 0.0)
        out["kd"].append(cfg.kd if i < legs else cfg.wheel_kd)
        out["vmax"].append(NOMINAL_VOLTAGE if cfg.envelope else 0.0)
        out["peak"].append(limit[i])
    return {k: tuple(v) for k, v in out.items()}


def configure_actuators(model, cfg: MotorConfig) -> None:
    """Write `cfg`'s motor constants into a compiled MjModel's dcmotor actuators (SDK order)."""
    c = actuator_constants(cfg)
    for i in range(robot.NUM_JOINTS):
        g = model.actuator_gainprm[i]
        g[GAIN_R], g[GAIN_K], g[GAIN_KP], g[GAIN_KD], g[GAIN_VMAX] = c["R"][i], c["K"][i], c["kp"][i], c["kd"][i], c["vmax"][i]
        model.actuator_forcerange[i] = (-c["peak"][i], c["peak"][i])


class MotorOutput(NamedTuple):
    desired: torch.Tensor  # PD torque before the envelope, (N, 16)
    applied: torch.Tensor  # torque sent to the simulator, (N, 16)
    at_limit: torch.Tensor  # bool (N, 16): desired torque at or beyond the DC-motor envelope


class Motor:
    """Actions -> actuator targets for N robots, the per-robot parameters of the model's dcmotors,
    and (`__call__`) the reference law they implement: PD, then the envelope."""

    def __init__(self, cfg: MotorConfig, num_envs: int, device: torch.device | str = "cpu"):
        self.cfg = cfg
        legs = robot.NUM_LEG_JOINTS
        self.default_pos = torch.tensor(robot.DEFAULT_JOINT_POS, device=device)
        self.is_leg = torch.arange(robot.NUM_JOINTS, device=device) < legs
        self.kp = torch.where(self.is_leg, cfg.kp, 0.0)
        # legs: damping on velocity; wheels: the velocity loop's gain
        self.kd = torch.where(self.is_leg, cfg.kd, cfg.wheel_kd)
        self.scale = torch.where(self.is_leg, cfg.leg_action_scale, cfg.wheel_action_scale)
        c = actuator_constants(cfg)
        calf = list(robot.CALF_IDS)
        self._calf = calf
        # the calves' winding resistance at full peak (factor 1): R scales as 1 / factor
        self._calf_r_full = torch.tensor([c["R"][i] * c["peak"][i] / robot.PEAK_TORQUE[i] for i in calf], device=device)
        self._calf_peak = robot.PEAK_TORQUE[robot.CALF_IDS[0]]
        self._free_limit = torch.tensor(free_torque_limit(cfg), device=device)  # envelope=False: the cap

    def write(self, sim, gain: torch.Tensor, active: torch.Tensor, q: torch.Tensor) -> None:
        """Before a policy step: per robot, the randomized gains (zero, with no voltage limit, while
        its motors are off: a passive fall) and, with the envelope, the calves' limit at their current angle (held over
        the step's substeps; docs/decisions.md measures what that changes)."""
        g = (gain * active[:, None]).to(sim.actuator_gainprm.dtype)
        sim.actuator_gainprm[:, :, GAIN_KP] = self.kp.to(g.dtype) * g
        sim.actuator_gainprm[:, :, GAIN_KD] = self.kd.to(g.dtype) * g
        # off is off: without a voltage limit the back-EMF bias cancels exactly (no braking past w0)
        vmax = NOMINAL_VOLTAGE if self.cfg.envelope else 0.0
        sim.actuator_gainprm[:, :, GAIN_VMAX] = (active.to(g.dtype) * vmax)[:, None]
        if self.cfg.envelope:
            factor = calf_factor(q[:, self._calf]).to(g.dtype)
            sim.actuator_gainprm[:, self._calf, GAIN_R] = self._calf_r_full.to(g.dtype) / factor
            limit = self._calf_peak * factor
            sim.actuator_forcerange[:, self._calf, 0] = -limit
            sim.actuator_forcerange[:, self._calf, 1] = limit

    def saturation(self, target: torch.Tensor, q: torch.Tensor, qd: torch.Tensor,
                   gain: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(desired PD torque, at the envelope) of the state a substep's force was computed from."""
        desired = self.desired_torque(target, q, qd, gain)
        lo, hi = torque_limits(q, qd, self.cfg.knee_fraction, envelope=True)
        return desired, (desired >= hi) | (desired <= lo)

    def excess(self, desired: torch.Tensor, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        """(N, 16) how far each desired torque reaches past the envelope at (q, qd), in the joint's peak
        torques: 0 inside it, growing with the overshoot where the at-limit count is flat."""
        lo, hi = torque_limits(q, qd, self.cfg.knee_fraction, envelope=True)
        peak = torch.tensor(robot.PEAK_TORQUE, dtype=desired.dtype, device=desired.device)
        return ((desired - hi).clamp(min=0.0) + (lo - desired).clamp(min=0.0)) / peak

    def action_envelope(self, q: torch.Tensor, qd: torch.Tensor, gain: torch.Tensor) -> torch.Tensor:
        """(N, 4, 16) the first substep's torque as an affine function of the action, with its envelope,
        all in each joint's peak torques: rows slope, offset (desired = slope * action + offset), lo, hi.
        What a differentiable envelope penalty on the policy's mean action needs (P3O's envelope loss)."""
        zero = torch.zeros_like(q)
        offset = self.desired_torque(self.targets(zero), q, qd, gain)
        slope = gain * torch.where(self.is_leg, self.kp, self.kd) * self.scale
        lo, hi = torque_limits(q, qd, self.cfg.knee_fraction, envelope=True)
        peak = _constants(q.device, q.dtype)[0]
        return torch.stack([slope, offset, lo, hi], 1) / peak

    def targets(self, action: torch.Tensor) -> torch.Tensor:
        """Position targets for the legs (rad), velocity targets for the wheels (rad/s)."""
        return torch.where(self.is_leg, self.default_pos + self.scale * action, self.scale * action)

    def desired_torque(self, target: torch.Tensor, q: torch.Tensor, qd: torch.Tensor, gain: torch.Tensor) -> torch.Tensor:
        """legs: m*Kp*(q* - q) - m*Kd*qd; wheels: m*Kd_w*(qd* - qd). Negative feedback (the paper's
        Eq. 4 prints the signs the other way round)."""
        pos_err = torch.where(self.is_leg, target - q, 0.0)
        vel_err = torch.where(self.is_leg, -qd, target - qd)
        return gain * (self.kp * pos_err + self.kd * vel_err)

    def __call__(self, target: torch.Tensor, q: torch.Tensor, qd: torch.Tensor, gain: torch.Tensor) -> MotorOutput:
        desired = self.desired_torque(target, q, qd, gain)
        env_min, env_max = torque_limits(q, qd, self.cfg.knee_fraction, envelope=True)
        at_limit = (desired >= env_max) | (desired <= env_min)
        if self.cfg.envelope:
            lo, hi = env_min, env_max
        else:
            hi = self._free_limit.to(qd.dtype).expand_as(qd)
            lo = -hi
        applied = torch.minimum(torch.maximum(desired, lo), hi)
        return MotorOutput(desired, applied, at_limit)


