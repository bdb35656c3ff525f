"""Skill (i), omnidirectional moving: track body-frame velocity commands (the heading law of
`CommandConfig`, or the yaw_rate law) for 20 s; success is the velocity tracking rule
(mujica/env/success.py), the curriculum promotes by the distance covered."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import torch

from mujica import rotations
from mujica.config import param
from mujica.skills.base import Skill, SkillConfig, check_ordinary_rows, ordinary_rows
from mujica.skills.task import LEAD, Task, towards_x, training_level
from mujica.terrain import STEP_WIDTH, Feature

if TYPE_CHECKING:
    from mujica.env.env import MujicaEnv


@dataclasses.dataclass
class MoveConfig(SkillConfig):
    REWARDS = {
        "track_lin_vel": 1.5,  # paper R_cmd_v; legged_gym 1.0, raised to lead the sum
        "track_ang_vel": 0.75,  # paper R_cmd_w; half the linear term as in legged_gym
        "lin_vel_z": -2.0,  # legged_gym: no bouncing
        "ang_vel_xy": -0.05,  # legged_gym: no rocking
        "flat_orientation": -1.0,  # Isaac Lab flat tasks: keep the base level
        "joint_torques": -1e-4,  # Isaac Lab Go2: energy, between anymal's 1e-5 and 2e-4
        "joint_acc": -2.5e-7,  # legged_gym, legs only: smooth joints
        "action_rate": -0.01,  # legged_gym: smooth actions
        # leg_pose off: a pull to the default pose slows lateral stepping (docs/decisions.md)
        "wheel_air_time": 1.0,  # legged_gym's feet_air_time on the wheels: lateral commands are met by stepping
        "termination": -50.0,  # -1 per fall after dt scaling: no dying early to end penalties
    }

    indicator: float = param(0.0, doc="zeta: 0, as the single-skill moving policies before it")
    episode_length_s: float = param(20.0, gt=0, doc="paper Sec. V-A")
    success_tolerance: float = param(0.25, gt=0, doc="m/s: success = no fall in the episode and a mean "
                                     "velocity error below this (a quarter of the paper's 1 m/s command)")
    success_settle_s: float = param(1.0, ge=0, doc="s from the start the velocity error does not count: "
                                    "the robot starts from rest")
    rows: tuple[int, ...] = param((3, 3, 2, 2, 3, 3), doc="training grid rows per ORDINARY_TERRAINS type: 16 (the "
                                  "paper's 33 rows do not say how they split), 3 each on stairs up/down, discrete "
                                  "and rough, the hardest to walk; 2 each on the slopes")

    def validate(self) -> None:
        check_ordinary_rows("MoveConfig.rows", self.rows)


class HeadingState:
    """The heading law's per-robot state: the episode's direction of travel in the world, the world
    velocity of the travel, the target heading (NaN: a constant yaw rate) and that rate."""

    FORMER = {"move_direction": "direction", "move_travel": "travel", "move_heading": "heading", "move_spin": "spin"}

    def __init__(self, n: int):
        self.direction = torch.zeros(n)
        self.travel = torch.zeros(n, 2)
        self.heading = torch.full((n,), torch.nan)
        self.spin = torch.zeros(n)


def move_commands(env: "MujicaEnv", env_ids: torch.Tensor, mine: torch.Tensor) -> torch.Tensor:
    """The moving law of `CommandConfig`: heading (the travel in the state's direction and travel, the
    yaw rule in its heading / spin, turned into body-frame commands by `follow_move_commands`) or
    yaw_rate ((vx, vy, wz) uniform in the ranges, |v_xy| capped, small speeds set to 0)."""
    c, n = env.cfg.commands, len(env_ids)
    if c.law == "yaw_rate":
        lo = torch.tensor([c.lin_vel_x[0], c.lin_vel_y[0], c.ang_vel_z[0]])
        hi = torch.tensor([c.lin_vel_x[1], c.lin_vel_y[1], c.ang_vel_z[1]])
        cmd = lo + (hi - lo) * torch.rand(n, 3, generator=env.generator)
        speed = cmd[:, :2].norm(dim=1, keepdim=True)
        cmd[:, :2] *= (speed >= c.zero_below).float() * (c.max_lin_speed / speed.clamp(min=c.max_lin_speed))
        return cmd
    state = SKILL.state(env)
    new_episode = env.episode_length_buf[env_ids] == 0  # the travel's direction is the episode's: drawn at its start
    draw = heading_draw(c, n, env.generator, new_episode, state.direction[env_ids])
    # only this sampler's robots: stage 2 calls it for recovery's robots too, after moving's own
    ids = env_ids[mine]
    state.direction[ids] = draw["direction"][mine]
    state.travel[ids] = draw["travel"][mine]
    state.heading[ids] = draw["heading"][mine]
    state.spin[ids] = draw["spin"][mine]
    return torch.zeros(n, 3)  # follow_move_commands fills them in


def hold_still(env: "MujicaEnv", ids: torch.Tensor) -> None:
    """The heading law's state for robots ids, so that following it commands zero."""
    state = SKILL.state(env)
    state.travel[ids] = 0.0
    state.heading[ids] = torch.nan
    state.spin[ids] = 0.0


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
        state = SKILL.state(env)
        env.commands[ids] = heading_commands(c, state.travel[ids], state.heading[ids], state.spin[ids],
                                             rotations.yaw(env.base_quat[ids]))


