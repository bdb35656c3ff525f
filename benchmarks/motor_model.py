"""What moving the motors into the model changed, measured on recorded trajectories.

    python benchmarks/motor_model.py [--policy CKPT] [--num-envs 256] [--steps 250] [--ground flat|grid]

The environment runs its one physics call per policy step as 4 single substeps here (bit-identical
in MuJoCo), so that every substep can be looked at:
1. The calves' angle-dependent limit is set once per policy step from the calf angle; the reference
   sets it every substep. Reported: how far the applied calf torque is from the reference's clip of
   the same desired torque at each substep's own angle (N*m; max, mean, share of substeps > 0.1).
2. After one physics call only the last substep is visible; the first substep's torque is known
   before the call (the state and targets it starts from). Reported: the violation rate (joints at
   the envelope per joint-step) in the last substep, in the first or the last (the environment's
   DC-motor cost), and in any substep (the reference).
Without --policy the actions are N(0, 0.5): a stand-in for an untrained policy. One JSON line.
"""

from __future__ import annotations

import argparse
import json

import torch

from mujica import robot
from mujica.env import EnvConfig, MujicaEnv
from mujica.motor import torque_limits


def measure(env: MujicaEnv, policy, steps: int) -> dict:
    sim, motor = env.sim, env.motor
    calf = list(robot.CALF_IDS)
    record = {"calf_diff": [], "any": torch.zeros(env.num_envs, robot.NUM_JOINTS, dtype=torch.bool),
              "last": torch.zeros(env.num_envs, robot.NUM_JOINTS, dtype=torch.bool)}
    step = sim.step

    def substeps(ctrl, nstep=1):
        record["any"] = torch.zeros_like(record["any"])
        for _ in range(nstep):
            step(ctrl, 1)
            q, qd = sim.actuator_state
            desired, at_limit = motor.saturation(ctrl, q, qd, sim.motor_gain)
            record["any"] |= at_limit
            record["last"] = at_limit
            lo, hi = torque_limits(q, qd, motor.cfg.knee_fraction)
            exact = torch.minimum(torch.maximum(desired, lo), hi)[:, calf]
            active = ~env.passive
            record["calf_diff"].append((sim.applied_torque[:, calf] - exact)[active].abs().flatten())

    sim.step = substeps
    obs = env.get_observations()
    last = anyone = counted = joint_steps = 0.0
    with torch.inference_mode():
        for _ in range(steps):
            actions = policy(obs)
            obs, _, _, extras = env.step(actions)
            if hasattr(policy, "reset"):
                policy.reset(extras["terminal_ids"])
            active = ~env.passive
            last += float((record["last"] & active[:, None]).sum())
            counted += float(env.at_torque_limit[active].sum())  # what the environment's cost counts
            anyone += float((record["any"] & active[:, None]).sum())
            joint_steps += float(active.sum()) * robot.NUM_JOINTS
    diff = torch.cat(record["calf_diff"])
    return {"calf_torque_diff_max": round(float(diff.max()), 4), "calf_torque_diff_mean": round(float(diff.mean()), 5),
            "calf_substeps_over_0.1": round(float((diff > 0.1).float().mean()), 5),
            "violation_rate_last_substep": round(last / max(joint_steps, 1.0), 6),
            "violation_rate_first_or_last": round(counted / max(joint_steps, 1.0), 6),
            "violation_rate_any_substep": round(anyone / max(joint_steps, 1.0), 6),
            "any_over_first_or_last": round(anyone / max(counted, 1.0), 4)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", help="a checkpoint or policy file (default: random actions)")
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--steps", type=int, default=250)
    parser.add_argument("--sampled", action="store_true", help="--policy's actions sampled as in training")
    parser.add_argument("--ground", choices=("flat", "grid"), default="flat")
    parser.add_argument("--skill", choices=("move", "recover"), default="move", help="flat ground: every robot's skill")
    args = parser.parse_args()
    torch.set_num_threads(1)
    env = MujicaEnv(EnvConfig(num_envs=args.num_envs, ground=args.ground, flat_skill=args.skill, num_threads=1))
    if args.policy:
        from mujica.learn.policy import load_policy

        policy = load_policy(args.policy, num_envs=args.num_envs, sampled=args.sampled, seed=1)
    else:
        gen = torch.Generator().manual_seed(0)
        policy = lambda obs: 0.5 * torch.randn(args.num_envs, 16, generator=gen)  # noqa: E731
    result = measure(env, policy, args.steps)
    print(json.dumps({"policy": args.policy or "random N(0, 0.5)", "sampled": args.sampled, "ground": args.ground, "skill": args.skill,
                      "num_envs": args.num_envs, "steps": args.steps, **result}))


if __name__ == "__main__":
    main()
