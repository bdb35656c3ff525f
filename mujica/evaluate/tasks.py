"""The paper's five evaluation tasks (Sec. V-B) as layouts, starts and command scripts.

Evaluation level L in 1..10 is training level 2 L (the paper: "level gaps doubled relative to
training"). One environment runs one task at every requested level: one lane per level, all robots
of a level on its lane (robots in a batch never touch each other, so they can share it).

- stairs moving: a lane of flights 8 treads up, a 1.5 m landing, 8 treads down, a landing, ... for
  more than the 20 m a 1 m/s robot covers in 20 s. Up and down both: training has both rows, and 20 m
  of stairs one way would be a 15 m tower.
- slope moving: 6 m up, a 1.5 m top, 6 m down, a 1.5 m bottom, ... (grade 5 % to 50 %).
- stairs recovery / slope recovery: the robot dropped (random orientation and leg posture, motors off
  for the 2 s fall) over a 12-tread flight / a 4 m slope, at a random point along it.
- platform climbing: a flat floor, then a wall as high as the training pit of that level
  (pit_depth: 0.15 m to 1.05 m) and the platform; the robot starts facing the wall, its base
  `climb_start_distance` from it, so the 3 s measure the climb, not the approach.

- flat tracking (not the paper's; what a user asks of a moving robot): flat ground, each robot one
  constant body-frame command of FLAT_COMMANDS for 20 s - stand still, 1 m/s forward and backwards,
  0.5 m/s forward, 0.5 m/s to either side, 1 rad/s yaw either way, and one combined - under moving's
  success rule, the planar error and the yaw-rate error reported per command; under the zero command
  the planar error is the robot's drift. One level: the ground has none.

Commands are a fixed script: moving, `move_speed` along the lane, fixed in the world, with a heading
hold on the lane's direction (wz = heading_gain * heading error, legged_gym's heading command);
climbing, `climb_speed` towards the wall, fixed in the world as in training; recovery, none; flat
tracking, its table, as a joystick gives them.
"""

from __future__ import annotations

import dataclasses

import torch

from mujica import rotations
from mujica.config import Config, ConfigError, param
from mujica.terrain import EDGES, STEP_WIDTH, Feature, Layout, pit_depth

TASKS = ("stairs_moving", "slope_moving", "stairs_recovery", "slope_recovery", "platform_climbing", "flat_tracking")
# flat tracking's commands, (vx, vy, wz) in the body frame: robot k of a level gets command k % 9
FLAT_COMMANDS = (("stand", (0.0, 0.0, 0.0)), ("forward", (1.0, 0.0, 0.0)), ("backwards", (-1.0, 0.0, 0.0)),
                 ("forward_slow", (0.5, 0.0, 0.0)), ("left", (0.0, 0.5, 0.0)), ("right", (0.0, -0.5, 0.0)),
                 ("yaw_left", (0.0, 0.0, 1.0)), ("yaw_right", (0.0, 0.0, -1.0)), ("combined", (0.5, 0.3, 0.5)))
FLAT_LANE = (40.0, 24.0)  # m: 20 m of 1 m/s either way from the middle, 10 m of 0.5 m/s sideways
EVAL_LEVELS = tuple(range(1, 11))
LEAD = 1.5  # m of flat ground before a lane's first feature
LAYOUT_CELL = 0.1  # m, the layouts' cells (mujica.terrain.Layout's horizontal_scale)


def training_level(eval_level: int) -> int:
    """The training level of an evaluation level: the gaps doubled."""
    return 2 * eval_level


