"""Skill (iii), fall recovery: dropped from the air in any orientation and leg posture, motors off
for the 2 s fall, then 4 s to stand up; success is a stable standing pose near the nominal one
(paper Sec. V-B), the curriculum promotes robots that end their episode in that pose. It never
terminates on a trunk contact (it starts on its back)."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import torch

from mujica import robot
from mujica.config import ConfigError, param
from mujica.env.success import is_standing
from mujica.skills import move
from mujica.skills.base import Skill, SkillConfig, check_ordinary_rows, ordinary_rows
from mujica.skills.task import LEAD, Task, training_level
from mujica.terrain import STEP_WIDTH, Feature

if TYPE_CHECKING:
    from mujica.env.env import MujicaEnv


@dataclasses.dataclass
class RecoverConfig(SkillConfig):
    # turn upright, then take the standing pose; counted only after the free fall (the policy has no say before)
    REWARDS = {
        "upright": 1.0,  # paper R_gravity
        "stand_pose": 1.0,  # paper R_poserr, only while nearly upright
        "joint_torques": -1e-4,  # as moving: flipping over still fits under the envelope
        "joint_acc": -2.5e-7,  # as moving
        "action_rate": -0.01,  # as moving
        "base_lin_vel_xy": -0.5,  # once up, stay put: there is no command to follow
    }

    indicator: float = param(-1.0, doc="zeta: one unit from moving, on the other side from climbing")
    episode_length_s: float = param(6.0, gt=0, doc="paper Sec. V-A: 2 s of free fall, then 4 s to recover")
    free_fall_s: float = param(2.0, ge=0, doc="paper Sec. V-A")
    passive_fall: bool = param(True, doc="motors off while falling: the robot lands in a posture of the "
                               "fall's making, not one the policy chose")
    drop_height: tuple[float, float] = param((0.7, 1.0), doc="m above the ground: clear of it in any "
                                             "orientation (a leg reaches 0.55 m from the base)")
    spawn_spread: float = param(3.0, ge=0, doc="m, uniform in x and y around the tile centre: robots land on "
                                "the tile's terrain (stairs, slopes...), not only its flat centre")
    success_within_s: float = param(3.5, ge=0, doc="s after the fall: a stand reached by then and held for "
                                    "success_hold_s lies within the paper's 4 s")
    success_hold_s: float = param(0.5, gt=0, doc="s: 'stable' standing")
    pose_tolerance: float = param(1.0, gt=0, doc="rad, norm of the 12 leg joints' error to the standing pose "
                                  "(0.29 rad RMS): the default pose's own PD sag under the robot's weight is 0.57 "
                                  "(median; 0.79 p90), so 0.5 failed robots standing still (docs/decisions.md)")
    max_ang_vel: float = param(0.5, gt=0, doc="rad/s: 'stable', the base no longer turning (success only: the "
                               "curriculum judges training's sampled actions, whose noise alone rocks the base at ~2)")
    commanded: bool = param(False, doc="True: recovery robots get moving's velocity commands (stage 2, paper "
                            "Sec. V-A: every environment treated equally); stage 1's recovery has none")
    rows: tuple[int, ...] = param((1, 1, 1, 1, 2, 2), doc="training grid rows per ORDINARY_TERRAINS type: 8, "
                                  "fewer than moving's (getting up hardly depends on the terrain type)")

    def validate(self) -> None:
        check_ordinary_rows("RecoverConfig.rows", self.rows)
        if self.free_fall_s >= self.episode_length_s:
            raise ConfigError("config field 'RecoverConfig.free_fall_s' must be shorter than episode_length_s")


def recover_commands(env: "MujicaEnv", env_ids: torch.Tensor, mine: torch.Tensor) -> torch.Tensor:
    """None (stage 1: stand up and stay), or moving's (`RecoverConfig.commanded`, stage 2: a fallen
    robot is commanded too, and getting up is how it earns its tracking reward)."""
    if SKILL.config(env.cfg.skills).commanded:
        return move.move_commands(env, env_ids, mine)
    move.hold_still(env, env_ids[mine])  # moving's rule, followed every step, then holds them still
    return torch.zeros(len(env_ids), 3)


def standing(env: "MujicaEnv", steady: bool = True) -> torch.Tensor:
    """Recovery's goal; `steady=False` leaves out the |w| test: the recovery curriculum's "within a
    certain range of the standard standing posture" (paper Sec. V-A), fair to training's sampled actions."""
    rec = SKILL.config(env.cfg.skills)
    legs = robot.NUM_LEG_JOINTS
    return is_standing(env.projected_gravity, env.joint_pos[:, :legs] - env.default_joint_pos[:legs],
                       env.base_ang_vel_b, upright_angle=env.cfg.rewards.upright_angle,
                       pose_tolerance=rec.pose_tolerance, max_ang_vel=rec.max_ang_vel if steady else torch.inf)


def in_standing_pose(env: "MujicaEnv") -> torch.Tensor:
    return standing(env, steady=False)


# --- evaluation: stairs and slope recovery (paper Sec. V-B) -------------------------------------------
# the robot dropped (random orientation and leg posture, motors off for the 2 s fall) over a 12-tread
# flight / a 4 m slope, at a random point along it, half a metre from its ends
def _dropped_over(kind: str, length: float) -> tuple:
    def lane(level: int) -> list[Feature]:
        return [Feature("flat", LEAD), Feature(kind, length, training_level(level)), Feature("flat", 1.5)]
    return lambda level, u, cfg: LEAD + 0.5 + (length - 1.0) * u, lane


_STAIRS_START, _STAIRS_LANE = _dropped_over("stairs_up", 12 * STEP_WIDTH)
_SLOPE_START, _SLOPE_LANE = _dropped_over("slope_up", 4.0)
TASKS = (Task("stairs_recovery", "recover", "stairs", 2, _STAIRS_LANE, _STAIRS_START, drop_lateral=True),
         Task("slope_recovery", "recover", "slope", 3, _SLOPE_LANE, _SLOPE_START, drop_lateral=True))

SKILL = Skill("recover", RecoverConfig, start="drop", terminates_on_trunk_contact=False, costs=("dc_motor",),
              commands=recover_commands, goal=standing, curriculum="goal", rows=lambda cfg: ordinary_rows(cfg.rows),
              grid_order=1, curriculum_goal=in_standing_pose,
              follow_commands=move.follow_move_commands,  # stage 2 commands recovery robots as moving's
              tasks=TASKS)
