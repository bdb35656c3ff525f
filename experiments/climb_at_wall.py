"""What a policy does at the evaluation's climbing wall, per skill indicator: the median robot's
progress towards and up the wall over time.

    OMP_NUM_THREADS=1 python experiments/climb_at_wall.py --policy mujica_cpu_stage1 [--level 1 --robots 64]

The platform_climbing task of `mujica eval` (robots 0.6 m from a wall as high as the training pit of
that level, commanded towards it at 1 m/s) run once with each indicator (moving's zeta, climbing's):
every 0.2 s the median over robots still in their first episode of the distance driven (dx), the rise
of the base (dz), the forward speed (body frame) and the share whose head or base touches something,
then the share of robots that were on the platform at some step of their first episode. It told a climbing skill that stops at the wall (vx
~0 from 0.8 s on) from one that climbs (dz rising): docs/history.md, "At the wall".
"""

from __future__ import annotations

import argparse
import json

import torch

from mujica.skills.climb import on_platform
from mujica.evaluate.run import EvalConfig, make_task_env
from mujica.evaluate.tasks import TASK
from mujica.learn.policy import load_policy, resolve_policy


def run(path: str, level: int, robots: int, zeta: float) -> dict:
    spec = load_policy(path).spec
    cfg = EvalConfig(tasks=("platform_climbing",), levels=(level,), seeds=1, robots=robots, num_threads=1)
    env, _, obs = make_task_env(spec, TASK["platform_climbing"], cfg, 0)
    policy = load_policy(path, num_envs=env.num_envs)
    start = env.base_pos.clone()
    reached = torch.zeros(env.num_envs, dtype=torch.bool)
    first = torch.ones(env.num_envs, dtype=torch.bool)  # robots still in their first episode: the ones measured
    trace = []
    for t in range(env.max_episode_length):
        obs, _, _, extras = env.step(policy(obs, skill_indicator=zeta))
        reached |= on_platform(env).cpu() & first
        first[extras["terminal_ids"].cpu()] = False  # ended (a fall): its respawn is another start
        policy.reset(extras["terminal_ids"])
        if t % 10 == 9 and first.any():
            moved = (env.base_pos - start).cpu()[first]
            trace.append({"t": round(env.dt * (t + 1), 2), "dx": round(float(moved[:, 0].median()), 3),
                          "dz": round(float(moved[:, 2].median()), 3),
                          "vx": round(float(env.base_lin_vel_b.cpu()[first][:, 0].median()), 3),
                          "head_or_base_contact": round(float(env.contact.cpu()[first][:, :2].any(1).float().mean()), 3),
                          "robots": int(first.sum())})
    return {"zeta": zeta, "ever_on_platform": round(float(reached.float().mean()), 3), "trace": trace}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", required=True, help="a policy file, checkpoint or shipped name")
    parser.add_argument("--level", type=int, default=1, help="evaluation level 1-10")
    parser.add_argument("--robots", type=int, default=64)
    args = parser.parse_args()
    path = resolve_policy(args.policy)
    indicators = load_policy(path).spec["skill_indicators"]  # the zeta each skill was trained with
    for skill in ("move", "climb"):
        print(json.dumps({"skill": skill, **run(path, args.level, args.robots, indicators[skill])}))


if __name__ == "__main__":
    main()
