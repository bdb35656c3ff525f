"""The selector's network and its inference: `SkillDistribution` (rsl_rl's distribution over the
skills), `SkillObservations` (the window of the last H observations it reads) and `Selector` (a
trained selector on its own, as evaluation and export use it)."""

from __future__ import annotations

import torch
from rsl_rl.modules.distribution import Distribution

from mujica.env import observations
from mujica.env.observations import SELECTOR_OBS, selector_input
from mujica.skills import SKILLS

NUM_SKILLS = len(SKILLS)


class SkillDistribution(Distribution):
    """rsl_rl's distribution interface for a choice among `num_skills`: the MLP's outputs are logits,
    an output is the chosen skill's index as a float (N, 1), the deterministic output the likeliest."""

    def __init__(self, output_dim: int, num_skills: int = NUM_SKILLS) -> None:
        if output_dim != 1:
            raise ValueError(f"a skill choice is one output, not {output_dim}")
        super().__init__(output_dim)
        self.num_skills = num_skills
        self._dist: torch.distributions.Categorical | None = None

    def update(self, mlp_output: torch.Tensor) -> None:
        self._dist = torch.distributions.Categorical(logits=mlp_output)

    def sample(self) -> torch.Tensor:
        return self._dist.sample()[:, None].float()

    def deterministic_output(self, mlp_output: torch.Tensor) -> torch.Tensor:
        return mlp_output.argmax(-1, keepdim=True).float()

    def as_deterministic_output_module(self) -> torch.nn.Module:
        return _ArgMax()

    @property
    def input_dim(self) -> int:
        return self.num_skills

    @property
    def mean(self) -> torch.Tensor:
        return self._dist.probs

    @property
    def std(self) -> torch.Tensor:
        p = self._dist.probs
        return (p * (1.0 - p)).sqrt()  # each skill's one-hot indicator's spread

    @property
    def entropy(self) -> torch.Tensor:
        return self._dist.entropy()

    @property
    def params(self) -> tuple[torch.Tensor, ...]:
        return (self._dist.logits,)

    def log_prob(self, outputs: torch.Tensor) -> torch.Tensor:
        return self._dist.log_prob(outputs[:, 0].long())

    def kl_divergence(self, old_params: tuple[torch.Tensor, ...], new_params: tuple[torch.Tensor, ...]) -> torch.Tensor:
        old, new = old_params[0].log_softmax(-1), new_params[0].log_softmax(-1)
        return (old.exp() * (old - new)).sum(-1)


class _ArgMax(torch.nn.Module):
    def forward(self, mlp_output: torch.Tensor) -> torch.Tensor:
        return mlp_output.argmax(-1, keepdim=True).float()


class SkillObservations:
    """The selector's input: each robot's last H observations without zeta, flattened (N, H * 57),
    newest last. `push(o_t)` after `reset(ids)` of the robots whose episode o_t starts: their
    window fills with it (as the estimator's)."""

    def __init__(self, num_envs: int, history: int, device: str | torch.device = "cpu"):
        self.window = torch.zeros(num_envs, history, SELECTOR_OBS, device=device)
        self.fresh = torch.ones(num_envs, dtype=torch.bool, device=device)

    def reset(self, env_ids: torch.Tensor | None = None) -> None:
        if env_ids is None:
            self.fresh[:] = True
        else:
            self.fresh[env_ids.to(self.fresh.device)] = True

    def push(self, policy_obs: torch.Tensor) -> torch.Tensor:
        frame = selector_input(policy_obs).to(self.window)
        self.window = torch.cat([self.window[:, 1:], frame[:, None]], 1)
        self.window[self.fresh] = frame[self.fresh, None]
        self.fresh[:] = False
        return self.window.flatten(1)

    def state_dict(self) -> dict:
        return {"window": self.window.clone(), "fresh": self.fresh.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.window, self.fresh = state["window"].clone(), state["fresh"].clone()


class Selector:
    """The trained selector on its own: policy observations (N, 58) -> the chosen skill (N,) as an
    index into skills.SKILLS (the likeliest, or `sampled` from its distribution). `indicator(skill)`
    gives the zeta the stage-1 policy is to observe; `last_probs` (N, 3) the distribution of the
    last call. `reset(ids)`: robots whose next observation starts a new episode."""

    def __init__(self, mlp: torch.nn.Module, normalizer: torch.nn.Module, spec: dict, num_envs: int = 1,
                 device: str | torch.device = "cpu", sampled: bool = False, seed: int = 0):
        self.mlp, self.normalizer, self.spec = mlp, normalizer, spec
        self.device = torch.device(device)
        self.inputs = SkillObservations(num_envs, spec["history"], self.device)
        self.decision_steps = spec.get("decision_steps", 1)  # files from before the field chose every step
        self.age = torch.zeros(num_envs, dtype=torch.long, device=self.device)  # steps since each robot's episode began
        self.choice = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        self.zetas = torch.tensor([spec["skill_indicators"][s] for s in SKILLS], device=self.device)
        self.generator = torch.Generator(device=self.device).manual_seed(seed) if sampled else None
        self.budget: dict = {}
        self.last_probs: torch.Tensor | None = None

    def reset(self, env_ids: torch.Tensor | None = None) -> None:
        self.inputs.reset(env_ids)
        if env_ids is None:
            self.age[:] = 0
        else:
            self.age[env_ids.to(self.device)] = 0

    @torch.no_grad()
    def __call__(self, obs) -> torch.Tensor:
        policy_obs = obs["policy"] if not isinstance(obs, torch.Tensor) else obs
        policy_obs = policy_obs.to(self.device)
        n = len(self.inputs.fresh)
        if policy_obs.shape != (n, observations.NUM_POLICY_OBS):
            raise ValueError(f"observations must be ({n}, {observations.NUM_POLICY_OBS}), got {tuple(policy_obs.shape)}")
        logits = self.mlp(self.normalizer(self.inputs.push(policy_obs)))
        self.last_probs = logits.softmax(-1)
        if self.generator is None:
            new = logits.argmax(-1)
        else:
            new = torch.multinomial(self.last_probs, 1, generator=self.generator)[:, 0]
        decides = self.age % self.decision_steps == 0  # a choice is held decision_steps steps from the episode start
        self.choice = torch.where(decides, new, self.choice)
        self.age += 1
        return self.choice.clone()

    def indicator(self, skill: torch.Tensor) -> torch.Tensor:
        return self.zetas[skill.to(self.device)]
