import pytest
import torch

from mujica.env import EnvConfig


@pytest.fixture
def small_cfg():
    """A small, noise-free environment config for fast tests."""
    cfg = EnvConfig(num_envs=8, num_threads=1)
    return cfg.override("obs.noise=False")


@pytest.fixture(autouse=True)
def _torch_threads():
    torch.set_num_threads(1)
