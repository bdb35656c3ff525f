"""Configuration of `MujicaEnv`. Every field says where its value comes from."""

from __future__ import annotations

import dataclasses

from mujica import robot
from mujica.config import Config, ConfigError, nested, param
from mujica.env.curriculum import CurriculumConfig
from mujica.motor import MotorConfig
from mujica.terrain import TerrainConfig


@dataclasses.dataclass
class CommandConfig(Config):
    """Velocity commands (vx, vy, wz), resampled during the episode."""

    lin_vel_x: tuple[float, float] = param((-1.0, 1.0), doc="m/s; the paper evaluates moving at 1 m/s")
    lin_vel_y: tuple[float, float] = param((-1.0, 1.0), doc="m/s; omnidirectional, same range as x")
    ang_vel_z: tuple[float, float] = param((-1.0, 1.0), doc="rad/s; legged_gym's default range")
    max_lin_speed: float = param(1.0, gt=0, doc="m/s: |(vx, vy)| is capped here, so 'up to 1 m/s' in any direction")
    resample_time_s: float = param(10.0, gt=0, doc="legged_gym: twice per 20 s episode")
    zero_below: float = param(0.2, ge=0, doc="|v_xy| below this becomes 0 (legged_gym): stand-still examples")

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
    noise: bool = param(True)
    ang_vel_noise: float = param(0.2, ge=0, doc="rad/s")
    gravity_noise: float = param(0.05, ge=0)
    joint_pos_noise: float = param(0.01, ge=0, doc="rad")
    joint_vel_noise: float = param(1.5, ge=0, doc="rad/s")
    clip: float = param(100.0, gt=0)


@dataclasses.dataclass
class RewardConfig(Config):
    """Weights of the named reward terms in mujica/env/rewards.py (multiplied by the policy dt, as
    in legged_gym, so they read as per-second rates). 0 switches a term off."""

    track_lin_vel: float = param(1.5, ge=0, doc="paper R_cmd_v; legged_gym 1.0, raised to lead the sum")
    track_ang_vel: float = param(0.75, ge=0, doc="paper R_cmd_w; half the linear term as in legged_gym")
    tracking_sigma: float = param(0.5, gt=0, doc="sigma of both tracking kernels, m/s (legged_gym sigma^2 0.25)")
    lin_vel_z: float = param(-2.0, le=0, doc="legged_gym: no bouncing")
    ang_vel_xy: float = param(-0.05, le=0, doc="legged_gym: no rocking")
    flat_orientation: float = param(-1.0, le=0, doc="Isaac Lab flat tasks: keep the base level on flat ground")
    joint_torques: float = param(-1e-4, le=0, doc="Isaac Lab Go2: energy, between anymal's 1e-5 and 2e-4")
    joint_acc: float = param(-2.5e-7, le=0, doc="legged_gym, legs only: smooth joints")
    action_rate: float = param(-0.01, le=0, doc="legged_gym: smooth actions")
    leg_pose: float = param(0.0, le=0, doc="off: even a small pull to the default pose slowed lateral stepping")
    wheel_air_time: float = param(1.0, ge=0, doc="legged_gym's feet_air_time on the wheels: without it lateral "
                                  "commands were not learned in 10 min (error 0.35 vs 0.09 m/s)")
    air_time_target: float = param(0.5, gt=0, doc="s; steps longer than this are rewarded (legged_gym)")
    termination: float = param(-50.0, le=0, doc="-1 per fall after dt scaling: no dying early to end penalties")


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
    backend: str = param("cpu", choices=("cpu",))
    ground: str = param("flat", choices=("flat", "grid"), doc="flat plane, or the curriculum's terrain grid")
    num_threads: int = param(0, ge=0, doc="physics threads; 0: one per core")
    episode_length_s: float = param(20.0, gt=0, doc="paper: 20 s episodes for moving and climbing")
    decimation: int = param(4, ge=1, doc="paper: physics 200 Hz, policy 50 Hz")
    skill_indicator: float = param(0.0, doc="zeta for omnidirectional moving")
    clip_actions: float = param(10.0, gt=0, doc="wide enough for 100 rad/s wheel targets; stops runaway means")
    terminate_on_contact: tuple[str, ...] = param(("base", "head"), doc="the trunk touching ground ends an episode")
    commands: CommandConfig = nested(CommandConfig)
    obs: ObsConfig = nested(ObsConfig)
    rewards: RewardConfig = nested(RewardConfig)
    init: InitConfig = nested(InitConfig)
    motor: MotorConfig = nested(MotorConfig)
    terrain: TerrainConfig = nested(TerrainConfig)
    curriculum: CurriculumConfig = nested(CurriculumConfig)

    def validate(self) -> None:
        unknown = [s for s in self.terminate_on_contact if s not in robot.SEGMENTS]
        if unknown:
            raise ConfigError(
                f"config field 'EnvConfig.terminate_on_contact' names unknown segment '{unknown[0]}' "
                f"(segments: {', '.join(robot.SEGMENTS)})"
            )
