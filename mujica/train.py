"""Stage-1 training on `MujicaEnv`: P3O with the state estimator (mujica/learn/runner.py, the
default), or rsl_rl's own PPO and runner, unmodified (`algo="ppo"`, the paper's vanilla baseline).

`TrainConfig` holds the environment config and the learners'; presets are functions returning
one. Checkpoints are written atomically (a temporary file, then a rename). P3O's hold everything
to continue exactly; the PPO baseline's hold networks, optimizer, normalizers, iteration, configs
and random-number states (its robots restart fresh episodes on resume).
"""

from __future__ import annotations

import dataclasses
import glob
import json
import os
import re
import time

import torch
from rsl_rl.runners import OnPolicyRunner

from mujica.config import Config, ConfigError, nested, param
from mujica.env import EnvConfig, MujicaEnv
from mujica.learn.estimator import EstimatorConfig
from mujica.learn.p3o import P3OConfig, PPOConfig


@dataclasses.dataclass
class TrainConfig(Config):
    env: EnvConfig = nested(EnvConfig)
    algo: str = param("p3o", choices=("p3o", "ppo"), doc="p3o: ours (paper); ppo: rsl_rl's, the baseline")
    p3o: P3OConfig = nested(P3OConfig)
    estimator: EstimatorConfig = nested(EstimatorConfig)
    ppo: PPOConfig = nested(PPOConfig)
    iterations: int = param(1500, ge=1)
    num_steps_per_env: int = param(24, ge=1, doc="legged_gym: 24 steps x envs per iteration")
    save_interval: int = param(50, ge=1, doc="a killed run loses at most this many iterations")
    actor_hidden_dims: tuple[int, ...] = param((128, 128, 128), doc="Isaac Lab's flat-ground MLP: the update stays cheap on 2 cores")
    critic_hidden_dims: tuple[int, ...] = param((128, 128, 128))
    cost_critic_hidden_dims: tuple[int, ...] = param((64, 64), doc="P3O's constraint critics: a violation count "
                                                     "is a simpler target than the return, and two more 128^3 "
                                                     "critics doubled the update on 2 cores")
    init_noise_std: float = param(1.0, gt=0)
    log_root: str = param("runs")
    run_name: str = param("")
    device: str = param("auto", doc="learner device: auto = cuda when available")

    def rsl_rl_dict(self) -> dict:
        mlp = lambda dims: {"class_name": "MLPModel", "hidden_dims": list(dims), "activation": "elu", "obs_normalization": True}  # noqa: E731
        actor = mlp(self.actor_hidden_dims)
        actor["distribution_cfg"] = {"class_name": "GaussianDistribution", "init_std": self.init_noise_std}
        return {
            "num_steps_per_env": self.num_steps_per_env,
            "save_interval": self.save_interval,
            "obs_groups": {"actor": ["policy"], "critic": ["critic"]},
            "algorithm": {"class_name": "PPO", **dataclasses.asdict(self.ppo)},
            "actor": actor,
            "critic": mlp(self.critic_hidden_dims),
            "logger": "tensorboard",
            "run_name": self.run_name,
        }


def preset(name: str) -> TrainConfig:
    """Stage 1 as the paper trains it: all three skills on the terrain grid with its curriculum.
    'cpu': sized for a 2-core machine; 'paper': 4096 envs x 30,000 iterations (paper, Sec. V-A)."""
    if name == "cpu":
        return TrainConfig(env=EnvConfig(ground="grid"))
    if name == "paper":
        # legged_gym's rough-terrain MLPs: a GPU makes their update cheap
        return TrainConfig(
            env=EnvConfig(num_envs=4096, ground="grid"), iterations=30000,
            actor_hidden_dims=(512, 256, 128), critic_hidden_dims=(512, 256, 128),
            cost_critic_hidden_dims=(512, 256, 128),
            estimator=EstimatorConfig(frame_dims=(128,), gru_hidden=128, reference_dims=(128,)),
        )
    raise ConfigError(f"unknown preset '{name}' (available: cpu, paper)")


def learner_device(cfg: TrainConfig) -> str:
    if cfg.device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return cfg.device


class MujicaRunner(OnPolicyRunner):
    """rsl_rl's runner with atomic checkpoints that also carry our configs and RNG states."""

    def __init__(self, env: MujicaEnv, cfg: TrainConfig, log_dir: str | None, device: str):
        self.train_cfg = cfg
        super().__init__(env, cfg.rsl_rl_dict(), log_dir=log_dir, device=device)

    def save(self, path: str, infos: dict | None = None) -> None:
        state = self.alg.save()
        state["iter"] = self.current_learning_iteration
        state["infos"] = infos
        state["mujica"] = {
            "config": self.train_cfg.to_dict(),
            "torch_rng": torch.get_rng_state(),
            "env_rng": self.env.generator.get_state(),
        }
        tmp = f"{path}.tmp"
        torch.save(state, tmp)
        os.replace(tmp, path)  # atomic: a reader sees the old file or the whole new one

    def load(self, path: str, load_cfg=None, strict: bool = True, map_location=None) -> dict:
        state = torch.load(path, weights_only=False, map_location=map_location)
        if "p3o" in state:
            raise ConfigError(f"checkpoint '{path}' was written by algo=p3o: resume it without --algo ppo")
        saved = state.get("mujica", {}).get("config")
        if saved is None:
            raise ConfigError(f"checkpoint '{path}' was not written by mujica train")
        check_compatible(TrainConfig.from_dict(saved), self.train_cfg, path)
        self.alg.load(state, load_cfg, strict)
        self.current_learning_iteration = state["iter"] + 1  # that iteration is done
        torch.set_rng_state(state["mujica"]["torch_rng"])
        self.env.generator.set_state(state["mujica"]["env_rng"])
        return state["infos"]


