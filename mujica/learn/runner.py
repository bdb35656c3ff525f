"""Stage-1 training (paper Sec. IV-A/B): P3O on `MujicaEnv` with the GRU state estimator.

One iteration: roll out `num_steps_per_env` steps (the actor reads the estimator's f_t and o_t, the
critics read the privileged observation), update the estimator on the rollout, update P3O, log,
and every `save_interval` iterations write a checkpoint. A checkpoint holds everything that evolves
(networks, optimizers, normalizers, the environment with its simulation, curriculum and timers, the
observation windows and estimator states, every random generator), so `resume` continues exactly
where it stopped.
A run whose robots all diverge, or whose losses or weights become non-finite, stops with
`TrainingDiverged` instead of training on.
Data-parallel (mujica/learn/distributed.py): each rank rolls out its own robots with its own random
streams; P3O and the estimator average their gradients over the ranks, so the networks stay identical;
the logged scalars are means over the ranks; rank 0 writes the logs and checkpoints, which hold every
rank's environment, windows, episode counters and random streams.
"""

from __future__ import annotations

import collections
import math
import os
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from mujica import robot
from mujica.config import JobError
from mujica.learn import checkpoint, distributed
from mujica.learn.config import TrainConfig, constraint_scope
from mujica.learn.estimator import EstimatorLearner
from mujica.learn.p3o import P3O
from mujica.learn.policy import Policy, policy_spec

if TYPE_CHECKING:
    from mujica.env.env import MujicaEnv


class TrainingDiverged(JobError):
    """Training cannot go on: every robot's simulation failed, or a loss or weight is not finite."""


