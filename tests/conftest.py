import pytest
import torch

from mujica.env import EnvConfig


@pytest.fixture
def small_cfg():
    """A small environment config for fast tests: no observation noise, no domain randomization."""
    cfg = EnvConfig(num_envs=8, num_threads=1).override("obs.noise=False")
    for item in ("friction", "base_mass", "motor_gain", "external_force", "push"):
        cfg = cfg.override(f"randomization.{item}=False")
    return cfg


@pytest.fixture(autouse=True)
def _torch_threads():
    torch.set_num_threads(1)
