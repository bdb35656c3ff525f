"""P3O: PPO with penalized constraints (paper Eq. 8-10, after Zhang et al. 2022, "Penalized
Proximal Policy Optimization").

The policy maximises reward while keeping K costs under their limits. Each minibatch minimises

    L = L_R + kappa * sum_i max{0, L_Ci + (1 - gamma)(J_Ci - delta_i)}
        + value_loss_coef * L_V + cost_value_loss_coef * sum_i L_VCi - entropy_coef * H

with L_R PPO's clipped surrogate and L_Ci the clipped cost surrogate taken on its pessimistic
side. A reward critic and one separate critic per cost read the critic (privileged) observation.

Choices the paper leaves open:
- Limits are per-step cost rates d_i (`cost_limits`); the discounted limit is delta_i = d_i / (1-gamma).
- J_Ci is estimated from the rollout batch as its mean per-step cost / (1 - gamma), the mean taken
  over the robot-steps the cost applies to (`cost_applies`: a skill it constrains, motors on): the
  discounted return of a cost paid at that rate every step. So (1-gamma)(J_Ci - delta_i) is
  mean_cost_i - d_i, in the units of the limit.
- Eq. 10 as written: L_Ci uses the cost advantages in their own units (the surrogate bound
  (1-gamma)(J_C(pi') - J_C(pi)) <= E[ratio A_C] that P3O rests on holds for raw advantages), only
  centred, so L_Ci is zero at the old policy and at the start of an update the gate opens exactly
  when the batch's cost rate is over its limit. L_Ci is averaged, and A_C centred, over the same
  robot-steps as J_Ci (`cost_surrogate_over`). Dividing A_C by its std (`cost_advantage="scaled"`,
  the earlier choice) puts L_Ci and the excess in different units. kappa is the penalty weight.
- The cost critics' value loss is not clipped: clip_param bounds a change of the normalized reward
  value, while raw cost returns are O(10) early on.
- Observations are normalized when collected (the normalizers learn in `act` only) and stored
  normalized: the update sees the inputs the rollout saw, so the first ratio is exactly 1.

What is not the paper's sits beside this in learn/p3o_hooks.py, each with its config section: kappa's
schedule (p3o.kappa_schedule), terms added to the actor loss (p3o.envelope, p3o.anchor) and the critic
warm-up freezing the actor (p3o.critic_warmup).
"""

from __future__ import annotations

import copy
import dataclasses
from collections import defaultdict
from collections.abc import Sequence

import torch
from rsl_rl.modules import MLP, EmpiricalNormalization
from torch import nn
from torch.distributions import Normal, kl_divergence

from mujica.config import Config, ConfigError, nested, param
from mujica.learn import distributed
from mujica.learn.p3o_hooks import (ActorTerm, AnchorConfig, AnchorLoss, CriticWarmup, CriticWarmupConfig,
                                    EnvelopeConfig, EnvelopeLoss, KappaSchedule, KappaScheduleConfig)


@dataclasses.dataclass
class PPOConfig(Config):
    """PPO hyperparameters, shared by rsl_rl's PPO (the baseline) and our P3O: legged_gym's, which
    rsl_rl's defaults also follow."""

    learning_rate: float = param(1e-3, gt=0)
    num_learning_epochs: int = param(5, ge=1)
    num_mini_batches: int = param(4, ge=1)
    clip_param: float = param(0.2, gt=0, doc="ratio clip; also clips the value updates, as rsl_rl")
    gamma: float = param(0.99, gt=0, le=1)
    lam: float = param(0.95, gt=0, le=1)
    value_loss_coef: float = param(1.0, ge=0)
    entropy_coef: float = param(0.01, ge=0)
    max_grad_norm: float = param(1.0, gt=0)
    desired_kl: float = param(0.01, gt=0)
    schedule: str = param("adaptive", choices=("adaptive", "fixed"), doc="adaptive: rsl_rl's KL rule")


