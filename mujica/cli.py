"""The `mujica` command: train | bench | terrain."""

from __future__ import annotations

import argparse
import json
import sys

from mujica.config import ConfigError


def _train(args) -> None:
    from mujica.sim import default_backend
    from mujica.train import TrainConfig, preset, train

    cfg = preset(args.preset)
    if args.config:
        with open(args.config) as f:
            cfg = TrainConfig.from_dict(json.load(f))
    overrides = list(args.set)
    if args.num_envs is not None:
        overrides.append(f"env.num_envs={args.num_envs}")
    if args.iterations is not None:
        overrides.append(f"iterations={args.iterations}")
    if args.algo is not None:
        overrides.append(f"algo={args.algo!r}")
    backend = args.backend or default_backend()
    if args.backend or backend == "warp":  # else the preset's (or --config's) backend
        overrides.append(f"env.backend={backend!r}")
    for item in overrides:
        cfg = cfg.override(item)
    train(cfg, resume=args.resume)


def _bench(args) -> None:
    from mujica import bench

    if args.what == "env":
        from mujica.sim import default_backend

        result = bench.bench_env(args.num_envs, seconds=args.seconds, terrain=args.terrain,
                                 backend=args.backend or default_backend())
    elif args.what == "compare":
        result = bench.bench_compare(iterations=args.iterations, seeds=args.seeds, num_envs=args.num_envs,
                                     out=args.out or "compare.png", overrides=tuple(args.set))
    elif args.what == "constraint":
        result = bench.bench_constraint(minutes=args.minutes, num_envs=args.num_envs, eval_seconds=args.eval_seconds,
                                        dc_limit=args.dc_limit, out=args.out or "constraint.png",
                                        overrides=tuple(args.set))
    else:
        result = bench.bench_learn(
            minutes=args.minutes, num_envs=args.num_envs, eval_seconds=args.eval_seconds, overrides=tuple(args.set),
            algo=args.algo or "p3o",
        )
    print(json.dumps(result))


def _terrain(args) -> None:
    from mujica.preview import terrain_preview
    from mujica.terrain import TerrainConfig

    cfg = TerrainConfig()
    for item in args.set:
        cfg = cfg.override(item)
    print(terrain_preview(cfg, args.out))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="mujica", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("train", help="train the stage-1 policy")
    p.add_argument("--preset", default="cpu", help="cpu (default) or paper")
    p.add_argument("--config", help="a JSON TrainConfig (as written to a run's config.json)")
    p.add_argument("--num-envs", type=int)
    p.add_argument("--iterations", type=int)
    p.add_argument("--resume", help="a run directory or checkpoint to continue")
    p.add_argument("--algo", choices=("p3o", "ppo"), help="p3o with the estimator (default), or rsl_rl's PPO baseline")
    p.add_argument("--backend", choices=("cpu", "warp"), help="physics (default: warp when CUDA is available, else cpu)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="e.g. env.rewards.move.action_rate=-0.02")
    p.set_defaults(func=_train)

    p = sub.add_parser("bench", help="measure the environment or a learning run")
    p.add_argument("what", choices=("env", "learn", "compare", "constraint"),
                   help="compare: P3O (kappa=0) vs rsl_rl PPO curves; constraint: violation rates of both")
    p.add_argument("--num-envs", type=int, default=1024)
    p.add_argument("--seconds", type=float, default=10.0, help="env: time for each of the two measurements")
    p.add_argument("--terrain", choices=("flat", "grid"), default="flat", help="env: flat ground or the terrain grid")
    p.add_argument("--backend", choices=("cpu", "warp"), help="env: physics (default: warp when CUDA is available)")
    p.add_argument("--minutes", type=float, default=30.0, help="learn: training budget")
    p.add_argument("--eval-seconds", type=float, default=20.0, help="learn: evaluation episode length")
    p.add_argument("--algo", choices=("p3o", "ppo"), help="learn: p3o (default) or rsl_rl's ppo")
    p.add_argument("--iterations", type=int, default=150, help="compare: iterations per run (the step budget)")
    p.add_argument("--dc-limit", type=float, default=0.01,
                   help="constraint: P3O's DC-motor limit, joints at the limit per step")
    p.add_argument("--seeds", type=int, default=2, help="compare: seeds per algorithm")
    p.add_argument("--out", help="compare, constraint: the plot (default compare.png, constraint.png)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="learn: config overrides")
    p.set_defaults(func=_bench)

    p = sub.add_parser("terrain", help="look at the terrain grid")
    p.add_argument("what", choices=("preview",))
    p.add_argument("--out", default="terrain.png", help="PNG file to write")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="TerrainConfig overrides")
    p.set_defaults(func=_terrain)

    args = parser.parse_args(argv)
    try:
        args.func(args)
    except ConfigError as err:
        sys.exit(f"mujica: config error: {err}")


if __name__ == "__main__":
    main()
