"""Stage 2's loop: `SelectorRunner`, rsl_rl's PPO on `SelectorEnv` (imitation of the rule first, if
configured: mujica/learn/selector/imitation.py), with stage 1's run folders, checkpoints, exact resume,
TensorBoard and progress bar. Data-parallel runs (mujica/learn/distributed.py) use rsl_rl's multi-GPU
path: gradients and KL averaged, the normalizers' statistics reduced over the ranks (rsl_rl's own)."""

from __future__ import annotations

import collections
import dataclasses
import math
import os
import time
from collections.abc import Callable

import torch
from rsl_rl.models import MLPModel
from rsl_rl.storage import RolloutStorage
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from mujica.config import JobError
from mujica.skills import SKILLS
from mujica.learn import checkpoint, distributed
from mujica.learn.checkpoint import SELECTOR_ALGO, CheckpointError
from mujica.learn.policy import load_policy, policy_env_config, resolve_policy
from mujica.learn.selector.config import SelectorConfig
from mujica.learn.selector.env import SelectorEnv
from mujica.learn.selector.imitation import anchor_log_prob, fit, frozen_actor, imitate
from mujica.learn.selector.io import selector_spec
from mujica.learn.selector.model import SkillDistribution


class SelectorRunner:
    """PPO (rsl_rl's) on `SelectorEnv`; the interface of mujica/train.py's runners."""

    def __init__(self, cfg: SelectorConfig, log_dir: str | None, device: str = "cpu",
                 world: distributed.World = distributed.World()):
        from mujica.env import MujicaEnv

        self.cfg, self.log_dir, self.world = cfg, log_dir, world
        self.device = torch.device(device)
        self.policy_path = resolve_policy(cfg.policy)
        spec = load_policy(self.policy_path).spec
        env_cfg = policy_env_config(spec, cfg.env)
        env = MujicaEnv(env_cfg.override(f"seed={env_cfg.seed + world.rank}") if world.distributed else env_cfg)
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

        multi_gpu = {"global_rank": world.rank, "local_rank": world.local_rank, "world_size": world.size}
        self.alg = PPO(actor, critic, storage, device=str(self.device), **dataclasses.asdict(cfg.ppo),
                       multi_gpu_cfg=multi_gpu if world.distributed else None)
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

    def join_ranks(self) -> None:
        """Every rank starts from rank 0's actor, critic and normalizers (rsl_rl's broadcast), checked."""
        if not self.world.distributed:
            return
        self.alg.broadcast_parameters()
        tensors = [*distributed.module_tensors(self.alg.actor), *distributed.module_tensors(self.alg.critic)]
        distributed.check_identical(tensors, self.world, "the selector's networks and normalizers")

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
                log_ratio = alg.transition.actions_log_prob - anchor_log_prob(self.anchor, obs, actions)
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
        if self.log_dir and self.writer is None and self.world.leader:
            self.writer = SummaryWriter(self.log_dir, flush_secs=10)
        bar = tqdm(total=num_iterations, initial=self.iteration, desc="stage 2 (selector)", unit="it", mininterval=2.0,
                   disable=not self.world.leader)
        stopped = False
        try:
            while self.iteration < num_iterations:
                start = time.perf_counter()
                imitating = self.iteration < self.cfg.imitation_iterations
                if not imitating and self.cfg.anchor_coef > 0 and self.anchor is None:
                    self.anchor = frozen_actor(self.alg.actor)
                labels = (torch.zeros(self.cfg.num_steps_per_env, self.env.num_envs, dtype=torch.long,
                                      device=self.device) if imitating or self.cfg.imitation_coef > 0 else None)
                logs = self._collect(labels)
                collected = time.perf_counter()
                if imitating:
                    losses = imitate(self.alg, labels, self.cfg.imitation_balanced)
                else:
                    obs = None if labels is None else self.alg.storage.observations.flatten(0, 1).clone()
                    losses = self.alg.update()
                    if labels is not None:
                        losses.update(fit(self.alg, obs, labels.flatten(), self.cfg.imitation_balanced,
                                          weight=self.cfg.imitation_coef))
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
        steps = self.cfg.num_steps_per_env * self.cfg.decision_steps * self.env.num_envs * self.world.size
        self.last_log = {**logs, **{f"/selector/loss/{k}": v for k, v in losses.items()},
                         "/train/mean_episode_return": sum(self.episode_returns) / max(len(self.episode_returns), 1),
                         "/selector/learning_rate": self.alg.learning_rate,
                         "/perf/env_steps_per_s": steps / (collect_s + learn_s),
                         "/perf/collection_s": collect_s, "/perf/learning_s": learn_s}
        self.last_log = distributed.mean_logs(self.last_log, self.world)
        if self.writer is not None:
            for key, value in self.last_log.items():
                self.writer.add_scalar(key.lstrip("/"), value, self.iteration)

    # --- checkpoints ------------------------------------------------------------------------------
    def budget(self) -> dict:
        steps = self.iteration * self.cfg.num_steps_per_env * self.cfg.decision_steps * self.env.num_envs * self.world.size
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

    RANK_STATE = ("env", "episodes", "torch_rng")  # what differs between the ranks of a data-parallel run

    def save(self, path: str) -> None:
        state = {"iteration": self.iteration, "ppo": self.alg.save(), "env": self.env.state_dict(),
                 "anchor": None if self.anchor is None else self.anchor.state_dict(), "init_from": self.init_from,
                 "spec": self.spec, "episodes": (list(self.episode_returns), self._return.clone()),
                 "torch_rng": torch.get_rng_state(), "wall_s": self.wall_s}
        if self.world.distributed:  # every rank's robots, episodes and random stream; rank 0 writes
            state["ranks"] = distributed.gather_objects(distributed.to_cpu(
                {k: state[k] for k in self.RANK_STATE}), self.world)
        if self.world.leader:
            checkpoint.save_checkpoint(path, state, algo=SELECTOR_ALGO, config=self.cfg.to_dict(),
                                       iteration=self.iteration, budget=self.budget(), world_size=self.world.size)
        distributed.barrier(self.world)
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
            self.anchor = frozen_actor(self.alg.actor)
            self.anchor.load_state_dict(state["anchor"])
        self.init_from = state.get("init_from")
        if self.world.distributed:
            state.update(state["ranks"][self.world.rank])
        self.env.load_state_dict(state["env"])
        returns, self._return = state["episodes"]
        self.episode_returns.clear(), self.episode_returns.extend(returns)
        torch.set_rng_state(state["torch_rng"])
        self.wall_s = state["wall_s"]
        self.last_checkpoint = path

