"""The three skills (paper Sec. III) as one registry, and their success detectors (paper Sec. V-B).

A `Skill` holds everything the environment needs to run its episodes: its config (indicator,
episode length), how it starts (on its feet or dropped from the air), its termination rule, its
command sampler, its reward weights and costs, its success rule and its curriculum rule. The
environment loops over `REGISTRY`; no other module branches on skill names.

Success detectors are functions of the environment's state. `SuccessTracker` follows them through an
episode and says at its end whether it succeeded:
- moving: no fall in the whole episode and a mean velocity error below `MoveSkill.success_tolerance`;
- climbing: on the platform (the ground under the base at the pit's rim), upright and without trunk
  contact, for `success_hold_s` without a break, having got there within `success_within_s`;
- recovery: standing (upright, legs near the standing pose, base not turning) for `success_hold_s`
  without a break, having got there within `success_within_s` after the free fall.

Command samplers draw their random numbers for every robot being reset, whatever its skill, and the
environment keeps each robot's own skill's values: the random stream does not depend on how many
robots have which skill.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING

import torch

from mujica import robot, rotations
from mujica.config import Config
from mujica.env.config import RewardConfig, SkillsConfig
from mujica.env.rewards import tilt
from mujica.terrain import pit_depth

if TYPE_CHECKING:
    from mujica.env.env import MujicaEnv


# --- goals: what a skill's success holds -----------------------------------------------------------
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


# --- command samplers: (n, 3) body-frame commands for the robots env_ids ---------------------------
def move_commands(env: "MujicaEnv", env_ids: torch.Tensor, mine: torch.Tensor) -> torch.Tensor:
    """(vx, vy, wz) uniform in the configured ranges, |v_xy| capped, small speeds set to 0."""
    c, n = env.cfg.commands, len(env_ids)
    lo = torch.tensor([c.lin_vel_x[0], c.lin_vel_y[0], c.ang_vel_z[0]])
    hi = torch.tensor([c.lin_vel_x[1], c.lin_vel_y[1], c.ang_vel_z[1]])
    cmd = lo + (hi - lo) * torch.rand(n, 3, generator=env.generator)
    speed = cmd[:, :2].norm(dim=1, keepdim=True)
    cmd[:, :2] *= (speed >= c.zero_below).float() * (c.max_lin_speed / speed.clamp(min=c.max_lin_speed))
    return cmd


def climb_commands(env: "MujicaEnv", env_ids: torch.Tensor, mine: torch.Tensor) -> torch.Tensor:
    """A speed towards a wall in a random world direction, wz = 0: kept in the world frame
    (`climb_velocity_w`); `follow_climb_commands` turns it into the body frame every step."""
    n = len(env_ids)
    lo, hi = env.cfg.skills.climb.speed
    heading = 2.0 * torch.pi * torch.rand(n, generator=env.generator)
    speed = lo + (hi - lo) * torch.rand(n, generator=env.generator)
    velocity_w = torch.stack([torch.cos(heading), torch.sin(heading)], 1) * speed[:, None]
    env.climb_velocity_w[env_ids] = torch.where(mine[:, None], velocity_w, 0.0)
    return torch.zeros(n, 3)


def no_commands(env: "MujicaEnv", env_ids: torch.Tensor, mine: torch.Tensor) -> torch.Tensor:
    return torch.zeros(len(env_ids), 3)


def follow_climb_commands(env: "MujicaEnv", ids: torch.Tensor) -> None:
    """Climbing commands are fixed in the world: the body-frame command follows the robot's yaw."""
    heading = rotations.yaw(env.base_quat[ids])
    cos, sin = torch.cos(heading), torch.sin(heading)
    vx, vy = env.climb_velocity_w[ids].unbind(1)
    env.commands[ids, 0] = cos * vx + sin * vy
    env.commands[ids, 1] = -sin * vx + cos * vy


def climb_reset(env: "MujicaEnv", env_ids: torch.Tensor, mine: torch.Tensor) -> None:
    """A climbing robot's pit depth, from its curriculum level (0 for the others)."""
    if env.curriculum is None:
        return
    levels = env.curriculum.levels[env_ids]
    depth = torch.tensor([pit_depth(level) for level in env.terrain.levels])[levels]
    env.pit_depth[env_ids] = torch.where(mine, depth, 0.0)