@dataclasses.dataclass
class P3OConfig(PPOConfig):
    """PPO's settings plus the constraint terms, and the sections of the hooks beside them (p3o_hooks.py)."""

    gamma: float = param(0.99, gt=0, lt=1, doc="< 1: J_C = mean cost / (1 - gamma) must be finite")
    cost_value_loss_coef: float = param(1.0, ge=0, doc="weight of the summed cost-critic losses")
    use_clipped_value_loss: bool = param(True, doc="rsl_rl's default, for the reward critic (never the cost critics)")
    kappa: float = param(1.0, ge=0, doc="penalty weight (final, after kappa_schedule's ramp); the paper gives none. "
                                        "0 is plain PPO")
    cost_advantage: str = param("centred", choices=("centred", "scaled"),
                                doc="centred: Eq. 10's units; scaled: also divided by the batch std (earlier)")
    cost_surrogate_over: str = param("applies", choices=("applies", "batch"),
                                     doc="robot-steps L_Ci is averaged and its advantages centred over: those the "
                                         "cost applies to, as J_Ci (a recovery-only constraint otherwise pushes with "
                                         "~1/6 of its weight and puts noise on the robots it does not cover), or all")
    cost_limits: tuple[float, ...] = param(
        (0.08, 0.05), ge=0,
        doc="per-step cost rates d_i, one per cost: 0.08 joints at the limit per step (0.5 % of joint-steps: "
            "half the shipped policy's 1 % floor, under the paper's < 3.5 %; standing up from a fall on the "
            "default targets alone costs 0.18) and 0.05 leg contacts per step (docs/decisions.md)",
    )
    normalize_advantage: bool = param(True, doc="centre and scale the reward advantages (over what: advantage_groups)")
    advantage_groups: str = param("skill", choices=("batch", "skill"),
                                  doc="what the reward advantages are normalized over: each skill's robots apart, so "
                                      "a skill with smaller rewards keeps its share of the gradient (PopArt's "
                                      "per-task idea, Hessel et al. 2019): joint cpu preset, platform climbing at "
                                      "level 1 0.45 vs 0.14 over iterations 200-350, recovery equal "
                                      "(docs/decisions.md); or the whole batch (rsl_rl's)")
    kappa_schedule: KappaScheduleConfig = nested(KappaScheduleConfig)
    envelope: EnvelopeConfig = nested(EnvelopeConfig)
    anchor: AnchorConfig = nested(AnchorConfig)
    critic_warmup: CriticWarmupConfig = nested(CriticWarmupConfig)


