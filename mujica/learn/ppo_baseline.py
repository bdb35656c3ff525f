"""The paper's vanilla baseline: rsl_rl's own PPO and OnPolicyRunner, unmodified, on `MujicaEnv`.

Our subclass only adds what a mujica run needs around rsl_rl's loop: atomic checkpoints with the
mujica header (config, budget, RNG states), and a per-iteration hook (rsl_rl's logger calls it
after each iteration) that stops on a callback or on non-finite losses. Its robots restart fresh
episodes on resume (rsl_rl keeps no environment state).

Data-parallel runs (torchrun) take rsl_rl's own multi-GPU path: rank 0's weights broadcast at the
start, gradients averaged in buckets, the KL averaged for the learning rate, rank 0 alone logging and
saving. Its normalizers learn per rank, as in rsl_rl; a resume restarts every rank's episodes (as a
one-process resume does) from rank 0's checkpoint, the other ranks' random streams drawn anew from
(seed, rank, iteration). Only the process group is ours: rsl_rl's is
NCCL-only, so CPU ranks join over gloo.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
from rsl_rl.runners import OnPolicyRunner
from rsl_rl.utils.logger import Logger

from mujica.learn import checkpoint, distributed
from mujica.learn.config import TrainConfig
from mujica.learn.runner import TrainingDiverged

if TYPE_CHECKING:
    from mujica.env.env import MujicaEnv


class _Stop(Exception):
    """Raised from the iteration hook to leave rsl_rl's loop after a finished iteration."""


class _HookedLogger(Logger):
    """rsl_rl's logger, calling `after_iteration(it, loss_dict)` once it has logged an iteration."""

    after_iteration: Callable[[int, dict], None] | None = None

    def log(self, *args, **kwargs) -> None:
        super().log(*args, **kwargs)
        if self.after_iteration is not None:
            self.after_iteration(kwargs["it"], kwargs["loss_dict"])


class RslRlPPORunner(OnPolicyRunner):
    """rsl_rl's OnPolicyRunner with mujica checkpoints and a stop callback."""

    def __init__(self, env: "MujicaEnv", cfg: TrainConfig, log_dir: str | None, device: str,
                 world: distributed.World = distributed.World()):
        self.train_cfg, self.world = cfg, world
        super().__init__(env, cfg.rsl_rl_dict(), log_dir=log_dir, device=device)
        self.logger = _HookedLogger(log_dir=log_dir, cfg=self.cfg, env_cfg=env.cfg, num_envs=env.num_envs,
                                    is_distributed=self.is_distributed, gpu_world_size=self.gpu_world_size,
                                    gpu_global_rank=self.gpu_global_rank, device=self.device)
        self.wall_s = 0.0
        self.last_checkpoint: str | None = None
        self._started = False

    def _configure_multi_gpu(self) -> None:
        """rsl_rl's multi-GPU settings from mujica's World; the process group NCCL on CUDA, gloo on the CPU."""
        w = self.world
        self.gpu_world_size, self.is_distributed = w.size, w.distributed
        self.gpu_local_rank, self.gpu_global_rank = w.local_rank, w.rank
        self.cfg["multi_gpu"] = ({"global_rank": w.rank, "local_rank": w.local_rank, "world_size": w.size}
                                 if w.distributed else None)
        distributed.init(w, str(self.device))

    def join_ranks(self) -> None:
        """Nothing here: rsl_rl broadcasts rank 0's parameters when learning starts."""

    @property
    def iteration(self) -> int:
        """Iterations done: rsl_rl's counter names the last one run (0 before and after the first)."""
        return self.current_learning_iteration + 1 if self._started else self.current_learning_iteration

    def learn_until(self, num_iterations: int, should_stop: Callable[[], bool] | None = None) -> bool:
        """Run until `num_iterations` in total are done or `should_stop()` (asked after each iteration)
        says so; a stop saves the iteration. True when stopped early."""
        first = not self._started and self.current_learning_iteration == 0
        remaining = num_iterations - self.iteration
        if remaining <= 0:
            return False
        start = time.perf_counter()

        def after_iteration(it: int, loss_dict: dict) -> None:
            self.wall_s += time.perf_counter() - after_iteration.last
            after_iteration.last = time.perf_counter()
            bad = [k for k, v in loss_dict.items() if not math.isfinite(v)]
            if bad:
                last = self.last_checkpoint or "none yet (no checkpoint was saved in this run)"
                raise TrainingDiverged(f"training stopped in iteration {it + 1}: non-finite {', '.join(bad[:3])}; "
                                       f"the last good checkpoint is {last}")
            if should_stop is not None and should_stop() and it + 1 < num_iterations:
                self.current_learning_iteration = it
                raise _Stop

        after_iteration.last = start
        self.logger.after_iteration = after_iteration
        try:
            # a resumed run's counter names the iteration already done: rsl_rl starts at it + 1 then
            self.current_learning_iteration += 0 if first else 1
            self._started = True
            super().learn(remaining, init_at_random_ep_len=first)
        except (ValueError, RuntimeError) as err:  # rsl_rl's NaN checks, torch's on NaN distributions
            poisoned = [n for n, p in self.alg.actor.named_parameters() if not bool(torch.isfinite(p).all())]
            if not poisoned and not any(word in str(err) for word in ("NaN", "Inf", "invalid values")):
                raise
            last = self.last_checkpoint or "none yet (no checkpoint was saved in this run)"
            raise TrainingDiverged(f"training stopped in iteration {self.current_learning_iteration + 1}: non-finite "
                                   f"values ({str(err).splitlines()[0][:120]}); the last good checkpoint is {last}") from err
        except _Stop:
            if self.logger.writer is not None:
                self.save(os.path.join(self.logger.log_dir, f"model_{self.current_learning_iteration}.pt"))
            return True
        finally:
            self.logger.after_iteration = None
            if self.logger.writer is not None:
                self.logger.writer.flush()
        return False

    def budget(self) -> dict:
        steps = self.iteration * self.train_cfg.num_steps_per_env * self.env.num_envs * self.world.size
        return checkpoint.budget(self.iteration, steps, self.wall_s)

    def save(self, path: str, infos: dict | None = None) -> None:
        state = self.alg.save()
        state["iter"] = self.current_learning_iteration
        state["infos"] = infos
        state["rng"] = {"torch": torch.get_rng_state(), "env": self.env.generator.get_state()}
        state["wall_s"] = self.wall_s
        checkpoint.save_checkpoint(path, state, algo="ppo", config=self.train_cfg.to_dict(),
                                   iteration=self.iteration, budget=self.budget(), world_size=self.world.size)
        self.last_checkpoint = path

    def load(self, path: str, load_cfg=None, strict: bool = True, map_location=None) -> dict:
        state, header = checkpoint.load_checkpoint(path, map_location=map_location)
        if header["algo"] != "ppo":
            raise checkpoint.CheckpointError(f"checkpoint '{path}' was trained with algo={header['algo']}, not ppo")
        checkpoint.check_compatible(header["config"], self.train_cfg.to_dict(), path)
        self.alg.load(state, load_cfg, strict)
        self.current_learning_iteration = state["iter"]  # the last iteration done
        self._started = True
        torch.set_rng_state(state["rng"]["torch"])
        self.env.generator.set_state(state["rng"]["env"])
        if self.world.rank > 0:  # rank 0 saved its own stream: the others draw theirs from (seed, rank, iteration)
            self.env.generator.manual_seed(self.train_cfg.env.seed + distributed.RANK_STREAM * self.world.rank + self.iteration)
        self.wall_s = state["wall_s"]
        self.last_checkpoint = path
        return state["infos"]