# --- the registry ----------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Skill:
    name: str
    start: str  # "standing": on the ground near the default pose; "drop": in the air, any orientation and posture
    terminates_on_trunk_contact: bool
    costs: tuple[str, ...]  # the paper's constraints (Table I) that apply to this skill
    commands: Callable[["MujicaEnv", torch.Tensor, torch.Tensor], torch.Tensor]
    goal: Callable[["MujicaEnv"], torch.Tensor] | None  # None: moving's tracking rule decides success
    curriculum: str  # "distance": promoted by the distance covered; "goal": by ending the episode at its goal
    follow_commands: Callable[["MujicaEnv", torch.Tensor], None] | None = None  # per-step command update
    on_reset: Callable[["MujicaEnv", torch.Tensor, torch.Tensor], None] | None = None

    def config(self, skills: SkillsConfig) -> Config:
        return getattr(skills, self.name)

    def reward_weights(self, rewards: RewardConfig) -> dict[str, float]:
        """{term: weight} of the named terms in mujica/env/rewards.py this skill uses (weight != 0)."""
        weights = getattr(rewards, self.name)
        return {f.name: w for f in dataclasses.fields(weights) if (w := getattr(weights, f.name)) != 0.0}

    def passive_s(self, skills: SkillsConfig) -> float:
        """Seconds at the episode start with the motors off (recovery's fall)."""
        cfg = self.config(skills)
        return cfg.free_fall_s if getattr(cfg, "passive_fall", False) else 0.0

    def success_window(self, skills: SkillsConfig) -> tuple[float, float]:
        """(seconds the goal must hold, latest second from the episode start a successful hold may begin)."""
        cfg = self.config(skills)
        if self.goal is None:
            return 0.0, 0.0
        return cfg.success_hold_s, getattr(cfg, "free_fall_s", 0.0) + cfg.success_within_s


REGISTRY = (
    Skill("move", start="standing", terminates_on_trunk_contact=True, costs=("dc_motor", "collision"),
          commands=move_commands, goal=None, curriculum="distance"),
    Skill("climb", start="standing", terminates_on_trunk_contact=True, costs=("dc_motor", "collision"),
          commands=climb_commands, goal=on_platform, curriculum="distance", follow_commands=follow_climb_commands,
          on_reset=climb_reset),
    Skill("recover", start="drop", terminates_on_trunk_contact=False, costs=("dc_motor",),
          commands=no_commands, goal=standing, curriculum="goal"),
)
SKILLS = tuple(s.name for s in REGISTRY)
BY_NAME = {s.name: s for s in REGISTRY}
MOVE, CLIMB, RECOVER = (SKILLS.index(name) for name in ("move", "climb", "recover"))


def per_robot(skill: torch.Tensor, values) -> torch.Tensor:
    """One value per skill (in REGISTRY order) -> one per robot."""
    return torch.tensor(values)[skill]


class SuccessTracker:
    """Per-environment success bookkeeping over an episode."""

    def __init__(self, cfg: SkillsConfig, skill: torch.Tensor, dt: float):
        self.cfg, self.dt = cfg, dt
        n = len(skill)
        self.streak = torch.zeros(n, dtype=torch.long)  # consecutive steps the goal has held
        self.reached = torch.zeros(n, dtype=torch.bool)
        self.speed_error_sum = torch.zeros(n)
        self.at_goal = torch.zeros(n, dtype=torch.bool)
        self.assign(skill)

    def assign(self, skill: torch.Tensor) -> None:
        """The robots' skills (after a change of assignment)."""
        self.skill = skill
        hold, start_by = zip(*(s.success_window(self.cfg) for s in REGISTRY))
        self.hold_steps = torch.round(torch.tensor(hold) / self.dt).long().clamp(min=1)[skill]
        self.start_by_s = torch.tensor(start_by)[skill]
        self.tracks_velocity = per_robot(skill, [s.goal is None for s in REGISTRY])

    def reset(self, env_ids: torch.Tensor) -> None:
        self.streak[env_ids] = 0
        self.reached[env_ids] = False
        self.speed_error_sum[env_ids] = 0.0

    def goal(self, env: "MujicaEnv") -> torch.Tensor:
        """(N,) bool: each robot at its own skill's goal (never for a skill without one)."""
        goal = torch.zeros(env.num_envs, dtype=torch.bool)
        for i, s in enumerate(REGISTRY):
            if s.goal is not None:
                goal = torch.where(self.skill == i, s.goal(env), goal)
        return goal

    def update(self, env: "MujicaEnv") -> None:
        """After a step: extend or break the goal streaks; accumulate moving's velocity error."""
        self.at_goal = self.goal(env)  # also the curriculum's test at an episode's end
        self.streak = torch.where(self.at_goal, self.streak + 1, 0)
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
        return torch.where(self.tracks_velocity[env_ids], moved, self.reached[env_ids])
