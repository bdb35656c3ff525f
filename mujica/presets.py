"""Named training configurations: `mujica train --preset NAME`, `mujica presets` lists them.

Each preset is one entry: a name, one line saying what it trains, and a function returning its
`TrainConfig`. Benchmarks build their runs from these names; the paper's baselines and ablations
are each one more entry. Only presets that train are listed.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from mujica.config import ConfigError
from mujica.env.config import EnvConfig
from mujica.learn.config import TrainConfig
from mujica.learn.estimator import EstimatorConfig


@dataclasses.dataclass(frozen=True)
class Preset:
    name: str
    summary: str
    build: Callable[[], TrainConfig]


def _cpu() -> TrainConfig:
    return TrainConfig(env=EnvConfig(ground="grid"))


def _paper() -> TrainConfig:
    # legged_gym's rough-terrain MLPs: a GPU makes their update cheap
    return TrainConfig(
        env=EnvConfig(num_envs=4096, ground="grid"), iterations=30000,
        actor_hidden_dims=(512, 256, 128), critic_hidden_dims=(512, 256, 128),
        cost_critic_hidden_dims=(512, 256, 128),
        estimator=EstimatorConfig(frame_dims=(128,), gru_hidden=128, reference_dims=(128,)),
    )


def _flat(**fields) -> Callable[[], TrainConfig]:
    return lambda: dataclasses.replace(TrainConfig(env=EnvConfig(ground="flat")), **fields)


def _flat_kappa0() -> TrainConfig:
    cfg = TrainConfig(env=EnvConfig(ground="flat"))
    return cfg.override("p3o.kappa=0.0")


PRESETS = {p.name: p for p in (
    Preset("cpu", "stage 1 as the paper trains it (P3O + state estimator, all three skills on the terrain "
                  "grid with its curriculum), sized for 2 CPU cores", _cpu),
    Preset("paper", "the paper's stage 1 (Sec. V-A): 4,096 robots x 30,000 iterations, larger networks; "
                    "for a GPU", _paper),
    Preset("ppo", "rsl_rl's PPO and runner, unmodified, on the cpu preset's grid: the paper's vanilla "
                  "baseline (actor on o_t, critic on the privileged state)", lambda: _cpu().override("algo='ppo'")),
    Preset("flat", "P3O + state estimator, omnidirectional moving only, on flat ground (bench learn, "
                   "bench constraint)", _flat()),
    Preset("flat-ppo", "rsl_rl's PPO on flat-ground moving (the baseline of bench learn, compare, "
                       "constraint)", _flat(algo="ppo")),
    Preset("flat-kappa0", "P3O with kappa = 0 on flat-ground moving: PPO's update in our code, "
                          "estimator included (bench compare)", _flat_kappa0),
)}


def preset(name: str) -> TrainConfig:
    if name not in PRESETS:
        raise ConfigError(f"unknown preset '{name}' (available: {', '.join(PRESETS)})")
    return PRESETS[name].build()
