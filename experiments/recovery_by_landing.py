"""Recovery success split by how the robot landed: does a policy get up from its back, or only from its
side and feet?

    OMP_NUM_THREADS=1 python experiments/recovery_by_landing.py POLICY [POLICY ...] [--task slope_recovery]
        [--level 1 --robots 64 --seed 0]
    OMP_NUM_THREADS=1 python experiments/recovery_by_landing.py --curve OUT.png LABEL=RUN_DIR [...] [--every 2]

POLICY is a policy file, a checkpoint (model_N.pt) or a shipped name; with --curve, every `--every`-th
checkpoint of each run is scored and plotted against environment steps (OUT.json beside it). The `mujica eval` recovery task
(robots dropped with motors off for the 2 s fall, then 4 s with the mean action) once per policy, the
same drops for each; a robot's landing is its tilt as the fall ends (the same for every policy): "on its back" above
2 rad (115 deg), "on its side" 1-2 rad, "near upright" below 1. For each group: the share that is
ever upright (tilt below the success rule's 0.35 rad) and the share that meets the success rule
(mujica/env/success.py, read from the episode record). Found that v2 (and every earlier recovery
run) rights itself only when it did not land on its back: docs/history.md, "Recovery from the back".
"""

from __future__ import annotations

import argparse
import json

import torch

from mujica.env.rewards import tilt
from mujica.evaluate.curves import checkpoints, parse_runs, steps_per_iteration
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


def curve(runs: list[str], out: str, every: int, **kw) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scores = []
    for label, folders in parse_runs(runs).items():  # every folder checked before any scoring
        for k, folder in enumerate(folders):
            for iteration, path in checkpoints(folder, every):
                row = run(path, **kw)
                row.update(label=label if len(folders) == 1 else f"{label} ({k + 1})", iteration=iteration, steps=(iteration + 1) * steps_per_iteration(folder))
                print(json.dumps(row), flush=True)
                scores.append(row)
    with open(out.rsplit(".", 1)[0] + ".json", "w") as f:
        json.dump(scores, f, indent=1)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4), sharey=True)
    for ax, (group, _, _) in zip(axes, LANDINGS):
        for label in dict.fromkeys(r["label"] for r in scores):
            rows = [r for r in scores if r["label"] == label and r[group]["robots"]]
            steps = [r["steps"] / 1e6 for r in rows]
            line, = ax.plot(steps, [r[group]["ever_upright"] for r in rows], "-o", label=f"{label}: ever upright")
            ax.plot(steps, [r[group]["success"] for r in rows], "--", color=line.get_color(), label=f"{label}: success")
        ax.set_title(f"landed {group.replace('_', ' ')}")
        ax.set_xlabel("environment steps (M)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(f"share of robots ({kw['task']}, level {kw['level']}, mean action)")
    axes[-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policies", nargs="+", help="policy files, checkpoints or shipped names (--curve: "
                        "[LABEL=]RUN_DIR)")
    parser.add_argument("--curve", metavar="OUT.png", help="score the runs' checkpoints and plot them")
    parser.add_argument("--every", type=int, default=1, help="--curve: every N-th checkpoint (and the last)")
    parser.add_argument("--task", default="slope_recovery", choices=("slope_recovery", "stairs_recovery"))
    parser.add_argument("--level", type=int, default=1, help="evaluation level 1-10")
    parser.add_argument("--robots", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0, help="evaluation seed: the same drops for every policy")
    args = parser.parse_args()
    if args.curve:
        curve(args.policies, args.curve, args.every, task=args.task, level=args.level, robots=args.robots,
              seed=args.seed)
        return
    for policy in args.policies:
        print(json.dumps(run(resolve_policy(policy), args.task, args.level, args.robots, args.seed)))


if __name__ == "__main__":
    main()
