"""Where a policy's DC-motor violations fall in a recovery episode: the violation rate (joints at the
torque-speed limit, as C_DC and `mujica eval` count them) by time since the motors came on, by joint,
and at the first steps beside what holding the joints where they lie would ask.

    OMP_NUM_THREADS=1 python experiments/dc_by_time.py POLICY [POLICY ...] [--task slope_recovery]
        [--level 1 --robots 64 --seed 100 --out OUT.png]

POLICY is a policy file, a checkpoint or a shipped name; each runs the `mujica eval` task once with the
mean action (the same drops for each). Found that v5's recovery violations are nearly all in the first
0.3 s after its 2 s passive fall: the first step asks ~0.9 rad of its leg joints at once (docs/history.md,
"Recovery's DC-motor violations are its first steps").
"""

from __future__ import annotations

import argparse
import json

import torch

from mujica import robot
from mujica.evaluate.run import EvalConfig, make_task_env
from mujica.evaluate.tasks import TASK
from mujica.learn.policy import load_policy, resolve_policy

BIN_STEPS = 5  # 0.1 s at 50 Hz
FIRST_STEPS = 3


def run(path: str, task: str, level: int, robots: int, seed: int) -> dict:
    spec = load_policy(path).spec
    cfg = EvalConfig(tasks=(task,), levels=(level,), seeds=1, robots=robots, num_threads=1)
    env, _, obs = make_task_env(spec, TASK[task], cfg, seed)
    n = env.num_envs
    policy = load_policy(path, num_envs=n, device=str(env.device))
    recorded = torch.zeros(n, dtype=torch.bool)
    bins = max(1, int(env.max_episode_length) // BIN_STEPS + 1)
    at_limit, counted = torch.zeros(bins), torch.zeros(bins)
    by_joint, steps = torch.zeros(robot.NUM_JOINTS), 0
    first = {k: {"policy": 0.0, "hold": 0.0, "excess": 0.0, "error": 0.0, "robots": 0} for k in range(FIRST_STEPS)}
    for _ in range(int(env.max_episode_length)):
        since = (env.episode_length_buf - env.passive_steps).cpu()
        on = ~recorded & (since >= 0)
        actions = policy(obs)
        early = on & (since < FIRST_STEPS)
        if early.any():  # the state this step's first substep computes its torque from
            target = env.motor.targets(actions.clamp(-env.cfg.clip_actions, env.cfg.clip_actions))
            q, qd, gain = env.joint_pos, env.joint_vel, env.sim.motor_gain
            desired, pol = env.motor.saturation(target, q, qd, gain)
            _, hold = env.motor.saturation(torch.where(env.motor.is_leg, q, 0.0), q, qd, gain)
            excess = env.motor.excess(desired, q, qd)
            error = (target - q)[:, :robot.NUM_LEG_JOINTS].abs().mean(1)
            for k in range(FIRST_STEPS):
                m = (early & (since == k)).to(env.device)
                if m.any():
                    f = first[k]
                    f["policy"] += float(pol[m].sum())
                    f["hold"] += float(hold[m].sum())
                    f["excess"] += float(excess[m].sum())
                    f["error"] += float(error[m].sum())
                    f["robots"] += int(m.sum())
        obs, _, _, extras = env.step(actions)
        policy.reset(extras["terminal_ids"])
        keep = on.clone()
        keep[extras["terminal_ids"].cpu()] = False  # respawned: their flags are the next episode's
        flags = env.at_torque_limit.cpu().float()[keep]
        b = (since[keep] // BIN_STEPS).clamp(max=bins - 1)
        at_limit.index_add_(0, b, flags.sum(1))
        counted.index_add_(0, b, torch.full((len(b),), float(robot.NUM_JOINTS)))
        by_joint += flags.sum(0)
        steps += int(keep.sum())
        recorded[extras["episodes"]["env_ids"].cpu()] = True
        if bool(recorded.all()):
            break
    rate = (at_limit / counted.clamp(min=1)).tolist()
    return {"policy": path, "task": task, "level": level, "robots": robots, "seed": seed,
            "violation_rate": float(by_joint.sum() / max(1, robot.NUM_JOINTS * steps)),
            "rate_by_0.1s": [round(r, 5) for r, c in zip(rate, counted.tolist()) if c > 0],
            "rate_by_joint": [round(float(j) / max(1, steps), 5) for j in by_joint],
            "first_steps": [{"step": k, "joints_at_limit": f["policy"] / max(1, f["robots"]),
                             "joints_at_limit_holding_q": f["hold"] / max(1, f["robots"]),
                             "excess_peak_torques": f["excess"] / max(1, f["robots"]),
                             "mean_leg_target_error_rad": f["error"] / max(1, f["robots"])}
                            for k, f in first.items()]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policies", nargs="+")
    parser.add_argument("--task", default="slope_recovery", choices=[t for t in TASK if "recovery" in t])
    parser.add_argument("--level", type=int, default=1)
    parser.add_argument("--robots", type=int, default=64)
    parser.add_argument("--seed", type=int, default=100)
    parser.add_argument("--out", default="", help="a PNG of the rate by time (OUT.json beside it)")
    args = parser.parse_args()
    results = [run(resolve_policy(p), args.task, args.level, args.robots, args.seed) for p in args.policies]
    for r in results:
        head = " ".join(f"{100 * x:.1f}" for x in r["rate_by_0.1s"][:8])
        print(f"{r['policy']}: {100 * r['violation_rate']:.3f} % of joint-steps; % by 0.1 s after motors on: {head} ...")
        for f in r["first_steps"]:
            print(f"  step {f['step']}: {f['joints_at_limit']:.2f} joints at the limit (holding q: "
                  f"{f['joints_at_limit_holding_q']:.2f}), overshoot {f['excess_peak_torques']:.2f} peak torques, "
                  f"|target - q| {f['mean_leg_target_error_rad']:.2f} rad")
    if args.out:
        plot(results, args.out, f"{args.task}, level {args.level}, {args.robots} robots, mean action")
        with open(args.out.rsplit(".", 1)[0] + ".json", "w") as fh:
            json.dump(results, fh, indent=1)
        print("wrote", args.out)


def label(path: str) -> str:
    """A shipped policy by its file name, a checkpoint by its run folder and file."""
    parts = path.rstrip("/").split("/")
    return parts[-1] if len(parts) < 2 or parts[-2] == "policies" else f"{parts[-2]}/{parts[-1]}"


def plot(results: list[dict], out: str, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for r in results:
        t = [0.1 * (k + 0.5) for k in range(len(r["rate_by_0.1s"]))]
        ax.plot(t, [100 * x for x in r["rate_by_0.1s"]], marker=".",
                label=f"{label(r['policy'])} ({100 * r['violation_rate']:.2f} % overall)")
    ax.set_yscale("symlog", linthresh=0.1)
    ax.set_xlabel("time since the motors came on (s)")
    ax.set_ylabel("joints at the torque-speed limit (%)")
    ax.set_title(title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=120)


if __name__ == "__main__":
    main()
