"""Benchmarks: `mujica bench env` (environment cost against raw physics) and `mujica bench learn`
(train flat-ground moving for a time budget, then evaluate tracking and falls)."""

from __future__ import annotations

import time

import torch

from mujica.env import EnvConfig, MujicaEnv
from mujica.terrain import TerrainConfig


def _timed(step, seconds: float) -> tuple[int, float]:
    """Calls of `step()` made in about `seconds`, and the time they took."""
    n, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        step()
        n += 1
    return n, elapsed


def _rates(steps: dict, num_envs: int, seconds: float, rounds: int = 5) -> dict:
    """Policy steps per second of each callable, measured in alternating slices of seconds/rounds
    each, so that a drift in the machine's speed falls on all of them alike."""
    for step in steps.values():
        for _ in range(3):  # warm-up
            step()
    count = {k: 0 for k in steps}
    spent = {k: 0.0 for k in steps}
    for _ in range(rounds):
        for name, step in steps.items():
            n, t = _timed(step, seconds / rounds)
            count[name] += n
            spent[name] += t
    return {k: count[k] * num_envs / spent[k] for k in steps}


def bench_env(num_envs: int = 1024, seconds: float = 10.0, terrain: str = "flat",
              terrain_cfg: TerrainConfig | None = None) -> dict:
    """Full environment step (PD at 200 Hz, envelope, observations, rewards, resets) with random
    actions, against raw mujoco.batch stepping of the same simulations with constant controls.
    terrain: 'flat' or 'grid' (the full curriculum grid). On the grid, a flat-ground environment is
    stepped in the same alternating slices, and the result adds its rate and grid_vs_flat."""
    cfg = EnvConfig(num_envs=num_envs, ground=terrain, terrain=terrain_cfg or TerrainConfig())
    env = MujicaEnv(cfg)
    gen = torch.Generator().manual_seed(0)
    actions = 0.5 * torch.randn(num_envs, env.num_actions, generator=gen)
    batch = env.sim.batch
    steps = {"env": lambda: env.step(actions), "raw": lambda: batch.step(nstep=cfg.decimation)}
    if terrain != "flat":
        flat = MujicaEnv(EnvConfig(num_envs=num_envs))
        steps["flat"] = lambda: flat.step(actions)
    with torch.inference_mode():
        rates = _rates(steps, num_envs, seconds)
    env_rate, raw_rate = rates["env"], rates["raw"]
    extra = {}
    if "flat" in rates:
        extra = {"flat_env_steps_per_s": round(rates["flat"], 1), "grid_vs_flat": round(env_rate / rates["flat"], 3)}
    return {
        "num_envs": num_envs,
        "terrain": terrain,
        "env_steps_per_s": round(env_rate, 1),
        "raw_steps_per_s": round(raw_rate, 1),
        "ratio": round(env_rate / raw_rate, 3),
        **extra,
    }


@torch.inference_mode()
def evaluate(policy, cfg: EnvConfig, seconds: float = 20.0, settle_s: float = 1.0) -> dict:
    """Run the deterministic policy on fresh robots for `seconds` with commands drawn as in
    training. Tracking errors are means over robot-steps, skipping the first `settle_s` after each
    command change and everything after a robot's first fall; fall_rate is the fraction of robots
    that fell (trunk contact) at least once."""
    env = MujicaEnv(cfg)
    obs = env.get_observations()
    fallen = torch.zeros(env.num_envs, dtype=torch.bool)
    lin_sum = ang_sum = count = 0.0
    settle_steps = int(round(settle_s / env.dt))
    since_change = torch.zeros(env.num_envs, dtype=torch.long)
    for _ in range(int(round(seconds / env.dt))):
        commands = env.commands.clone()
        obs, _, dones, _ = env.step(policy(obs))
        # velocities reached under the command that was active for this step
        lin_err = (commands[:, :2] - env.base_lin_vel_b[:, :2]).norm(dim=1)
        ang_err = (commands[:, 2] - env.base_ang_vel_b[:, 2]).abs()
        since_change = torch.where((env.commands != commands).any(1), 0, since_change + 1)
        fallen |= env.terminated
        valid = ~fallen & ~dones.bool() & (since_change > settle_steps)
        lin_sum += float(lin_err[valid].sum())
        ang_sum += float(ang_err[valid].sum())
        count += float(valid.sum())
    return {
        "lin_vel_error": round(lin_sum / max(count, 1.0), 4),
        "ang_vel_error": round(ang_sum / max(count, 1.0), 4),
        "fall_rate": round(float(fallen.float().mean()), 4),
        "eval_robots": env.num_envs,
        "eval_seconds": seconds,
    }


def bench_learn(
    minutes: float = 30.0, num_envs: int = 1024, eval_seconds: float = 20.0, log_root: str = "runs",
    overrides: tuple[str, ...] = (),
) -> dict:
    """Train flat-ground omnidirectional moving from scratch (cpu preset) for `minutes`, then evaluate."""
    from mujica.train import preset, train_for

    cfg = preset("cpu").override(f"env.num_envs={num_envs}").override(f"log_root={log_root!r}")
    cfg = cfg.override("run_name='bench_learn'").override("iterations=1000000")
    for item in overrides:
        cfg = cfg.override(item)
    start = time.perf_counter()
    runner = train_for(cfg, seconds=minutes * 60.0)
    trained_s = time.perf_counter() - start
    policy = runner.get_inference_policy()
    eval_cfg = cfg.env.override(f"seed={cfg.env.seed + 1}")  # robots and commands the policy has not seen
    result = evaluate(policy, eval_cfg, seconds=eval_seconds)
    iterations = runner.current_learning_iteration + 1
    return {
        "minutes": round(trained_s / 60.0, 2),
        "iterations": iterations,
        "env_steps": iterations * cfg.num_steps_per_env * num_envs,
        **result,
        "log_dir": runner.logger.log_dir,
    }
