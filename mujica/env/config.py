"""Configuration of `MujicaEnv`. Every field says where its value comes from."""

from __future__ import annotations

import dataclasses

from mujica import robot
from mujica.config import Config, ConfigError, check_device_name, nested, param
from mujica.env.curriculum import CurriculumConfig
from mujica.motor import MotorConfig
from mujica.terrain import TerrainConfig


@dataclasses.dataclass
class CommandConfig(Config):
    """Velocity commands (vx, vy, wz) in the body frame, resampled during the episode, by one of two laws:
    - heading (legged_gym's heading commands, made straight): each episode a direction of travel in the
      world, each draw a speed from zero_below to max_lin_speed; the yaw rate steers to a target heading (wz =
      heading_gain x its error, within ang_vel_z) in heading_fraction of the draws, else it is a
      constant rate from ang_vel_z; stand_fraction of the draws are exactly zero. The body-frame
      (vx, vy) follows the robot's heading every step, so the travel is straight in the world and an
      ideal tracker's displacement is what it was asked to cover: the curriculum can compare with it.
      Forward, sideways and backwards all come: the target heading is drawn apart from the travel.
    - yaw_rate: (vx, vy, wz) uniform in the ranges, constant between draws (the former law: its
      circles kept ideal trackers near the spawn area, and the curriculum low)."""

    law: str = param("heading", choices=("heading", "yaw_rate"), absent="yaw_rate",
                     doc="heading: straight travel, steered or spinning (see the class); yaw_rate: uniform (vx, vy, wz)")
    lin_vel_x: tuple[float, float] = param((-1.0, 1.0), doc="m/s, the yaw_rate law; the paper evaluates moving at 1 m/s")
    lin_vel_y: tuple[float, float] = param((-1.0, 1.0), doc="m/s, the yaw_rate law; omnidirectional, same range as x")
    ang_vel_z: tuple[float, float] = param((-1.0, 1.0), doc="rad/s; legged_gym's default range")
    max_lin_speed: float = param(1.0, gt=0, doc="m/s: |(vx, vy)| is capped here, so 'up to 1 m/s' in any direction")
    resample_time_s: float = param(10.0, gt=0, doc="legged_gym: twice per 20 s episode")
    zero_below: float = param(0.2, ge=0, doc="m/s: yaw_rate law, |v_xy| below this becomes 0 (legged_gym: stand-still "
                              "examples); heading law, the slowest speed drawn (its stand-still is stand_fraction's)")
    heading_fraction: float = param(0.75, ge=0, le=1, doc="heading law: the share of draws steering to a heading; "
                                    "the rest spin at a constant rate (trains yaw-rate tracking while travelling)")
    heading_gain: float = param(0.5, ge=0, doc="1/s: wz = gain x heading error (legged_gym's 0.5; the evaluation's)")
    stand_fraction: float = param(0.1, ge=0, le=1, doc="heading law: the share of draws that are exactly zero: a "
                                  "policy that creeps under a zero command (v6: 0.28 m/s) has too few of them")

    def validate(self) -> None:
        for name in ("lin_vel_x", "lin_vel_y", "ang_vel_z"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ConfigError(f"config field 'CommandConfig.{name}' = {(lo, hi)}: low must be <= high")


@dataclasses.dataclass
class ObsConfig(Config):
    """Observation scales (legged_gym's, so values are O(1)) and uniform noise in physical units
    (legged_gym's noise levels). The critic sees the noise-free values."""

    ang_vel_scale: float = param(0.25, gt=0)
    lin_vel_scale: float = param(2.0, gt=0)
    joint_pos_scale: float = param(1.0, gt=0)
    joint_vel_scale: float = param(0.05, gt=0)
    command_scale: tuple[float, float, float] = param((2.0, 2.0, 0.25))
    height_scale: float = param(5.0, gt=0)
    wheel_distance_scale: float = param(5.0, gt=0, doc="wheel-ground distances are ~0-0.2 m")
    skill_indicator: bool = param(True, doc="False: zeta is observed as 0 by every robot, in o_t and so in the "
                                  "critic's copy of it (Eq. 3): the paper's 'w/o indicator' policies, with the "
                                  "observation's layout (58 values) and the deploy loop unchanged")
    noise: bool = param(True)
    ang_vel_noise: float = param(0.2, ge=0, doc="rad/s")
    gravity_noise: float = param(0.05, ge=0)
    joint_pos_noise: float = param(0.01, ge=0, doc="rad")
    joint_vel_noise: float = param(1.5, ge=0, doc="rad/s")
    clip: float = param(100.0, gt=0)


@dataclasses.dataclass
class SkillRewards(Config):
    """One skill's reward: a weight for every named term in mujica/env/rewards.py, multiplied by the
    policy dt (legged_gym), so they read as per-second rates. 0 switches a term off, and every term is
    off here: each skill's class below sets its own. Every skill can weight every term, so one reward
    for all skills (the no-indicator-shared preset) is a config. The order is the sum's (each skill's
    terms keep the order they have always been added in)."""

    track_lin_vel: float = param(0.0, ge=0)
    track_ang_vel: float = param(0.0, ge=0)
    lin_vel_z: float = param(0.0, le=0)
    ang_vel_xy: float = param(0.0, le=0)
    flat_orientation: float = param(0.0, le=0)
    upright: float = param(0.0, ge=0)
    stand_pose: float = param(0.0, ge=0)
    joint_torques: float = param(0.0, le=0)
    joint_acc: float = param(0.0, le=0)
    action_rate: float = param(0.0, le=0)
    leg_pose: float = param(0.0, le=0)
    wheel_air_time: float = param(0.0, ge=0)
    termination: float = param(0.0, le=0)
    base_lin_vel_xy: float = param(0.0, le=0)
    torque_excess: float = param(0.0, le=0)


@dataclasses.dataclass
class MoveRewards(SkillRewards):
    """Skill (i), omnidirectional moving."""

    track_lin_vel: float = param(1.5, ge=0, doc="paper R_cmd_v; legged_gym 1.0, raised to lead the sum")
    track_ang_vel: float = param(0.75, ge=0, doc="paper R_cmd_w; half the linear term as in legged_gym")
    lin_vel_z: float = param(-2.0, le=0, doc="legged_gym: no bouncing")
    ang_vel_xy: float = param(-0.05, le=0, doc="legged_gym: no rocking")
    flat_orientation: float = param(-1.0, le=0, doc="Isaac Lab flat tasks: keep the base level")
    joint_torques: float = param(-1e-4, le=0, doc="Isaac Lab Go2: energy, between anymal's 1e-5 and 2e-4")
    joint_acc: float = param(-2.5e-7, le=0, doc="legged_gym, legs only: smooth joints")
    action_rate: float = param(-0.01, le=0, doc="legged_gym: smooth actions")
    leg_pose: float = param(0.0, le=0, doc="off: a pull to the default pose slows lateral stepping (docs/decisions.md)")
    wheel_air_time: float = param(1.0, ge=0, doc="legged_gym's feet_air_time on the wheels: lateral commands are "
                                  "met by stepping, which this rewards (docs/decisions.md)")
    termination: float = param(-50.0, le=0, doc="-1 per fall after dt scaling: no dying early to end penalties")


@dataclasses.dataclass
class ClimbRewards(SkillRewards):
    """Skill (ii), high-platform climbing: track the linear command towards the wall, nothing on the
    base's attitude or vertical motion (climbing needs both), the same smoothness terms as moving."""

    track_lin_vel: float = param(1.5, ge=0, doc="paper R_cmd_v, as for moving; body frame, so driving "
                                 "up the wall with the base pitched up still counts")
    joint_torques: float = param(-1e-4, le=0, doc="as moving")
    joint_acc: float = param(-2.5e-7, le=0, doc="as moving")
    action_rate: float = param(-0.01, le=0, doc="as moving")
    termination: float = param(-50.0, le=0, doc="as moving")


@dataclasses.dataclass
class RecoverRewards(SkillRewards):
    """Skill (iii), fall recovery: turn upright, then take the standing pose. Counted only after the
    free fall (the policy has no say before)."""

    upright: float = param(1.0, ge=0, doc="paper R_gravity")
    stand_pose: float = param(1.0, ge=0, doc="paper R_poserr, only while nearly upright")
    joint_torques: float = param(-1e-4, le=0, doc="as moving: flipping over still fits under the envelope")
    joint_acc: float = param(-2.5e-7, le=0, doc="as moving")
    action_rate: float = param(-0.01, le=0, doc="as moving")
    base_lin_vel_xy: float = param(-0.5, le=0, doc="once up, stay put: there is no command to follow")


@dataclasses.dataclass
class RewardConfig(Config):
    """Per-skill reward weights: a skill's terms never reach another skill's robots (`shared` gives
    every skill the same ones)."""

    tracking_sigma: float = param(0.5, gt=0, doc="sigma of the tracking kernels, m/s (legged_gym sigma^2 0.25)")
    air_time_target: float = param(0.5, gt=0, doc="s; steps longer than this are rewarded (legged_gym)")
    gravity_sigma_sq: float = param(1.0, gt=0, doc="rad; R_gravity = exp(-angle/sigma^2): 0.04 upside down, "
                                    "a slope all the way up")
    pose_sigma_sq: float = param(1.0, gt=0, doc="rad^2; R_poserr = exp(-|q-q_stand|^2/sigma^2) over the 12 leg "
                                 "joints: 0.37 at a 1 rad total error")
    upright_angle: float = param(0.35, gt=0, doc="rad (20 deg): paper epsilon, the tilt below which R_poserr counts")
    move: MoveRewards = nested(MoveRewards)
    climb: ClimbRewards = nested(ClimbRewards)
    recover: RecoverRewards = nested(RecoverRewards)

    def shared(self) -> "RewardConfig":
        """One reward for every skill: the union of the skills' terms, each at the weight the skills that
        use it give it (they agree on every shared term; refused if not)."""
        union = {}
        for skill in (self.move, self.climb, self.recover):
            for f in dataclasses.fields(SkillRewards):
                weight = getattr(skill, f.name)
                if weight != 0.0 and union.setdefault(f.name, weight) != weight:
                    raise ConfigError(f"reward term '{f.name}' has different weights in different skills: no union")
        return dataclasses.replace(self, **{name: cls(**union) for name, cls in (
            ("move", MoveRewards), ("climb", ClimbRewards), ("recover", RecoverRewards))})


@dataclasses.dataclass
class MoveSkill(Config):
    indicator: float = param(0.0, doc="zeta: 0, as the single-skill moving policies before it")
    episode_length_s: float = param(20.0, gt=0, doc="paper Sec. V-A")
    success_tolerance: float = param(0.25, gt=0, doc="m/s: success = no fall in the episode and a mean "
                                     "velocity error below this (a quarter of the paper's 1 m/s command)")
    success_settle_s: float = param(1.0, ge=0, doc="s from the start the velocity error does not count: "
                                    "the robot starts from rest")


@dataclasses.dataclass
class ClimbSkill(Config):
    indicator: float = param(1.0, doc="zeta: one unit from moving, so the normalized input tells them apart")
    episode_length_s: float = param(20.0, gt=0, doc="paper Sec. V-A")
    speed: tuple[float, float] = param((0.5, 1.0), doc="m/s, command towards a wall in a random world "
                                       "direction (the paper climbs in any direction)")
    success_within_s: float = param(3.0, gt=0, doc="paper V-B: on the platform within 3 s of the start")
    success_hold_s: float = param(1.0, gt=0, doc="... and stable there (upright, no trunk contact) this long")
    platform_margin: float = param(0.05, ge=0, doc="m: the ground under the base within this of the pit's rim")
    clock_start_distance: float = param(0.6, gt=0, doc="m from the wall where the 3 s begin in training: where "
                                        "the evaluation starts its robots (TaskConfig.climb_start_distance)")

    def validate(self) -> None:
        if not 0 < self.speed[0] <= self.speed[1]:
            raise ConfigError(f"config field 'ClimbSkill.speed' = {self.speed}: need 0 < low <= high")


@dataclasses.dataclass
class RecoverSkill(Config):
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

    def validate(self) -> None:
        if self.free_fall_s >= self.episode_length_s:
            raise ConfigError("config field 'RecoverSkill.free_fall_s' must be shorter than episode_length_s")


@dataclasses.dataclass
class SkillsConfig(Config):
    """The three skills (paper Sec. III): each robot's skill is fixed by its terrain row in stage 1."""

    move: MoveSkill = nested(MoveSkill)
    climb: ClimbSkill = nested(ClimbSkill)
    recover: RecoverSkill = nested(RecoverSkill)

    def validate(self) -> None:
        zetas = [self.move.indicator, self.climb.indicator, self.recover.indicator]
        if len(set(zetas)) != 3:
            raise ConfigError(f"config fields 'SkillsConfig.*.indicator' = {zetas}: each skill needs its own value")


@dataclasses.dataclass
class RandomizationConfig(Config):
    """Domain randomization, paper Table II, per environment; each item can be switched off."""

    friction: bool = param(True)
    static_friction: tuple[float, float] = param((0.6, 1.0), doc="paper Table II")
    dynamic_friction: tuple[float, float] = param((0.4, 0.8), doc="paper Table II")
    base_mass: bool = param(True)
    base_mass_bias: tuple[float, float] = param((-1.0, 3.0), doc="kg, paper Table II")
    motor_gain: bool = param(True)
    motor_gain_range: tuple[float, float] = param((0.8, 1.2), doc="paper Table II; drawn per joint")
    external_force: bool = param(True)
    force_range: tuple[float, float] = param((-10.0, 10.0), doc="N per world axis, paper Table II")
    force_interval_s: tuple[float, float] = param((2.0, 3.0), doc="s, paper Table II; held in between")
    push: bool = param(True)
    push_velocity: tuple[float, float] = param((-1.0, 1.0), doc="m/s added along world x or y, paper Table II")
    push_interval_s: tuple[float, float] = param((8.0, 12.0), doc="s, paper Table II")

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, tuple) and value[0] > value[1]:
                raise ConfigError(f"config field 'RandomizationConfig.{f.name}' = {value}: low must be <= high")
        if self.dynamic_friction[0] < 0 or self.static_friction[0] < 0:
            raise ConfigError("config fields 'RandomizationConfig.*_friction' must be >= 0")
        if self.force_interval_s[0] <= 0 or self.push_interval_s[0] <= 0:
            raise ConfigError("config fields 'RandomizationConfig.*_interval_s' must be > 0")


