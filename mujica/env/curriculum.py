"""Terrain curriculum (paper, Sec. V-A, after Rudin et al. 2022): every robot has a row (its skill and
terrain) and a level (its column); at the end of each episode it moves up, down or stays.

Moving and climbing are judged against what their commands asked: the displacement an ideal
tracker would have made (`commanded_displacement`, the body-frame command turned by the robot's
heading every step), capped at `promote_distance` of the tile size (legged_gym's half tile: the
robot left the tile's centre and crossed into its terrain) - the target. A robot goes up when it
covered `promote_ratio` of the target and survived `promote_time` of the episode, down when it covered
less than `demote_ratio` of it; an episode whose target is under `min_target` m (a stand-still
command) moves it neither way. Promotion and demotion thus compare like with like: an ideal tracker
is promoted whatever its command, a robot standing still demoted (rule "displacement"). The former
rule ("tile") promoted at the half tile whatever the command, which under the yaw-rate law an ideal
tracker could not reach in ~48 % of episodes.
Rows whose skill is promoted by its goal (recovery: mujica/skills/recover.py `standing`, upright near
the standing posture) go up when the episode ended at the goal, and down otherwise. Past the top level a robot goes to a random level, as Isaac Lab does, so the hardest
tiles stay populated without everything piling up there. A fraction `rehearse_fraction` of the episode
ends of robots on rehearsing rows (their skill's `rehearses`: moving's) sends the robot to a random level at or below its new one, so the easy tiles the
evaluation's level 1 is cut from keep being driven at full speed.
"""

from __future__ import annotations

import dataclasses

import torch

from mujica.config import Config, param


@dataclasses.dataclass
class CurriculumConfig(Config):
    enabled: bool = param(True)
    max_init_level: int = param(5, ge=1, doc="legged_gym: robots start on the five easiest levels")
    rule: str = param("displacement", choices=("displacement", "tile"), absent="tile",
                      doc="displacement: up and down against the ideal tracker's displacement (see the module); "
                          "tile: up at promote_distance of the tile whatever the command (legged_gym's)")
    promote_distance: float = param(0.5, gt=0, doc="fraction of the tile size: the target's cap (legged_gym: half)")
    promote_ratio: float = param(0.8, gt=0, le=1, doc="displacement rule: the share of the target to cover")
    min_target: float = param(1.0, ge=0, doc="m: a target below this moves no robot (a stand-still command "
                              "leaves the spawn area's 1 m half-width untested)")
    promote_time: float = param(0.8, gt=0, le=1, doc="fraction of the episode survived")
    demote_ratio: float = param(0.5, gt=0, le=1, doc="legged_gym: below half the commanded distance")
    rehearse_fraction: float = param(0.0, ge=0, le=1, doc="rehearsing rows (moving's): the share of episode ends sent to a random "
                                     "level at or below the robot's own, so the easy tiles keep being driven at full "
                                     "speed. 0: tried at 0.25 and 0.5 against moving's overshoot on level 1, it did "
                                     "not remove it in 290 iterations (docs/decisions.md, session 9)")


def commanded_displacement(yaw: torch.Tensor, commands: torch.Tensor, dt: float) -> torch.Tensor:
    """(N, 2) world-frame displacement over dt of a robot at heading `yaw` (N,) that tracks its body-
    frame command (vx, vy, wz) (N, 3) exactly; summed over an episode, the ideal tracker's."""
    cos, sin = torch.cos(yaw), torch.sin(yaw)
    vx, vy = commands[:, 0], commands[:, 1]
    return torch.stack([cos * vx - sin * vy, sin * vx + cos * vy], 1) * dt


class Curriculum:
    def __init__(self, cfg: CurriculumConfig, row_skills: list[str], row_terrains: list[str], num_envs: int,
                 num_levels: int, generator: torch.Generator, row_by_goal: list[bool], row_rehearses: list[bool]):
        self.cfg = cfg
        self.num_levels = num_levels
        self.generator = generator
        self.row_skills, self.row_terrains = row_skills, row_terrains
        # robots spread evenly over the rows
        self.rows = torch.arange(num_envs) % len(row_skills)
        top = min(cfg.max_init_level, num_levels) if cfg.enabled else num_levels
        self.levels = torch.randint(0, top, (num_envs,), generator=generator)
        self.by_goal = torch.tensor(row_by_goal)[self.rows]  # promoted by ending at the goal, not by distance
        self.rehearses = torch.tensor(row_rehearses)[self.rows]

    def update(self, env_ids: torch.Tensor, distance: torch.Tensor, commanded_distance: torch.Tensor,
               survived_fraction: torch.Tensor, tile_size: float, at_goal: torch.Tensor) -> None:
        """Move the robots env_ids whose episodes just ended; every argument has one entry per robot."""
        if not self.cfg.enabled or len(env_ids) == 0:
            return
        c = self.cfg
        by_goal = self.by_goal[env_ids]
        if c.rule == "displacement":
            target = commanded_distance.clamp(max=c.promote_distance * tile_size)
            counts = target >= c.min_target
            tracked = counts & (distance >= c.promote_ratio * target) & (survived_fraction >= c.promote_time)
            lagged = counts & (distance < c.demote_ratio * target)
        else:
            tracked = (distance >= c.promote_distance * tile_size) & (survived_fraction >= c.promote_time)
            lagged = distance < c.demote_ratio * commanded_distance
        up = torch.where(by_goal, at_goal, tracked)
        down = torch.where(by_goal, ~at_goal, lagged & ~tracked)
        levels = self.levels[env_ids] + up.long() - down.long()
        past_top = levels >= self.num_levels
        random_levels = torch.randint(0, self.num_levels, (len(env_ids),), generator=self.generator)
        levels = torch.where(past_top, random_levels, levels.clamp(min=0))
        if c.rehearse_fraction > 0:
            draw = torch.rand(len(env_ids), generator=self.generator)
            rehearse = self.rehearses[env_ids] & (draw < c.rehearse_fraction)
            lower = (torch.rand(len(env_ids), generator=self.generator) * (levels + 1)).long()
            levels = torch.where(rehearse, lower, levels)
        self.levels[env_ids] = levels

    def log(self) -> dict[str, float]:
        """Mean level (1-based) and the fraction at the top level, per skill and terrain."""
        out = {}
        row_names = [f"{s}_{t}" for s, t in zip(self.row_skills, self.row_terrains)]
        for name in dict.fromkeys(row_names):
            rows = torch.tensor([i for i, n in enumerate(row_names) if n == name])
            mask = torch.isin(self.rows, rows)
            if mask.any():
                levels = self.levels[mask].float()
                out[f"/curriculum/{name}/mean_level"] = float(levels.mean()) + 1.0
                out[f"/curriculum/{name}/at_top"] = float((levels == self.num_levels - 1).float().mean())
        return out
