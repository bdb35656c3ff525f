"""Reward terms and constraint costs: small named functions of the environment's state.

Each reward takes the env and returns (N,) per-step values; `RewardConfig` holds a weight of the
same name. Costs are the paper's constraints (Table I), per step, unweighted: P3O uses them.
"""

from __future__ import annotations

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


REWARDS = {
    f.__name__: f
    for f in (
        track_lin_vel, track_ang_vel, lin_vel_z, ang_vel_xy, flat_orientation,
        joint_torques, joint_acc, action_rate, leg_pose, wheel_air_time, termination,
    )
}


def dc_motor(env: "MujicaEnv") -> torch.Tensor:
    """Paper C_DC-motor: the number of the 16 joints whose desired torque reached the torque-speed
    limit in any substep of this policy step."""
    return env.at_torque_limit.sum(1).float()


def collision(env: "MujicaEnv") -> torch.Tensor:
    """Paper C_collision: the number of thigh and calf segments touching anything."""
    ids = list(robot.SEGMENT_GROUPS["thigh"] + robot.SEGMENT_GROUPS["calf"])
    return env.contact[:, ids].sum(1).float()


COSTS = {f.__name__: f for f in (dc_motor, collision)}