def gae(rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, last_values: torch.Tensor,
        gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalized advantage estimation over (T, N) tensors; returns (returns, advantages).

    dones[t] means the episode ended after step t: neither the value nor the advantage of step
    t+1 flows back across it. Used for the reward and for each cost alike."""
    advantages = torch.zeros_like(values)
    next_advantage = torch.zeros_like(last_values)
    next_values = last_values
    for t in reversed(range(rewards.shape[0])):
        not_done = 1.0 - dones[t].float()
        delta = rewards[t] + not_done * gamma * next_values - values[t]
        next_advantage = delta + not_done * gamma * lam * next_advantage
        advantages[t] = next_advantage
        next_values = values[t]
    return advantages + values, advantages


def p3o_loss(log_probs: torch.Tensor, old_log_probs: torch.Tensor, advantages: torch.Tensor,
             cost_advantages: torch.Tensor, mean_costs: torch.Tensor, kappa: float | torch.Tensor, gamma: float,
             cost_limits: Sequence[float] | torch.Tensor, clip: float,
             cost_applies: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:
    """Policy part of the P3O loss, L_R + kappa * sum_i max{0, L_Ci + (1-gamma)(J_Ci - delta_i)}.

    Shapes: log_probs, old_log_probs, advantages (B,); cost_advantages (B, K); mean_costs (K,),
    the batch's mean per-step costs; cost_limits (K,), per-step rates d_i; cost_applies (B, K),
    the robot-steps each L_Ci is averaged over (None: all of them). Returns the loss and
    detached parts: surrogate, cost_surrogate (K,), excess (K,) = (1-gamma)(J - delta),
    gate_active (K,) bool, penalty."""
    ratio = torch.exp(log_probs - old_log_probs)
    clipped = ratio.clamp(1.0 - clip, 1.0 + clip)
    surrogate = torch.max(-advantages * ratio, -advantages * clipped).mean()
    # costs are minimised, so the pessimistic side is the larger estimate
    pessimistic = torch.max(cost_advantages * ratio[:, None], cost_advantages * clipped[:, None])
    if cost_applies is None:
        cost_surrogate = pessimistic.mean(0)
    else:  # a minibatch with none of a cost's robot-steps has L_Ci = 0
        weights = cost_applies.to(pessimistic.dtype)
        cost_surrogate = (pessimistic * weights).sum(0) / weights.sum(0).clamp(min=1.0)
    mean_costs = torch.as_tensor(mean_costs, dtype=log_probs.dtype, device=log_probs.device)
    limits = torch.as_tensor(cost_limits, dtype=log_probs.dtype, device=log_probs.device)
    j, delta = mean_costs / (1.0 - gamma), limits / (1.0 - gamma)
    excess = (1.0 - gamma) * (j - delta)
    gated = cost_surrogate + excess
    penalty = (kappa * torch.relu(gated)).sum()  # kappa: one weight, or one per constraint (K,)
    info = {"surrogate": surrogate, "cost_surrogate": cost_surrogate, "excess": excess,
            "gate_active": gated > 0, "penalty": penalty}
    return surrogate + penalty, {k: v.detach() for k, v in info.items()}


class P3OModel(nn.Module):
    """Everything learned or normalized, so one state_dict carries it: a Gaussian actor with a
    state-independent log std, a reward critic and one critic per cost."""

    def __init__(self, num_actor_obs: int, num_critic_obs: int, num_actions: int, num_costs: int,
                 actor_hidden_dims: Sequence[int], critic_hidden_dims: Sequence[int],
                 init_noise_std: float, activation: str = "elu", cost_critic_hidden_dims: Sequence[int] | None = None):
        super().__init__()
        cost_dims = tuple(cost_critic_hidden_dims or critic_hidden_dims)
        self.actor = MLP(num_actor_obs, num_actions, tuple(actor_hidden_dims), activation)
        # log space keeps the std positive whatever the optimizer does
        self.log_std = nn.Parameter(torch.full((num_actions,), float(init_noise_std)).log())
        self.critic = MLP(num_critic_obs, 1, tuple(critic_hidden_dims), activation)
        # separate networks: costs and reward have unrelated scales and shapes
        self.cost_critics = nn.ModuleList(
            MLP(num_critic_obs, 1, cost_dims, activation) for _ in range(num_costs)
        )
        self.actor_obs_normalizer = EmpiricalNormalization(num_actor_obs)
        self.critic_obs_normalizer = EmpiricalNormalization(num_critic_obs)

    @property
    def std(self) -> torch.Tensor:
        return self.log_std.exp()

    def distribution(self, actor_obs: torch.Tensor) -> Normal:
        """The policy on already-normalized observations."""
        mean = self.actor(actor_obs)
        return Normal(mean, self.std.expand_as(mean))

    def values(self, critic_obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(reward value (B,), cost values (B, K)) on already-normalized observations."""
        costs = torch.cat([c(critic_obs) for c in self.cost_critics], dim=-1)
        return self.critic(critic_obs).squeeze(-1), costs


class P3OStorage:
    """One rollout, tensors shaped (T, N, ...). Observations are stored normalized."""

    def __init__(self, num_steps: int, num_envs: int, num_actor_obs: int, num_critic_obs: int,
                 num_actions: int, num_costs: int, device: torch.device):
        z = lambda *shape: torch.zeros(num_steps, num_envs, *shape, device=device)  # noqa: E731
        self.num_steps, self.num_envs, self.device = num_steps, num_envs, device
        self.actor_obs, self.critic_obs = z(num_actor_obs), z(num_critic_obs)
        self.actions, self.means, self.stds = z(num_actions), z(num_actions), z(num_actions)
        self.log_probs, self.values, self.rewards, self.dones = z(), z(), z(), z()
        self.cost_values, self.costs, self.raw_costs = z(num_costs), z(num_costs), z(num_costs)
        self.cost_applies = z(num_costs)
        self.returns, self.advantages = z(), z()
        self.cost_returns, self.cost_advantages = z(num_costs), z(num_costs)
        self.inputs: dict[str, torch.Tensor] = {}  # what actor terms read (ActorTerm.inputs), made when first given
        self.step = 0

    def store_inputs(self, inputs: dict[str, torch.Tensor]) -> None:
        """The actor terms' inputs of this step, (N, ...) each, kept as float."""
        for name, value in inputs.items():
            if name not in self.inputs:
                self.inputs[name] = torch.zeros(self.num_steps, *value.shape, device=self.device)
            self.inputs[name][self.step] = value.to(self.device, torch.float32)

    def clear(self) -> None:
        self.step = 0


def _normalize(x: torch.Tensor) -> torch.Tensor:
    """Centre and scale over the (T, N) batch, per trailing channel."""
    flat = x.flatten(0, 1)
    return (x - flat.mean(0)) / (flat.std(0) + 1e-8)


class P3O:
    """The P3O learner: collects a rollout through `act` / `process_env_step`, then
    `compute_returns` and `update`."""

    # the rollout's tensors an update reads, beside the actor terms' inputs
    BATCH = ("actor_obs", "critic_obs", "actions", "means", "stds", "log_probs", "values", "returns", "advantages",
             "cost_values", "cost_returns", "cost_advantages", "cost_applies")

    def __init__(self, num_actor_obs: int, num_critic_obs: int, num_actions: int, num_costs: int,
                 cfg: P3OConfig, actor_hidden_dims: Sequence[int], critic_hidden_dims: Sequence[int],
                 init_noise_std: float, num_envs: int, num_steps: int, device: str | torch.device = "cpu",
                 generator: torch.Generator | None = None, activation: str = "elu",
                 cost_critic_hidden_dims: Sequence[int] | None = None):
        if num_costs < 1 or len(cfg.cost_limits) != num_costs:
            raise ConfigError(f"P3OConfig.cost_limits has {len(cfg.cost_limits)} values for {num_costs} costs")
        if num_envs * num_steps < cfg.num_mini_batches:
            raise ConfigError(
                f"P3OConfig.num_mini_batches = {cfg.num_mini_batches} exceeds the batch of {num_envs * num_steps}"
            )
        self.cfg, self.num_costs = cfg, num_costs
        self.world = distributed.World()  # a data-parallel run sets its own (mujica/learn/distributed.py)
        self.device = torch.device(device)
        self.generator = generator
        # random draws happen where the generator lives, then move to the learner's device
        self._rng_device = generator.device if generator is not None else self.device
        self.model = P3OModel(num_actor_obs, num_critic_obs, num_actions, num_costs, actor_hidden_dims,
                              critic_hidden_dims, init_noise_std, activation, cost_critic_hidden_dims).to(self.device)
        m = self.model
        self.actor, self.critic, self.cost_critics = m.actor, m.critic, m.cost_critics
        self.actor_obs_normalizer, self.critic_obs_normalizer = m.actor_obs_normalizer, m.critic_obs_normalizer
        self.learning_rate = cfg.learning_rate
        self.updates = 0  # updates done: the hooks' clock
        # the hooks (p3o_hooks.py); an actor term is on with a weight above 0
        self.kappa_schedule = KappaSchedule(cfg.kappa, cfg.kappa_schedule, num_costs)
        self.critic_warmup = CriticWarmup(cfg.critic_warmup)
        terms = ((cfg.envelope.coef, EnvelopeLoss(cfg.envelope, cfg.kappa_schedule.hold_iterations)),
                 (cfg.anchor.coef, AnchorLoss(cfg.anchor, m.actor)))
        self.actor_terms: list[ActorTerm] = [term for coef, term in terms if coef > 0]
        self.optimizer = torch.optim.Adam(m.parameters(), lr=self.learning_rate)
        # gradients are clipped per network, as rsl_rl clips actor and critic apart
        self._clip_groups = [list(m.actor.parameters()) + [m.log_std], list(m.critic.parameters())]
        self._clip_groups += [list(c.parameters()) for c in m.cost_critics]
        self.storage = P3OStorage(num_steps, num_envs, num_actor_obs, num_critic_obs, num_actions, num_costs,
                                  self.device)

    def rollout_inputs(self, env) -> dict[str, torch.Tensor]:
        """What the actor terms read of this step, from the environment before it steps: `act`'s `inputs`."""
        return {name: value for term in self.actor_terms for name, value in term.rollout_inputs(env).items()}

    # --- rollout -------------------------------------------------------------------------------

    @torch.no_grad()
    def act(self, actor_obs: torch.Tensor, critic_obs: torch.Tensor,
            inputs: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """Sample actions for (N, ...) observations and record the step's policy and values;
        `inputs`: what the actor terms read of this step (`rollout_inputs`), each term's `inputs` needed."""
        s, inputs = self.storage, inputs or {}
        if s.step >= s.num_steps:
            raise RuntimeError("rollout storage is full: call compute_returns() and update() first")
        missing = [n for term in self.actor_terms for n in term.inputs if n not in inputs]
        if missing:
            raise ValueError(f"act() needs each step's {', '.join(missing)} (from rollout_inputs) for the actor terms")
        s.store_inputs(inputs)
        # (rsl_rl's normalizer reduces its statistics over the ranks itself when torch.distributed is up)
        self.actor_obs_normalizer.update(actor_obs)
        self.critic_obs_normalizer.update(critic_obs)
        a_obs, c_obs = self.actor_obs_normalizer(actor_obs), self.critic_obs_normalizer(critic_obs)
        dist = self.model.distribution(a_obs)
        noise = torch.randn(dist.mean.shape, generator=self.generator, device=self._rng_device)
        actions = dist.mean + dist.stddev * noise.to(self.device)
        t = s.step
        s.actor_obs[t], s.critic_obs[t], s.actions[t] = a_obs, c_obs, actions
        s.means[t], s.stds[t], s.log_probs[t] = dist.mean, dist.stddev, dist.log_prob(actions).sum(-1)
        s.values[t], s.cost_values[t] = self.model.values(c_obs)
        return actions

    @torch.no_grad()
    def process_env_step(self, rewards: torch.Tensor, costs: torch.Tensor, dones: torch.Tensor,
                         time_outs: torch.Tensor, terminal_critic_obs: torch.Tensor | None = None,
                         terminal_ids: torch.Tensor | None = None, cost_applies: torch.Tensor | None = None) -> None:
        """Record rewards (N,), costs (N, K) and episode ends (N,) of the step `act` began;
        cost_applies (N, K): which robot-steps each cost constrains (None: all), for J_C.
        terminal_critic_obs: the last (raw) critic observations of the episodes that ended, rows
        terminal_ids; without them a time-out bootstraps from this step's own value (rsl_rl's
        approximation)."""
        s, gamma = self.storage, self.cfg.gamma
        t = s.step
        costs = costs.to(self.device, torch.float32).reshape(s.num_envs, self.num_costs)
        time_outs = time_outs.to(self.device, torch.float32)
        s.raw_costs[t] = costs  # J_C is estimated from what was really paid, where it applies
        s.cost_applies[t] = 1.0 if cost_applies is None else cost_applies.to(self.device, torch.float32).reshape(costs.shape)
        # a time-out is no terminal state: add the value the episode would have gone on to collect
        next_values, next_cost_values = s.values[t].clone(), s.cost_values[t].clone()
        if terminal_critic_obs is not None and len(terminal_ids):
            ids = terminal_ids.to(self.device)
            next_values[ids], next_cost_values[ids] = self.model.values(
                self.critic_obs_normalizer(terminal_critic_obs.to(self.device)))
        s.rewards[t] = rewards.to(self.device) + gamma * next_values * time_outs
        s.costs[t] = costs + gamma * next_cost_values * time_outs[:, None]
        s.dones[t] = dones.to(self.device, torch.float32)
        s.step += 1

    @torch.no_grad()
    def compute_returns(self, last_critic_obs: torch.Tensor, groups: torch.Tensor | None = None) -> None:
        """GAE for the reward and each cost, bootstrapped from the values after the last step.
        `groups` (N,) ints, each robot's skill: with `advantage_groups` "skill" the reward advantages
        are normalized within each group's robots (None: all robots one group, as "batch")."""
        s, cfg = self.storage, self.cfg
        if s.step != s.num_steps:
            raise RuntimeError(f"rollout holds {s.step} of {s.num_steps} steps")
        last_values, last_cost_values = self.model.values(self.critic_obs_normalizer(last_critic_obs))
        s.returns, s.advantages = gae(s.rewards, s.values, s.dones, last_values, cfg.gamma, cfg.lam)
        for i in range(self.num_costs):
            s.cost_returns[..., i], s.cost_advantages[..., i] = gae(
                s.costs[..., i], s.cost_values[..., i], s.dones, last_cost_values[:, i], cfg.gamma, cfg.lam
            )
        if cfg.normalize_advantage and cfg.advantage_groups == "skill" and groups is not None:
            groups = groups.to(self.device)
            for g in groups.unique():
                mine = groups == g
                s.advantages[:, mine] = _normalize(s.advantages[:, mine])
        elif cfg.normalize_advantage:
            s.advantages = _normalize(s.advantages)
        if cfg.cost_surrogate_over == "applies":  # centred (and scaled) over J_C's robot-steps, 0 elsewhere
            applies = s.cost_applies
            count = applies.flatten(0, 1).sum(0)
            mean = (s.cost_advantages * applies).flatten(0, 1).sum(0) / count.clamp(min=1.0)
            centred = (s.cost_advantages - mean) * applies
            if cfg.cost_advantage == "scaled":
                std = (centred.square().flatten(0, 1).sum(0) / (count - 1.0).clamp(min=1.0)).sqrt()
                centred = centred / (std + 1e-8)
            s.cost_advantages = centred
        else:
            centred = s.cost_advantages - s.cost_advantages.flatten(0, 1).mean(0)
            s.cost_advantages = _normalize(s.cost_advantages) if cfg.cost_advantage == "scaled" else centred

    # --- update --------------------------------------------------------------------------------

    def _value_loss(self, values: torch.Tensor, old_values: torch.Tensor, returns: torch.Tensor,
                    clip: bool) -> torch.Tensor:
        """Mean over the batch (dim 0) of rsl_rl's (optionally clipped) squared value error."""
        loss = (values - returns).pow(2)
        if clip:
            clipped = old_values + (values - old_values).clamp(-self.cfg.clip_param, self.cfg.clip_param)
            loss = torch.max(loss, (clipped - returns).pow(2))
        return loss.mean(0)

    def _adapt_learning_rate(self, kl: torch.Tensor) -> None:
        """rsl_rl's rule: step the learning rate so the per-minibatch KL stays near desired_kl."""
        desired = self.cfg.desired_kl
        if kl > 2.0 * desired:
            self.learning_rate = max(1e-5, self.learning_rate / 1.5)
        elif 0.0 < kl < desired / 2.0:
            self.learning_rate = min(1e-2, self.learning_rate * 1.5)
        for group in self.optimizer.param_groups:
            group["lr"] = self.learning_rate

    def update(self) -> dict[str, float]:
        """Epochs of minibatch steps on the rollout; returns mean losses and statistics, clears storage.
        Each step: Eq. 8's policy loss (p3o_loss) and the critics' losses, then the hooks' actor terms;
        in the critic warm-up the critics' losses only."""
        s, cfg, terms = self.storage, self.cfg, self.actor_terms
        batch = {n: getattr(s, n).flatten(0, 1) for n in self.BATCH} | {n: v.flatten(0, 1) for n, v in s.inputs.items()}
        # fixed for the whole update: J_C of this rollout, over the robot-steps each cost applies to; the hooks'
        # (over every rank's rollout: each rank steers by the same J_C)
        mean_costs = (distributed.total(s.raw_costs.flatten(0, 1).sum(0), self.world)
                      / distributed.total(s.cost_applies.flatten(0, 1).sum(0), self.world).clamp(min=1.0))
        kappa = torch.tensor(self.kappa_schedule(self.updates), device=self.device)
        weights = [term.weight(self.updates) for term in terms]
        actor_frozen = self.critic_warmup.freezes_actor(self.updates)  # critics only: the actor's grads stay None
        for term in terms:
            term.prepare(batch)
        size = batch["values"].shape[0]
        mini = size // cfg.num_mini_batches
        sums: dict[str, float] = defaultdict(float)
        for _ in range(cfg.num_learning_epochs):
            perm = torch.randperm(size, generator=self.generator, device=self._rng_device).to(self.device)
            for k in range(cfg.num_mini_batches):
                mb = {n: v[perm[k * mini:(k + 1) * mini]] for n, v in batch.items()}
                dist = self.model.distribution(mb["actor_obs"])
                log_probs = dist.log_prob(mb["actions"]).sum(-1)
                entropy = dist.entropy().sum(-1).mean()
                values, cost_values = self.model.values(mb["critic_obs"])
                with torch.no_grad():
                    kl = distributed.mean(kl_divergence(Normal(mb["means"], mb["stds"]), dist).sum(-1).mean(), self.world)
                if cfg.schedule == "adaptive" and not actor_frozen:  # a frozen actor's KL is 0
                    self._adapt_learning_rate(kl)
                # Eq. 8: L_R (Eq. 9) + kappa * sum_i max{0, L_Ci (Eq. 10)}; then the critics' losses
                applies = mb["cost_applies"] if cfg.cost_surrogate_over == "applies" else None
                policy_loss, info = p3o_loss(log_probs, mb["log_probs"], mb["advantages"], mb["cost_advantages"],
                                             mean_costs, kappa, cfg.gamma, cfg.cost_limits, cfg.clip_param, applies)
                value_loss = self._value_loss(values, mb["values"], mb["returns"], cfg.use_clipped_value_loss)
                cost_value_loss = self._value_loss(cost_values, mb["cost_values"], mb["cost_returns"], False).sum()
                loss = cfg.value_loss_coef * value_loss + cfg.cost_value_loss_coef * cost_value_loss
                if not actor_frozen:
                    loss = loss + policy_loss - cfg.entropy_coef * entropy
                for term, weight in zip(terms, weights):  # the hooks' terms, beside Eq. 8-10
                    value = term.value(dist.mean, mb)
                    if not actor_frozen:
                        loss = loss + weight * value
                    sums[term.name] += value.item()
                parts = {"surrogate_loss": info["surrogate"], "penalty": info["penalty"], "value_loss": value_loss,
                         "cost_value_loss": cost_value_loss, "entropy": entropy}
                self._step(loss, parts)
                for key, part in (*parts.items(), ("kl", kl)):
                    sums[key] += part.item()
                for i in range(self.num_costs):
                    sums[f"cost_surrogate_{i}"] += info["cost_surrogate"][i].item()
                    sums[f"gate_active_{i}"] += float(info["gate_active"][i])
        self.updates += 1
        s.clear()
        return self._summary(sums, kappa, mean_costs)

    def _summary(self, sums: dict[str, float], kappa: torch.Tensor, mean_costs: torch.Tensor) -> dict[str, float]:
        """An update's logs: the minibatches' means of `sums`, the learning rate, kappa and J_C's rates."""
        n = self.cfg.num_learning_epochs * self.cfg.num_mini_batches
        out = {key: v / n for key, v in sums.items()}
        out["learning_rate"] = self.learning_rate
        out["kappa"] = float(kappa.max())
        if self.kappa_schedule.per_constraint:
            for i in range(self.num_costs):
                out[f"kappa_{i}"] = float(kappa[i])
        for i in range(self.num_costs):
            out[f"mean_cost_{i}"] = mean_costs[i].item()
        return out

    def _step(self, loss: torch.Tensor, parts: dict[str, torch.Tensor]) -> None:
        """One optimizer step on `loss`, gradients clipped per network; a loss that is not finite stops
        before it, naming which of its `parts` is not: NaN weights would poison every later update."""
        finite = torch.isfinite(loss)
        if self.world.distributed:  # every rank stops, or none
            finite = distributed.total(finite.float().reshape(1), self.world).item() == self.world.size
        if not finite:
            bad = [k for k, v in parts.items() if not torch.isfinite(v)]
            raise FloatingPointError(f"non-finite {', '.join(bad) or 'values on another rank'} in the update")
        self.optimizer.zero_grad()
        loss.backward()
        distributed.average_gradients(self.model.parameters(), self.world)
        for group in self._clip_groups:
            nn.utils.clip_grad_norm_(group, self.cfg.max_grad_norm)
        self.optimizer.step()

    @property
    def kappa(self) -> float:
        """The largest penalty weight of the next update (every constraint's when none is held apart)."""
        return max(self.kappa_schedule(self.updates))

    # --- inference and checkpoints -------------------------------------------------------------

    @torch.no_grad()
    def policy_inference(self, actor_obs: torch.Tensor) -> torch.Tensor:
        """The mean action for raw observations (normalizer applied, not updated)."""
        return self.actor(self.actor_obs_normalizer(actor_obs))

    def state_dict(self) -> dict:
        """A copy (later updates do not change it) of networks, normalizers, optimizer, learning rate, the
        hooks' clock and the actor terms' own state (the anchor's frozen actor)."""
        return copy.deepcopy({"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                              "learning_rate": self.learning_rate, "updates": self.updates,
                              "actor_terms": {term.name: term.state_dict() for term in self.actor_terms}})

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.learning_rate = state["learning_rate"]
        self.updates = state["updates"]
        for term in self.actor_terms:
            term.load_state_dict(state["actor_terms"][term.name])
        for group in self.optimizer.param_groups:
            group["lr"] = self.learning_rate
