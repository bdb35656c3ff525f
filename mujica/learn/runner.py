"""Stage-1 training (paper Sec. IV-A/B): P3O on `MujicaEnv` with the GRU state estimator.

One iteration: roll out `num_steps_per_env` steps (the actor reads the estimator's f_t and o_t, the
critics read the privileged observation), update the estimator on the rollout, update P3O, log,
and every `save_interval` iterations write a checkpoint. A checkpoint holds everything that evolves
(networks, optimizers, normalizers, the environment with its simulation, curriculum and timers, the
observation windows, every random generator), so `resume` continues exactly where it stopped.
"""

from __future__ import annotations

import collections
import os
import time
from typing import TYPE_CHECKING

import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from mujica import robot
from mujica.config import ConfigError
from mujica.env import MujicaEnv
from mujica.learn.estimator import EstimatorLearner, ObservationHistory
from mujica.learn.p3o import P3O

if TYPE_CHECKING:
    from mujica.train import TrainConfig


class EstimatorPolicy:
    """The deployable stage-1 policy: observation window -> estimator -> actor (mean action).
    `reset(ids)` marks robots whose episodes restart: their window refills with the next observation.
    With `std` (the actor's per-action noise) it samples as in training instead: the policy whose
    expected costs P3O constrains, for evaluations of exactly that."""

    def __init__(self, estimator, actor, actor_obs_normalizer, num_envs: int, history: int, num_obs: int, device,
                 std: torch.Tensor | None = None, seed: int = 0):
        self.estimator, self.actor, self.normalizer = estimator, actor, actor_obs_normalizer
        self.history = ObservationHistory(num_envs, history, num_obs, device)
        self._fresh = torch.ones(num_envs, dtype=torch.bool, device=device)
        self.std = std
        self.generator = torch.Generator(device=device).manual_seed(seed) if std is not None else None

    def reset(self, env_ids: torch.Tensor) -> None:
        self._fresh[env_ids] = True

    @torch.no_grad()
    def features(self, policy_obs: torch.Tensor) -> torch.Tensor:
        """Push o_t, then the estimator's f_t (N, F) from the window; `last_estimate` keeps its
        parts (velocity, collision logits, wheel distances, latent)."""
        self.history.push(policy_obs)
        fresh = self._fresh.nonzero().flatten()
        if len(fresh):
            self.history.reset(fresh, policy_obs[fresh])
            self._fresh[:] = False
        self.window = self.history.data  # (N, H, O): what the estimator read, for its training data
        out = self.estimator(self.window)
        self.last_estimate = self.estimator.split(out)
        return self.estimator.to_features(out)

    @torch.no_grad()
    def __call__(self, obs) -> torch.Tensor:
        policy_obs = obs["policy"]
        actor_obs = torch.cat([self.features(policy_obs), policy_obs], dim=1)
        mean = self.actor(self.normalizer(actor_obs))
        if self.std is None:
            return mean
        return mean + self.std * torch.randn(mean.shape, generator=self.generator, device=mean.device)


