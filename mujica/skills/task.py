"""An evaluation task a skill contributes (mujica/evaluate/tasks.py runs them): its lane at each
evaluation level, where its robots start on it, the commands it scripts and what its success needs.

Evaluation level L in 1..10 is training level 2 L (the paper: "level gaps doubled relative to
training"). Lanes run along world +x and start with LEAD m of flat ground.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import torch

from mujica import rotations
from mujica.terrain import Feature

LEAD = 1.5  # m of flat ground before a lane's first feature


def training_level(eval_level: int) -> int:
    """The training level of an evaluation level: the gaps doubled."""
    return 2 * eval_level


def towards_x(env, speed: float) -> torch.Tensor:
    """(N, 3): `speed` along world +x (the lanes' direction) in each robot's body frame, wz = 0."""
    heading = rotations.yaw(env.base_quat)
    v = torch.full_like(heading, speed)
    return torch.stack([torch.cos(heading) * v, -torch.sin(heading) * v, torch.zeros_like(heading)], 1)


@dataclasses.dataclass(frozen=True)
class Task:
    name: str
    skill: str  # the registered skill this task tests
    terrain: str  # the training terrain it resembles (report labels)
    order: int  # its place in the evaluation's task order (the paper's Fig. 6 order first)
    lane: Callable[[int], list[Feature]]  # evaluation level -> the lane's features
    start: Callable[[int, torch.Tensor, Any], torch.Tensor]  # (level, (n,) uniform draws, TaskConfig) -> m along it
    commands: Callable[[Any, Any], torch.Tensor] | None = None  # (env, TaskConfig) -> (N, 3) each step; None: zero
    script: Callable[[Any, int, int], Callable] | None = None  # (TaskConfig, robots, levels) -> a script by robot
    platform: Callable[[int], float] | None = None  # level -> the platform height its goal needs (None: none)
    single_level: bool = False  # one level whatever is asked (its ground has none)
    width: float | None = None  # m, its lanes' width (None: TaskConfig.lane_width)
    drop_lateral: bool = False  # starts spread across the lane's centre line (TaskConfig.drop_lateral)
    episode_s: Callable[[Any], float] | None = None  # TaskConfig -> its episode length (None: the skill's)
    climbing_command: bool = False  # its commands are what the selector's climb response answers (switching)

    def levels(self, requested) -> list[int]:
        """The evaluation levels this task runs of those requested."""
        return [1] if self.single_level else list(requested)

    def lane_width(self, cfg) -> float:
        return self.width if self.width is not None else cfg.lane_width

    def platform_height(self, level: int) -> float:
        """m; 0 for a task without a platform."""
        return self.platform(level) if self.platform is not None else 0.0

    def start_distance(self, level: int, n: int, cfg, generator: torch.Generator) -> torch.Tensor:
        """(n,) distances along the lane where robots start (dropped robots: over the feature); n
        uniform numbers are drawn whether the task uses them or not (the stream stays the tasks')."""
        return self.start(level, torch.rand(n, generator=generator), cfg)