# --- evaluation: stairs and slope moving (paper Sec. V-B), flat tracking ------------------------------
# flat tracking (not the paper's; what a user asks of a moving robot): each robot one constant body-frame
# command (vx, vy, wz) of FLAT_COMMANDS for 20 s, robot k of a level command k % 9
FLAT_COMMANDS = (("stand", (0.0, 0.0, 0.0)), ("forward", (1.0, 0.0, 0.0)), ("backwards", (-1.0, 0.0, 0.0)),
                 ("forward_slow", (0.5, 0.0, 0.0)), ("left", (0.0, 0.5, 0.0)), ("right", (0.0, -0.5, 0.0)),
                 ("yaw_left", (0.0, 0.0, 1.0)), ("yaw_right", (0.0, 0.0, -1.0)), ("combined", (0.5, 0.3, 0.5)))
FLAT_LANE = (40.0, 24.0)  # m: 20 m of 1 m/s either way from the middle, 10 m of 0.5 m/s sideways


def stairs_lane(level: int) -> list[Feature]:
    """Flights 8 treads up, a 1.5 m landing, 8 treads down, a landing, ... for more than the 20 m a
    1 m/s robot covers in 20 s (up and down both: training has both rows)."""
    t, flight = training_level(level), 8 * STEP_WIDTH
    cycle = [Feature("stairs_up", flight, t), Feature("flat", 1.5), Feature("stairs_down", flight, t), Feature("flat", 1.5)]
    return [Feature("flat", LEAD), *cycle * 3]


def slope_lane(level: int) -> list[Feature]:
    """6 m up, a 1.5 m top, 6 m down, a 1.5 m bottom, ... (grade 5 % to 50 %)."""
    t = training_level(level)
    cycle = [Feature("slope_up", 6.0, t), Feature("flat", 1.5), Feature("slope_down", 6.0, t), Feature("flat", 1.5)]
    return [Feature("flat", LEAD), *cycle * 2]


def on_the_lead(level: int, u: torch.Tensor, cfg) -> torch.Tensor:
    return LEAD - 1.0 + 0.5 * u  # on the lead, the first feature 0.5-1 m ahead


def along_the_lane(env, cfg) -> torch.Tensor:
    """(N, 3): move_speed along the lane (+x) whatever the heading (moving is omnidirectional), and
    the heading held towards it (wz = heading_gain * heading error, legged_gym's heading command)."""
    commands = towards_x(env, cfg.move_speed)
    heading = rotations.yaw(env.base_quat)
    commands[:, 2] = (cfg.heading_gain * torch.atan2(torch.sin(-heading), torch.cos(-heading))).clamp(-1.0, 1.0)
    return commands


def flat_command_index(robots: int, levels: int) -> torch.Tensor:
    """(robots x levels,) which of FLAT_COMMANDS each robot of a flat-tracking run gets (level-major)."""
    return (torch.arange(robots) % len(FLAT_COMMANDS)).repeat(levels)


def flat_script(cfg, robots: int, levels: int):
    table = torch.tensor([c for _, c in FLAT_COMMANDS])[flat_command_index(robots, levels)]

    def constant(env) -> None:
        env.commands[:] = table.to(env.commands.device)
    return constant


TASKS = (
    Task("stairs_moving", "move", "stairs", 0, stairs_lane, on_the_lead, commands=along_the_lane),
    Task("slope_moving", "move", "slope", 1, slope_lane, on_the_lead, commands=along_the_lane),
    Task("flat_tracking", "move", "flat", 5, lambda level: [Feature("flat", FLAT_LANE[0])],
         lambda level, u, cfg: torch.full((len(u),), FLAT_LANE[0] / 2), script=flat_script, single_level=True,
         width=FLAT_LANE[1]),
)

SKILL = Skill("move", MoveConfig, start="standing", terminates_on_trunk_contact=True, costs=("dc_motor", "collision"),
              commands=move_commands, goal=None, curriculum="distance", rows=lambda cfg: ordinary_rows(cfg.rows),
              grid_order=0, follow_commands=follow_move_commands, rehearses=True, new_state=HeadingState, tasks=TASKS)
