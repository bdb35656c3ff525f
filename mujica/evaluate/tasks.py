"""The evaluation tasks (the paper's five, Sec. V-B, and flat tracking) as layouts, starts and
command scripts. Each skill contributes its own (mujica/skills/task.py `Task`, in its module):

- stairs moving / slope moving: lanes of stairs or slopes up and down, the robot commanded along
  them (`move_speed`, fixed in the world, with a heading hold on the lane's direction);
- stairs recovery / slope recovery: the robot dropped over a flight / a slope;
- platform climbing: a wall as high as the training pit of that level, the robot starting
  `climb_start_distance` from it, commanded at it (`climb_speed`);
- flat tracking (not the paper's; what a user asks of a moving robot): flat ground, each robot one
  constant body-frame command of FLAT_COMMANDS for 20 s under moving's success rule, the planar and
  yaw-rate errors reported per command; one level: the ground has none.

One environment runs one task at every requested level: one lane per level, all robots of a level on
its lane (robots in a batch never touch each other, so they can share it). Evaluation level L is
training level 2 L.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import torch

from mujica.config import Config, ConfigError, param
from mujica.skills import REGISTRY
from mujica.skills.move import FLAT_COMMANDS, flat_command_index  # noqa: F401 - flat tracking's table, reported by run
from mujica.skills.task import LEAD, Task, training_level  # noqa: F401
from mujica.terrain import EDGES, Layout


class _Tasks(Mapping):
    """{name: Task} of the registered skills' tasks, in the evaluation's order: a live view."""

    def _now(self) -> dict[str, Task]:
        return {t.name: t for t in sorted((t for s in REGISTRY for t in s.tasks), key=lambda t: t.order)}

    def __getitem__(self, name: str) -> Task:
        return self._now()[name]

    def __iter__(self):
        return iter(self._now())

    def __len__(self) -> int:
        return len(self._now())


TASK: Mapping[str, Task] = _Tasks()
TASKS = tuple(TASK)  # the evaluation's default tasks: the built-in skills', the paper's Fig. 6 order first
EVAL_LEVELS = tuple(range(1, 11))
LAYOUT_CELL = 0.1  # m, the layouts' cells (mujica.terrain.Layout's horizontal_scale)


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


def check_tasks(tasks, levels) -> None:
    """One line naming what is wrong with the requested tasks and levels."""
    unknown = [t for t in tasks if t not in TASK]
    if unknown:
        raise ConfigError(f"unknown task '{unknown[0]}' (tasks: {', '.join(TASK)})")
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
    if task.drop_lateral:
        xy[:, 1] += cfg.drop_lateral * (2.0 * torch.rand(len(xy), generator=generator) - 1.0)
    platform = torch.tensor([task.platform_height(level) for level in levels]).repeat_interleave(robots)
    return {"xy": xy, "yaw": torch.zeros(len(xy)), "platform_height": platform, "lane": lane}


def command_script(task: Task, cfg: TaskConfig, robots: int = 0, levels: int = 1):
    """The env's command script for `task` (env.command_script): sets every robot's commands. A task
    whose commands are by robot (flat tracking's) needs the robots per level and the levels."""
    if task.script is not None:
        return task.script(cfg, robots, levels)

    def script(env) -> None:
        env.commands[:] = 0.0 if task.commands is None else task.commands(env, cfg)
    return script
