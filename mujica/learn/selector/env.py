"""Stage 2's environment: `stage2_env` (its EnvConfig: the stage-1 grid, the unified reward, no
episode ended by a fall) and `SelectorEnv` (what PPO steps: a skill per robot, the frozen stage-1
policy acting with its indicator)."""

from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDict

from mujica.env.config import EnvConfig
from mujica.env.success import fallen
from mujica.skills import MOVE, RECOVER, SKILLS
from mujica.skills.recover import standing
from mujica.learn.policy import Policy
from mujica.learn.selector.model import NUM_SKILLS, SkillObservations


def stage2_env(env: EnvConfig | None = None) -> EnvConfig:
    """Stage 2's environment from a stage-1 one: every skill rewarded by moving's velocity tracking
    terms alone, recovery robots commanded and given moving's 20 s, no episode ended by a fall."""
    env = env or EnvConfig(ground="grid")
    move = env.skills.move.rewards
    tracking = {"track_lin_vel": move.track_lin_vel, "track_ang_vel": move.track_ang_vel}
    env = dataclasses.replace(env, skills=env.skills.with_rewards(tracking), terminate_on_contact=())
    env = env.override("skills.recover.commanded=True")
    return env.override(f"skills.recover.episode_length_s={env.skills.move.episode_length_s}")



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
