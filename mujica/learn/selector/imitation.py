"""The runner's imitation of `SelectorEnv.rule_choice`: DAgger's update (`imitate`), the rule's
cross-entropy that holds PPO near it afterwards (`fit`), and the anchor of KL-regularized PPO, the
actor as imitation left it (`frozen_actor`, `anchor_log_prob`)."""

from __future__ import annotations

import collections
import copy
from typing import TYPE_CHECKING

import torch
from rsl_rl.models import MLPModel
from tensordict import TensorDict

from mujica.learn.selector.model import NUM_SKILLS

if TYPE_CHECKING:
    from rsl_rl.algorithms import PPO


def frozen_actor(actor: MLPModel) -> MLPModel:
    """A copy of the actor that no update or normalizer step changes: the anchor."""
    return copy.deepcopy(actor).eval().requires_grad_(False)


def anchor_log_prob(anchor: MLPModel, obs: TensorDict, actions: torch.Tensor) -> torch.Tensor:
    """(N,) log pi_anchor of each robot's chosen skill."""
    logits = anchor.mlp(anchor.get_latent(obs))
    return logits.log_softmax(-1).gather(-1, actions.long()).squeeze(-1)


def imitate(alg: PPO, labels: torch.Tensor, balanced: bool) -> dict[str, float]:
    """DAgger's update on the rollout in storage: the actor's logits to the rule's labels (cross-
    entropy), the critic to the returns, over PPO's epochs and mini-batches; then, as PPO's update
    does, the observation normalizers learn the rollout (else PPO's first update would rescale
    every input the imitation fitted); the storage cleared."""
    storage = alg.storage
    obs = storage.observations.flatten(0, 1)
    losses = fit(alg, obs, labels.flatten(), balanced, storage.returns.flatten(0, 1), epochs=alg.num_learning_epochs)
    alg.actor.update_normalization(obs)
    alg.critic.update_normalization(obs)
    storage.clear()
    return losses


def fit(alg: PPO, obs: TensorDict, labels: torch.Tensor, balanced: bool, returns: torch.Tensor | None = None,
        epochs: int = 1, weight: float = 1.0) -> dict[str, float]:
    """`weight` x the cross-entropy of the actor's logits to `labels` (weighted by `label_weights`),
    plus the critic's squared error to `returns` if given, over PPO's mini-batches, with its optimizer
    and gradient clip."""
    device = labels.device
    n = len(labels)
    size = n // alg.num_mini_batches
    class_weights = label_weights(labels, balanced)
    sums = collections.defaultdict(lambda: torch.zeros((), device=device))  # read once, not per batch
    for _ in range(epochs):
        order = torch.randperm(n, device=device)
        for k in range(alg.num_mini_batches):
            mb = order[k * size:(k + 1) * size]
            logits = alg.actor.mlp(alg.actor.get_latent(obs[mb]))
            cross_entropy = torch.nn.functional.cross_entropy(logits, labels[mb], weight=class_weights)
            loss = weight * cross_entropy
            if returns is not None:
                value_loss = (alg.critic(obs[mb]) - returns[mb]).square().mean()
                loss = loss + alg.value_loss_coef * value_loss
                sums["value"] += value_loss.detach()
            alg.optimizer.zero_grad()
            loss.backward()
            if alg.is_multi_gpu:  # a data-parallel run: the gradients' mean over the ranks, as PPO's own steps
                alg.reduce_parameters()
            torch.nn.utils.clip_grad_norm_([p for g in alg.optimizer.param_groups for p in g["params"]],
                                           alg.max_grad_norm)
            alg.optimizer.step()
            sums["imitation_cross_entropy"] += cross_entropy.detach()
            sums["imitation_accuracy"] += (logits.argmax(-1) == labels[mb]).float().mean()
    return {k: float(v) / (epochs * alg.num_mini_batches) for k, v in sums.items()}


def label_weights(labels: torch.Tensor, balanced: bool) -> torch.Tensor | None:
    """Per-skill cross-entropy weights, the inverse of each skill's share of `labels` (None: not
    `balanced`, unweighted)."""
    if not balanced:
        return None
    counts = torch.bincount(labels, minlength=NUM_SKILLS).float()
    return len(labels) / (NUM_SKILLS * counts.clamp(min=1.0))
