"""Stage 2 (paper Sec. IV-D, V-A): the skill selector over the frozen stage-1 policy.

The selector reads the last H = 6 policy observations without zeta and outputs a categorical
distribution over the skills (skills.REGISTRY order); the chosen skill's indicator is the zeta the
frozen stage-1 policy observes that step. Asymmetric actor-critic: the critic reads the privileged
observation (Eq. 3). Trained with rsl_rl's PPO, its MLPModel and rollout storage, the selector's
output distribution being `SkillDistribution`; `SelectorEnv` wraps `MujicaEnv` and the frozen
policy as the environment PPO sees, `SelectorRunner` is the loop, with stage 1's run folders,
checkpoints, exact resume, TensorBoard and progress bar (mujica/train.py runs both stages).

Stage 2's environment (`stage2_env`): the stage-1 terrain grid, every row as in stage 1 (robots start
fallen, in pits, on stairs, on slopes), every robot commanded (a fallen one too) and rewarded by
velocity tracking alone (the paper's unified reward), and a fall ends no episode: getting up is how
a fallen robot earns its reward again.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import math
import os
import time
from collections.abc import Callable

import torch
from rsl_rl.models import MLPModel
from rsl_rl.modules import MLP, EmpiricalNormalization
from rsl_rl.modules.distribution import Distribution
from rsl_rl.storage import RolloutStorage
from tensordict import TensorDict
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from mujica import robot
from mujica.config import Config, ConfigError, JobError, check_device_name, nested, param
from mujica.env import observations
from mujica.env.config import EnvConfig
from mujica.env.rewards import tilt
from mujica.skills import MOVE, RECOVER, SKILLS
from mujica.skills.recover import standing
from mujica.learn import checkpoint
from mujica.learn.checkpoint import SELECTOR_ALGO, SELECTOR_FORMAT, CheckpointError, atomic_save
from mujica.learn.p3o import PPOConfig
from mujica.learn.policy import (POLICY_FORMAT, Policy, load_policy, policy_env_config, policy_fingerprint,
                                 resolve_policy)

SELECTOR_SCHEMA = 1
NUM_SKILLS = len(SKILLS)
SELECTOR_OBS = observations.INDICATOR_INDEX  # o_t without zeta (its last value): 57
FALLEN_TILT = 1.0  # rad: a base tilted more than this, or on the ground, has fallen (the test)


def selector_input(policy_obs: torch.Tensor) -> torch.Tensor:
    """o_t (N, 58) -> what the selector reads of it (N, 57): everything but zeta."""
    return policy_obs[..., :SELECTOR_OBS]


_BASE = robot.SEGMENTS.index("base")


def fallen(env) -> torch.Tensor:
    """(N,) robots that have fallen: base tilted more than FALLEN_TILT or the base touching anything
    (read from the contacts, whatever segments end an episode: stage 2's end none)."""
    return (tilt(env.projected_gravity) > FALLEN_TILT) | env.contact[:, _BASE]


def stage2_env(env: EnvConfig | None = None) -> EnvConfig:
    """Stage 2's environment from a stage-1 one: every skill rewarded by moving's velocity tracking
    terms alone, recovery robots commanded and given moving's 20 s, no episode ended by a fall."""
    env = env or EnvConfig(ground="grid")
    move = env.skills.move.rewards
    tracking = {"track_lin_vel": move.track_lin_vel, "track_ang_vel": move.track_ang_vel}
    env = dataclasses.replace(env, skills=env.skills.with_rewards(tracking), terminate_on_contact=())
    env = env.override("skills.recover.commanded=True")
    return env.override(f"skills.recover.episode_length_s={env.skills.move.episode_length_s}")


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


class SelectorEnv:
    """What PPO steps in stage 2 (rsl_rl's VecEnv interface): an action is a skill per robot (N, 1);
    the frozen stage-1 policy acts with that skill's indicator, `MujicaEnv` steps. Observations:
    "selector" (the last H observations without zeta) and "critic" (the privileged one).

    Counts for the logs since `pop_stats()`: the chosen skill per robot-step by the robot's row task,
    by terrain and by situation (fallen or not), and skill switches per ended episode."""

    def __init__(self, env, policy: Policy, history: int, decision_steps: int = 1, switch_penalty: float = 0.0,
                 tracks_rule: bool = False):
        self.env, self.policy, self.decision_steps = env, policy, decision_steps
        self.tracks_rule = tracks_rule  # keep the imitation rule's state each step (`rule_choice`)
        self.switch_penalty = switch_penalty
        self.num_envs, self.num_actions, self.device, self.cfg = env.num_envs, 1, env.device, env.cfg
        self.zetas = torch.tensor([policy.spec["skill_indicators"][s] for s in SKILLS], device=env.device)
        self.inputs = SkillObservations(env.num_envs, history, env.device)
        self.choice = torch.zeros(env.num_envs, dtype=torch.long, device=env.device)  # the skill chosen last step
        self.switches = torch.zeros(env.num_envs, device=env.device)  # this episode's changes of skill
        self.getting_up = env.passive_steps.to(env.device) > 0  # the rule's: fallen and not yet recovered
        self.standing_steps = torch.zeros(env.num_envs, dtype=torch.long, device=env.device)
        self.recovered_steps = round(env.cfg.skills.recover.success_hold_s / env.dt)  # recovery's own success
        self._everyone = torch.arange(env.num_envs, device=env.device)
        curriculum = env.curriculum
        kinds = sorted({kind for _, kind in env.terrain.rows}) if curriculum is not None else ["flat"]
        self.kinds = kinds
        self._row_kind = (torch.tensor([kinds.index(k) for _, k in env.terrain.rows]) if curriculum is not None
                          else torch.zeros(1, dtype=torch.long)).to(env.device)
        self._clear_stats()
        self._env_obs = env.get_observations()
        self._obs = TensorDict({"selector": self.inputs.push(self._env_obs["policy"]), "critic": self._env_obs["critic"]},
                               batch_size=[self.num_envs], device=self.device)

    @property
    def max_episode_length(self) -> int:
        return self.env.max_episode_length

    @property
    def episode_length_buf(self) -> torch.Tensor:
        return self.env.episode_length_buf

    def rule_choice(self) -> torch.Tensor:
        """(N,) the skill the imitation rule picks for the state the last observation shows: recovery
        from a fall (tilt > 1 rad or the base down, or a drop) until the robot has stood for recovery's
        success hold (a hand-over at the first standing step cuts that hold short), otherwise the skill
        of the robot's row task, recovery rows' robots moving once up. It reads the simulator's state;
        the selector learns it from proprioception alone."""
        row = torch.where(self.env.skill == RECOVER, MOVE, self.env.skill)
        return torch.where(self.getting_up, RECOVER, row)

    def _track_falls(self, ended: torch.Tensor) -> None:
        env = self.env
        self.standing_steps = torch.where(standing(env), self.standing_steps + 1, 0)
        self.getting_up = (self.getting_up | fallen(env)) & (self.standing_steps < self.recovered_steps)
        self.getting_up[ended] = env.passive_steps[ended].to(self.device) > 0  # a new episode: dropped or not
        self.standing_steps[ended] = 0

    def _terrain_kind(self) -> torch.Tensor:
        if self.env.curriculum is None:
            return torch.zeros(self.num_envs, dtype=torch.long, device=self.device)
        return self._row_kind[self.env.curriculum.rows]

    def _clear_stats(self) -> None:
        """Counts on the env's device, read once per iteration (no host sync per step)."""
        zeros = lambda *shape: torch.zeros(*shape, device=self.device)  # noqa: E731
        self.stats = {"task": zeros(NUM_SKILLS, NUM_SKILLS), "terrain": zeros(len(self.kinds), NUM_SKILLS),
                      "situation": zeros(2, NUM_SKILLS), "switches": zeros(()), "penalty": zeros(()), "episodes": 0,
                      "steps": 0}

    def pop_stats(self) -> dict:
        stats = self.stats
        self._clear_stats()
        return stats

    def get_observations(self) -> TensorDict:
        return self._obs

    def step(self, actions: torch.Tensor):
        """One choice per robot, held `decision_steps` policy steps: the reward is their sum up to the
        first episode end among them (a restarted robot's steps after it belong to no choice of its new
        episode, and carry none), less `switch_penalty` where the choice changed the skill; done and
        time-out if any of them ended. extras["logs"]: every policy step's episode logs."""
        env = self.env
        skill = actions.reshape(-1).round().long().clamp(0, NUM_SKILLS - 1).to(env.device)
        zeta = self.zetas[skill]
        switched = (self.choice >= 0) & (skill != self.choice)
        reward = -self.switch_penalty * switched.float()
        self.stats["penalty"] -= reward.sum()
        done = torch.zeros(self.num_envs, dtype=torch.bool, device=env.device)
        time_out = torch.zeros_like(done)
        logs = []
        for _ in range(self.decision_steps):
            env.set_skill_indicator(self._everyone, zeta)  # the critic's copy of o_t
            self._count(skill)
            env_obs, rewards, dones, extras = env.step(self.policy(self._env_obs, skill_indicator=zeta))
            reward += torch.where(done, 0.0, rewards)
            time_out |= extras["time_outs"].bool() & ~done
            done |= dones.bool()
            logs.append(extras["log"])
            ended = extras["terminal_ids"]
            self.policy.reset(ended)
            self.inputs.reset(ended)
            if self.tracks_rule:
                self._track_falls(ended)
            self.stats["switches"] += self.switches[ended].sum()
            self.stats["episodes"] += len(ended)
            self.switches[ended] = 0.0
            self.choice[ended] = -1  # a new episode's first choice is no switch
            self._env_obs = env_obs
            window = self.inputs.push(env_obs["policy"])
        self._obs = TensorDict({"selector": window, "critic": env_obs["critic"]}, batch_size=[self.num_envs],
                               device=self.device)
        return self._obs, reward, done.long(), {**extras, "time_outs": time_out, "logs": logs}

    def _count(self, skill: torch.Tensor) -> None:
        # a robot in its passive fall has no say: its choice is not counted
        one_hot = torch.nn.functional.one_hot(skill, NUM_SKILLS).float() * (~self.env.passive)[:, None]
        self.switches += ((self.choice >= 0) & (skill != self.choice)).float()
        self.choice = skill.clone()  # its own tensor: an ended episode marks its robot in it
        self.stats["task"].index_add_(0, self.env.skill, one_hot)
        self.stats["terrain"].index_add_(0, self._terrain_kind(), one_hot)
        self.stats["situation"].index_add_(0, fallen(self.env).long(), one_hot)
        self.stats["steps"] += 1

    def state_dict(self) -> dict:
        return {"env": self.env.state_dict(), "inputs": self.inputs.state_dict(), "choice": self.choice.clone(),
                "switches": self.switches.clone(), "getting_up": self.getting_up.clone(),
                "standing_steps": self.standing_steps.clone(), "env_obs": self._env_obs.clone(),
                "policy": {"history": self.policy.history.data, "fresh": self.policy._fresh.clone(),
                           "hidden": self.policy.hidden.clone()}}

    def load_state_dict(self, state: dict) -> None:
        self.env.load_state_dict(state["env"])
        self.inputs.load_state_dict(state["inputs"])
        self.choice, self.switches = state["choice"].clone(), state["switches"].clone()
        if "getting_up" in state:  # checkpoints from before the imitation rule lack it; PPO never reads it
            self.getting_up, self.standing_steps = state["getting_up"].clone(), state["standing_steps"].clone()
        self._env_obs = state["env_obs"].clone()
        p = state["policy"]
        self.policy.history._buf, self.policy._fresh, self.policy.hidden = (
            p["history"].clone(), p["fresh"].clone(), p["hidden"].clone())
        self._obs = TensorDict({"selector": self.inputs.window.flatten(1), "critic": self._env_obs["critic"]},
                               batch_size=[self.num_envs], device=self.device)


def read_selector_start(path: str, cfg: SelectorConfig) -> tuple[dict, dict]:
    """(state, header) of the stage-2 checkpoint a fresh run with `cfg` starts from (init_from), read
    and checked before any environment is built: a selector's, over the same stage-1 policy, with
    the same networks and inputs. CheckpointError in one line otherwise."""
    if not os.path.isfile(path):
        raise CheckpointError(f"init_from '{path}': no such stage-2 checkpoint")
    state, header = checkpoint.load_checkpoint(path)
    if header["algo"] != SELECTOR_ALGO:
        raise CheckpointError(f"init_from '{path}' is a stage-1 ({header['algo']}) checkpoint, not a selector's")
    theirs = SelectorConfig.from_dict(header["config"])
    changed = [f for f in ("history", "actor_hidden_dims", "critic_hidden_dims")
               if getattr(theirs, f) != getattr(cfg, f)]
    if changed:
        raise CheckpointError(f"init_from '{path}' has other networks or inputs than this run: "
                              f"{', '.join(f'{f}={getattr(theirs, f)!r} -> {getattr(cfg, f)!r}' for f in changed)}")
    policy_path = resolve_policy(cfg.policy)
    if state["spec"]["policy"]["fingerprint"] != policy_fingerprint(load_policy(policy_path)):
        raise CheckpointError(f"init_from '{path}' was trained over another stage-1 policy "
                              f"('{state['spec']['policy']['path']}') than '{policy_path}'")
    return state, header


def selector_spec(cfg: SelectorConfig, policy_path: str, policy: Policy) -> dict:
    """What a selector file carries: its input and output, and the stage-1 policy it drives."""
    return {"skills": list(SKILLS), "skill_indicators": dict(policy.spec["skill_indicators"]),
            "history": cfg.history, "decision_steps": cfg.decision_steps, "input": f"the last {cfg.history} policy observations without zeta "
                                             f"({SELECTOR_OBS} values each), newest last, flattened",
            "actor_hidden_dims": list(cfg.actor_hidden_dims),
            "policy": {"path": policy_path, "fingerprint": policy_fingerprint(policy), "budget": policy.budget}}


class SelectorRunner:
    """PPO (rsl_rl's) on `SelectorEnv`; the interface of mujica/train.py's runners."""

    def __init__(self, cfg: SelectorConfig, log_dir: str | None, device: str = "cpu"):
        from mujica.env import MujicaEnv

        self.cfg, self.log_dir = cfg, log_dir
        self.device = torch.device(device)
        self.policy_path = resolve_policy(cfg.policy)
        spec = load_policy(self.policy_path).spec
        env = MujicaEnv(policy_env_config(spec, cfg.env))
        policy = load_policy(self.policy_path, num_envs=env.num_envs, device=str(env.device))
        self.env = SelectorEnv(env, policy, cfg.history, cfg.decision_steps, cfg.switch_penalty,
                               tracks_rule=cfg.imitation_iterations > 0 or cfg.imitation_coef > 0)
        self.spec = selector_spec(cfg, self.policy_path, policy)
        obs = self.env.get_observations()
        groups = {"actor": ["selector"], "critic": ["critic"]}
        actor = MLPModel(obs, groups, "actor", 1, hidden_dims=list(cfg.actor_hidden_dims), activation="elu",
                         obs_normalization=True, distribution_cfg={"class_name": SkillDistribution})
        critic = MLPModel(obs, groups, "critic", 1, hidden_dims=list(cfg.critic_hidden_dims), activation="elu",
                          obs_normalization=True)
        storage = RolloutStorage("rl", env.num_envs, cfg.num_steps_per_env, obs, [1], str(self.device))
        from rsl_rl.algorithms import PPO

        self.alg = PPO(actor, critic, storage, device=str(self.device), **dataclasses.asdict(cfg.ppo))
        self.anchor: MLPModel | None = None  # anchor_coef > 0: the actor as the first PPO update found it, frozen
        self.init_from: dict | None = None  # the warm start's source: its checkpoint and budget
        self.iteration = 0
        self.episode_returns = collections.deque(maxlen=200)
        self._return = torch.zeros(env.num_envs)
        self.writer: SummaryWriter | None = None
        self.wall_s = 0.0
        self.last_checkpoint: str | None = None
        env.spread_episode_starts()

    @property
    def train_cfg(self) -> SelectorConfig:
        return self.cfg

    @torch.no_grad()
    def _collect(self, labels: torch.Tensor | None = None) -> dict[str, float]:
        """One rollout into PPO's storage; `labels` (T, N), if given, gets the rule's choice at each step."""
        env, alg = self.env, self.alg
        obs = env.get_observations().to(self.device)
        rewards_sum = torch.zeros((), device=env.device)
        log_ratio_sum = torch.zeros((), device=self.device)
        all_failed = torch.zeros((), dtype=torch.bool, device=env.device)
        logs: dict[str, list[float]] = collections.defaultdict(list)
        for t in range(self.cfg.num_steps_per_env):
            if labels is not None:
                labels[t] = env.rule_choice().to(self.device)
            actions = alg.act(obs)
            penalty = None
            if self.anchor is not None:  # the KL penalty's one-sample estimate, on the choice made
                log_ratio = alg.transition.actions_log_prob - self._anchor_log_prob(obs, actions)
                penalty = self.cfg.anchor_coef * log_ratio
                log_ratio_sum += log_ratio.mean()
            obs, rewards, dones, extras = env.step(actions)
            obs, rewards = obs.to(self.device), rewards.to(self.device)
            alg.process_env_step(obs, rewards if penalty is None else rewards - penalty, dones.to(self.device), extras)
            self._return += rewards.cpu()
            ended = dones.cpu().bool()
            self.episode_returns.extend(self._return[ended].tolist())
            self._return[ended] = 0.0
            rewards_sum += rewards.mean()
            all_failed |= extras["diverged"].all()  # read once after the rollout: no sync per step
            for log in extras["logs"]:
                for key, value in log.items():
                    logs[key].append(float(value))
        if bool(all_failed):
            raise JobError(f"stage 2 stopped in iteration {self.iteration + 1}: every robot's simulation failed in "
                               f"one step; the last good checkpoint is {self.last_checkpoint or 'none yet'}")
        alg.compute_returns(obs)
        out = {key: sum(v) / len(v) for key, v in logs.items()}
        out["/selector/reward_per_step"] = float(rewards_sum) / (self.cfg.num_steps_per_env * self.cfg.decision_steps)
        if self.anchor is not None:  # an estimate of KL(pi || pi_anchor) per choice
            out["/selector/anchor_kl"] = float(log_ratio_sum) / self.cfg.num_steps_per_env
        out.update(self._choice_logs(env.pop_stats()))
        return out

    def _frozen_actor(self) -> MLPModel:
        """A copy of the actor that no update or normalizer step changes: the anchor."""
        return copy.deepcopy(self.alg.actor).eval().requires_grad_(False)

    def _anchor_log_prob(self, obs: TensorDict, actions: torch.Tensor) -> torch.Tensor:
        """(N,) log pi_anchor of each robot's chosen skill."""
        logits = self.anchor.mlp(self.anchor.get_latent(obs))
        return logits.log_softmax(-1).gather(-1, actions.long()).squeeze(-1)

    def _imitate(self, labels: torch.Tensor) -> dict[str, float]:
        """DAgger's update on the rollout in storage: the actor's logits to the rule's labels (cross-
        entropy), the critic to the returns, over PPO's epochs and mini-batches; then, as PPO's update
        does, the observation normalizers learn the rollout (else PPO's first update would rescale
        every input the imitation fitted); the storage cleared."""
        storage = self.alg.storage
        obs = storage.observations.flatten(0, 1)
        losses = self._fit(obs, labels.flatten(), storage.returns.flatten(0, 1), epochs=self.alg.num_learning_epochs)
        self.alg.actor.update_normalization(obs)
        self.alg.critic.update_normalization(obs)
        storage.clear()
        return losses

    def _fit(self, obs: TensorDict, labels: torch.Tensor, returns: torch.Tensor | None = None, epochs: int = 1,
             weight: float = 1.0) -> dict[str, float]:
        """`weight` x the cross-entropy of the actor's logits to `labels` (plus the critic's squared error
        to `returns`, if given) over PPO's mini-batches, with its optimizer and gradient clip."""
        alg = self.alg
        n = len(labels)
        size = n // alg.num_mini_batches
        class_weights = self._label_weights(labels)
        sums = collections.defaultdict(lambda: torch.zeros((), device=self.device))  # read once, not per batch
        for _ in range(epochs):
            order = torch.randperm(n, device=self.device)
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
                torch.nn.utils.clip_grad_norm_([p for g in alg.optimizer.param_groups for p in g["params"]],
                                               alg.max_grad_norm)
                alg.optimizer.step()
                sums["imitation_cross_entropy"] += cross_entropy.detach()
                sums["imitation_accuracy"] += (logits.argmax(-1) == labels[mb]).float().mean()
        return {k: float(v) / (epochs * alg.num_mini_batches) for k, v in sums.items()}

    def _label_weights(self, labels: torch.Tensor) -> torch.Tensor | None:
        """Per-skill cross-entropy weights, the inverse of each skill's share of `labels` (None: unweighted)."""
        if not self.cfg.imitation_balanced:
            return None
        counts = torch.bincount(labels, minlength=NUM_SKILLS).float()
        return len(labels) / (NUM_SKILLS * counts.clamp(min=1.0))

    def _choice_logs(self, stats: dict) -> dict[str, float]:
        """Fractions of robot-steps choosing each skill: by row task, by terrain, by situation."""
        out = {}
        for table, names in (("task", SKILLS), ("terrain", self.env.kinds), ("situation", ("upright", "fallen"))):
            counts = stats[table].cpu()
            for i, name in enumerate(names):
                total = counts[i].sum()
                if total > 0:
                    for k, skill in enumerate(SKILLS):
                        out[f"/selector/choice_by_{table}/{name}/{skill}"] = float(counts[i, k] / total)
        if stats["steps"]:  # what the reward lost to switching, per robot and policy step
            out["/selector/switch_penalty_per_step"] = float(stats["penalty"]) / (stats["steps"] * self.env.num_envs)
        if stats["episodes"]:
            out["/selector/switches_per_episode"] = float(stats["switches"]) / stats["episodes"]
        return out

    def learn_until(self, num_iterations: int, should_stop: Callable[[], bool] | None = None) -> bool:
        """Run until `num_iterations` in total or `should_stop()` (asked after each iteration); the
        last iteration is checkpointed. True when stopped early."""
        if self.log_dir and self.writer is None:
            self.writer = SummaryWriter(self.log_dir, flush_secs=10)
        bar = tqdm(total=num_iterations, initial=self.iteration, desc="stage 2 (selector)", unit="it", mininterval=2.0)
        stopped = False
        try:
            while self.iteration < num_iterations:
                start = time.perf_counter()
                imitating = self.iteration < self.cfg.imitation_iterations
                if not imitating and self.cfg.anchor_coef > 0 and self.anchor is None:
                    self.anchor = self._frozen_actor()
                labels = (torch.zeros(self.cfg.num_steps_per_env, self.env.num_envs, dtype=torch.long,
                                      device=self.device) if imitating or self.cfg.imitation_coef > 0 else None)
                logs = self._collect(labels)
                collected = time.perf_counter()
                if imitating:
                    losses = self._imitate(labels)
                else:
                    obs = None if labels is None else self.alg.storage.observations.flatten(0, 1).clone()
                    losses = self.alg.update()
                    if labels is not None:
                        losses.update(self._fit(obs, labels.flatten(), weight=self.cfg.imitation_coef))
                learned = time.perf_counter()
                bad = [k for k, v in losses.items() if not math.isfinite(v)]
                if bad:
                    raise JobError(f"stage 2 stopped in iteration {self.iteration + 1}: non-finite {bad[0]}; the "
                                       f"last good checkpoint is {self.last_checkpoint or 'none yet'}")
                self.wall_s += learned - start
                self._log(logs, losses, collected - start, learned - collected)
                mean_return = sum(self.episode_returns) / max(len(self.episode_returns), 1)
                bar.set_postfix(reward=f"{mean_return:.2f}",
                                fallen_recover=f"{logs.get('/selector/choice_by_situation/fallen/recover', math.nan):.2f}",
                                switches=f"{logs.get('/selector/switches_per_episode', math.nan):.1f}", refresh=False)
                bar.update(1)
                self.iteration += 1
                stopped = should_stop is not None and should_stop()
                if self.log_dir and (self.iteration % self.cfg.save_interval == 0 or self.iteration == num_iterations
                                     or stopped):
                    self.save(os.path.join(self.log_dir, f"model_{self.iteration}.pt"))
                if stopped:
                    break
        finally:
            bar.close()
            if self.writer is not None:
                self.writer.flush()
        return stopped

    def _log(self, logs: dict, losses: dict, collect_s: float, learn_s: float) -> None:
        steps = self.cfg.num_steps_per_env * self.cfg.decision_steps * self.env.num_envs
        self.last_log = {**logs, **{f"/selector/loss/{k}": v for k, v in losses.items()},
                         "/train/mean_episode_return": sum(self.episode_returns) / max(len(self.episode_returns), 1),
                         "/selector/learning_rate": self.alg.learning_rate,
                         "/perf/env_steps_per_s": steps / (collect_s + learn_s),
                         "/perf/collection_s": collect_s, "/perf/learning_s": learn_s}
        if self.writer is not None:
            for key, value in self.last_log.items():
                self.writer.add_scalar(key.lstrip("/"), value, self.iteration)

    # --- checkpoints ------------------------------------------------------------------------------
    def budget(self) -> dict:
        steps = self.iteration * self.cfg.num_steps_per_env * self.cfg.decision_steps * self.env.num_envs
        return checkpoint.budget(self.iteration, steps, self.wall_s, self.init_from)

    def warm_start(self, path: str, state: dict, header: dict) -> None:
        """Start this fresh run from the actor and critic (with their normalizers) of the stage-2
        checkpoint `path` (its `state` and `header` as `read_selector_start` read and checked them)."""
        try:
            self.alg.actor.load_state_dict(state["ppo"]["actor_state_dict"])
            self.alg.critic.load_state_dict(state["ppo"]["critic_state_dict"])
        except RuntimeError as err:  # e.g. another critic observation: the env config differs
            first = str(err).strip().splitlines()[-1].strip()
            raise CheckpointError(f"init_from '{path}' does not fit this run's networks ({first})") from err
        self.init_from = {"checkpoint": os.path.abspath(path), "iteration": header["iteration"],
                          "budget": header["budget"]}

    def save(self, path: str) -> None:
        state = {"iteration": self.iteration, "ppo": self.alg.save(), "env": self.env.state_dict(),
                 "anchor": None if self.anchor is None else self.anchor.state_dict(), "init_from": self.init_from,
                 "spec": self.spec, "episodes": (list(self.episode_returns), self._return.clone()),
                 "torch_rng": torch.get_rng_state(), "wall_s": self.wall_s}
        checkpoint.save_checkpoint(path, state, algo=SELECTOR_ALGO, config=self.cfg.to_dict(), iteration=self.iteration,
                                   budget=self.budget())
        self.last_checkpoint = path

    def load(self, path: str) -> None:
        state, header = checkpoint.load_checkpoint(path, map_location=self.device)
        if header["algo"] != SELECTOR_ALGO:
            raise CheckpointError(f"checkpoint '{path}' is a stage-1 ({header['algo']}) checkpoint, not a selector's")
        checkpoint.check_compatible(header["config"], self.cfg.to_dict(), path, config_class=SelectorConfig)
        if state["spec"]["policy"]["fingerprint"] != self.spec["policy"]["fingerprint"]:
            raise CheckpointError(f"checkpoint '{path}' was trained over another stage-1 policy than "
                                  f"'{self.policy_path}' (its networks changed): resume needs the same one")
        self.iteration = state["iteration"]
        self.alg.load(state["ppo"], None, strict=True)
        if state.get("anchor") is not None:  # files from before anchor_coef have none
            self.anchor = self._frozen_actor()
            self.anchor.load_state_dict(state["anchor"])
        self.init_from = state.get("init_from")
        self.env.load_state_dict(state["env"])
        returns, self._return = state["episodes"]
        self.episode_returns.clear(), self.episode_returns.extend(returns)
        torch.set_rng_state(state["torch_rng"])
        self.wall_s = state["wall_s"]
        self.last_checkpoint = path


# --- the selector file ------------------------------------------------------------------------------
def save_selector(path: str, selector: Selector) -> None:
    """The selector on its own: its network, normalizer, specification and budget."""
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ConfigError(f"cannot write the selector '{path}': no folder '{folder}'")
    atomic_save({"format": SELECTOR_FORMAT, "schema": SELECTOR_SCHEMA, "spec": selector.spec,
                 "budget": selector.budget, "mlp": selector.mlp.state_dict(),
                 "normalizer": selector.normalizer.state_dict()}, path)


def load_selector(path: str, num_envs: int = 1, device: str = "cpu", sampled: bool = False, seed: int = 0) -> Selector:
    """A `Selector` for `num_envs` robots from a selector file or a stage-2 training checkpoint."""
    state = checkpoint.read_file(path, "selector", map_location=device)
    if isinstance(state, dict) and state.get("format") == SELECTOR_FORMAT:
        if state["schema"] != SELECTOR_SCHEMA:
            raise CheckpointError(f"selector '{path}' is of schema {state['schema']}, this mujica reads "
                                  f"{SELECTOR_SCHEMA}: written by a newer mujica")
        spec, mlp_state, norm_state, budget = state["spec"], state["mlp"], state["normalizer"], state["budget"]
    elif isinstance(state, dict) and state.get("format") == POLICY_FORMAT:
        raise CheckpointError(f"'{path}' is a stage-1 policy file, not a skill selector: give it as --policy "
                              f"(a selector is a stage-2 run's selector.pt, from mujica train-selector)")
    else:
        header = checkpoint.checked_header(state, path)
        if header["algo"] != SELECTOR_ALGO:
            raise CheckpointError(f"'{path}' is a stage-1 ({header['algo']}) checkpoint, not a selector's: give it "
                                  f"as --policy (a selector is a stage-2 run's selector.pt)")
        spec, budget = state["spec"], header["budget"]
        actor = state["ppo"]["actor_state_dict"]
        mlp_state = {k.removeprefix("mlp."): v for k, v in actor.items() if k.startswith("mlp.")}
        norm_state = {k.removeprefix("obs_normalizer."): v for k, v in actor.items() if k.startswith("obs_normalizer.")}
    num_in = spec["history"] * SELECTOR_OBS
    mlp = MLP(num_in, NUM_SKILLS, tuple(spec["actor_hidden_dims"]), "elu")
    mlp.load_state_dict(mlp_state)
    normalizer = EmpiricalNormalization(num_in)
    normalizer.load_state_dict(norm_state)
    mlp.to(device).eval(), normalizer.to(device).eval()
    selector = Selector(mlp, normalizer, spec, num_envs, device, sampled=sampled, seed=seed)
    selector.budget = budget
    return selector


def check_pairing(selector: Selector, policy: Policy, policy_path: str) -> None:
    """Refuse a stage-1 policy other than the one the selector was trained over (by its networks:
    the policy file, the checkpoint it came from and its ONNX export all pass)."""
    trained = selector.spec["policy"]
    if policy_fingerprint(policy) != trained["fingerprint"]:
        raise ConfigError(f"the selector was trained over the stage-1 policy '{trained['path']}' "
                          f"(fingerprint {trained['fingerprint'][:12]}), not '{policy_path}'")
