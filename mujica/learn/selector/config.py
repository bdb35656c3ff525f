"""`SelectorConfig`: a stage-2 training run's configuration."""

from __future__ import annotations

import dataclasses

from mujica.config import Config, ConfigError, check_device_name, nested, param
from mujica.env.config import EnvConfig
from mujica.learn.p3o import PPOConfig
from mujica.learn.selector.env import stage2_env


@dataclasses.dataclass
class SelectorConfig(Config):
    """A stage-2 training run: the frozen stage-1 policy, stage 2's environment, the selector's
    networks and PPO."""

    policy: str = param("", doc="the frozen stage-1 policy: a policy file, checkpoint or shipped name")
    env: EnvConfig = dataclasses.field(default_factory=stage2_env)
    history: int = param(6, ge=1, doc="paper Sec. IV-D: the last H observations, H = 6 as the estimator's window")
    decision_steps: int = param(1, ge=1, doc="policy steps each choice is held: 1 is the paper's 50 Hz selector; "
                                "more makes each choice a longer stretch of one skill (docs/decisions.md, stage 2)")
    switch_penalty: float = param(0.0, ge=0, doc="reward taken for each change of skill (not the paper's: 0 is "
                                  "its reward); its 50 Hz selector chattered at ~12 switches per second and a get-up "
                                  "cut short by them does not finish (docs/decisions.md, stage 2)")
    imitation_iterations: int = param(0, ge=0, doc="iterations at the run's start in which the selector imitates "
                                      "`SelectorEnv.rule_choice` (DAgger: its own choices step the robots, the rule "
                                      "labels each choice; cross-entropy, the critic fitted to the returns), PPO "
                                      "after: not the paper's, whose PPO alone needs ~10,000 iterations of 4,096 "
                                      "robots; 0 is the paper's (docs/decisions.md, stage 2)")
    imitation_balanced: bool = param(True, doc="weight each skill's labels by the inverse of its share of the "
                                     "rollout: recovering robots are a minority of stage 2's robot-steps (8 of the "
                                     "grid's 33 rows start fallen)", absent=False)  # runs before the field fitted unweighted
    imitation_coef: float = param(0.0, ge=0, doc="after imitation_iterations: weight of the rule's cross-entropy in "
                                  "one more pass over each rollout after PPO's update (PPO held near the rule where "
                                  "its reward does not tell the skills apart); 0: PPO alone")
    init_from: str = param("", doc="a stage-2 checkpoint over the same stage-1 policy whose actor and critic (with "
                           "their normalizers) this run starts from; the optimizer, environment and counters start "
                           "new: PPO after imitation in a run of its own, so arms can differ in PPO's settings")
    anchor_coef: float = param(0.0, ge=0, doc="beta of KL-regularized PPO: each choice's reward less beta * "
                               "log(pi(a|s) / pi_anchor(a|s)), pi_anchor the actor as the first PPO update found it, "
                               "frozen (the KL penalty of RL fine-tuning from a supervised policy): PPO kept near "
                               "the imitation where the paper's reward hardly tells the skills apart; 0: the "
                               "paper's PPO (docs/decisions.md, stage 2)")
    actor_hidden_dims: tuple[int, ...] = param((128, 64), ge=1, nonempty=True,
                                               doc="a 3-way choice from 342 inputs: smaller than the skills' actor")
    critic_hidden_dims: tuple[int, ...] = param((128, 128, 128), ge=1, nonempty=True, doc="as stage 1's critic")
    ppo: PPOConfig = nested(PPOConfig)
    iterations: int = param(10000, ge=1, doc="paper Sec. V-A: 10,000 iterations of stage 2")
    num_steps_per_env: int = param(24, ge=1, doc="as stage 1")
    save_interval: int = param(50, ge=1, doc="a killed run loses at most this many iterations")
    log_root: str = param("runs", doc="run folders are made under it")
    run_name: str = param("", doc="appended to the run folder's time stamp")
    device: str = param("auto", doc="learner device: auto = cuda when available")

    def validate(self) -> None:
        check_device_name(self.device, "SelectorConfig.device")
        if not self.log_root:
            raise ConfigError("config field 'SelectorConfig.log_root' must name a folder")
        if "/" in self.run_name or self.run_name in (".", ".."):
            raise ConfigError(f"config field 'SelectorConfig.run_name' = {self.run_name!r}: a name, not a path")
        if self.anchor_coef > 0 and not (self.init_from or self.imitation_iterations):
            raise ConfigError(f"config field 'SelectorConfig.anchor_coef' = {self.anchor_coef}: it anchors PPO to the "
                              f"selector it starts from, and this run starts from random weights (set init_from or "
                              f"imitation_iterations)")
