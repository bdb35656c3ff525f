"""What a stage-2 selector can gain: stage 2's reward per policy step over a stage-1 policy when the
indicator follows a fixed rule instead of a learned selector.

    OMP_NUM_THREADS=1 python experiments/selector_headroom.py --policy mujica_cpu_stage1 [--robots 256 --steps 600]

Rules: `row` (each robot's terrain-row skill, stage 1's oracle), `move` / `climb` / `recover` (one
skill for all), `rule` (fallen - tilt above 1 rad or the base touching - recover; up, the row's
skill, recovery rows moving). The same stage-2 environment and seed for each; the first 150 steps
(the recovery rows' 2 s fall and first stand-up) are not counted. One JSON line per rule: the reward
per step, by the robot's row task, and the share of robot-steps fallen. A learned selector's
`selector/reward_per_step` (TensorBoard) is on the same scale.
"""

from __future__ import annotations

import argparse
import json

import torch

from mujica.env import MujicaEnv
from mujica.env.config import EnvConfig
from mujica.skills import SKILLS
from mujica.env.success import fallen
from mujica.learn.policy import load_policy, policy_env_config, resolve_policy
from mujica.learn.selector import stage2_env

RULES = ("row", "move", "climb", "recover", "rule")
SKIP = 150  # steps: the recovery rows' fall and first stand-up


def choose(rule: str, env) -> torch.Tensor:
    if rule == "row":
        return env.skill
    if rule == "rule":
        up = torch.where(env.skill == SKILLS.index("recover"), SKILLS.index("move"), env.skill)
        return torch.where(fallen(env), SKILLS.index("recover"), up)
    return torch.full((env.num_envs,), SKILLS.index(rule))


def measure(policy_path: str, rule: str, robots: int, steps: int, seed: int) -> dict:
    spec = load_policy(policy_path).spec
    env = MujicaEnv(policy_env_config(spec, stage2_env(EnvConfig(num_envs=robots, ground="grid", num_threads=1,
                                                                 seed=seed))))
    policy = load_policy(policy_path, num_envs=robots)
    zetas = torch.tensor([spec["skill_indicators"][s] for s in SKILLS])
    total, count = torch.zeros(len(SKILLS)), torch.zeros(len(SKILLS))
    down = 0.0
    obs = env.get_observations()
    for t in range(steps):
        obs, reward, _, extras = env.step(policy(obs, skill_indicator=zetas[choose(rule, env)]))
        policy.reset(extras["terminal_ids"])
        if t >= SKIP:
            total.index_add_(0, env.skill, reward)
            count.index_add_(0, env.skill, torch.ones(robots))
            down += float(fallen(env).float().mean())
    return {"rule": rule, "reward_per_step": round(float(total.sum() / count.sum()), 5),
            "by_row_task": {s: round(float(total[i] / count[i]), 5) if count[i] else None for i, s in enumerate(SKILLS)},
            "fallen_share": round(down / (steps - SKIP), 3), "robots": robots, "steps": steps}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", required=True, help="a stage-1 policy file, checkpoint or shipped name")
    parser.add_argument("--rules", nargs="+", default=list(RULES), choices=RULES)
    parser.add_argument("--robots", type=int, default=256)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args()
    if args.steps <= SKIP:
        parser.error(f"--steps must exceed the {SKIP} uncounted steps")
    torch.set_num_threads(1)
    for rule in args.rules:
        torch.manual_seed(0)
        print(json.dumps(measure(resolve_policy(args.policy), rule, args.robots, args.steps, args.seed)), flush=True)


if __name__ == "__main__":
    main()