def check_compatible(saved: TrainConfig, current: TrainConfig, path: str) -> None:
    """Refuse a checkpoint whose networks or observations would not fit this run."""
    fields = ("algo", "actor_hidden_dims", "critic_hidden_dims", "cost_critic_hidden_dims", "estimator",
              "num_steps_per_env")
    for f in fields:
        if getattr(saved, f) != getattr(current, f):
            raise ConfigError(
                f"checkpoint '{path}' has {f}={getattr(saved, f)}, this run {getattr(current, f)}: it cannot be resumed"
            )
    if saved.env.obs != current.env.obs or saved.env.motor != current.env.motor:
        raise ConfigError(f"checkpoint '{path}' was trained with other observation or motor settings")
    if current.algo == "p3o":  # the environment itself is restored: it must be the same one
        for f in ("num_envs", "backend", "ground", "terrain", "skills"):
            if getattr(saved.env, f) != getattr(current.env, f):
                raise ConfigError(f"checkpoint '{path}' has env.{f}={getattr(saved.env, f)}, this run "
                                  f"{getattr(current.env, f)}: it cannot be resumed")


def latest_checkpoint(run_dir: str) -> str:
    files = glob.glob(os.path.join(run_dir, "model_*.pt"))
    if not files:
        raise FileNotFoundError(f"no checkpoint (model_*.pt) in '{run_dir}'")
    return max(files, key=lambda f: int(re.search(r"model_(\d+)\.pt$", f).group(1)))


class _OutOfTime(Exception):
    pass


def _make_run(cfg: TrainConfig, resume: str | None):
    torch.manual_seed(cfg.env.seed)
    if resume is not None:
        ckpt = latest_checkpoint(resume) if os.path.isdir(resume) else resume
        log_dir = os.path.dirname(os.path.abspath(ckpt))
    else:
        ckpt = None
        stamp = time.strftime("%Y%m%d-%H%M%S")
        base = os.path.join(cfg.log_root, f"{stamp}{'_' + cfg.run_name if cfg.run_name else ''}")
        log_dir, n = base, 1
        while os.path.exists(log_dir):  # two runs started in the same second get their own folders
            log_dir, n = f"{base}-{n}", n + 1
    os.makedirs(log_dir, exist_ok=True)
    with open(os.path.join(log_dir, "config.json"), "w") as f:
        json.dump(cfg.to_dict(), f, indent=2)
    env = MujicaEnv(cfg.env)
    if cfg.algo == "p3o":
        from mujica.learn.runner import P3ORunner

        runner = P3ORunner(env, cfg, log_dir=log_dir, device=learner_device(cfg))
    else:
        runner = MujicaRunner(env, cfg, log_dir=log_dir, device=learner_device(cfg))
    if ckpt is not None:
        runner.load(ckpt)
        done = runner.iteration if cfg.algo == "p3o" else runner.current_learning_iteration
        print(f"resuming from {ckpt} at iteration {done}")
    return runner, ckpt


def train(cfg: TrainConfig, resume: str | None = None):
    """Train stage 1 for cfg.iterations; `resume` is a run directory or checkpoint to continue."""
    runner, ckpt = _make_run(cfg, resume)
    if cfg.algo == "p3o":
        runner.learn(cfg.iterations)
        return runner
    remaining = cfg.iterations - runner.current_learning_iteration
    if remaining > 0:
        runner.learn(remaining, init_at_random_ep_len=ckpt is None)
    return runner


def train_for(cfg: TrainConfig, seconds: float):
    """Train from scratch until `seconds` of wall time have passed (checked after each iteration),
    then save a final checkpoint. For time-budgeted benchmarks."""
    runner, _ = _make_run(cfg, None)
    deadline = time.monotonic() + seconds
    if cfg.algo == "p3o":
        runner.learn(cfg.iterations, deadline=deadline)
        return runner
    log = runner.logger.log

    def log_then_check(*args, **kwargs):
        log(*args, **kwargs)
        if time.monotonic() >= deadline:
            raise _OutOfTime

    runner.logger.log = log_then_check
    try:
        runner.learn(cfg.iterations, init_at_random_ep_len=True)
    except _OutOfTime:
        runner.save(os.path.join(runner.logger.log_dir, f"model_{runner.current_learning_iteration}.pt"))
    finally:
        runner.logger.log = log
    return runner
