"""Named training configurations: `mujica train --preset NAME`, `mujica presets` lists them.

Each preset is one entry: a name, one line saying what it trains, and a function returning its
`TrainConfig`. Benchmarks build their runs from these names. The paper's methods (issue 16: its Fig. 6
baselines and ablations, Fig. 5's unconstrained policy, Table III's policies without the indicator)
are entries too, each carrying the paper's own words (`paper`); every difference from `mujica` is a
config field. Only presets that train are listed.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from mujica.config import ConfigError
from mujica.env.config import EnvConfig
from mujica.learn.config import TrainConfig, constraint_scope
from mujica.learn.estimator import EstimatorConfig
from mujica.learn.selector import SelectorConfig, stage2_env

# no-dc-constraint's torque limit, N*m: above Fig. 5's +-100 axis (the paper's unconstrained thighs
# pass it), while our PD's worst requests (~400) stay capped; see docs/decisions.md, Methods
UNCONSTRAINED_TORQUE_CAP = 200.0


@dataclasses.dataclass(frozen=True)
class Preset:
    name: str
    summary: str
    build: Callable[[], TrainConfig | SelectorConfig]
    paper: str = ""  # a method of the paper: its name and description there (Sec. V-B, V-C)


# recovery's rewards for getting up from the back: R_gravity's sigma^2 1 -> 3 (the paper's form; its
# slope on the back 0.043 -> 0.117 per rad) and the smoothness penalties a fifth, which on the back
# outweighed what a small roll earns (docs/decisions.md, "Recovery from the back")
GETUP_REWARDS = ("env.rewards.gravity_sigma_sq=3.0", "env.skills.recover.rewards.action_rate=-0.002",
                 "env.skills.recover.rewards.joint_torques=-2e-5", "env.skills.recover.rewards.joint_acc=-5e-8")
# what the hand-made chain of v1-v6 learned, as one configuration trained from scratch (docs/decisions.md,
# "One recipe"): each line a choice the paper does not make, its value there one --set away
CPU_RECIPE = (
    *GETUP_REWARDS,
    # the DC-motor constraint per skill group, so recovery's first steps cannot spend moving's headroom
    "constraints=('dc_motor@move+climb', 'dc_motor@recover', 'collision')", "p3o.cost_limits=(0.05, 0.10, 0.05)",
    # kappa 3 (v4-v6), ramped in from 0 over 300 updates; recovery's DC-motor penalty held off for its first
    # 700 (its flip is found only without it: ~350 updates of 512 recovery robots alone, 248 robots here)
    "p3o.kappa=3.0", "p3o.kappa_schedule.start=0.0", "p3o.kappa_schedule.ramp_iterations=300",
    "p3o.kappa_schedule.hold_iterations=700", "p3o.kappa_schedule.held=(False, True, False)",
    # recovery's first motors-on steps, which the DC cost never learned away, after the hold (v6: 50, a fine-tune)
    "p3o.envelope.coef=20.0",
    # a quarter of moving's episode ends rehearse an easier level: the evaluation's level 1 keeps being driven
    "env.curriculum.rehearse_fraction=0.25",
    # vertical risers from the first level: a 0.086 m wheel rolls up ~0.02 m, the evaluation's stairs keep 0.05
    "env.terrain.stairs_first_rise=0.02",
    # ~100 M environment steps (1,024 robots x 24 steps x 4,200 iterations): --minutes ends a session's share
    "iterations=4200",
)


def _cpu() -> TrainConfig:
    return _with(TrainConfig(env=EnvConfig(ground="grid")), *CPU_RECIPE)


def _paper() -> TrainConfig:
    # the recipe at the paper's size; legged_gym's rough-terrain MLPs: a GPU makes their update cheap
    cfg = dataclasses.replace(
        _cpu(), iterations=30000, actor_hidden_dims=(512, 256, 128), critic_hidden_dims=(512, 256, 128),
        cost_critic_hidden_dims=(512, 256, 128),
        estimator=EstimatorConfig(frame_dims=(128,), gru_hidden=128, reference_dims=(128,)))
    return cfg.override("env.num_envs=4096")


def _flat(**fields) -> Callable[[], TrainConfig]:
    return lambda: dataclasses.replace(TrainConfig(env=EnvConfig(ground="flat")), **fields)


def _flat_kappa0() -> TrainConfig:
    cfg = TrainConfig(env=EnvConfig(ground="flat"))
    return cfg.override("p3o.kappa=0.0")


def _with(cfg: TrainConfig, *assignments: str) -> TrainConfig:
    for assignment in assignments:
        cfg = cfg.override(assignment)
    return cfg


def _ppo() -> TrainConfig:
    return _cpu().override("algo='ppo'")


# --- the paper's methods: `mujica` changed in named fields ------------------------------------------
def _without_head(head: str) -> Callable[[], TrainConfig]:
    def build() -> TrainConfig:
        cfg = _cpu()
        heads = tuple(h for h in cfg.estimator.heads if h != head)
        return dataclasses.replace(cfg, estimator=dataclasses.replace(cfg.estimator, heads=heads))
    return build


def _without_indicator(shared_reward: bool) -> Callable[[], TrainConfig]:
    def build() -> TrainConfig:
        cfg = _cpu().override("env.obs.skill_indicator=False")
        if shared_reward:  # one reward for all: the smoothness terms at moving's weights, not recovery's get-up ones
            s = cfg.env.skills
            smooth = {k: getattr(s.move.rewards, k) for k in ("action_rate", "joint_torques", "joint_acc")}
            recover = dataclasses.replace(s.recover, rewards=dataclasses.replace(s.recover.rewards, **smooth))
            skills = dataclasses.replace(s, recover=recover).shared_rewards()
            cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, skills=skills))
        return cfg
    return build


def _dreamwaq_p3o() -> TrainConfig:
    cfg = _cpu()
    # DreamWaQ's estimator in ours' place (same window H, latent size and learning rate): velocity
    # explicit, the rest implicit through the beta-VAE; a 2-layer encoder about as large as ours
    estimator = dataclasses.replace(cfg.estimator, model="dreamwaq", heads=("velocity",), memory="window",
                                    frame_dims=(128, 64), decoder_dims=(64, 128))
    return dataclasses.replace(cfg, estimator=estimator)


def _without_dc_constraint() -> TrainConfig:
    cfg = _cpu()
    motor = dataclasses.replace(cfg.env.motor, envelope=False, torque_cap=UNCONSTRAINED_TORQUE_CAP)
    kept = [i for i, c in enumerate(cfg.constraints) if constraint_scope(c)[0] != "dc_motor"]
    pick = lambda values: tuple(values[i] for i in kept) if values else values  # noqa: E731
    # a constraint, its limit and its hold flag go together (P3O refuses one without the other); no
    # envelope, so no envelope loss
    p3o = cfg.p3o
    p3o = dataclasses.replace(p3o, cost_limits=pick(p3o.cost_limits), envelope=dataclasses.replace(p3o.envelope, coef=0.0),
                              kappa_schedule=dataclasses.replace(p3o.kappa_schedule, held=pick(p3o.kappa_schedule.held)))
    return dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, motor=motor),
                               constraints=pick(cfg.constraints), p3o=p3o)


PRESETS = {p.name: p for p in (
    Preset("cpu", "stage 1 as the paper trains it (P3O + state estimator, all three skills on the terrain "
                  "grid with its curriculum), sized for 2 CPU cores: one run from scratch, ~100 M steps, with "
                  "the schedules the v1-v6 chain found (CPU_RECIPE)", _cpu),
    Preset("paper", "the paper's stage 1 (Sec. V-A): the cpu recipe with 4,096 robots x 30,000 iterations and "
                    "larger networks; for a GPU", _paper),
    Preset("ppo", "rsl_rl's PPO and runner, unmodified, on the cpu preset's grid: the paper's vanilla "
                  "baseline (actor on o_t, critic on the privileged state)", _ppo),
    Preset("flat", "P3O + state estimator, omnidirectional moving only, on flat ground (bench learn, "
                   "bench constraint)", _flat()),
    Preset("flat-ppo", "rsl_rl's PPO on flat-ground moving (the baseline of bench learn, compare, "
                       "constraint)", _flat(algo="ppo")),
    Preset("flat-kappa0", "P3O with kappa = 0 on flat-ground moving: PPO's update in our code, "
                          "estimator included (bench compare)", _flat_kappa0),
    # the paper's methods (issue 16)
    Preset("mujica", "ours: the cpu preset (P3O with the DC-motor and collision constraints, the estimator's "
                     "velocity, wheel-height and collision heads and its SwAV latent, the skill indicator)", _cpu,
           paper="MUJICA (Ours): Training with all modules."),
    Preset("no-velocity", "mujica without the estimator's velocity head: not predicted, not trained, not given "
                          "to the actor (3 values fewer)", _without_head("velocity"),
           paper="MUJICA w/o Velocity: Training without base linear velocity estimation."),
    Preset("no-wheel-height", "mujica without the wheel-ground distance head (4 values fewer)",
           _without_head("wheel_distance"),
           paper="MUJICA w/o Wheel Height: Training without wheel-ground distance estimation."),
    Preset("no-collision", "mujica without the segment collision head (18 values fewer)", _without_head("collision"),
           paper="MUJICA w/o Collision: Training without robot segment collision estimation."),
    Preset("dreamwaq-p3o", "P3O with the same constraints, DreamWaQ's context-aided estimator in place of ours: a "
                           "beta-VAE over the observation window that estimates the base velocity explicitly and "
                           "a latent implicitly, trained to reconstruct the next observation (Nahrendra et al. 2023)",
           _dreamwaq_p3o,
           paper="DreamWaQ + P3O: A framework trained with constraints, which explicitly estimates base linear "
                 "velocity and implicitly infers privileged state using the context-aided VAE estimator network."),
    Preset("vanilla-ppo", "the ppo preset: rsl_rl's PPO and runner, no estimator, no constraint cost (the "
                          "motors keep their envelope); actor on o_t, critic on the privileged observation "
                          "(Eq. 3) as ours: 'only proprioception' is what the deployed policy reads, the critic "
                          "is training-only, so only the actor's inputs and the learner differ", _ppo,
           paper="Vanilla PPO: Training with only proprioception."),
    Preset("no-indicator-shared", "mujica with zeta held at 0 for every robot, and every skill's robots on one "
                                  "reward: the union of the three skills' terms", _without_indicator(True),
           paper="w/o indicator (shared reward): Training without the skill indicator and with unified "
                 "rewards across all tasks."),
    Preset("no-indicator-separate", "mujica with zeta held at 0 for every robot, each skill's own reward kept",
           _without_indicator(False),
           paper="w/o indicator (separate reward): Training without the skill indicator and with reward "
                 "terms differing by tasks."),
    Preset("no-dc-constraint", f"mujica without the DC-motor constraint: no torque-speed envelope (a constant "
                               f"{UNCONSTRAINED_TORQUE_CAP:.0f} N*m cap) and no DC-motor cost in P3O; the "
                               f"collision constraint stays", _without_dc_constraint,
           paper="Fig. 5 (a)-(d): results without DC-motor constraints."),
)}
METHODS = tuple(name for name, p in PRESETS.items() if p.paper)  # the paper's methods, ours first


def preset(name: str) -> TrainConfig:
    if name not in PRESETS:
        raise ConfigError(f"unknown preset '{name}' (available: {', '.join(PRESETS)})")
    return PRESETS[name].build()


# --- stage 2 (`mujica train-selector --policy P --preset NAME`): the selector over a frozen policy ---------
def _selector_cpu() -> SelectorConfig:
    return SelectorConfig(iterations=1000)  # 2 cores run ~40 iterations an hour at 1,024 robots: --minutes ends it


def _selector_paper() -> SelectorConfig:
    return SelectorConfig(env=stage2_env(EnvConfig(num_envs=4096, ground="grid")), iterations=10000)


SELECTOR_PRESETS = {p.name: p for p in (
    Preset("selector-cpu", "stage 2 on the cpu preset's grid (1,024 robots): every row, every robot commanded, "
                           "velocity tracking as the only reward, falls not ending episodes", _selector_cpu),
    Preset("selector-paper", "the paper's stage 2 (Sec. V-A): 4,096 robots x 10,000 iterations; for a GPU",
           _selector_paper),
)}


def selector_preset(name: str) -> SelectorConfig:
    if name not in SELECTOR_PRESETS:
        raise ConfigError(f"unknown stage-2 preset '{name}' (available: {', '.join(SELECTOR_PRESETS)})")
    return SELECTOR_PRESETS[name].build()
