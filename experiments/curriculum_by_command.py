"""Why a training curriculum promotes or demotes: one episode per robot on a run's own terrain grid,
the level changes split by the command's direction and yaw rate.

    OMP_NUM_THREADS=1 python experiments/curriculum_by_command.py RUN_DIR [--checkpoint model_207.pt]
        [--robots 256] [--forward]

The run's environment (its config.json: terrain rows, commands, curriculum), `--robots` robots, the
checkpoint's mean action, until every robot has ended one full episode (a 20 s moving episode: 1,000
steps plus the spread of first episodes). For the full episodes it prints the median displacement
and the ideal tracker's (the curriculum's `commanded_distance`), the shares promoted and demoted, and
the same by the last command's direction (forward, diagonal, sideways, backwards) and by |yaw rate|.
`--forward` replaces the commands by 1 m/s straight ahead with no yaw: what the robots can do when
asked only that. It told that the ascending-stairs rows' curriculum is held down by the commands,
not by the stepping (docs/history.md, "The policies do step up stairs").
"""

from __future__ import annotations

import argparse
import json
import os

import torch

from mujica.env import MujicaEnv
from mujica.learn.checkpoint import checkpoint_files
from mujica.learn.config import TrainConfig
from mujica.learn.policy import load_policy

DIRECTIONS = (("forward", 0.0, 30.0), ("diagonal", 30.0, 60.0), ("sideways", 60.0, 120.0), ("backwards", 120.0, 180.1))


def measure(run_dir: str, checkpoint: str, robots: int, forward: bool) -> dict:
    with open(os.path.join(run_dir, "config.json")) as f:
        cfg = TrainConfig.from_dict(json.load(f)).env.override(f"num_envs={robots}")
    if forward:
        for field, value in (("lin_vel_x", (1.0, 1.0)), ("lin_vel_y", (0.0, 0.0)), ("ang_vel_z", (0.0, 0.0))):
            cfg = cfg.override(f"commands.{field}={value}")
    env = MujicaEnv(cfg)
    policy = load_policy(checkpoint, num_envs=robots)
    rows = []
    update = env.curriculum.update

    def spy(env_ids, distance, commanded_distance, survived_fraction, tile_size, at_goal):
        before = env.curriculum.levels[env_ids].clone()
        update(env_ids, distance, commanded_distance, survived_fraction, tile_size, at_goal)
        change = env.curriculum.levels[env_ids] - before
        rows.append(torch.stack([change.float(), distance, commanded_distance, survived_fraction,
                                 *env.commands[env_ids].T], 1))

    env.curriculum.update = spy
    obs = env.restart()
    ended = torch.zeros(robots, dtype=torch.bool)
    while not ended.all():
        obs, _, _, extras = env.step(policy(obs))
        ended[extras["terminal_ids"].cpu()] = True
        policy.reset(extras["terminal_ids"])
    table = torch.cat(rows)
    table = table[table[:, 3] > 0.99]  # full episodes only
    change, distance, commanded = table[:, 0], table[:, 1], table[:, 2]
    angle = torch.rad2deg(torch.atan2(table[:, 5].abs(), table[:, 4]))  # 0 forward, 90 sideways, 180 backwards
    asked = commanded > 1.0  # robots asked to move at least 1 m

    def shares(mask: torch.Tensor) -> dict:
        return {"episodes": int(mask.sum()),
                "displacement_over_commanded": round(float((distance[mask] / commanded[mask]).median()), 2) if mask.any() else None,
                "promoted": round(float((change[mask] > 0).float().mean()), 2) if mask.any() else None,
                "demoted": round(float((change[mask] < 0).float().mean()), 2) if mask.any() else None}

    return {"run": run_dir, "checkpoint": checkpoint, "forward_only": forward, "full_episodes": len(table),
            "displacement_median_m": round(float(distance.median()), 2),
            "commanded_median_m": round(float(commanded.median()), 2), **shares(torch.ones_like(asked)),
            "by_direction": {name: shares(asked & (angle >= lo) & (angle < hi)) for name, lo, hi in DIRECTIONS},
            "yaw_above_0.5": shares(asked & (table[:, 6].abs() > 0.5)),
            "yaw_below_0.3": shares(asked & (table[:, 6].abs() < 0.3))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="a training run folder (its config.json and checkpoints)")
    parser.add_argument("--checkpoint", help="a checkpoint file in it (default: the newest)")
    parser.add_argument("--robots", type=int, default=256)
    parser.add_argument("--forward", action="store_true", help="commands: 1 m/s forward, no yaw")
    args = parser.parse_args()
    checkpoint = os.path.join(args.run, args.checkpoint) if args.checkpoint else checkpoint_files(args.run)[-1][1]
    print(json.dumps(measure(args.run, checkpoint, args.robots, args.forward)))


if __name__ == "__main__":
    main()
