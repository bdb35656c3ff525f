"""The three skills (paper Sec. III) and their success detectors (paper Sec. V-B).

Detectors are functions of the environment's state. `SuccessTracker` follows them through an
episode and says at its end whether it succeeded:
- moving: no fall in the whole episode and a mean velocity error below `MoveSkill.success_tolerance`;
- climbing: on the platform (the ground under the base at the pit's rim), upright and without trunk
  contact, for `success_hold_s` without a break, having got there within `success_within_s`;
- recovery: standing (upright, legs near the standing pose, base not turning) for `success_hold_s`
  without a break, having got there within `success_within_s` after the free fall.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from mujica import robot
from mujica.env.config import SkillsConfig
from mujica.env.rewards import tilt

if TYPE_CHECKING:
    from mujica.env.env import MujicaEnv

SKILLS = ("move", "climb", "recover")
MOVE, CLIMB, RECOVER = range(3)


def standing(env: "MujicaEnv") -> torch.Tensor:
    """(N,) bool: upright, leg joints within the tolerance of the standing pose, base not turning."""
    rec = env.cfg.skills.recover
    legs = robot.NUM_LEG_JOINTS
    pose_error = (env.joint_pos[:, :legs] - env.default_joint_pos[:legs]).norm(dim=1)
    return (
        (tilt(env.projected_gravity) < env.cfg.rewards.upright_angle)
        & (pose_error <= rec.pose_tolerance)
        & (env.base_ang_vel_b.norm(dim=1) <= rec.max_ang_vel)
    )


def on_platform(env: "MujicaEnv") -> torch.Tensor:
    """(N,) bool: out of the pit (the ground under the base is up at the rim), upright, trunk clear."""
    rim = env.start_ground + env.pit_depth - env.cfg.skills.climb.platform_margin
    out = env.terrain.height(env.base_pos[:, :2]) >= rim
    return out & (env.pit_depth > 0) & (tilt(env.projected_gravity) < env.cfg.rewards.upright_angle) & ~env.trunk_contact


class SuccessTracker:
    """Per-environment success bookkeeping over an episode."""

    def __init__(self, cfg: SkillsConfig, skill: torch.Tensor, dt: float):
        self.cfg, self.skill, self.dt = cfg, skill, dt
        n = len(skill)
        self.streak = torch.zeros(n, dtype=torch.long)  # consecutive steps the goal has held
        self.reached = torch.zeros(n, dtype=torch.bool)
        self.speed_error_sum = torch.zeros(n)
        hold = torch.tensor([0.0, cfg.climb.success_hold_s, cfg.recover.success_hold_s])
        # latest time (s from the episode start) a successful streak may begin
        start_by = torch.tensor([0.0, cfg.climb.success_within_s, cfg.recover.free_fall_s + cfg.recover.success_within_s])
        self.hold_steps = torch.round(hold / dt).long().clamp(min=1)[skill]
        self.start_by_s = start_by[skill]

    def reset(self, env_ids: torch.Tensor) -> None:
        self.streak[env_ids] = 0
        self.reached[env_ids] = False
        self.speed_error_sum[env_ids] = 0.0

    def update(self, env: "MujicaEnv") -> None:
        """After a step: extend or break the goal streaks; accumulate moving's velocity error."""
        goal = torch.where(self.skill == CLIMB, on_platform(env), standing(env)) & (self.skill != MOVE)
        self.streak = torch.where(goal, self.streak + 1, 0)
        started_s = (env.episode_length_buf - self.streak).float() * self.dt
        self.reached |= (self.streak >= self.hold_steps) & (started_s <= self.start_by_s + 1e-6)
        self.speed_error_sum += (env.commands[:, :2] - env.base_lin_vel_b[:, :2]).norm(dim=1)

    def success(self, env: "MujicaEnv", env_ids: torch.Tensor) -> torch.Tensor:
        """Whether the episodes of env_ids, ending now, succeeded."""
        steps = env.episode_length_buf[env_ids].float().clamp(min=1.0)
        moved = (
            ~env.terminated[env_ids]
            & (env.episode_length_buf[env_ids] >= env.max_episode_steps[env_ids])
            & (self.speed_error_sum[env_ids] / steps <= self.cfg.move.success_tolerance)
        )
        return torch.where(self.skill[env_ids] == MOVE, moved, self.reached[env_ids])