@dataclasses.dataclass
class TaskConfig(Config):
    """How the tasks are run; the paper fixes the success rules (mujica/env/success.py), not these."""

    move_speed: float = param(1.0, gt=0, doc="m/s: the paper's 1 m/s target velocity")
    heading_gain: float = param(0.5, ge=0, doc="1/s: wz = gain * heading error (legged_gym's heading command), so "
                                "robots hold the lane's direction")
    climb_speed: float = param(1.0, gt=0, doc="m/s towards the wall: the top of training's range, as the 3 s are short")
    climb_start_distance: float = param(0.6, gt=0, doc="m from the base centre to the wall: the head (8 cm past the "
                                        "front wheels) then starts ~0.2 m from it")
    climb_episode_s: float = param(5.0, gt=0, doc="s: the 3 s to climb, the 1 s hold, and a second of margin")
    drop_lateral: float = param(0.5, ge=0, doc="m: recovery drops uniform across the lane's centre line +- this")
    lane_width: float = param(4.0, gt=0, doc="m: a robot 2 m off its lane's centre line is counted off_lane (2 m in "
                              "20 s is only 0.1 m/s of tracking error, so success does not say it)")
    edges: str = param("vertical", choices=EDGES, doc="vertical: risers and walls are box faces, as real ones; ramp: the "
                       "former height field, every edge a one-cell ramp (to compare with numbers measured there)")


    def validate(self) -> None:
        cells = self.lane_width / LAYOUT_CELL
        if abs(cells - round(cells)) > 1e-6:
            raise ConfigError(f"config field 'TaskConfig.lane_width' = {self.lane_width}: a whole number of the "
                              f"layout's {LAYOUT_CELL} m cells (a lane's walls stand on cell edges)")


@dataclasses.dataclass(frozen=True)
class Task:
    name: str
    skill: str  # the skill registry's name of the skill this task tests
    terrain: str  # the training terrain it resembles (report labels)

    def lane(self, level: int) -> list[Feature]:
        """The lane of evaluation level `level`."""
        t = training_level(level)
        if self.name == "stairs_moving":
            flight = 8 * STEP_WIDTH
            cycle = [Feature("stairs_up", flight, t), Feature("flat", 1.5),
                     Feature("stairs_down", flight, t), Feature("flat", 1.5)]
            return [Feature("flat", LEAD), *cycle * 3]
        if self.name == "slope_moving":
            cycle = [Feature("slope_up", 6.0, t), Feature("flat", 1.5), Feature("slope_down", 6.0, t), Feature("flat", 1.5)]
            return [Feature("flat", LEAD), *cycle * 2]
        if self.name == "stairs_recovery":
            return [Feature("flat", LEAD), Feature("stairs_up", 12 * STEP_WIDTH, t), Feature("flat", 1.5)]
        if self.name == "slope_recovery":
            return [Feature("flat", LEAD), Feature("slope_up", 4.0, t), Feature("flat", 1.5)]
        if self.name == "flat_tracking":
            return [Feature("flat", FLAT_LANE[0])]
        return [Feature("flat", 3.0), Feature("step", height=self.platform_height(level)), Feature("flat", 3.0)]

    def levels(self, requested) -> list[int]:
        """The evaluation levels this task runs of those requested: flat tracking has one."""
        return [1] if self.name == "flat_tracking" else list(requested)

    def lane_width(self, cfg: TaskConfig) -> float:
        return FLAT_LANE[1] if self.name == "flat_tracking" else cfg.lane_width

    def platform_height(self, level: int) -> float:
        """m; 0 for a task without a platform."""
        return pit_depth(training_level(level)) if self.name == "platform_climbing" else 0.0

    def start_distance(self, level: int, n: int, cfg: TaskConfig, generator: torch.Generator) -> torch.Tensor:
        """(n,) distances along the lane where robots start (dropped robots: over the feature)."""
        u = torch.rand(n, generator=generator)
        if self.name.endswith("_moving"):
            return LEAD - 1.0 + 0.5 * u  # on the lead, the first feature 0.5-1 m ahead
        if self.name.endswith("_recovery"):
            length = self.lane(level)[1].length
            return LEAD + 0.5 + (length - 1.0) * u  # over the flight or slope, half a metre from its ends
        if self.name == "flat_tracking":
            return torch.full((n,), FLAT_LANE[0] / 2)
        return torch.full((n,), 3.0 - cfg.climb_start_distance)


TASK = {name: Task(name, skill, terrain) for name, skill, terrain in (
    ("stairs_moving", "move", "stairs"), ("slope_moving", "move", "slope"), ("stairs_recovery", "recover", "stairs"),
    ("slope_recovery", "recover", "slope"), ("platform_climbing", "climb", "pit"), ("flat_tracking", "move", "flat"))}


