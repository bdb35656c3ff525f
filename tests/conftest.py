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


TINY_RUN = ("env.num_envs=16", "env.num_threads=1", "num_steps_per_env=8", "iterations=2", "save_interval=1",
            "device='cpu'", "env.terrain.num_levels=2", "env.skills.move.rows=(1, 0, 0, 0, 0, 0)",
            "env.skills.recover.rows=(1, 0, 0, 0, 0, 0)", "env.skills.climb.rows=1")


@pytest.fixture(scope="session")
def tiny_runs(tmp_path_factory):
    """{algo: runner} of two-iteration runs of the cpu (P3O) and ppo presets (read them, do not resume them)."""
    from mujica.presets import preset
    from mujica.train import train

    out = {}
    for name, algo in (("cpu", "p3o"), ("ppo", "ppo")):
        cfg = preset(name)
        for item in (*TINY_RUN, f"log_root={str(tmp_path_factory.mktemp(algo))!r}"):
            cfg = cfg.override(item)
        out[algo] = train(cfg)
    return out


@pytest.fixture(scope="session")
def tiny_selector(tiny_runs, tmp_path_factory):
    """(selector.pt, the stage-1 policy.pt it drives) of a two-iteration stage-2 run over tiny_runs' P3O run."""
    import os

    from mujica.learn.selector import SelectorConfig
    from mujica.train import train

    policy = os.path.join(tiny_runs["p3o"].log_dir, "policy.pt")
    cfg = SelectorConfig(policy=policy)
    for item in (*TINY_RUN, f"log_root={str(tmp_path_factory.mktemp('selector'))!r}"):
        cfg = cfg.override(item)
    runner = train(cfg)
    return os.path.join(runner.log_dir, "selector.pt"), policy


def record_episodes(steps: int) -> list:
    """8 robots x `steps` zero-action steps: [(observations (8, 58), ids whose episode starts with them)],
    with 10-step move and climb episodes so that windows restart mid-recording."""
    from mujica.env import EnvConfig, MujicaEnv

    cfg = EnvConfig(num_envs=8, num_threads=1)
    cfg = cfg.override("skills.move.episode_length_s=0.2").override("skills.climb.episode_length_s=0.2")
    env = MujicaEnv(cfg)
    obs, fresh = env.get_observations()["policy"].clone(), torch.arange(8)
    frames = []
    for _ in range(steps):
        frames.append((obs, fresh))
        next_obs, _, _, extras = env.step(torch.zeros(8, 16))
        obs, fresh = next_obs["policy"].clone(), extras["terminal_ids"].clone()
    assert sum(len(ids) for _, ids in frames[1:]) > 0  # some windows did restart
    return frames


class EmulatorProcess:
    """`python -m mujica.deploy.dds` (the emulated robot on DDS) in its own process, as the robot is; a
    context manager: on exit it is interrupted and `output` holds its summary line(s)."""

    def __init__(self, domain: int, seconds: float = 60.0):
        import os
        import subprocess
        import sys

        self.output = ""
        self.process = subprocess.Popen(
            [sys.executable, "-m", "mujica.deploy.dds", "--domain", str(domain), "--seconds", str(seconds)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"))

    def __enter__(self) -> "EmulatorProcess":
        return self

    def __exit__(self, *exc) -> None:
        import signal
        import subprocess

        self.process.send_signal(signal.SIGINT)
        try:
            self.output = self.process.communicate(timeout=10)[0]
        except subprocess.TimeoutExpired:  # the summary is printed before the process's teardown
            self.process.kill()
            self.output = self.process.communicate()[0]
