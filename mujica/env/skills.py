"""The three skills (paper Sec. III) as one registry.

A `Skill` holds everything the environment needs to run its episodes: its config (indicator,
episode length), how it starts (on its feet or dropped from the air), its termination rule, its
command sampler, its reward weights and costs, its success rule and its curriculum rule. The
environment loops over `REGISTRY`; no other module branches on skill names.

A skill's goal and success rule live in mujica/env/success.py (the one definition training and
evaluation share).

Command samplers draw their random numbers for every robot being reset, whatever its skill, and the
environment keeps each robot's own skill's values: the random stream does not depend on how many
robots have which skill.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING

import torch

from mujica import rotations
from mujica.config import Config
from mujica.env.config import RewardConfig, SkillsConfig
from mujica.env.success import in_standing_pose, on_platform, standing
from mujica.terrain import pit_depth

if TYPE_CHECKING:
    from mujica.env.env import MujicaEnv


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
    (`climb_velocity_w`); `follow_climb_commands` turns it into the body frame every step. Drawn once
    per episode (`Skill.resamples_commands`). The success clock starts when a robot driving at that
    speed would be as near the wall as the evaluation starts it (`ClimbSkill.clock_start_distance`)."""
    n = len(env_ids)
    cfg = env.cfg.skills.climb
    lo, hi = cfg.speed
    heading = 2.0 * torch.pi * torch.rand(n, generator=env.generator)
    speed = lo + (hi - lo) * torch.rand(n, generator=env.generator)
    direction = torch.stack([torch.cos(heading), torch.sin(heading)], 1)
    env.climb_velocity_w[env_ids] = torch.where(mine[:, None], direction * speed[:, None], 0.0)
    wall = wall_distance(env, env_ids, direction)
    delay = ((wall - cfg.clock_start_distance).clamp(min=0.0) / speed).nan_to_num(0.0)
    env.success.delay(env_ids[mine], delay[mine])
    return torch.zeros(n, 3)


WALL_SEARCH = torch.arange(1, 161) * 0.05  # m along the command: pits are 2 x 4 m, so 8 m always reaches a wall


def wall_distance(env: "MujicaEnv", env_ids: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
    """(n,) m from each robot's base along `direction` (n, 2) to where the ground first rises half
    its pit's depth above its start; NaN where it does not within WALL_SEARCH."""
    reach = WALL_SEARCH.to(direction.device)
    points = env.base_pos[env_ids, None, :2] + reach[None, :, None] * direction[:, None, :]
    rise = env.terrain.height(points) - env.start_ground[env_ids, None]
    above = rise > 0.5 * env.pit_depth[env_ids, None]
    first = above.float().argmax(1)
    return torch.where(above.any(1) & (env.pit_depth[env_ids] > 0), reach[first], torch.nan)


def recover_commands(env: "MujicaEnv", env_ids: torch.Tensor, mine: torch.Tensor) -> torch.Tensor:
    """None (stage 1: stand up and stay), or moving's (`RecoverSkill.commanded`, stage 2: a fallen
    robot is commanded too, and getting up is how it earns its tracking reward)."""
    if env.cfg.skills.recover.commanded:
        return move_commands(env, env_ids, mine)
    return torch.zeros(len(env_ids), 3)


def follow_climb_commands(env: "MujicaEnv", ids: torch.Tensor) -> None:
    """Climbing commands are fixed in the world: the body-frame command follows the robot's yaw."""
    heading = rotations.yaw(env.base_quat[ids])
    cos, sin = torch.cos(heading), torch.sin(heading)
    vx, vy = env.climb_velocity_w[ids].unbind(1)
    env.commands[ids, 0] = cos * vx + sin * vy
    env.commands[ids, 1] = -sin * vx + cos * vy


def climb_reset(env: "MujicaEnv", env_ids: torch.Tensor, mine: torch.Tensor) -> None:
    """A climbing robot's pit depth (its platform's height): from its curriculum level, or as its
    layout placed it (`env.set_starts`); 0 for the others."""
    if env.curriculum is None:
        depth = env.platform_height[env_ids]
    else:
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
    curriculum_goal: Callable[["MujicaEnv"], torch.Tensor] | None = None  # "goal" curriculum's test (None: goal)
    resamples_commands: bool = True  # False: one command per episode (CommandConfig.resample_time_s is moving's)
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


REGISTRY = (
    Skill("move", start="standing", terminates_on_trunk_contact=True, costs=("dc_motor", "collision"),
          commands=move_commands, goal=None, curriculum="distance"),
    Skill("climb", start="standing", terminates_on_trunk_contact=True, costs=("dc_motor", "collision"),
          commands=climb_commands, goal=on_platform, curriculum="distance", follow_commands=follow_climb_commands,
          on_reset=climb_reset, resamples_commands=False),  # a new direction could send it back over the pit
    Skill("recover", start="drop", terminates_on_trunk_contact=False, costs=("dc_motor",),
          commands=recover_commands, goal=standing, curriculum="goal", curriculum_goal=in_standing_pose),
)
SKILLS = tuple(s.name for s in REGISTRY)
BY_NAME = {s.name: s for s in REGISTRY}
MOVE, CLIMB, RECOVER = (SKILLS.index(name) for name in ("move", "climb", "recover"))


def per_robot(skill: torch.Tensor, values) -> torch.Tensor:
    """One value per skill (in REGISTRY order) -> one per robot."""
    return torch.tensor(values)[skill]