def check_tasks(tasks, levels) -> None:
    """One line naming what is wrong with the requested tasks and levels."""
    unknown = [t for t in tasks if t not in TASK]
    if unknown:
        raise ConfigError(f"unknown task '{unknown[0]}' (tasks: {', '.join(TASKS)})")
    odd = [lv for lv in levels if lv not in EVAL_LEVELS]
    if odd:
        raise ConfigError(f"evaluation level {odd[0]} is outside 1-10")
    if not tasks or not levels:
        raise ConfigError("no tasks or no levels to evaluate")
    for what, given in (("task", list(tasks)), ("level", list(levels))):
        twice = [x for k, x in enumerate(given) if x in given[:k]]
        if twice:  # each would be run, and counted, twice
            raise ConfigError(f"{what} {twice[0]} is given twice")


def task_layout(task: Task, levels: list[int], cfg: TaskConfig) -> Layout:
    """One lane per level, in the order given."""
    return Layout([task.lane(level) for level in levels], lane_width=task.lane_width(cfg), edges=cfg.edges)


def place_robots(task: Task, levels: list[int], robots: int, layout: Layout, cfg: TaskConfig,
                 generator: torch.Generator) -> dict:
    """Start points, headings, platform heights and lane index of `robots` robots per level (level-major)."""
    lane = torch.arange(len(levels)).repeat_interleave(robots)
    distance = torch.cat([task.start_distance(level, robots, cfg, generator) for level in levels])
    xy = layout.point(lane, distance)
    if task.skill == "recover":
        xy[:, 1] += cfg.drop_lateral * (2.0 * torch.rand(len(xy), generator=generator) - 1.0)
    platform = torch.tensor([task.platform_height(level) for level in levels]).repeat_interleave(robots)
    return {"xy": xy, "yaw": torch.zeros(len(xy)), "platform_height": platform, "lane": lane}


def _towards_x(env, speed: float) -> torch.Tensor:
    """(N, 3): `speed` along world +x (the lanes' direction) in each robot's body frame, wz = 0."""
    heading = rotations.yaw(env.base_quat)
    v = torch.full_like(heading, speed)
    return torch.stack([torch.cos(heading) * v, -torch.sin(heading) * v, torch.zeros_like(heading)], 1)


def move_commands(env, cfg: TaskConfig) -> torch.Tensor:
    """(N, 3): move_speed along the lane (+x) whatever the heading (moving is omnidirectional), and
    the heading held towards it."""
    commands = _towards_x(env, cfg.move_speed)
    heading = rotations.yaw(env.base_quat)
    commands[:, 2] = (cfg.heading_gain * torch.atan2(torch.sin(-heading), torch.cos(-heading))).clamp(-1.0, 1.0)
    return commands


def climb_commands(env, cfg: TaskConfig) -> torch.Tensor:
    """(N, 3): climb_speed towards +x (the wall) fixed in the world, as training's climbing commands."""
    return _towards_x(env, cfg.climb_speed)


def flat_command_index(robots: int, levels: int) -> torch.Tensor:
    """(robots x levels,) which of FLAT_COMMANDS each robot of a flat-tracking run gets (level-major)."""
    return (torch.arange(robots) % len(FLAT_COMMANDS)).repeat(levels)


def command_script(task: Task, cfg: TaskConfig, robots: int = 0, levels: int = 1):
    """The env's command script for `task` (env.command_script): sets every robot's commands. Flat
    tracking's needs the robots per level and the levels (its commands are by robot)."""
    if task.name == "flat_tracking":
        table = torch.tensor([c for _, c in FLAT_COMMANDS])[flat_command_index(robots, levels)]

        def constant(env) -> None:
            env.commands[:] = table.to(env.commands.device)
        return constant
    commands = {"move": move_commands, "climb": climb_commands}.get(task.skill)

    def script(env) -> None:
        env.commands[:] = 0.0 if commands is None else commands(env, cfg)
    return script