class P3ORunner:
    def __init__(self, env: "MujicaEnv", cfg: TrainConfig, log_dir: str | None, device: str = "cpu",
                 world: distributed.World = distributed.World()):
        self.env, self.cfg, self.log_dir, self.world = env, cfg, log_dir, world
        self.device = torch.device(device)
        n, steps = env.num_envs, cfg.num_steps_per_env
        obs = env.get_observations()
        num_obs, num_critic_obs = obs["policy"].shape[1], obs["critic"].shape[1]
        # P3O sees the configured constraints only, as columns of the env's costs (which it logs in full),
        # each over the skills it names
        scopes = [constraint_scope(c) for c in cfg.constraints]
        self.constraint_ids = [env.cost_names.index(cost) for cost, _ in scopes]
        self.constraint_skills = [skills for _, skills in scopes]
        self.num_costs = len(self.constraint_ids)
        # one generator per consumer, seeded from the run's seed: streams that do not disturb each other
        seed = cfg.env.seed + distributed.RANK_STREAM * world.rank
        self.estimator = EstimatorLearner(num_obs, cfg.estimator, num_segments=len(robot.SEGMENTS), num_wheels=4,
                                          generator=torch.Generator().manual_seed(seed + 1), device=device)
        num_features = self.estimator.estimator.num_features
        self.alg = P3O(num_features + num_obs, num_critic_obs, env.num_actions, self.num_costs, cfg.p3o,
                       cfg.actor_hidden_dims, cfg.critic_hidden_dims, cfg.init_noise_std, n, steps, device,
                       generator=torch.Generator(device=self.device).manual_seed(seed + 2),
                       cost_critic_hidden_dims=cfg.cost_critic_hidden_dims)
        self.alg.world = self.estimator.world = world
        self.spec = policy_spec(cfg.env, algo="p3o", actor_hidden_dims=cfg.actor_hidden_dims, estimator=cfg.estimator)
        self.policy = Policy(self.alg.actor, self.alg.actor_obs_normalizer, self.estimator.estimator, n, num_obs,
                             cfg.estimator.history, self.device, spec=self.spec)
        z = lambda *shape: torch.zeros(steps, n, *shape, device=self.device)  # noqa: E731
        # what the estimator learns from, per rollout step: its window, h_{t-1}, the episode starts,
        # o_{t+1} and the true state at t (named as `EstimatorLearner.update`'s arguments)
        self.est_data = {
            "history": z(cfg.estimator.history, num_obs), "hidden": z(self.estimator.estimator.hidden_size),
            "starts": torch.zeros(steps, n, dtype=torch.bool, device=self.device), "next_obs": z(num_obs),
            "velocity": z(3), "collision": z(len(robot.SEGMENTS)), "wheel_distance": z(4),
            "valid": torch.zeros(steps, n, dtype=torch.bool, device=self.device),
        }
        self.iteration = 0  # the next iteration to run
        self.episode_returns = collections.deque(maxlen=200)
        self.episode_lengths = collections.deque(maxlen=200)
        self._return = torch.zeros(n, device=self.device)
        self._length = torch.zeros(n, device=self.device)
        self.writer: SummaryWriter | None = None  # made when training starts: a refused run writes nothing
        self.wall_s = 0.0  # training time over all sessions of this run, for the budget
        self.last_checkpoint: str | None = None
        self.init_from: dict | None = None  # the warm start's source: its checkpoint and budget
        env.spread_episode_starts()  # resets spread over the episode length; a resume restores the real ones

    def join_ranks(self) -> None:
        """Every rank starts from rank 0's networks, normalizers and optimizer states, and checks it:
        called once the run is built (fresh, warm-started or resumed); nothing for one process."""
        if not self.world.distributed:
            return
        tensors = [*distributed.module_tensors(self.alg.model), *distributed.module_tensors(self.estimator.estimator)]
        distributed.broadcast_tensors(tensors, self.world)
        distributed.check_identical(tensors, self.world, "the networks and normalizers")

    # --- one iteration ----------------------------------------------------------------------------
    @torch.no_grad()
    def _collect(self) -> dict[str, float]:
        env, alg, d = self.env, self.alg, self.est_data
        logs: dict[str, list[float]] = collections.defaultdict(list)
        violations = torch.zeros(2, device=self.device)
        dc, coll = env.cost_names.index("dc_motor"), env.cost_names.index("collision")
        obs = env.get_observations().to(self.device)
        all_failed = torch.zeros((), dtype=torch.bool, device=env.device)
        for t in range(self.cfg.num_steps_per_env):
            features = self.policy.features(obs["policy"])
            d["history"][t], d["hidden"][t] = self.policy.window, self.policy.hidden_in
            d["starts"][t] = self.policy.started
            d["velocity"][t], d["wheel_distance"][t] = env.base_lin_vel_b, env.wheel_ground_distance
            d["collision"][t] = env.contact.float()
            actions = alg.act(torch.cat([features, obs["policy"]], 1), obs["critic"], alg.rollout_inputs(env))
            obs, rewards, dones, extras = env.step(actions)
            all_failed |= extras["diverged"].all()  # read once after the rollout: no sync per step
            obs = obs.to(self.device)
            ids, terminal = extras["terminal_ids"], extras["terminal_obs"]
            keep, scoped = self.constraint_ids, self._constraint_robots()
            alg.process_env_step(rewards, extras["costs"][:, keep] * scoped, dones, extras["time_outs"],
                                 terminal["critic"], ids, extras["cost_applies"][:, keep] & scoped)
            # o_{t+1} of an ending episode is its own last observation, not the next episode's first
            next_obs = obs["policy"].clone()
            next_obs[ids] = terminal["policy"].to(self.device)
            d["next_obs"][t], d["valid"][t] = next_obs, ~extras["diverged"]
            self.policy.reset(ids)
            self._track_episodes(rewards, dones)
            costs = extras["costs"]
            violations += torch.stack([costs[:, dc].mean() / robot.NUM_JOINTS, (costs[:, coll] > 0).float().mean()])
            for key, value in extras["log"].items():
                logs[key].append(float(value))
        if bool(all_failed):
            self._diverged("every robot's simulation failed in one step of the rollout")
        alg.compute_returns(obs["critic"], groups=env.skill)
        out = {key: sum(v) / len(v) for key, v in logs.items()}
        steps = self.cfg.num_steps_per_env
        out["/violation/dc_motor"] = float(violations[0]) / steps  # fraction of joint-steps at the limit
        out["/violation/collision"] = float(violations[1]) / steps  # fraction of robot-steps with a leg contact
        return out

    def _constraint_robots(self) -> torch.Tensor:
        """(N, K) bool: which robots each constraint covers, from their skills now."""
        is_skill = self.env.is_skill
        return torch.stack([sum(is_skill[s] for s in skills).bool() for skills in self.constraint_skills], 1)

    def _track_episodes(self, rewards: torch.Tensor, dones: torch.Tensor) -> None:
        self._return += rewards
        self._length += 1
        ended = dones.bool().nonzero().flatten()
        self.episode_returns.extend(self._return[ended].tolist())
        self.episode_lengths.extend(self._length[ended].tolist())
        self._return[ended] = 0.0
        self._length[ended] = 0.0

    def _update_estimator(self) -> dict[str, float]:
        return self.estimator.update(**self.est_data)  # (steps, robots, ...): whole sequences per robot

    def learn(self, num_iterations: int, should_stop: Callable[[], bool] | None = None) -> bool:
        """Run until `num_iterations` in total are done, or until `should_stop()` (asked after each
        iteration) says so; either way the last iteration is checkpointed. True when stopped early."""
        cfg = self.cfg
        if self.log_dir and self.writer is None and self.world.leader:
            self.writer = SummaryWriter(self.log_dir, flush_secs=10)
        bar = tqdm(total=num_iterations, initial=self.iteration, desc="stage 1 (P3O)", unit="it", mininterval=2.0,
                   disable=not self.world.leader)
        stopped = False
        try:
            while self.iteration < num_iterations:
                start = time.perf_counter()
                logs = self._collect()
                collected = time.perf_counter()
                est = self._update_estimator()
                try:
                    ppo = self.alg.update()
                except FloatingPointError as err:
                    self._diverged(str(err))
                learned = time.perf_counter()
                self._check_finite(ppo)
                self.wall_s += learned - start
                self._log(logs, est, ppo, collected - start, learned - collected)
                bar.set_postfix(reward=f"{self._mean(self.episode_returns):.2f}",
                                dc=f"{logs['/violation/dc_motor']:.4f}", coll=f"{logs['/violation/collision']:.3f}",
                                v_err=f"{est.get('velocity_error', math.nan):.3f}", refresh=False)
                bar.update(1)
                self.iteration += 1
                stopped = should_stop is not None and should_stop()
                if self.log_dir and (self.iteration % cfg.save_interval == 0 or self.iteration == num_iterations or stopped):
                    self.save(os.path.join(self.log_dir, f"model_{self.iteration}.pt"))
                if stopped:
                    break
        finally:
            bar.close()
            if self.writer is not None:
                self.writer.flush()
        return stopped

    def _diverged(self, what: str) -> None:
        last = self.last_checkpoint or "none yet (no checkpoint was saved in this run)"
        raise TrainingDiverged(f"training stopped in iteration {self.iteration + 1}: {what}; the last good "
                               f"checkpoint is {last}")

    def _check_finite(self, ppo: dict) -> None:
        """Losses and every learned weight finite, or stop: an update on NaN poisons everything after."""
        bad = [k for k, v in ppo.items() if not math.isfinite(v)]
        named = [*self.alg.model.named_parameters(), *self.estimator.estimator.named_parameters(prefix="estimator")]
        bad += [name for name, p in named if not bool(torch.isfinite(p).all())]
        if bad:
            self._diverged(f"non-finite {', '.join(bad[:3])}")

    learn_until = learn  # the name both runners share (rsl_rl's runner has its own `learn`)

    @property
    def train_cfg(self) -> TrainConfig:
        return self.cfg

    @staticmethod
    def _mean(values) -> float:
        return sum(values) / len(values) if values else 0.0

    def _log(self, logs: dict, est: dict, ppo: dict, collect_s: float, learn_s: float) -> None:
        self.last_log = {**logs, **{f"/estimator/{k}": v for k, v in est.items()},
                         **{f"/p3o/{k}": v for k, v in ppo.items()}}
        steps = self.cfg.num_steps_per_env * self.env.num_envs * self.world.size
        self.last_log.update({
            "/train/mean_episode_return": self._mean(self.episode_returns),
            "/train/mean_episode_length": self._mean(self.episode_lengths),
            "/train/action_std": float(self.alg.model.std.detach().mean()),
            "/perf/env_steps_per_s": steps / (collect_s + learn_s),
            "/perf/collection_s": collect_s, "/perf/learning_s": learn_s,
        })
        self.last_log = distributed.mean_logs(self.last_log, self.world)
        if self.writer is not None:
            for key, value in self.last_log.items():
                self.writer.add_scalar(key.lstrip("/"), value, self.iteration)

    # --- checkpoints ------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "iteration": self.iteration,
            "config": self.cfg.to_dict(),
            "p3o": self.alg.state_dict(),
            "p3o_generator": self.alg.generator.get_state(),
            "estimator": self.estimator.state_dict(),
            "env": self.env.state_dict(),
            "policy_history": self.policy.history.data,
            "policy_fresh": self.policy._fresh.clone(),
            "policy_hidden": self.policy.hidden.clone(),
            "episodes": (list(self.episode_returns), list(self.episode_lengths), self._return.clone(),
                         self._length.clone()),
            "torch_rng": torch.get_rng_state(),
            "init_from": self.init_from,
        }

    def _rank_state(self) -> dict:
        """What differs between ranks: the robots, their windows and episodes, the random streams."""
        return {"env": self.env.state_dict(), "policy_history": self.policy.history.data,
                "policy_fresh": self.policy._fresh.clone(), "policy_hidden": self.policy.hidden.clone(),
                "episodes": (list(self.episode_returns), list(self.episode_lengths), self._return.clone(),
                             self._length.clone()),
                "torch_rng": torch.get_rng_state(), "p3o_generator": self.alg.generator.get_state(),
                "estimator_generator": self.estimator.generator.get_state()}

    def _load_rank_state(self, part: dict) -> None:
        self.env.load_state_dict(part["env"])
        self.policy.history._buf = part["policy_history"].clone()
        self.policy._fresh = part["policy_fresh"].clone()
        self.policy.hidden = part["policy_hidden"].clone()
        returns, lengths, self._return, self._length = part["episodes"]
        self.episode_returns.clear(), self.episode_returns.extend(returns)
        self.episode_lengths.clear(), self.episode_lengths.extend(lengths)
        torch.set_rng_state(part["torch_rng"])
        self.alg.generator.set_state(part["p3o_generator"])
        self.estimator.generator.set_state(part["estimator_generator"])

    def budget(self) -> dict:
        steps = self.iteration * self.cfg.num_steps_per_env * self.env.num_envs * self.world.size
        return checkpoint.budget(self.iteration, steps, self.wall_s, self.init_from)

    def warm_start(self, path: str, state: dict, header: dict) -> None:
        """Start this fresh run from the learned weights of `path` (its `state` and `header` as
        policy.read_warm_start read and checked them): actor, the std, the actor's normalizer and the
        estimator's networks, and from a checkpoint also the reward and cost critics and their
        normalizer. The optimizers, learning rate, kappa clock, environment and counters stay new."""
        with_critics = header.get("critics", True)
        try:
            missing, _ = self.alg.model.load_state_dict(state["p3o"]["model"], strict=with_critics)
            self.estimator.estimator.load_state_dict(state["estimator"]["estimator"])
        except RuntimeError as err:  # e.g. another observation size: the env config differs
            first = str(err).strip().splitlines()[-1].strip()
            raise checkpoint.CheckpointError(f"init_from '{path}' does not fit this run's networks ({first})") from err
        fresh = [k for k in missing if not k.startswith(("critic.", "cost_critics.", "critic_obs_normalizer."))]
        if fresh:  # a policy file lacks the critics only
            raise checkpoint.CheckpointError(f"init_from '{path}' lacks {', '.join(fresh[:3])}")
        self.init_from = {"checkpoint": os.path.abspath(path), "iteration": header["iteration"],
                          "budget": header["budget"]}

    def save(self, path: str) -> None:
        """Every rank calls it; rank 0 writes one checkpoint with every rank's own state."""
        state = {**self.state_dict(), "wall_s": self.wall_s}
        if self.world.distributed:
            state["ranks"] = distributed.gather_objects(distributed.to_cpu(self._rank_state()), self.world)
        if self.world.leader:
            checkpoint.save_checkpoint(path, state, algo="p3o", config=self.cfg.to_dict(), iteration=self.iteration,
                                       budget=self.budget(), world_size=self.world.size)
        distributed.barrier(self.world)  # the file is whole before any rank goes on
        self.last_checkpoint = path

    def load(self, path: str) -> None:
        state, header = checkpoint.load_checkpoint(path, map_location=self.device)
        if header["algo"] != "p3o":
            raise checkpoint.CheckpointError(f"checkpoint '{path}' was trained with algo={header['algo']}, not p3o")
        checkpoint.check_compatible(header["config"], self.cfg.to_dict(), path)
        self.iteration = state["iteration"]
        self.alg.load_state_dict(state["p3o"])
        self.alg.generator.set_state(state["p3o_generator"])
        self.estimator.load_state_dict(state["estimator"])
        self.env.load_state_dict(state["env"])
        self.policy.history._buf = state["policy_history"].clone()
        self.policy._fresh = state["policy_fresh"].clone()
        # checkpoints from before the carried memory have none: they are window runs, which never read it
        self.policy.hidden = state.get("policy_hidden", self.policy.hidden).clone()
        returns, lengths, self._return, self._length = state["episodes"]
        self.episode_returns.clear(), self.episode_returns.extend(returns)
        self.episode_lengths.clear(), self.episode_lengths.extend(lengths)
        torch.set_rng_state(state["torch_rng"])
        self.wall_s = state["wall_s"]
        self.init_from = state.get("init_from")  # checkpoints before warm starts had none
        if self.world.distributed:
            self._load_rank_state(state["ranks"][self.world.rank])
        self.last_checkpoint = path

    def get_inference_policy(self, num_envs: int | None = None, sampled: bool = False, seed: int = 0) -> Policy:
        """A fresh deployable policy (its own observation windows) sharing this runner's networks;
        `sampled`: actions drawn from the policy's distribution (its noise frozen at the current std)."""
        n, history, num_obs = self.policy.history._buf.shape
        policy = Policy(self.alg.actor, self.alg.actor_obs_normalizer, self.estimator.estimator, num_envs or n,
                        num_obs, history, self.device, noise_std=self.alg.model.std.detach().clone(), sampled=sampled,
                        seed=seed, spec=self.spec)
        policy.budget = self.budget()
        return policy
