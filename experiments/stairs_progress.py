"""How far up the evaluation's stairs a policy gets: the stairs_moving task's progress over time.

    OMP_NUM_THREADS=1 python experiments/stairs_progress.py --policy mujica_cpu_stage1 [--level 1 --robots 64]

The stairs_moving task of `mujica eval` (robots 0.5-1 m before a flight of 8 treads up, then a landing,
8 treads down, a landing, ..., commanded 1 m/s along the lane) run with moving's zeta: every second the
median over robots still in their first episode of the distance driven along the lane (dx), the
ground's rise under the base in treads (the first flight's top is 8), the forward speed, and the share
that ended by a fall (base contact) or left the lane sideways; then over every robot's first episode the highest tread reached and the share
that reached the first tread, the flight's top and the second flight. Success is binary (the mean speed
error over 20 s); this says where on the stairs a failing policy stops.
"""

from __future__ import annotations

import argparse
import json

import torch

from mujica.evaluate.run import EvalConfig, make_task_env
from mujica.evaluate.tasks import TASK, training_level
from mujica.learn.policy import load_policy, resolve_policy
from mujica.terrain import STEP_WIDTH, stairs_step_height


def run(path: str, level: int, robots: int) -> dict:
    spec = load_policy(path).spec
    cfg = EvalConfig(tasks=("stairs_moving",), levels=(level,), seeds=1, robots=robots, num_threads=1)
    env, lane, obs = make_task_env(spec, TASK["stairs_moving"], cfg, 0)
    policy = load_policy(path, num_envs=env.num_envs)
    zeta = spec["skill_indicators"]["move"]
    rise = stairs_step_height(training_level(level))
    layout = env.terrain
    flights = [k for k, f in enumerate(layout.lanes[0]) if f.kind == "stairs_up"]
    flight_treads = round(layout.lanes[0][flights[0]].length / STEP_WIDTH)
    second_flight_x = float(layout.point(0, layout.feature_start(0, flights[1]))[0])  # world x where it begins
    start = env.base_pos.clone().cpu()
    start_ground = layout.height(env.base_pos[:, :2]).cpu()
    first = torch.ones(env.num_envs, dtype=torch.bool)  # robots still in their first episode: the ones measured
    fell = torch.zeros(env.num_envs, dtype=torch.bool)
    best = torch.zeros(env.num_envs)  # the highest tread under the base so far
    second = torch.zeros(env.num_envs, dtype=torch.bool)  # on the second flight up
    left = torch.zeros(env.num_envs, dtype=torch.bool)  # left the lane sideways (mujica eval: off_lane)
    trace = []
    steps_per_s = round(1.0 / env.dt)
    for t in range(env.max_episode_length):
        left |= first & layout.off_lane(lane, env.base_pos[:, :2].cpu())
        obs, _, _, extras = env.step(policy(obs, skill_indicator=zeta))
        ended = extras["terminal_ids"].cpu()
        episodes = extras["episodes"]  # the ended episodes' records, as `mujica eval` counts them
        ids = episodes["env_ids"].cpu()
        fell[ids] |= first[ids] & episodes["fall"].cpu()
        treads = (layout.height(env.base_pos[:, :2]).cpu() - start_ground) / rise
        dx = (env.base_pos.cpu() - start)[:, 0]
        best = torch.where(first, torch.maximum(best, treads), best)
        second |= first & (env.base_pos[:, 0].cpu() > second_flight_x)
        first[ended] = False  # ended: its respawn is another start
        policy.reset(extras["terminal_ids"])
        if (t + 1) % steps_per_s == 0:
            alive = first
            trace.append({"t": round(env.dt * (t + 1), 1),
                          "dx": round(float(dx[alive].median()), 2) if alive.any() else None,
                          "treads": round(float(treads[alive].median()), 2) if alive.any() else None,
                          "vx": round(float(env.base_lin_vel_b.cpu()[alive][:, 0].median()), 2) if alive.any() else None,
                          "fallen": round(float(fell.float().mean()), 3),
                          "left_lane": round(float(left.float().mean()), 3)})
    reached = best.round()
    return {"level": level, "riser_m": round(rise, 4), "robots": env.num_envs,
            "highest_tread_median": float(reached.median()),
            "reached_first_tread": round(float((reached >= 1).float().mean()), 3),
            "reached_flight_top": round(float((reached >= flight_treads).float().mean()), 3),
            "reached_second_flight": round(float(second.float().mean()), 3),
            "fallen": round(float(fell.float().mean()), 3), "left_lane": round(float(left.float().mean()), 3),
            "trace": trace}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", required=True, help="a policy file, checkpoint or shipped name")
    parser.add_argument("--level", type=int, nargs="+", default=[1], help="evaluation levels 1-10")
    parser.add_argument("--robots", type=int, default=64)
    args = parser.parse_args()
    path = resolve_policy(args.policy)
    for level in args.level:
        print(json.dumps(run(path, level, args.robots)))


if __name__ == "__main__":
    main()
