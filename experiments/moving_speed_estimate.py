"""Does a policy overshoot the commanded speed, and does its velocity estimate say why?

    OMP_NUM_THREADS=1 python experiments/moving_speed_estimate.py POLICY [POLICY ...] [--task slope_moving]
        [--robots 32 --steps 300] [--train-robots 256 --train-steps 400]

POLICY is a policy file, a checkpoint (model_N.pt) or a shipped name. Two measurements per policy, the
policy's mean action throughout:
- on the `mujica eval` task at level 1 (1 m/s forward): the mean body-frame velocity, the estimator's
  velocity and the estimate's error, over the steps after the first second;
- in training's own environment (the cpu grid, every skill, the curriculum's starting levels): the
  moving robots binned by commanded speed (their speed, the estimate's speed, the tracking error), by
  their true forward speed (the estimate's forward speed beside it: is it biased?), and those commanded
  above 0.6 m/s binned by the command's direction in the body frame (the command, the
  body velocity, the error, the yaw rate commanded and followed): is the skill omnidirectional?
Found that v3's estimate reads 0.85 m/s at a true 1.27 on level 1's slopes and low on training's tiles
too whenever the robot drives forward, and that v2 and v3 follow no lateral command (body vy ~0 at every
direction): docs/history.md, "Why moving overshoots".
"""

from __future__ import annotations

import argparse
import math

import torch

from mujica.env import MujicaEnv
from mujica.env.config import EnvConfig
from mujica.evaluate.run import EvalConfig, make_task_env
from mujica.evaluate.tasks import TASK
from mujica.learn.policy import load_policy, policy_env_config, resolve_policy

SPEED_BINS = ((0.0, 0.2), (0.2, 0.5), (0.5, 0.8), (0.8, 0.95), (0.95, 1.01))
FORWARD_BINS = ((-2.0, -0.5), (-0.5, 0.3), (0.3, 0.7), (0.7, 1.0), (1.0, 1.3), (1.3, 3.0))  # true body vx, m/s
DIRECTION_BINS = ((-30, 30), (30, 60), (60, 120), (120, 150), (150, 181), (-181, -150), (-150, -120), (-120, -60),
                  (-60, -30))  # degrees from straight ahead, counter-clockwise positive


def on_task(path: str, task: str, robots: int, steps: int) -> dict:
    spec = load_policy(path).spec
    env, _, obs = make_task_env(spec, TASK[task], EvalConfig(tasks=(task,), levels=(1,), seeds=1, robots=robots,
                                                             num_threads=1), 0)
    policy = load_policy(path, num_envs=env.num_envs)
    settle = round(1.0 / env.dt)
    speed, estimate, error = [], [], []
    for t in range(steps):
        obs, _, _, extras = env.step(policy(obs))
        policy.reset(extras["terminal_ids"])
        if t >= settle:
            v, e = env.base_lin_vel_b, policy.last_estimate["velocity"]
            speed.append(v[:, 0].mean()), estimate.append(e[:, 0].mean()), error.append((e - v).norm(dim=1).mean())
    return {name: float(torch.stack(x).mean()) for name, x in
            (("vx", speed), ("vx_estimate", estimate), ("estimate_error", error))}


def in_training(path: str, robots: int, steps: int) -> tuple[list[tuple], list[tuple], list[tuple]]:
    """(by commanded speed, by true forward speed, by commanded direction) tables of the moving robots in
    training's environment."""
    spec = load_policy(path).spec
    env = MujicaEnv(policy_env_config(spec, EnvConfig(num_envs=robots, ground="grid", num_threads=1, seed=7)))
    policy = load_policy(path, num_envs=env.num_envs)
    obs = env.restart()
    rows = []  # per moving robot-step: command (vx, vy, wz), body velocity (vx, vy), estimate (vx, vy), yaw rate
    for t in range(steps):
        obs, _, _, extras = env.step(policy(obs))
        policy.reset(extras["terminal_ids"])
        if t >= 50:  # past the first episodes' start
            m = env.is_skill["move"]
            rows.append(torch.cat([env.commands[m, :3], env.base_lin_vel_b[m, :2],
                                   policy.last_estimate["velocity"][m, :2], env.base_ang_vel_b[m, 2:3]], 1))
    r = torch.cat(rows)
    cmd, v, est, wz = r[:, 0:2], r[:, 3:5], r[:, 5:7], r[:, 7]
    speed, error = cmd.norm(dim=1), (v - cmd).norm(dim=1)
    by_speed = []
    for lo, hi in SPEED_BINS:
        m = (speed >= lo) & (speed < hi)
        if m.any():
            by_speed.append((lo, hi, int(m.sum()), *(float(x[m].mean()) for x in
                                                      (speed, v.norm(dim=1), est.norm(dim=1), error))))
    by_forward = []
    for lo, hi in FORWARD_BINS:
        m = (v[:, 0] >= lo) & (v[:, 0] < hi)
        if m.any():
            by_forward.append((lo, hi, int(m.sum()), float(v[m, 0].mean()), float(est[m, 0].mean())))
    angle = torch.atan2(cmd[:, 1], cmd[:, 0]) * 180 / math.pi
    by_direction = []
    for lo, hi in DIRECTION_BINS:
        m = (angle >= lo) & (angle < hi) & (speed > 0.6)
        if m.any():
            by_direction.append((lo, hi, int(m.sum()), *(float(x) for x in cmd[m].mean(0)),
                                 *(float(x) for x in v[m].mean(0)), float(error[m].mean()),
                                 float(r[m, 2].abs().mean()), float((wz[m] * r[m, 2].sign()).mean())))
    return by_speed, by_forward, by_direction


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policies", nargs="+")
    parser.add_argument("--task", default="slope_moving", choices=("slope_moving", "stairs_moving"))
    parser.add_argument("--robots", type=int, default=32)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--train-robots", type=int, default=256)
    parser.add_argument("--train-steps", type=int, default=400, help="0 skips the training-environment part")
    args = parser.parse_args()
    if 0 < args.train_steps <= 50:
        parser.error(f"--train-steps {args.train_steps}: the first 50 steps are not counted; give more, or 0 to skip")
    for name in args.policies:
        path = resolve_policy(name)
        task = on_task(path, args.task, args.robots, args.steps)
        print(f"{name}: {args.task} level 1, commanded 1 m/s: vx {task['vx']:.2f}, estimate "
              f"{task['vx_estimate']:.2f}, estimate error {task['estimate_error']:.3f} m/s")
        if args.train_steps:
            by_speed, by_forward, by_direction = in_training(path, args.train_robots, args.train_steps)
            for lo, hi, n, cmd, v, e, err in by_speed:
                print(f"  training env, |cmd| {lo:.2f}-{hi:.2f} ({n} robot-steps): |cmd| {cmd:.2f}, |v| {v:.2f}, "
                      f"|estimate| {e:.2f}, tracking error {err:.2f}")
            for lo, hi, n, vx, e in by_forward:
                print(f"  training env, true vx {lo:+.1f}..{hi:+.1f} ({n} robot-steps): vx {vx:+.2f}, estimate {e:+.2f}")
            for lo, hi, n, cx, cy, vx, vy, err, wz_cmd, wz in by_direction:
                print(f"  training env, command {lo:+d}..{hi:+d} deg ({n} robot-steps): cmd ({cx:+.2f}, {cy:+.2f}), "
                      f"v ({vx:+.2f}, {vy:+.2f}), error {err:.2f}; |wz| commanded {wz_cmd:.2f}, followed {wz:+.2f}")


if __name__ == "__main__":
    main()
