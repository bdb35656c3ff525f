"""Config validation: errors name the field."""

import pytest

from mujica.config import ConfigError
from mujica.env import EnvConfig
from mujica.learn.config import TrainConfig
from mujica.presets import preset


def test_unknown_field_named():
    with pytest.raises(ConfigError, match="unknown config field 'env.skills.move.rewards.track_speed'"):
        TrainConfig.from_dict({"env": {"skills": {"move": {"rewards": {"track_speed": 1.0}}}}})


def test_negative_count_named():
    with pytest.raises(ConfigError, match="EnvConfig.num_envs"):
        EnvConfig(num_envs=-4)


def test_out_of_range_named():
    with pytest.raises(ConfigError, match="MotorConfig.knee_fraction"):
        TrainConfig.from_dict({"env": {"motor": {"knee_fraction": 1.5}}})
    with pytest.raises(ConfigError, match="MoveConfig.rewards.lin_vel_z"):
        EnvConfig().override("skills.move.rewards.lin_vel_z=2.0")  # a penalty must not be positive


def test_wrong_type_named():
    with pytest.raises(ConfigError, match="EnvConfig.decimation"):
        EnvConfig(decimation=2.5)
    with pytest.raises(ConfigError, match="CommandConfig.lin_vel_x"):
        EnvConfig().override("commands.lin_vel_x=(1.0, -1.0)")


def test_unknown_segment_named():
    with pytest.raises(ConfigError, match="unknown segment 'tail'"):
        EnvConfig(terminate_on_contact=("base", "tail"))


def test_override_and_round_trip():
    cfg = preset("cpu").override("env.skills.move.rewards.action_rate=-0.02").override("env.num_envs=64")
    assert cfg.env.skills.move.rewards.action_rate == -0.02 and cfg.env.num_envs == 64
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="unknown config field 'env.nope'"):
        cfg.override("env.nope=1")


def test_presets():
    assert preset("paper").env.num_envs == 4096 and preset("paper").iterations == 30000
    with pytest.raises(ConfigError, match="unknown preset 'gpu'"):
        preset("gpu")


def test_a_config_saved_before_skills_owned_their_rewards_and_rows_loads_as_today():
    """Checkpoints written before the skill modules: env.rewards.<skill> and env.terrain.<skill>_rows."""
    today = preset("cpu").override("env.skills.recover.rewards.joint_acc=-1e-7").override("env.skills.climb.rows=2")
    saved = today.to_dict()
    env = saved["env"]
    for name, skill in env["skills"].items():
        env["rewards"][name] = skill.pop("rewards")
        env["terrain"][f"{name}_rows"] = skill.pop("rows")
    assert TrainConfig.from_dict(saved) == today
