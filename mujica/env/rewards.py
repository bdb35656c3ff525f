"""Reward terms and constraint costs: small named functions of the environment's state.

Each reward takes the env and returns (N,) per-step values for every robot; `REWARDS` registers it
by name with its sign, and every skill's config (`EnvConfig.skills.<skill>.rewards`) has a weight of
that name, applied to that skill's robots only. A new term is one function and one `register` call
(and a weight in the skills that use it). Costs are the paper's constraints (Table I), per step,
unweighted: P3O uses them; each skill (mujica/skills/) lists the costs it pays.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING

import torch

from mujica import robot

if TYPE_CHECKING:
    from mujica.env.env import MujicaEnv


def track_lin_vel(env: "MujicaEnv") -> torch.Tensor:
    """Paper R_cmd_v: exp(-|cmd_xy - v_xy|^2 / sigma^2), body-frame base velocity."""
    err = (env.commands[:, :2] - env.base_lin_vel_b[:, :2]).square().sum(1)
    return torch.exp(-err / env.cfg.rewards.tracking_sigma**2)


def track_ang_vel(env: "MujicaEnv") -> torch.Tensor:
    """Paper R_cmd_w: exp(-(cmd_wz - w_z)^2 / sigma^2)."""
    err = (env.commands[:, 2] - env.base_ang_vel_b[:, 2]).square()
    return torch.exp(-err / env.cfg.rewards.tracking_sigma**2)


def lin_vel_z(env: "MujicaEnv") -> torch.Tensor:
    return env.base_lin_vel_b[:, 2].square()


def ang_vel_xy(env: "MujicaEnv") -> torch.Tensor:
    return env.base_ang_vel_b[:, :2].square().sum(1)


def flat_orientation(env: "MujicaEnv") -> torch.Tensor:
    return env.projected_gravity[:, :2].square().sum(1)


def joint_torques(env: "MujicaEnv") -> torch.Tensor:
    return env.applied_torque.square().sum(1)


def torque_excess(env: "MujicaEnv") -> torch.Tensor:
    """Summed overshoot of the desired torques past the envelope, in peak torques (Motor.excess): C_DC
    counts joints at the limit, which is flat deep in saturation (recovery's first step after the fall asks
    ~0.9 rad of its joints at once), so only this says how far back to come. Read from the last substep's
    state, as `desired_torque`; computed only where a skill weights it."""
    excess = env.motor.excess(env.desired_torque, *env.sim.actuator_state)
    return (excess * (~env.passive)[:, None]).sum(1)


def joint_acc(env: "MujicaEnv") -> torch.Tensor:
    legs = robot.NUM_LEG_JOINTS
    acc = (env.joint_vel[:, :legs] - env.last_joint_vel[:, :legs]) / env.dt
    return acc.square().sum(1)


def action_rate(env: "MujicaEnv") -> torch.Tensor:
    return (env.actions - env.last_actions).square().sum(1)


def leg_pose(env: "MujicaEnv") -> torch.Tensor:
    legs = robot.NUM_LEG_JOINTS
    return (env.joint_pos[:, :legs] - env.default_joint_pos[:legs]).square().sum(1)


def wheel_air_time(env: "MujicaEnv") -> torch.Tensor:
    """legged_gym's feet_air_time: at each touch-down, the flight time beyond the target; only
    while the robot is asked to move."""
    flight = (env.last_wheel_air_time - env.cfg.rewards.air_time_target) * env.wheel_first_contact
    return flight.sum(1) * (env.commands[:, :2].norm(dim=1) > 0.1)


def termination(env: "MujicaEnv") -> torch.Tensor:
    return env.terminated.float()


def tilt(projected_gravity: torch.Tensor) -> torch.Tensor:
    """Angle (rad) between the base's z axis and the world's up: 0 upright, pi upside down."""
    return torch.acos((-projected_gravity[:, 2]).clamp(-1.0, 1.0))


def upright(env: "MujicaEnv") -> torch.Tensor:
    """Paper R_gravity: exp(-angle(g_b, g_world) / sigma^2)."""
    return torch.exp(-tilt(env.projected_gravity) / env.cfg.rewards.gravity_sigma_sq)


def stand_pose(env: "MujicaEnv") -> torch.Tensor:
    """Paper R_poserr: exp(-|q - q_stand|^2 / sigma^2) over the leg joints, only while nearly upright."""
    r = env.cfg.rewards
    legs = robot.NUM_LEG_JOINTS
    err = (env.joint_pos[:, :legs] - env.default_joint_pos[:legs]).square().sum(1)
    return torch.exp(-err / r.pose_sigma_sq) * (tilt(env.projected_gravity) < r.upright_angle)


def base_lin_vel_xy(env: "MujicaEnv") -> torch.Tensor:
    return env.base_lin_vel_b[:, :2].square().sum(1)


@dataclasses.dataclass(frozen=True)
class Term:
    fn: Callable[["MujicaEnv"], torch.Tensor]
    sign: int  # +1: a reward, its weights >= 0; -1: a penalty, its weights <= 0

    def __call__(self, env: "MujicaEnv") -> torch.Tensor:
        return self.fn(env)


REWARDS: dict[str, Term] = {}  # by name, in the order every skill's terms are summed


def register(fn: Callable[["MujicaEnv"], torch.Tensor], sign: int) -> Callable:
    """Add a reward term named as its function (summed after those registered before)."""
    if fn.__name__ in REWARDS or sign not in (1, -1):
        raise ValueError(f"reward term '{fn.__name__}': registered already, or a sign other than +1 / -1")
    REWARDS[fn.__name__] = Term(fn, sign)
    return fn


for _fn, _sign in ((track_lin_vel, 1), (track_ang_vel, 1), (lin_vel_z, -1), (ang_vel_xy, -1),
                   (flat_orientation, -1), (upright, 1), (stand_pose, 1), (joint_torques, -1), (joint_acc, -1),
                   (action_rate, -1), (leg_pose, -1), (wheel_air_time, 1), (termination, -1),
                   (base_lin_vel_xy, -1), (torque_excess, -1)):
    register(_fn, _sign)


def dc_motor(env: "MujicaEnv") -> torch.Tensor:
    """Paper C_DC-motor: the number of the 16 joints whose desired torque reached the torque-speed
    limit in the first or the last substep of this policy step: the first is computed from the state
    the step starts in, the last is what a single physics call leaves visible (docs/decisions.md
    compares it with counting every substep)."""
    return env.at_torque_limit.sum(1).float()


def collision(env: "MujicaEnv") -> torch.Tensor:
    """Paper C_collision: the number of thigh and calf segments touching anything."""
    ids = list(robot.SEGMENT_GROUPS["thigh"] + robot.SEGMENT_GROUPS["calf"])
    return env.contact[:, ids].sum(1).float()


COSTS = {f.__name__: f for f in (dc_motor, collision)}  # which skills pay which: each skill's `costs` (paper Table I)