@dataclasses.dataclass
class InitConfig(Config):
    """Where a robot starts an episode."""

    base_height: float = param(0.42, gt=0, doc="m; the stance at the default pose settles at ~0.39-0.41")
    joint_pos_noise: float = param(0.1, ge=0, doc="rad, uniform around the default pose")
    base_vel_noise: float = param(0.2, ge=0, doc="m/s and rad/s, uniform per axis")
    spawn_noise: float = param(0.5, ge=0, doc="m, uniform in x and y around the tile centre (inside its flat area)")


@dataclasses.dataclass
class EnvConfig(Config):
    num_envs: int = param(1024, ge=1)
    seed: int = param(0, ge=0)
    backend: str = param("cpu", choices=("cpu", "warp"), doc="physics: mujoco.batch on the CPU, or MuJoCo Warp "
                         "(GPU, or Warp's CPU device for tests); `mujica train` picks warp when CUDA is there")
    sim_device: str = param("auto", doc="warp backend's device: auto = cuda when available, else cpu")
    ground: str = param("flat", choices=("flat", "grid"), doc="flat plane, or the curriculum's terrain grid")
    num_threads: int = param(0, ge=0, doc="physics threads; 0: one per core")
    decimation: int = param(4, ge=1, doc="paper: physics 200 Hz, policy 50 Hz")
    flat_skill: str = param("move", choices=("move", "recover"), doc="every robot's skill on flat ground "
                            "(the grid gives each row its own)")
    clip_actions: float = param(10.0, gt=0, doc="wide enough for 100 rad/s wheel targets; stops runaway means")
    terminate_on_contact: tuple[str, ...] = param(("base",), doc="paper Sec. V-A: a base collision ends a moving "
                                                  "or climbing episode (recovery never terminates); not the head, "
                                                  "which climbing uses to feel the ledge")
    commands: CommandConfig = nested(CommandConfig)
    obs: ObsConfig = nested(ObsConfig)
    skills: SkillsConfig = nested(SkillsConfig)
    rewards: RewardConfig = nested(RewardConfig)
    randomization: RandomizationConfig = nested(RandomizationConfig)
    init: InitConfig = nested(InitConfig)
    motor: MotorConfig = nested(MotorConfig)
    terrain: TerrainConfig = nested(TerrainConfig)
    curriculum: CurriculumConfig = nested(CurriculumConfig)

    def validate(self) -> None:
        check_device_name(self.sim_device, "EnvConfig.sim_device")
        unknown = [s for s in self.terminate_on_contact if s not in robot.SEGMENTS]
        if unknown:
            raise ConfigError(
                f"config field 'EnvConfig.terminate_on_contact' names unknown segment '{unknown[0]}' "
                f"(segments: {', '.join(robot.SEGMENTS)})"
            )
