"""What self-collision costs: environment steps per second with the robot's own geoms colliding
(the MJCF's contype/conaffinity bit 4) and with that bit cleared, in alternating slices.

    python benchmarks/self_collision_cost.py [--num-envs 1024] [--seconds 20] [--skill move|recover]

One JSON line.
"""

from __future__ import annotations

import argparse
import json

import mujoco
import torch

import mujica.env.env as env_module
from mujica.bench import _rates
from mujica.env import EnvConfig, MujicaEnv

SELF_BIT = 4


def without_self_collision(build):
    def build_model(*args, **kwargs):
        model = build(*args, **kwargs)
        robot_geoms = model.geom_bodyid > 0  # the world body holds the ground and terrain
        model.geom_contype[robot_geoms] &= ~SELF_BIT
        model.geom_conaffinity[robot_geoms] &= ~SELF_BIT
        return model
    return build_model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, default=1024)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--skill", choices=("move", "recover"), default="move")
    args = parser.parse_args()
    cfg = EnvConfig(num_envs=args.num_envs, flat_skill=args.skill)
    with_self = MujicaEnv(cfg)
    build = env_module.build_model
    env_module.build_model = without_self_collision(build)
    try:
        without = MujicaEnv(cfg)
    finally:
        env_module.build_model = build
    gen = torch.Generator().manual_seed(0)
    actions = (0.5 * torch.randn(args.num_envs, 16, generator=gen))
    with torch.inference_mode():
        rates = _rates({"self_collision": lambda: with_self.step(actions), "none": lambda: without.step(actions)},
                       args.num_envs, args.seconds)
    print(json.dumps({"num_envs": args.num_envs, "skill": args.skill,
                      "env_steps_per_s_self_collision": round(rates["self_collision"], 1),
                      "env_steps_per_s_without": round(rates["none"], 1),
                      "ratio": round(rates["self_collision"] / rates["none"], 3),
                      "mujoco": mujoco.__version__}))


if __name__ == "__main__":
    main()
