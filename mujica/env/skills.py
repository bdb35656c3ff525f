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
    """The moving law of `CommandConfig`: heading (the travel in `env.move_direction` and `env.move_travel`, the yaw rule in
    `env.move_heading` / `env.move_spin`, turned into body-frame commands by `follow_move_commands`) or
    yaw_rate ((vx, vy, wz) uniform in the ranges, |v_xy| capped, small speeds set to 0)."""
    c, n = env.cfg.commands, len(env_ids)
    if c.law == "yaw_rate":
        lo = torch.tensor([c.lin_vel_x[0], c.lin_vel_y[0], c.ang_vel_z[0]])
        hi = torch.tensor([c.lin_vel_x[1], c.lin_vel_y[1], c.ang_vel_z[1]])
        cmd = lo + (hi - lo) * torch.rand(n, 3, generator=env.generator)
        speed = cmd[:, :2].norm(dim=1, keepdim=True)
        cmd[:, :2] *= (speed >= c.zero_below).float() * (c.max_lin_speed / speed.clamp(min=c.max_lin_speed))
        return cmd
    new_episode = env.episode_length_buf[env_ids] == 0  # the travel's direction is the episode's: drawn at its start
    draw = heading_draw(c, n, env.generator, new_episode, env.move_direction[env_ids])
    env.move_direction[env_ids] = draw["direction"]
    env.move_travel[env_ids] = torch.where(mine[:, None], draw["travel"], 0.0)
    env.move_heading[env_ids] = torch.where(mine, draw["heading"], torch.nan)
    env.move_spin[env_ids] = torch.where(mine, draw["spin"], 0.0)
    return torch.zeros(n, 3)  # follow_move_commands fills them in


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
    env.move_travel[env_ids[mine]] = 0.0  # moving's rule, followed every step, then holds them still
    env.move_heading[env_ids[mine]] = torch.nan
    env.move_spin[env_ids[mine]] = 0.0
    return torch.zeros(len(env_ids), 3)


def heading_draw(c, n: int, generator: torch.Generator, new_episode: torch.Tensor, direction: torch.Tensor) -> dict:
    """One draw of the heading law (`CommandConfig`) for n robots: the travel's world direction (kept
    from `direction` unless `new_episode`), its world velocity `travel` (n, 2), the target `heading`
    (NaN: spinning) and the constant `spin` rate."""
    u = torch.rand(n, 6, generator=generator)
    direction = torch.where(new_episode, 2.0 * torch.pi * u[:, 0], direction)
    speed = c.zero_below + (c.max_lin_speed - c.zero_below) * u[:, 1]  # stand-still comes from stand_fraction alone
    stand = u[:, 2] < c.stand_fraction
    speed = torch.where(stand, 0.0, speed)
    steer = (u[:, 3] < c.heading_fraction) & ~stand
    lo, hi = c.ang_vel_z
    return {"direction": direction, "travel": torch.stack([torch.cos(direction), torch.sin(direction)], 1) * speed[:, None],
            "heading": torch.where(steer, torch.pi * (2.0 * u[:, 4] - 1.0), torch.nan),
            "spin": torch.where(steer | stand, 0.0, lo + (hi - lo) * u[:, 5])}


def heading_commands(c, travel: torch.Tensor, heading: torch.Tensor, spin: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """(n, 3) body-frame commands of the heading law at the robots' yaw: the world travel turned into
    the body frame, wz steering to the target heading (or the constant spin where it is NaN)."""
    cos, sin = torch.cos(yaw), torch.sin(yaw)
    vx, vy = travel.unbind(1)
    error = torch.atan2(torch.sin(heading - yaw), torch.cos(heading - yaw))
    wz = torch.where(torch.isnan(heading), spin, (c.heading_gain * error).clamp(*c.ang_vel_z))
    return torch.stack([cos * vx + sin * vy, -sin * vx + cos * vy, wz], 1)


def follow_move_commands(env: "MujicaEnv", ids: torch.Tensor) -> None:
    """The heading law, every step (the yaw_rate law's commands stay as drawn)."""
    c = env.cfg.commands
    if c.law == "heading":
        env.commands[ids] = heading_commands(c, env.move_travel[ids], env.move_heading[ids], env.move_spin[ids],
                                             rotations.yaw(env.base_quat[ids]))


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
          commands=move_commands, goal=None, curriculum="distance", follow_commands=follow_move_commands),
    Skill("climb", start="standing", terminates_on_trunk_contact=True, costs=("dc_motor", "collision"),
          commands=climb_commands, goal=on_platform, curriculum="distance", follow_commands=follow_climb_commands,
          on_reset=climb_reset, resamples_commands=False),  # a new direction could send it back over the pit
    Skill("recover", start="drop", terminates_on_trunk_contact=False, costs=("dc_motor",),
          commands=recover_commands, goal=standing, curriculum="goal", curriculum_goal=in_standing_pose,
          follow_commands=follow_move_commands),  # stage 2 commands recovery robots as moving's
)
SKILLS = tuple(s.name for s in REGISTRY)
BY_NAME = {s.name: s for s in REGISTRY}
MOVE, CLIMB, RECOVER = (SKILLS.index(name) for name in ("move", "climb", "recover"))


def per_robot(skill: torch.Tensor, values) -> torch.Tensor:
    """One value per skill (in REGISTRY order) -> one per robot."""
    return torch.tensor(values)[skill]
