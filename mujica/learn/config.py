"""`TrainConfig`: what a stage-1 training run is, environment and learners. Presets
(mujica/presets.py) are functions returning one."""

from __future__ import annotations

import dataclasses

import torch

from mujica.config import Config, ConfigError, check_device_name, nested, param
from mujica.env.config import EnvConfig
from mujica.env.rewards import COSTS
from mujica.skills import SKILLS
from mujica.learn.estimator import EstimatorConfig
from mujica.learn.p3o import P3OConfig, PPOConfig

@dataclasses.dataclass
class TrainConfig(Config):
    env: EnvConfig = nested(EnvConfig)
    algo: str = param("p3o", choices=("p3o", "ppo"), doc="p3o: ours (paper); ppo: rsl_rl's, the baseline")
    p3o: P3OConfig = nested(P3OConfig)
    constraints: tuple[str, ...] = param(tuple(COSTS), nonempty=True,
                                         doc="the environment's costs P3O constrains, p3o.cost_limits holding one "
                                             "limit each in this order (P3O checks, so --set can change one, then "
                                             "the other); the env computes and logs every cost whatever this says "
                                             "(no-dc-constraint leaves dc_motor out). 'cost@skill+skill' constrains "
                                             "the cost over those skills' robots only, with its own critic and "
                                             "limit: one skill then cannot spend the headroom another leaves")
    estimator: EstimatorConfig = nested(EstimatorConfig)
    ppo: PPOConfig = nested(PPOConfig)
    iterations: int = param(1500, ge=1)
    num_steps_per_env: int = param(24, ge=1, doc="legged_gym: 24 steps x envs per iteration")
    save_interval: int = param(50, ge=1, doc="a killed run loses at most this many iterations")
    actor_hidden_dims: tuple[int, ...] = param((128, 128, 128), ge=1, nonempty=True,
                                               doc="Isaac Lab's flat-ground MLP: the update stays cheap on 2 cores")
    critic_hidden_dims: tuple[int, ...] = param((128, 128, 128), ge=1, nonempty=True, doc="as the actor's")
    cost_critic_hidden_dims: tuple[int, ...] = param((64, 64), ge=1, nonempty=True,
                                                     doc="P3O's constraint critics: a violation count is a simpler "
                                                         "target than the return (see docs/decisions.md)")
    init_noise_std: float = param(1.0, gt=0)
    log_root: str = param("runs", doc="run folders are made under it")
    run_name: str = param("", doc="appended to the run folder's time stamp")
    device: str = param("auto", doc="learner device: auto = cuda when available")
    init_from: str = param("", doc="a P3O checkpoint whose learned weights (actor, critics, normalizers, estimator) "
                                   "this fresh run starts from, everything else (optimizer, kappa clock, "
                                   "curriculum, counters) anew: a skill learned alone joins the joint run "
                                   "without relearning it; or a policy file (a shipped policy), which brings "
                                   "actor, std, normalizer and estimator but no critics: give "
                                   "p3o.critic_warmup.iterations so they fit before the actor moves; "
                                   "'' trains from scratch")

    def validate(self) -> None:
        check_device_name(self.device, "TrainConfig.device")
        if not self.log_root:
            raise ConfigError("config field 'TrainConfig.log_root' must name a folder")
        if "/" in self.run_name or self.run_name in (".", ".."):
            raise ConfigError(f"config field 'TrainConfig.run_name' = {self.run_name!r}: a name, not a path")
        if self.init_from and self.algo != "p3o":
            raise ConfigError(f"config field 'TrainConfig.init_from' = {self.init_from!r}: warm starts are for "
                              f"algo='p3o', not {self.algo!r}")
        covered: set[tuple[str, str]] = set()
        for constraint in self.constraints:
            cost, skills = constraint_scope(constraint)
            if cost not in COSTS or not skills or any(s not in SKILLS for s in skills):
                raise ConfigError(f"config field 'TrainConfig.constraints' = {self.constraints}: {constraint!r} is "
                                  f"not a cost of {', '.join(COSTS)}, alone or as 'cost@skill+skill' with skills "
                                  f"of {', '.join(SKILLS)}")
            if covered & {(cost, s) for s in skills}:
                raise ConfigError(f"config field 'TrainConfig.constraints' = {self.constraints}: {constraint!r} "
                                  f"constrains {cost} on a skill another entry already does")
            covered |= {(cost, s) for s in skills}

    def rsl_rl_dict(self) -> dict:
        """The train_cfg of rsl_rl's OnPolicyRunner for the PPO baseline."""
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


def learner_device(cfg: TrainConfig) -> str:
    if cfg.device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return cfg.device


def constraint_scope(constraint: str) -> tuple[str, tuple[str, ...]]:
    """(cost, skills) of a TrainConfig.constraints entry: 'dc_motor' is every skill's, 'dc_motor@recover'
    the recovery robots' only, 'dc_motor@move+climb' those two skills'."""
    cost, scoped, skills = constraint.partition("@")
    return cost, tuple(skills.split("+")) if scoped else SKILLS
