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
from mujica.learn.config import TrainConfig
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


# recovery's rewards for getting up from the back: R_gravity's sigma^2 1 -> 3 (the paper's form; its
# slope on the back 0.043 -> 0.117 per rad) and the smoothness penalties a fifth, which on the back
# outweighed what a small roll earns (docs/decisions.md, "Recovery from the back")
GETUP_REWARDS = ("env.rewards.gravity_sigma_sq=3.0", "env.rewards.recover.action_rate=-0.002",
                 "env.rewards.recover.joint_torques=-2e-5", "env.rewards.recover.joint_acc=-5e-8")


def _with(cfg: TrainConfig, *assignments: str) -> TrainConfig:
    for assignment in assignments:
        cfg = cfg.override(assignment)
    return cfg


def _cpu_recovery() -> TrainConfig:
    # recovery alone on its 8 rows (the grid's default); the DC-motor penalty held off until the flip
    # is found (~350 iterations alone), then ramped in over 150
    return _with(_cpu(), *GETUP_REWARDS, "env.num_envs=512", "env.terrain.move_rows=(0, 0, 0, 0, 0, 0)",
                 "env.terrain.climb_rows=0",
                 "p3o.kappa_start=0.0", "p3o.kappa_hold_iterations=350", "p3o.kappa_ramp_iterations=150")


def _cpu_joint_warm() -> TrainConfig:
    return _with(_cpu(), *GETUP_REWARDS)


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
        if shared_reward:
            cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, rewards=cfg.env.rewards.shared()))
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
    kept = tuple(c for c in cfg.constraints if c != "dc_motor")
    limits = tuple(cfg.p3o.cost_limits[cfg.constraints.index(c)] for c in kept)
    # a constraint and its limit go together (P3O refuses one without the other)
    return dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, motor=motor), constraints=kept,
                               p3o=dataclasses.replace(cfg.p3o, cost_limits=limits))


PRESETS = {p.name: p for p in (
    Preset("cpu", "stage 1 as the paper trains it (P3O + state estimator, all three skills on the terrain "
                  "grid with its curriculum), sized for 2 CPU cores", _cpu),
    Preset("paper", "the paper's stage 1 (Sec. V-A): 4,096 robots x 30,000 iterations, larger networks; "
                    "for a GPU", _paper),
    Preset("ppo", "rsl_rl's PPO and runner, unmodified, on the cpu preset's grid: the paper's vanilla "
                  "baseline (actor on o_t, critic on the privileged state)", _ppo),
    Preset("cpu-recovery", "stage 1, first part of the two-part cpu recipe: recovery alone (512 robots, its 8 "
                           "rows) with the get-up rewards, the DC-motor penalty held off 350 iterations and "
                           "ramped in over 150", _cpu_recovery),
    Preset("cpu-joint-warm", "stage 1, second part: the cpu preset with the get-up rewards, started from a "
                             "cpu-recovery checkpoint (--set \"init_from='RUN/model_N.pt'\")", _cpu_joint_warm),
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
