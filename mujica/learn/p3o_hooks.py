"""P3O's optional schedules and regularizers, none of them the paper's, each beside the core of
learn/p3o.py with its own config section under TrainConfig.p3o and its reason in its doc.

P3O calls three kinds of hook at fixed points of an update, nothing else:
- `KappaSchedule` (p3o.kappa_schedule): Eq. 8's penalty weight kappa, per constraint, for each update;
- actor terms (`ActorTerm`: `EnvelopeLoss` p3o.envelope, `AnchorLoss` p3o.anchor): weight(update) *
  value(mean action, minibatch) added to the actor loss, value logged under the term's `name`;
  each on when its coef is above 0;
- `CriticWarmup` (p3o.critic_warmup): updates in which the actor is frozen and only the critics learn.
"""

from __future__ import annotations

import copy
import dataclasses

import torch
from torch import nn

from mujica.config import Config, ConfigError, param


# --- kappa's schedule ----------------------------------------------------------------------------------
@dataclasses.dataclass
class KappaScheduleConfig(Config):
    """kappa (p3o.kappa, the final weight) ramped in linearly from `start` (NP3O's schedule), the held
    constraints first kept at `start` for `hold_iterations`. The paper's kappa is constant:
    ramp_iterations 0 (and no hold) gives that."""

    start: float = param(0.1, ge=0, doc="kappa at iteration 0, ramped linearly to p3o.kappa: recovery alone, "
                                        "45 min: more upright and stand reward than kappa 1 throughout "
                                        "(docs/decisions.md)")
    ramp_iterations: int = param(200, ge=0, doc="iterations of the ramp; 0: kappa from the first iteration")
    hold_iterations: int = param(0, ge=0, doc="iterations kappa stays at `start` before its ramp begins: "
                                              "flipping over from the back is found only with the DC-motor "
                                              "penalty off (recovery alone: from ~350 iterations, docs/decisions.md)")
    held: tuple[bool, ...] = param((), doc="which constraints the hold applies to, one flag each in the order of "
                                           "p3o.cost_limits; (): every one. The others ramp from the first update: "
                                           "recovery's DC-motor penalty held while moving's and climbing's apply")


class KappaSchedule:
    """kappa per constraint per update: `start` while held, then linear to `kappa` over the ramp."""

    def __init__(self, kappa: float, cfg: KappaScheduleConfig, num_costs: int):
        if cfg.held and len(cfg.held) != num_costs:
            raise ConfigError(f"config field 'p3o.kappa_schedule.held' has {len(cfg.held)} flags for {num_costs} costs")
        self.kappa, self.cfg = kappa, cfg
        self.held = cfg.held or (True,) * num_costs

    def __call__(self, update: int) -> list[float]:
        cfg = self.cfg
        return [cfg.start + (self.kappa - cfg.start) * self._ramp(update - (cfg.hold_iterations if h else 0))
                for h in self.held]

    def _ramp(self, ramped: int) -> float:
        """0 before the ramp starts, then linear to 1 over ramp_iterations (a step at 0)."""
        if ramped < 0:
            return 0.0
        ramp = self.cfg.ramp_iterations
        return 1.0 if ramped >= ramp else ramped / ramp

    @property
    def per_constraint(self) -> bool:
        """Whether `held` names the constraints one by one: then each one's kappa is logged too."""
        return bool(self.cfg.held)


# --- terms added to the actor loss ---------------------------------------------------------------------
class ActorTerm:
    """A term weight(update) * value(mean, minibatch) added to P3O's actor loss. P3O calls
    `rollout_inputs(env)` before each rollout step (the (N, ...) tensors the term reads later, stored
    with the step under their names, listed in `inputs`), `prepare(batch)` once per update on the
    flattened rollout (to add what it reads per minibatch), then `value` per minibatch (a scalar,
    differentiable in the mean action; logged as `name`, averaged over the update's minibatches).
    `state_dict`: what a resume needs beyond the config."""

    name = ""
    inputs: tuple[str, ...] = ()

    def rollout_inputs(self, env) -> dict[str, torch.Tensor]:
        return {}

    def prepare(self, batch: dict[str, torch.Tensor]) -> None:
        pass

    def weight(self, update: int) -> float:
        raise NotImplementedError

    def value(self, mean: torch.Tensor, mb: dict[str, torch.Tensor]) -> torch.Tensor:
        raise NotImplementedError

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass


