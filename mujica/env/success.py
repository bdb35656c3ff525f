"""Success as the paper defines it (Sec. V-B), written once: training's logs, the curriculum's goal
test and `mujica eval` all read it from here.

Goals are pure functions of named state tensors (tests build the states by hand); each skill feeds its
own from the environment (mujica/skills/: recovery's `standing`, climbing's `on_platform`). `SuccessTracker` follows the goals through an
episode and says at its end whether it succeeded:

- moving ("maintaining a 1 m/s target velocity for 20 s"), or any skill without a goal: the episode
  runs its full length with no base collision, and "holds" the velocity: the mean planar speed error
  |v_cmd - v| over the steps after the first `success_settle_s` (moving's 1 s: the start from rest) is
  at most its `success_tolerance` (0.25 m/s, a quarter of the command);
- climbing ("onto the platform within 3 s and maintaining stability"): on the platform - the ground
  under the base at the rim's height, upright, trunk clear - for `success_hold_s` without a break,
  that stretch begun within `success_within_s` of the episode start (in training, of the moment
  the robot would be as near the wall as the evaluation starts it: `SuccessTracker.delay`);
- recovery ("a stable standing pose similar to the nominal posture in 4 s"): standing - upright, the
  leg joints near the standing pose, the base not turning - for `success_hold_s`, begun within
  `success_within_s` after the passive fall (3.5 s + 0.5 s: inside the paper's 4 s).

An episode's record (`episode_record`) carries its success beside its fall, tracking error and
DC-motor violations, so the training logs and the evaluation count the same things.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from mujica import robot
from mujica.env.rewards import tilt

if TYPE_CHECKING:
    from mujica.env.env import MujicaEnv
    from mujica.skills import Skill, SkillsConfig

FALLEN_TILT = 1.0  # rad: a base tilted more than this, or on the ground, has fallen (the test)
_BASE = robot.SEGMENTS.index("base")


# --- goals as functions of the state -----------------------------------------------------------------
def is_standing(projected_gravity: torch.Tensor, leg_pos_error: torch.Tensor, base_ang_vel: torch.Tensor, *,
                upright_angle: float, pose_tolerance: float, max_ang_vel: float) -> torch.Tensor:
    """(N,) bool: tilt below upright_angle, |q_legs - q_stand| (N, 12) within pose_tolerance (norm),
    |angular velocity| within max_ang_vel."""
    return ((tilt(projected_gravity) < upright_angle) & (leg_pos_error.norm(dim=1) <= pose_tolerance)
            & (base_ang_vel.norm(dim=1) <= max_ang_vel))


def is_on_platform(ground_under_base: torch.Tensor, rim_height: torch.Tensor, projected_gravity: torch.Tensor,
                   trunk_contact: torch.Tensor, *, upright_angle: float) -> torch.Tensor:
    """(N,) bool: the ground under the base is at least rim_height (the platform's top less a margin),
    the base is upright and the trunk touches nothing. rim_height NaN: no platform, never."""
    return (ground_under_base >= rim_height) & (tilt(projected_gravity) < upright_angle) & ~trunk_contact


def fallen(env: "MujicaEnv") -> torch.Tensor:
    """(N,) robots that have fallen: base tilted more than FALLEN_TILT or the base touching anything
    (read from the contacts, whatever segments end an episode: stage 2's end none)."""
    return (tilt(env.projected_gravity) > FALLEN_TILT) | env.contact[:, _BASE]


# --- the tracker ---------------------------------------------------------------------------------------
def success_window(skill: "Skill", skills: "SkillsConfig") -> tuple[float, float]:
    """(seconds the goal must hold, latest second from the episode start a successful hold may begin)."""
    if skill.goal is None:
        return 0.0, 0.0
    cfg = skill.config(skills)
    return cfg.success_hold_s, skill.passive_s(skills) + cfg.success_within_s


class SuccessTracker:
    """Per-environment success bookkeeping over an episode (the rules in the module docstring)."""

    def __init__(self, cfg: "SkillsConfig", registry: tuple["Skill", ...], skill: torch.Tensor, dt: float):
        self.cfg, self.registry, self.dt = cfg, registry, dt
        n = len(skill)
        self.streak = torch.zeros(n, dtype=torch.long)  # consecutive steps the goal has held
        self.reached = torch.zeros(n, dtype=torch.bool)
        self.speed_error_sum = torch.zeros(n)
        self.yaw_error_sum = torch.zeros(n)
        self.speed_error_steps = torch.zeros(n)
        self.delay_s = torch.zeros(n)  # per episode: when its success window opens (climbing: near the wall)
        self.at_goal = torch.zeros(n, dtype=torch.bool)
        # every robot's tracking error skips the velocity-tracking skill's settling: one clock for all records
        trackers = [s.config(cfg) for s in registry if s.goal is None]
        self.settle_steps = round(trackers[0].success_settle_s / dt) if trackers else 0
        self.assign(skill)

    def assign(self, skill: torch.Tensor) -> None:
        """The robots' skills (after a change of assignment)."""
        self.skill = skill
        hold, start_by = zip(*(success_window(s, self.cfg) for s in self.registry))
        self.hold_steps = torch.round(torch.tensor(hold) / self.dt).long().clamp(min=1)[skill]
        self.start_by_s = torch.tensor(start_by)[skill]
        self.tracks_velocity = torch.tensor([s.goal is None for s in self.registry])[skill]
        self.tolerance = torch.tensor([s.config(self.cfg).success_tolerance if s.goal is None else 0.0
                                       for s in self.registry])[skill]

    def reset(self, env_ids: torch.Tensor) -> None:
        self.streak[env_ids] = 0
        self.reached[env_ids] = False
        self.speed_error_sum[env_ids] = 0.0
        self.yaw_error_sum[env_ids] = 0.0
        self.speed_error_steps[env_ids] = 0.0
        self.delay_s[env_ids] = 0.0

    def delay(self, env_ids: torch.Tensor, seconds: torch.Tensor) -> None:
        """Open the success window of env_ids' episodes `seconds` later (after their reset)."""
        self.delay_s[env_ids] = seconds.to(self.delay_s)

    def goal(self, env: "MujicaEnv") -> torch.Tensor:
        """(N,) bool: each robot at its own skill's goal (never for a skill without one)."""
        goal = torch.zeros(env.num_envs, dtype=torch.bool)
        for i, s in enumerate(self.registry):
            if s.goal is not None:
                goal = torch.where(self.skill == i, s.goal(env), goal)
        return goal

    def update(self, env: "MujicaEnv") -> None:
        """After a step: extend or break the goal streaks; accumulate the speed error past the settling."""
        self.at_goal = self.goal(env)  # also the curriculum's test at an episode's end
        self.update_from(self.at_goal, env.episode_length_buf,
                         (env.commands[:, :2] - env.base_lin_vel_b[:, :2]).norm(dim=1),
                         (env.commands[:, 2] - env.base_ang_vel_b[:, 2]).abs())

    def update_from(self, at_goal: torch.Tensor, episode_steps: torch.Tensor, speed_error: torch.Tensor,
                    yaw_error: torch.Tensor | None = None) -> None:
        """The same from the state's values: goal flags, steps since the episode start (this one
        included), planar speed error (m/s), yaw-rate error (rad/s)."""
        self.streak = torch.where(at_goal, self.streak + 1, 0)
        started_s = (episode_steps - self.streak + 1).float() * self.dt  # the time of the streak's first state
        self.reached |= (self.streak >= self.hold_steps) & (started_s <= self.delay_s + self.start_by_s + 1e-6)
        settled = (episode_steps > self.settle_steps).float()
        self.speed_error_sum += speed_error * settled
        if yaw_error is not None:
            self.yaw_error_sum += yaw_error * settled
        self.speed_error_steps += settled

    def tracking_error(self, env_ids: torch.Tensor) -> torch.Tensor:
        """Mean planar speed error (m/s) after the settling, NaN before any step past it."""
        steps = self.speed_error_steps[env_ids]
        return torch.where(steps > 0, self.speed_error_sum[env_ids] / steps.clamp(min=1.0), torch.nan)

    def yaw_error(self, env_ids: torch.Tensor) -> torch.Tensor:
        """Mean yaw-rate error (rad/s) after the settling, NaN before any step past it."""
        steps = self.speed_error_steps[env_ids]
        return torch.where(steps > 0, self.yaw_error_sum[env_ids] / steps.clamp(min=1.0), torch.nan)

    def success(self, env_ids: torch.Tensor, ran_full_length: torch.Tensor) -> torch.Tensor:
        """Whether the episodes of env_ids, ending now, succeeded. ran_full_length: each reached its
        last step with no base collision (moving's first condition)."""
        error = self.tracking_error(env_ids)
        moved = ran_full_length & (error <= self.tolerance[env_ids])  # NaN compares False
        return torch.where(self.tracks_velocity[env_ids], moved, self.reached[env_ids])


# --- the episode record ---------------------------------------------------------------------------------
RECORD_FIELDS = ("skill", "success", "fall", "diverged", "time_out", "full", "length_s", "tracking_error",
                 "yaw_error", "violation_rate")


def episode_record(env: "MujicaEnv", env_ids: torch.Tensor, time_outs: torch.Tensor, success: torch.Tensor) -> dict:
    """{field: (n,) tensor} of the episodes of env_ids, ending now (RECORD_FIELDS):
    fall = ended by a base collision (not a failed simulation, which is `diverged`);
    full = the episode ran from its skill's start (not one of training's spread first episodes, whose
    success is not counted);
    tracking_error = mean planar speed error after the settling (m/s, NaN if none; under a zero command
    the robot's drift); yaw_error = mean yaw-rate error after the settling (rad/s);
    violation_rate = share of the episode's active joint-steps at the DC-motor limit."""
    diverged = env.diverged[env_ids]
    active = env.active_joint_steps[env_ids]
    return {
        "skill": env.skill[env_ids],
        "success": success,
        "fall": env.terminated[env_ids] & ~diverged,
        "diverged": diverged,
        "time_out": time_outs[env_ids],
        "full": env.full_episode[env_ids],
        "length_s": env.episode_length_buf[env_ids].float() * env.dt,
        "tracking_error": env.success.tracking_error(env_ids),
        "yaw_error": env.success.yaw_error(env_ids),
        "violation_rate": torch.where(active > 0, env.at_limit_joint_steps[env_ids] / active.clamp(min=1.0), 0.0),
    }
