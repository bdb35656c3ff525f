"""Recovery success split by how the robot landed: does a policy get up from its back, or only from its
side and feet?

    OMP_NUM_THREADS=1 python benchmarks/recovery_by_landing.py POLICY [POLICY ...] [--task slope_recovery]
        [--level 1 --robots 64 --seed 0]

POLICY is a policy file, a checkpoint (model_N.pt) or a shipped name. The `mujica eval` recovery task
(robots dropped with motors off for the 2 s fall, then 4 s with the mean action) once per policy, the
same drops for each; a robot's landing is its tilt as the fall ends (the same for every policy): "on its back" above
2 rad (115 deg), "on its side" 1-2 rad, "near upright" below 1. For each group: the share that is
ever upright (tilt below the success rule's 0.35 rad) and the share that meets the success rule
(mujica/env/success.py, read from the episode record). Found that v2 (and every earlier recovery
run) rights itself only when it did not land on its back: docs/decisions.md, "Recovery from the back".
"""

from __future__ import annotations

import argparse
import json

import torch

from mujica.env.rewards import tilt
from mujica.evaluate.run import EvalConfig, make_task_env
from mujica.evaluate.tasks import TASK
from mujica.learn.policy import load_policy, resolve_policy

LANDINGS = (("on_back", 2.0, float("inf")), ("on_side", 1.0, 2.0), ("near_upright", 0.0, 1.0))


def run(path: str, task: str, level: int, robots: int, seed: int) -> dict:
    spec = load_policy(path).spec
    cfg = EvalConfig(tasks=(task,), levels=(level,), seeds=1, robots=robots, num_threads=1)
    env, _, obs = make_task_env(spec, TASK[task], cfg, seed)
    policy = load_policy(path, num_envs=env.num_envs)
    upright_angle = env.cfg.rewards.upright_angle
    landing_step = round(env.cfg.skills.recover.free_fall_s / env.dt)  # the fall's last step: no policy had a say yet
    n = env.num_envs
    landed = torch.full((n,), float("nan"))
    ever_upright = torch.zeros(n, dtype=torch.bool)
    success = torch.zeros(n, dtype=torch.bool)
    first = torch.ones(n, dtype=torch.bool)  # robots still in their first episode: the ones measured
    for t in range(env.max_episode_length):
        obs, _, _, extras = env.step(policy(obs))
        angle = tilt(env.projected_gravity).cpu()
        if t + 1 == landing_step:
            landed = angle.clone()
        if t + 1 > landing_step:
            ever_upright |= (angle < upright_angle) & first
        ended = extras["episodes"]
        ids = ended["env_ids"].cpu()
        success[ids] |= ended["success"].cpu() & first[ids]
        first[extras["terminal_ids"].cpu()] = False
        policy.reset(extras["terminal_ids"])
        if not first.any():
            break
    out = {"policy": path, "task": task, "level": level, "robots": n}
    for name, lo, hi in LANDINGS:
        group = (landed >= lo) & (landed < hi)
        k = int(group.sum())
        out[name] = {"robots": k,
                     "ever_upright": round(float(ever_upright[group].float().mean()), 3) if k else None,
                     "success": round(float(success[group].float().mean()), 3) if k else None}
    out["success"] = round(float(success.float().mean()), 3)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policies", nargs="+", help="policy files, checkpoints or shipped names")
    parser.add_argument("--task", default="slope_recovery", choices=("slope_recovery", "stairs_recovery"))
    parser.add_argument("--level", type=int, default=1, help="evaluation level 1-10")
    parser.add_argument("--robots", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0, help="evaluation seed: the same drops for every policy")
    args = parser.parse_args()
    for policy in args.policies:
        print(json.dumps(run(resolve_policy(policy), args.task, args.level, args.robots, args.seed)))


if __name__ == "__main__":
    main()
