"""Configuration of `MujicaEnv`. Every field says where its value comes from."""

from __future__ import annotations

import dataclasses

from mujica import robot
from mujica.config import Config, ConfigError, check_device_name, nested, param
from mujica.env.curriculum import CurriculumConfig
from mujica.motor import MotorConfig
from mujica.skills import SKILLS, SkillsConfig, default_skills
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
class RewardConfig(Config):
    """The reward terms' own parameters (mujica/env/rewards.py); each skill's weights are in its config
    (`EnvConfig.skills.<skill>.rewards`): a skill's terms never reach another skill's robots."""

    tracking_sigma: float = param(0.5, gt=0, doc="sigma of the tracking kernels, m/s (legged_gym sigma^2 0.25)")
    air_time_target: float = param(0.5, gt=0, doc="s; steps longer than this are rewarded (legged_gym)")
    gravity_sigma_sq: float = param(1.0, gt=0, doc="rad; R_gravity = exp(-angle/sigma^2): 0.04 upside down, "
                                    "a slope all the way up")
    pose_sigma_sq: float = param(1.0, gt=0, doc="rad^2; R_poserr = exp(-|q-q_stand|^2/sigma^2) over the 12 leg "
                                 "joints: 0.37 at a 1 rad total error")
    upright_angle: float = param(0.35, gt=0, doc="rad (20 deg): paper epsilon, the tilt below which R_poserr counts")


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
    flat_skill: str = param("move", doc="every robot's skill on flat ground (the grid gives each row its own): "
                            "a registered skill's name")
    clip_actions: float = param(10.0, gt=0, doc="wide enough for 100 rad/s wheel targets; stops runaway means")
    terminate_on_contact: tuple[str, ...] = param(("base",), doc="paper Sec. V-A: a base collision ends a moving "
                                                  "or climbing episode (recovery never terminates); not the head, "
                                                  "which climbing uses to feel the ledge")
    commands: CommandConfig = nested(CommandConfig)
    obs: ObsConfig = nested(ObsConfig)
    skills: SkillsConfig = dataclasses.field(default_factory=default_skills)  # one field per registered skill
    rewards: RewardConfig = nested(RewardConfig)
    randomization: RandomizationConfig = nested(RandomizationConfig)
    init: InitConfig = nested(InitConfig)
    motor: MotorConfig = nested(MotorConfig)
    terrain: TerrainConfig = nested(TerrainConfig)
    curriculum: CurriculumConfig = nested(CurriculumConfig)

    def validate(self) -> None:
        check_device_name(self.sim_device, "EnvConfig.sim_device")
        if self.flat_skill not in SKILLS:
            raise ConfigError(f"config field 'EnvConfig.flat_skill' = {self.flat_skill!r} is no skill "
                              f"(skills: {', '.join(SKILLS)})")
        unknown = [s for s in self.terminate_on_contact if s not in robot.SEGMENTS]
        if unknown:
            raise ConfigError(
                f"config field 'EnvConfig.terminate_on_contact' names unknown segment '{unknown[0]}' "
                f"(segments: {', '.join(robot.SEGMENTS)})"
            )

    @classmethod
    def from_dict(cls, data: dict, prefix: str = "") -> "EnvConfig":
        """Also a config saved when each skill's reward weights were `rewards.<skill>` and its grid rows
        `terrain.<skill>_rows`: now `skills.<skill>.rewards` and `skills.<skill>.rows`."""
        if not isinstance(data, dict):
            return super().from_dict(data, prefix)
        rewards, terrain = data.get("rewards") or {}, data.get("terrain") or {}
        moved = {(s, "rewards"): ("rewards", s) for s in SKILLS if isinstance(rewards.get(s), dict)}
        moved.update({(s, "rows"): ("terrain", f"{s}_rows") for s in SKILLS if f"{s}_rows" in terrain})
        if moved:
            data = {**data, "rewards": dict(rewards), "terrain": dict(terrain)}
            skills = data["skills"] = {k: dict(v) for k, v in data.get("skills", {}).items()}
            for (skill, field), (section, key) in moved.items():
                skills.setdefault(skill, {})[field] = data[section].pop(key)
        return super().from_dict(data, prefix)
