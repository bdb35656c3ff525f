"""What a skill is, and the registry of skills (paper Sec. III).

A `Skill` holds everything the environment, the terrain grid, the curriculum and the evaluation need
of it: its config class (indicator, episode length, reward weights, its own settings), how it starts
(on its feet or dropped from the air), its termination rule, its command sampler, its costs, its
success goal, its curriculum rule, its terrain rows, its evaluation tasks and the per-robot state it
owns. `register` adds one; `REGISTRY` and `SKILLS` are live views of the skills in registration
order (a robot's skill index is its place there). Outside mujica/skills/ only defaults, presets and
the evaluation's protocol tables (the sequential course, the selector's responses) name a skill.

Configs come from the registry too: `SkillsConfig` (EnvConfig.skills) has one field per registered
skill, each that skill's config class; a skill's `rewards` has one weight per reward term registered
in mujica/env/rewards.py, its defaults the skill's `REWARDS` mapping.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, ClassVar

import torch

from mujica.config import Config, ConfigError, param
from mujica.env import rewards as terms
from mujica.terrain import ORDINARY_TERRAINS

if TYPE_CHECKING:
    from mujica.env.env import MujicaEnv


# --- configs ------------------------------------------------------------------------------------------
@dataclasses.dataclass
class RewardWeights(Config):
    """One skill's reward: a weight per registered reward term (mujica/env/rewards.py REWARDS), multiplied
    by the policy dt (legged_gym), so they read as per-second rates; 0 switches a term off. Every skill
    can weight every term. The sum runs in REWARDS' order. The fields are made per skill from its
    `REWARDS` defaults (`SkillConfig.weights_class`)."""

    def nonzero(self) -> dict[str, float]:
        """{term: weight} of the terms this skill uses, in the order of the sum."""
        return {f.name: w for f in dataclasses.fields(self) if (w := getattr(self, f.name)) != 0.0}


@functools.cache
def _weights_class(label: str, defaults: tuple[tuple[str, float], ...], names: tuple[str, ...]) -> type:
    given = dict(defaults)
    unknown = [t for t in given if t not in names]
    if unknown:
        raise ConfigError(f"config '{label}' names unknown reward term '{unknown[0]}' (terms: {', '.join(names)})")
    fields = [(name, float, param(given.get(name, 0.0), **({"ge": 0.0} if terms.REWARDS[name].sign > 0 else {"le": 0.0})))
              for name in names]
    return dataclasses.make_dataclass(label, fields, bases=(RewardWeights,))


@dataclasses.dataclass
class SkillConfig(Config):
    """What every skill's config has; a skill's own class adds its settings and sets `REWARDS`, the
    default {term: weight} of its reward."""

    REWARDS: ClassVar[dict[str, float]] = {}

    indicator: float = param(0.0, doc="zeta: the value the policy observes for this skill (each skill its own)")
    episode_length_s: float = param(20.0, gt=0, doc="paper Sec. V-A")
    rewards: RewardWeights = None  # filled from REWARDS: the field's class depends on the registered terms

    def __post_init__(self) -> None:
        if self.rewards is None:
            self.rewards = self.weights_class()()
        elif isinstance(self.rewards, dict):  # {term: weight}: the others at their defaults
            self.rewards = self.weights_class().from_dict(self.rewards, f"{type(self).__name__}.rewards.")
        super().__post_init__()

    @classmethod
    def weights_class(cls) -> type:
        """This skill's RewardWeights class: every registered term, REWARDS' values the defaults."""
        return _weights_class(f"{cls.__name__}.rewards", tuple(cls.REWARDS.items()), tuple(terms.REWARDS))

    @classmethod
    def from_dict(cls, data: dict, prefix: str = "") -> "SkillConfig":
        if not isinstance(data, dict) or "rewards" not in data:
            return super().from_dict(data, prefix)
        data = dict(data)
        weights = cls.weights_class().from_dict(data.pop("rewards"), f"{prefix}rewards.")
        return dataclasses.replace(super().from_dict(data, prefix), rewards=weights)


@dataclasses.dataclass
class SkillsConfig(Config):
    """Every registered skill's config, a field per skill (`skills.move.indicator`), also by name
    (`skills["move"]`). The class with the fields is made from the registry (`skills_config_class`)."""

    def __getitem__(self, name: str) -> SkillConfig:
        return getattr(self, name)

    def items(self):
        return [(f.name, getattr(self, f.name)) for f in dataclasses.fields(self)]

    def validate(self) -> None:
        zetas = [cfg.indicator for _, cfg in self.items()]
        if len(set(zetas)) != len(zetas):
            raise ConfigError(f"config fields 'SkillsConfig.*.indicator' = {zetas}: each skill needs its own value")

    @classmethod
    def from_dict(cls, data: dict, prefix: str = "") -> "SkillsConfig":
        return super().from_dict(data, prefix) if cls is not SkillsConfig else skills_config_class().from_dict(data, prefix)

    def with_rewards(self, weights: dict[str, float]) -> "SkillsConfig":
        """A copy with every skill rewarded by `weights` alone ({term: weight}; every other term 0)."""
        return dataclasses.replace(self, **{name: dataclasses.replace(cfg, rewards=cfg.weights_class()(**{
            f.name: weights.get(f.name, 0.0) for f in dataclasses.fields(cfg.rewards)})) for name, cfg in self.items()})

    def shared_rewards(self) -> "SkillsConfig":
        """One reward for every skill: the union of the skills' terms, each at the weight the skills that
        use it give it (they agree on every shared term; refused if not)."""
        union: dict[str, float] = {}
        for _, cfg in self.items():
            for name, weight in cfg.rewards.nonzero().items():
                if union.setdefault(name, weight) != weight:
                    raise ConfigError(f"reward term '{name}' has different weights in different skills: no union")
        return self.with_rewards(union)


@functools.cache
def _skills_config_class(skills: tuple[tuple[str, type], ...]) -> type:
    return dataclasses.make_dataclass("SkillsConfig", [(name, cls, dataclasses.field(default_factory=cls))
                                                       for name, cls in skills], bases=(SkillsConfig,))


def skills_config_class() -> type:
    """The SkillsConfig class of the skills registered now."""
    return _skills_config_class(tuple((s.name, s.settings) for s in _REGISTERED))


def default_skills() -> SkillsConfig:
    return skills_config_class()()


# --- the skill ------------------------------------------------------------------------------------------
Sampler = Callable[["MujicaEnv", torch.Tensor, torch.Tensor], torch.Tensor]


@dataclasses.dataclass(frozen=True)
class Skill:
    name: str
    settings: type  # its SkillConfig subclass: EnvConfig.skills.<name>
    # "standing": on the ground near the default pose; "drop": in the air, any orientation and posture (its
    # config then has drop_height, spawn_spread and, for a fall with the motors off, passive_fall and free_fall_s)
    start: str
    terminates_on_trunk_contact: bool
    costs: tuple[str, ...]  # the paper's constraints (Table I) that apply to this skill
    commands: Sampler  # (env, env_ids, mine) -> (n, 3) body-frame commands (draws for all n, keeps mine)
    goal: Callable[["MujicaEnv"], torch.Tensor] | None  # None: the velocity tracking rule decides success
    curriculum: str  # "distance": promoted by the distance covered; "goal": by ending the episode at its goal
    rows: Callable[[Any], list[str]]  # its config -> the terrain of each of its rows of the training grid
    grid_order: int  # where its rows go in the grid: the skills' blocks by ascending grid_order
    follow_commands: Callable[["MujicaEnv", torch.Tensor], None] | None = None  # per-step command update
    curriculum_goal: Callable[["MujicaEnv"], torch.Tensor] | None = None  # "goal" curriculum's test (None: goal)
    rehearses: bool = False  # its rows take part in the curriculum's rehearsal (CurriculumConfig.rehearse_fraction)
    resamples_commands: bool = True  # False: one command per episode (CommandConfig.resample_time_s is moving's)
    on_reset: Callable[["MujicaEnv", torch.Tensor, torch.Tensor], None] | None = None
    new_state: Callable[[int], Any] | None = None  # num_envs -> the per-robot state it owns (env.skill_states)
    tasks: tuple = ()  # the evaluation tasks it contributes (mujica/skills/task.py Task)

    def config(self, skills: SkillsConfig) -> SkillConfig:
        return skills[self.name]

    def reward_weights(self, skills: SkillsConfig) -> dict[str, float]:
        """{term: weight} of the reward terms this skill uses (weight != 0), in the order of the sum."""
        return self.config(skills).rewards.nonzero()

    def passive_s(self, skills: SkillsConfig) -> float:
        """Seconds at the episode start with the motors off (recovery's fall)."""
        cfg = self.config(skills)
        return cfg.free_fall_s if getattr(cfg, "passive_fall", False) else 0.0

    def state(self, env: "MujicaEnv"):
        """The per-robot state this skill owns in `env`."""
        return env.skill_states[self.name]


def ordinary_rows(counts: tuple[int, ...]) -> list[str]:
    """Rows per ORDINARY_TERRAINS type -> the terrain of each row."""
    return [terrain for terrain, count in zip(ORDINARY_TERRAINS, counts) for _ in range(count)]


def check_ordinary_rows(field: str, counts: tuple[int, ...]) -> None:
    if len(counts) != len(ORDINARY_TERRAINS) or any(r < 0 for r in counts):
        raise ConfigError(f"config field '{field}' needs {len(ORDINARY_TERRAINS)} counts >= 0 "
                          f"(one per {', '.join(ORDINARY_TERRAINS)}), got {counts}")


# --- the registry ---------------------------------------------------------------------------------------
_REGISTERED: list[Skill] = []
_RESERVED = {name for name in dir(SkillsConfig) if not name.startswith("__")}


def register(skill: Skill) -> Skill:
    """Add a skill (after those registered before: its index is its place)."""
    if any(s.name == skill.name for s in _REGISTERED):
        raise ValueError(f"a skill named '{skill.name}' is registered already")
    if not skill.name.isidentifier() or skill.name in _RESERVED:
        raise ValueError(f"'{skill.name}' cannot name a skill (a config field: an identifier, not one of {sorted(_RESERVED)})")
    _REGISTERED.append(skill)
    return skill


def unregister(name: str) -> None:
    _REGISTERED.remove(by_name(name))


def by_name(name: str) -> Skill:
    for s in _REGISTERED:
        if s.name == name:
            return s
    raise KeyError(f"no skill '{name}' (skills: {', '.join(s.name for s in _REGISTERED)})")


class _Live(Sequence):
    """A read-only sequence that always shows the registry as it is now."""

    def __init__(self, view: Callable[[Skill], Any]):
        self._view = view

    def __getitem__(self, i):
        return tuple(self._view(s) for s in _REGISTERED)[i]

    def __len__(self) -> int:
        return len(_REGISTERED)

    def __repr__(self) -> str:
        return repr(tuple(self))


REGISTRY: Sequence[Skill] = _Live(lambda s: s)
SKILLS: Sequence[str] = _Live(lambda s: s.name)


def grid_rows(skills: SkillsConfig) -> list[tuple[str, str]]:
    """(skill, terrain) of every row of the training grid, top to bottom: each skill's rows in a block,
    the blocks by grid_order."""
    ordered = sorted(_REGISTERED, key=lambda s: s.grid_order)
    return [(s.name, terrain) for s in ordered for terrain in s.rows(s.config(skills))]


def per_robot(skill: torch.Tensor, values) -> torch.Tensor:
    """One value per skill (in REGISTRY order) -> one per robot."""
    return torch.tensor(values)[skill]