@dataclasses.dataclass
class EnvelopeConfig(Config):
    """The envelope loss; off (coef 0) by default, as the paper has none."""

    coef: float = param(0.0, ge=0, doc="weight of a differentiable penalty on the mean action's first-substep "
                                       "torque past the DC-motor envelope (peak torques, summed over joints, "
                                       "averaged over motors-on robot-steps); not the paper's (0). The DC cost "
                                       "counts joints at the limit, flat deep in saturation, and recovery's first "
                                       "motors-on step, a few of ~25,000 robot-steps per update, never learned "
                                       "away under it (docs/decisions.md). Off during kappa's hold "
                                       "(p3o.kappa_schedule.hold_iterations), as the held constraints are: a flip "
                                       "needs peak torque")
    margin: float = param(0.1, ge=0, lt=1, doc="peak torques inside the envelope where that penalty starts: a "
                                               "torque exactly on the envelope still counts as at the limit")


class EnvelopeLoss(ActorTerm):
    """The mean action's first-substep torque past the DC-motor envelope shrunk by the margin, in peak
    torques summed over joints, averaged over the motors-on robot-steps (MujicaEnv.action_envelope)."""

    name = "envelope_excess"
    inputs = ("envelope", "envelope_active")

    def __init__(self, cfg: EnvelopeConfig, hold_iterations: int):
        self.cfg, self.hold_iterations = cfg, hold_iterations

    def rollout_inputs(self, env) -> dict[str, torch.Tensor]:
        envelope, motors_on = env.action_envelope()  # (N, 4, A): slope, offset, lo, hi; (N,)
        return {"envelope": envelope, "envelope_active": motors_on}

    def weight(self, update: int) -> float:
        return self.cfg.coef * float(update >= self.hold_iterations)  # off in kappa's hold

    def value(self, mean: torch.Tensor, mb: dict[str, torch.Tensor]) -> torch.Tensor:
        slope, offset, lo, hi = mb["envelope"].unbind(1)
        active = mb["envelope_active"]
        desired = slope * mean + offset
        margin = self.cfg.margin
        excess = (desired - (hi - margin)).clamp(min=0.0) + ((lo + margin) - desired).clamp(min=0.0)
        return (excess.sum(-1) * active).sum() / active.sum().clamp(min=1.0)


@dataclasses.dataclass
class AnchorConfig(Config):
    """The anchor; off (coef 0) by default, as the paper has none."""

    coef: float = param(0.0, ge=0, doc="weight of the squared distance, summed over actions and averaged over the "
                                       "batch, between the mean action and that of the actor the run's first update "
                                       "started from (a warm start's): a fine-tune changes what its other terms ask "
                                       "and little else. Not the paper's (0: none); a fine-tune with the envelope "
                                       "loss alone lost moving and climbing in 50 updates (docs/decisions.md)")


class AnchorLoss(ActorTerm):
    """Squared distance of the mean action from the frozen actor's, the actor as the run's first update
    found it; the frozen copy is saved with the learner, so a resume keeps it."""

    name = "anchor_distance"

    def __init__(self, cfg: AnchorConfig, actor: nn.Module):
        self.cfg, self.actor = cfg, actor
        self.frozen: nn.Module | None = None

    def prepare(self, batch: dict[str, torch.Tensor]) -> None:
        if self.frozen is None:
            self.frozen = self._copy()
        with torch.no_grad():  # its mean actions, once per update: it never changes
            batch["anchored"] = self.frozen(batch["actor_obs"])

    def weight(self, update: int) -> float:
        return self.cfg.coef

    def value(self, mean: torch.Tensor, mb: dict[str, torch.Tensor]) -> torch.Tensor:
        return (mean - mb["anchored"]).square().sum(-1).mean()

    def state_dict(self) -> dict:
        return {} if self.frozen is None else {"actor": self.frozen.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.frozen = None
        if "actor" in state:
            self.frozen = self._copy()
            self.frozen.load_state_dict(state["actor"])

    def _copy(self) -> nn.Module:
        return copy.deepcopy(self.actor).requires_grad_(False)


# --- the gate freezing the actor -----------------------------------------------------------------------
@dataclasses.dataclass
class CriticWarmupConfig(Config):
    """Critic warm-up; off (0 updates) by default, as the paper has none."""

    iterations: int = param(0, ge=0, doc="updates at a run's start in which only the critics learn, the actor "
                                         "and its std frozen: a warm start from a policy file brings no critics, "
                                         "and their first random advantages would undo the policy")


class CriticWarmup:
    """Whether an update leaves the actor as it is: no actor loss, no actor term, no learning-rate step."""

    def __init__(self, cfg: CriticWarmupConfig):
        self.cfg = cfg

    def freezes_actor(self, update: int) -> bool:
        return update < self.cfg.iterations
