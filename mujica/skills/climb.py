"""Skill (ii), high-platform climbing: out of a pit, driving at a wall in a random world direction;
success is being on the platform within 3 s and staying there (paper Sec. V-B), the curriculum
promotes by the distance covered."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import torch

from mujica import rotations
from mujica.config import ConfigError, param
from mujica.env.success import is_on_platform
from mujica.skills.base import Skill, SkillConfig
from mujica.skills.task import Task, towards_x, training_level
from mujica.terrain import Feature, pit_depth

if TYPE_CHECKING:
    from mujica.env.env import MujicaEnv


@dataclasses.dataclass
class ClimbConfig(SkillConfig):
    # track the linear command towards the wall, nothing on the base's attitude or vertical motion
    # (climbing needs both), the same smoothness terms as moving
    REWARDS = {
        "track_lin_vel": 1.5,  # paper R_cmd_v, as for moving; body frame, so driving up the wall pitched up counts
        "joint_torques": -1e-4,  # as moving
        "joint_acc": -2.5e-7,  # as moving
        "action_rate": -0.01,  # as moving
        "termination": -50.0,  # as moving
    }

    indicator: float = param(1.0, doc="zeta: one unit from moving, so the normalized input tells them apart")
    episode_length_s: float = param(20.0, gt=0, doc="paper Sec. V-A")
    speed: tuple[float, float] = param((0.5, 1.0), doc="m/s, command towards a wall in a random world "
                                       "direction (the paper climbs in any direction)")
    success_within_s: float = param(3.0, gt=0, doc="paper V-B: on the platform within 3 s of the start")
    success_hold_s: float = param(1.0, gt=0, doc="... and stable there (upright, no trunk contact) this long")
    platform_margin: float = param(0.05, ge=0, doc="m: the ground under the base within this of the pit's rim")
    clock_start_distance: float = param(0.6, gt=0, doc="m from the wall where the 3 s begin in training: where "
                                        "the evaluation starts its robots (TaskConfig.climb_start_distance)")
    rows: int = param(9, ge=0, doc="training grid pit rows (its own terrain, and the hardest skill)")

    def validate(self) -> None:
        if not 0 < self.speed[0] <= self.speed[1]:
            raise ConfigError(f"config field 'ClimbConfig.speed' = {self.speed}: need 0 < low <= high")


class ClimbState:
    """Per robot: the command, fixed in the world frame, and its pit's depth (0: not climbing)."""

    FORMER = {"climb_velocity_w": "velocity_w", "pit_depth": "pit_depth"}

    def __init__(self, n: int):
        self.velocity_w = torch.zeros(n, 2)
        self.pit_depth = torch.zeros(n)


def climb_commands(env: "MujicaEnv", env_ids: torch.Tensor, mine: torch.Tensor) -> torch.Tensor:
    """A speed towards a wall in a random world direction, wz = 0: kept in the world frame
    (`ClimbState.velocity_w`); `follow_climb_commands` turns it into the body frame every step. Drawn
    once per episode (`Skill.resamples_commands`). The success clock starts when a robot driving at
    that speed would be as near the wall as the evaluation starts it (`ClimbConfig.clock_start_distance`)."""
    n = len(env_ids)
    cfg = SKILL.config(env.cfg.skills)
    lo, hi = cfg.speed
    heading = 2.0 * torch.pi * torch.rand(n, generator=env.generator)
    speed = lo + (hi - lo) * torch.rand(n, generator=env.generator)
    direction = torch.stack([torch.cos(heading), torch.sin(heading)], 1)
    SKILL.state(env).velocity_w[env_ids] = torch.where(mine[:, None], direction * speed[:, None], 0.0)
    wall = wall_distance(env, env_ids, direction)
    delay = ((wall - cfg.clock_start_distance).clamp(min=0.0) / speed).nan_to_num(0.0)
    env.success.delay(env_ids[mine], delay[mine])
    return torch.zeros(n, 3)


WALL_SEARCH = torch.arange(1, 161) * 0.05  # m along the command: pits are 2 x 4 m, so 8 m always reaches a wall


def wall_distance(env: "MujicaEnv", env_ids: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
    """(n,) m from each robot's base along `direction` (n, 2) to where the ground first rises half
    its pit's depth above its start; NaN where it does not within WALL_SEARCH."""
    depth = SKILL.state(env).pit_depth
    reach = WALL_SEARCH.to(direction.device)
    points = env.base_pos[env_ids, None, :2] + reach[None, :, None] * direction[:, None, :]
    rise = env.terrain.height(points) - env.start_ground[env_ids, None]
    above = rise > 0.5 * depth[env_ids, None]
    first = above.float().argmax(1)
    return torch.where(above.any(1) & (depth[env_ids] > 0), reach[first], torch.nan)


def follow_climb_commands(env: "MujicaEnv", ids: torch.Tensor) -> None:
    """Climbing commands are fixed in the world: the body-frame command follows the robot's yaw."""
    heading = rotations.yaw(env.base_quat[ids])
    cos, sin = torch.cos(heading), torch.sin(heading)
    vx, vy = SKILL.state(env).velocity_w[ids].unbind(1)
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
    SKILL.state(env).pit_depth[env_ids] = torch.where(mine, depth, 0.0)


def on_platform(env: "MujicaEnv") -> torch.Tensor:
    """Climbing's goal, out of the pit: the platform's top is the spawn ground plus the pit depth (its
    wall height)."""
    depth = SKILL.state(env).pit_depth
    rim = env.start_ground + depth - SKILL.config(env.cfg.skills).platform_margin
    rim = torch.where(depth > 0, rim, torch.nan)
    return is_on_platform(env.terrain.height(env.base_pos[:, :2]), rim, env.projected_gravity, env.trunk_contact,
                          upright_angle=env.cfg.rewards.upright_angle)


# --- evaluation: platform climbing (paper Sec. V-B) -----------------------------------------------------
# a flat floor, then a wall as high as the training pit of that level (0.15 m to 1.05 m) and the platform;
# the robot starts facing the wall, its base `climb_start_distance` from it, so the 3 s measure the climb
def platform(level: int) -> float:
    return pit_depth(training_level(level))


TASKS = (Task("platform_climbing", "climb", "pit", 4,
              lambda level: [Feature("flat", 3.0), Feature("step", height=platform(level)), Feature("flat", 3.0)],
              lambda level, u, cfg: torch.full((len(u),), 3.0 - cfg.climb_start_distance),
              commands=lambda env, cfg: towards_x(env, cfg.climb_speed),  # fixed in the world, as training's
              platform=platform, episode_s=lambda cfg: cfg.climb_episode_s, climbing_command=True),)

SKILL = Skill("climb", ClimbConfig, start="standing", terminates_on_trunk_contact=True, costs=("dc_motor", "collision"),
              commands=climb_commands, goal=on_platform, curriculum="distance", rows=lambda cfg: ["pit"] * cfg.rows,
              grid_order=2, follow_commands=follow_climb_commands,
              on_reset=climb_reset, resamples_commands=False,  # a new direction could send it back over the pit
              new_state=ClimbState, tasks=TASKS)