class P3ORunner:
    def __init__(self, env: MujicaEnv, cfg: "TrainConfig", log_dir: str | None, device: str = "cpu"):
        self.env, self.cfg, self.log_dir = env, cfg, log_dir
        self.device = torch.device(device)
        n, steps = env.num_envs, cfg.num_steps_per_env
        obs = env.get_observations()
        num_obs, num_critic_obs = obs["policy"].shape[1], obs["critic"].shape[1]
        self.num_costs = len(env.cost_names)
        # one generator per consumer, seeded from the run's seed: streams that do not disturb each other
        seed = cfg.env.seed
        self.estimator = EstimatorLearner(num_obs, cfg.estimator, num_segments=len(robot.SEGMENTS), num_wheels=4,
                                          generator=torch.Generator().manual_seed(seed + 1), device=device)
        num_features = self.estimator.estimator.num_features
        self.alg = P3O(num_features + num_obs, num_critic_obs, env.num_actions, self.num_costs, cfg.p3o,
                       cfg.actor_hidden_dims, cfg.critic_hidden_dims, cfg.init_noise_std, n, steps, device,
                       generator=torch.Generator(device=self.device).manual_seed(seed + 2),
                       cost_critic_hidden_dims=cfg.cost_critic_hidden_dims)
        self.policy = EstimatorPolicy(self.estimator.estimator, self.alg.actor, self.alg.actor_obs_normalizer, n,
                                      cfg.estimator.history, num_obs, self.device)
        z = lambda *shape: torch.zeros(steps, n, *shape, device=self.device)  # noqa: E731
        # what the estimator learns from, per rollout step: its window, o_{t+1} and the true state at t
        self.est_data = {
            "history": z(cfg.estimator.history, num_obs), "next_obs": z(num_obs), "velocity": z(3),
            "collision": z(len(robot.SEGMENTS)), "wheel_distance": z(4),
            "valid": torch.zeros(steps, n, dtype=torch.bool, device=self.device),
        }
        self.iteration = 0  # the next iteration to run
        self.episode_returns = collections.deque(maxlen=200)
        self.episode_lengths = collections.deque(maxlen=200)
        self._return = torch.zeros(n, device=self.device)
        self._length = torch.zeros(n, device=self.device)
        self.writer = SummaryWriter(log_dir, flush_secs=10) if log_dir else None
        # episodes start at random points of their length (as rsl_rl's init_at_random_ep_len), so
        # resets spread out instead of all robots timing out together; a resume restores the real ones
        fraction = torch.rand(n, generator=env.generator)
        env.episode_length_buf[:] = (fraction * env.max_episode_steps).long()

    # --- one iteration ----------------------------------------------------------------------------
    @torch.no_grad()
    def _collect(self) -> dict[str, float]:
        env, alg, d = self.env, self.alg, self.est_data
        logs: dict[str, list[float]] = collections.defaultdict(list)
        violations = torch.zeros(2, device=self.device)
        dc, coll = env.cost_names.index("dc_motor"), env.cost_names.index("collision")
        obs = env.get_observations().to(self.device)
        for t in range(self.cfg.num_steps_per_env):
            features = self.policy.features(obs["policy"])
            d["history"][t] = self.policy.window
            d["velocity"][t], d["wheel_distance"][t] = env.base_lin_vel_b, env.wheel_ground_distance
            d["collision"][t] = env.contact.float()
            actions = alg.act(torch.cat([features, obs["policy"]], 1), obs["critic"])
            obs, rewards, dones, extras = env.step(actions)
            obs = obs.to(self.device)
            ids, terminal = extras["terminal_ids"], extras["terminal_obs"]
            alg.process_env_step(rewards, extras["costs"], dones, extras["time_outs"], terminal["critic"], ids)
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
        alg.compute_returns(obs["critic"])
        out = {key: sum(v) / len(v) for key, v in logs.items()}
        steps = self.cfg.num_steps_per_env
        out["/violation/dc_motor"] = float(violations[0]) / steps  # fraction of joint-steps at the limit
        out["/violation/collision"] = float(violations[1]) / steps  # fraction of robot-steps with a leg contact
        return out

    def _track_episodes(self, rewards: torch.Tensor, dones: torch.Tensor) -> None:
        self._return += rewards
        self._length += 1
        ended = dones.bool().nonzero().flatten()
        self.episode_returns.extend(self._return[ended].tolist())
        self.episode_lengths.extend(self._length[ended].tolist())
        self._return[ended] = 0.0
        self._length[ended] = 0.0

    def _update_estimator(self) -> dict[str, float]:
        d = self.est_data
        flat = {k: v.flatten(0, 1) for k, v in d.items()}
        return self.estimator.update(flat["history"], flat["next_obs"], flat["velocity"], flat["collision"],
                                     flat["wheel_distance"], flat["valid"])

    def learn(self, num_iterations: int, deadline: float | None = None) -> None:
        """Run until `num_iterations` in total are done (or time.monotonic() passes `deadline`)."""
        cfg = self.cfg
        bar = tqdm(total=num_iterations, initial=self.iteration, desc="stage 1 (P3O)", unit="it", mininterval=2.0)
        while self.iteration < num_iterations:
            start = time.perf_counter()
            logs = self._collect()
            collected = time.perf_counter()
            est = self._update_estimator()
            ppo = self.alg.update()
            learned = time.perf_counter()
            self._log(logs, est, ppo, collected - start, learned - collected)
            bar.set_postfix(reward=f"{self._mean(self.episode_returns):.2f}",
                            dc=f"{logs['/violation/dc_motor']:.4f}", coll=f"{logs['/violation/collision']:.3f}",
                            v_err=f"{est['velocity_error']:.3f}", refresh=False)
            bar.update(1)
            self.iteration += 1
            out_of_time = deadline is not None and time.monotonic() >= deadline
            if self.log_dir and (self.iteration % cfg.save_interval == 0 or self.iteration == num_iterations or out_of_time):
                self.save(os.path.join(self.log_dir, f"model_{self.iteration}.pt"))
            if out_of_time:
                break
        bar.close()

    @staticmethod
    def _mean(values) -> float:
        return sum(values) / len(values) if values else 0.0

    def _log(self, logs: dict, est: dict, ppo: dict, collect_s: float, learn_s: float) -> None:
        self.last_log = {**logs, **{f"/estimator/{k}": v for k, v in est.items()},
                         **{f"/p3o/{k}": v for k, v in ppo.items()}}
        steps = self.cfg.num_steps_per_env * self.env.num_envs
        self.last_log.update({
            "/train/mean_episode_return": self._mean(self.episode_returns),
            "/train/mean_episode_length": self._mean(self.episode_lengths),
            "/train/action_std": float(self.alg.model.std.detach().mean()),
            "/perf/env_steps_per_s": steps / (collect_s + learn_s),
            "/perf/collection_s": collect_s, "/perf/learning_s": learn_s,
        })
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
            "episodes": (list(self.episode_returns), list(self.episode_lengths), self._return.clone(),
                         self._length.clone()),
            "torch_rng": torch.get_rng_state(),
        }

    def save(self, path: str) -> None:
        tmp = f"{path}.tmp"
        torch.save(self.state_dict(), tmp)
        os.replace(tmp, path)  # atomic: a reader sees the old file or the whole new one

    def load(self, path: str) -> None:
        from mujica.train import TrainConfig, check_compatible

        state = torch.load(path, weights_only=False, map_location=self.device)  # our own file
        if "p3o" not in state:
            raise ConfigError(f"checkpoint '{path}' is not a P3O stage-1 checkpoint (written by --algo ppo?)")
        check_compatible(TrainConfig.from_dict(state["config"]), self.cfg, path)
        self.iteration = state["iteration"]
        self.alg.load_state_dict(state["p3o"])
        self.alg.generator.set_state(state["p3o_generator"])
        self.estimator.load_state_dict(state["estimator"])
        self.env.load_state_dict(state["env"])
        self.policy.history._buf = state["policy_history"].clone()
        self.policy._fresh = state["policy_fresh"].clone()
        returns, lengths, self._return, self._length = state["episodes"]
        self.episode_returns.clear(), self.episode_returns.extend(returns)
        self.episode_lengths.clear(), self.episode_lengths.extend(lengths)
        torch.set_rng_state(state["torch_rng"])

    def get_inference_policy(self, num_envs: int | None = None, sampled: bool = False,
                             seed: int = 0) -> EstimatorPolicy:
        """A fresh deployable policy (its own observation windows) sharing this runner's networks;
        `sampled`: actions drawn from the policy's distribution (its noise frozen at the current std)."""
        n, history, num_obs = self.policy.history._buf.shape
        std = self.alg.model.std.detach().clone() if sampled else None
        return EstimatorPolicy(self.estimator.estimator, self.alg.actor, self.alg.actor_obs_normalizer,
                               num_envs or n, history, num_obs, self.device, std=std, seed=seed)
