"""The `mujica` command: train | train-selector | presets | eval | report | play | export | sim2sim | deploy | bench | curves | terrain. Thin: parse, check, build from
presets, run."""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import signal
import sys

from mujica.config import ConfigError, JobError, check_output_file, raise_interrupted


def _positive(kind, zero: bool = False):
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not (value >= 0 if zero else value > 0) or value != value or value == float("inf"):
            raise argparse.ArgumentTypeError(f"must be {'>=' if zero else '>'} 0 and finite, got {text}")
        return value
    return parse



# flags of `mujica train` that a resume may not change: the run's own configuration is used
_FIXED_ON_RESUME = {"preset": "--preset", "config": "--config", "num_envs": "--num-envs", "backend": "--backend",
                    "set": "--set", "policy": "--policy"}


def _train(args) -> int | None:
    from mujica.train import summary, train

    if args.resume is not None:
        given = [flag for attr, flag in _FIXED_ON_RESUME.items() if getattr(args, attr, None)]
        if given:
            raise ConfigError(f"{given[0]} cannot be used with --resume: a resume continues the run with its own "
                              f"configuration (only --iterations and --minutes may be given)")
        runner = train(resume=args.resume, iterations=args.iterations, minutes=args.minutes, command=_command_line())
    else:
        cfg = _selector_config(args) if args.command == "train-selector" else _train_config(args)
        runner = train(cfg, iterations=args.iterations, minutes=args.minutes, command=_command_line())
    if runner.world.leader:  # a data-parallel run's other ranks say nothing: rank 0 speaks for the run
        for line in summary(runner):
            print(line)
        _emit({"run_dir": runner.log_dir, "iteration": runner.iteration, "checkpoint": runner.last_checkpoint})
    if runner.signalled:  # saved and resumable, but not the iterations asked for
        return 128 + runner.signalled


def _command_line() -> str:
    return "mujica " + shlex.join(sys.argv[1:])


def _train_config(args):
    from mujica.learn.config import TrainConfig
    from mujica.presets import preset
    from mujica.sim import default_backend

    backend = args.backend or default_backend()
    name = args.preset or ("paper" if backend == "warp" else "cpu")  # the paper's size needs a GPU
    if not args.preset and not args.config:
        print(f"mujica train: preset {name!r} ({'CUDA and MuJoCo Warp found' if name == 'paper' else 'no GPU'}; "
              f"--preset chooses another)", file=sys.stderr)
    cfg = preset(name)
    if args.config:
        cfg = TrainConfig.from_dict(_read_json(args.config))
    overrides = list(args.set)
    if args.num_envs is not None:
        overrides.append(f"env.num_envs={args.num_envs}")
    if args.backend or backend == "warp":  # else the preset's (or --config's) backend
        overrides.append(f"env.backend={backend!r}")
    for item in overrides:
        cfg = cfg.override(item)
    return cfg


def _selector_config(args):
    from mujica.learn.selector import SelectorConfig
    from mujica.presets import selector_preset

    if not args.policy:
        raise ConfigError("mujica train-selector needs --policy: the stage-1 policy the selector drives")
    cfg = SelectorConfig.from_dict(_read_json(args.config)) if args.config else selector_preset(args.preset or "selector-cpu")
    overrides = [f"policy={args.policy!r}", *args.set]
    if args.num_envs is not None:
        overrides.append(f"env.num_envs={args.num_envs}")
    for item in overrides:
        cfg = cfg.override(item)
    return cfg


def _read_json(path: str) -> dict:
    try:
        with open(path) as f:
            data = json.load(f)
    except OSError as err:
        raise ConfigError(f"--config '{path}': {err.strerror}") from None
    except json.JSONDecodeError as err:
        raise ConfigError(f"--config '{path}' is not JSON: {err}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"--config '{path}' must hold a JSON object (a TrainConfig), got {type(data).__name__}")
    return data


def _presets(args) -> None:
    from mujica.presets import PRESETS, SELECTOR_PRESETS, preset, selector_preset

    if args.show:  # the whole configuration: defaults are read from the code, not copied into prose
        cfg = selector_preset(args.show) if args.show in SELECTOR_PRESETS else preset(args.show)
        print(json.dumps(cfg.to_dict(), indent=2))
        return
    width = max(len(name) for name in (*PRESETS, *SELECTOR_PRESETS))
    for name, p in {**PRESETS, **SELECTOR_PRESETS}.items():
        print(f"{name:<{width}}  {p.summary}")
        if p.paper:  # one of the paper's methods: in its own words
            print(f"{'':<{width}}  paper: \"{p.paper}\"")


def _bench(args) -> int | None:
    from mujica import bench

    if args.what == "methods":
        result = _bench_methods(args)
        _emit(result)
        return 128 + result["signal"] if result.get("stopped") else None  # stopped by a signal: not done
    num_envs = args.num_envs or 1024  # the cpu preset's robots
    if args.what in ("compare", "constraint"):
        out = args.out or f"{args.what}.png"
        check_output_file(out, "--out", (".png",))
    if args.what == "env":
        from mujica.sim import default_backend

        result = bench.bench_env(num_envs, seconds=args.seconds, terrain=args.terrain,
                                 backend=args.backend or default_backend())
    elif args.what == "compare":
        result = bench.bench_compare(iterations=args.iterations, seeds=args.seeds, num_envs=num_envs,
                                     out=out, overrides=tuple(args.set))
    elif args.what == "constraint":
        result = bench.bench_constraint(minutes=args.minutes, num_envs=num_envs, eval_seconds=args.eval_seconds,
                                        dc_limit=args.dc_limit, out=out, overrides=tuple(args.set))
    else:
        result = bench.bench_learn(minutes=args.minutes, num_envs=num_envs, eval_seconds=args.eval_seconds,
                                   overrides=tuple(args.set), preset_name=args.preset or "flat")
    _emit(result)


def _bench_methods(args) -> dict:
    from mujica.bench import bench_methods
    from mujica.evaluate.run import EvalConfig, quick

    overrides = ((f"env.num_envs={args.num_envs}",) if args.num_envs else ()) + tuple(args.set)
    return bench_methods(tuple(args.methods or ()), budget_minutes=args.budget_minutes, steps=args.steps,
                         seeds=args.seeds, out=args.out or "methods", overrides=overrides,
                         eval_cfg=quick(EvalConfig()) if args.quick else EvalConfig(),
                         sequential_episodes=args.episodes, command=_command_line())


def _ship(args) -> None:
    from mujica.ship import ship

    _emit(ship(args.source, args.name, args.out, args.eval_dir, args.report, args.note, force=args.force))


def _curves(args) -> None:
    from mujica.evaluate.curves import learning_curves, parse_runs
    from mujica.evaluate.tasks import check_tasks

    check_output_file(args.out, "--out", (".png",))
    if not args.tasks and not args.tags and not args.sequential:
        raise ConfigError("mujica curves needs --tasks or --sequential to score checkpoints, --tags to plot, or both")
    if args.tasks:
        check_tasks(args.tasks, args.levels)
    runs = parse_runs(args.runs)
    curves = learning_curves(runs, args.tasks, args.levels, args.robots, args.tags, args.out, args.every,
                             args.until, args.smooth, args.seed, args.sequential)
    _emit({"out": args.out, "checkpoints": len(curves["scores"]), "skipped": len(curves["skipped"])})


def _eval_config(args):
    from mujica.evaluate.run import EvalConfig, quick

    cfg = EvalConfig()
    if args.quick:
        cfg = quick(cfg)
    fields = {"tasks": tuple(args.tasks) if args.tasks else None, "levels": tuple(args.levels) if args.levels else None,
              "seeds": args.seeds, "robots": args.robots, "backend": args.backend, "num_threads": args.num_threads,
              "indicator": None if args.sequential else "selector" if args.selector else args.indicator,
              "selector": None if args.sequential else args.selector, "sampled": args.sampled or None}
    data = cfg.to_dict()
    data.update({k: v for k, v in fields.items() if v is not None})
    for item in args.set:
        cfg = EvalConfig.from_dict(data).override(item)
        data = cfg.to_dict()
    return EvalConfig.from_dict(data)


def _eval(args) -> None:
    from mujica.evaluate.run import evaluate_policy
    from mujica.evaluate.sequential import run_sequential

    from mujica.evaluate.switching import describe

    if args.selector and args.indicator not in (None, "selector"):
        raise ConfigError(f"--selector chooses the indicator every step: it cannot be used with --indicator "
                          f"{args.indicator}")
    cfg = _eval_config(args)
    out = args.out or "eval"
    if args.sequential:
        result = run_sequential(args.policy, out, episodes=args.episodes, cfg=cfg, label=args.label, seed=args.course_seed,
                                indicator="selector" if args.selector else args.indicator or "oracle",
                                selector=args.selector, force=args.force)
        if result["selector"]:
            print(f"{'sequential':<18} {describe(result['selector'])}")
        _emit({k: result[k] for k in ("stages", "stage_success", "failures", "time_s")})
        return
    result = evaluate_policy(args.policy, out, cfg, label=args.label, force=args.force)
    for cell in result["cells"]:
        print(f"{cell['task']:<18} level {cell['level']:>2}  success {cell['success']:.2f} +- {cell['success_std']:.2f}  "
              f"falls {cell['fall_rate']:.2f}  left lane {cell['off_lane_rate']:.2f}  violations {cell['violation_rate']:.4f}")
    for task, summary in (result["selector"] or {}).get("tasks", {}).items():
        print(f"{task:<18} {describe(summary)}")
    _emit({"out": os.path.abspath(out), "time_s": result["time_s"], "cells": len(result["cells"])})


def _report(args) -> None:
    from mujica.evaluate.report import write_report

    print(write_report(args.eval_dirs, args.out))


def _play(args) -> None:
    from mujica.evaluate.play import play

    _emit(play(args.policy, args.task, args.level, out=args.out, viewer=args.viewer, seed=args.seed, fps=args.fps,
               seconds=args.seconds, selector=args.selector))


def _export(args) -> None:
    from mujica.deploy.export import export_onnx, export_selector_onnx

    if args.selector:  # a file of its own beside the policy's (export_selector_onnx says why)
        _emit(export_selector_onnx(args.selector, args.out))
    else:
        _emit(export_onnx(args.policy, args.out))


def _sim2sim(args) -> int | None:
    from mujica.deploy.sim2sim import sim2sim

    result = sim2sim(args.onnx, script=args.script, seconds=args.seconds, task=args.terrain, level=args.level,
                     lying=not args.standing, out=args.out, viewer=args.viewer, realtime=args.realtime,
                     selector_onnx=args.selector_onnx)
    _emit(result)
    if result["faults"]:  # the safety layer took the robot from the policy: the run did not do its job
        return _unfinished("sim2sim", f"the safety layer stopped the policy: {result['faults'][0]}")
    return None


def _deploy(args) -> int | None:
    import logging
    import time

    from mujica.deploy.loop import DeployLoop, Gamepad, Keyboard, Script, check_layout, command_limits
    from mujica.deploy.onnx_policy import OnnxPolicy
    from mujica.deploy.onnx_selector import OnnxSelector

    epoch = time.monotonic()  # the log's times count from the program's start, not the machine's boot
    # mujica's own lines at INFO; a library's notes (PyOpenGL's, when MUJOCO_GL is set) are not the robot's
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(message)s")
    logging.getLogger("mujica").setLevel(logging.INFO)
    policy = OnnxPolicy(args.onnx)  # every check before the link opens: the file's facts against the robot's
    check_layout(policy.spec)
    selector = OnnxSelector(args.selector_onnx) if args.selector_onnx else None
    if selector is not None:
        selector.check_pairing(policy)
    script = Script.parse(args.script, command_limits(policy.spec))
    from mujica.deploy.dds import DdsLink

    link = DdsLink(domain_id=args.domain, interface=args.interface)
    # a closed terminal or a kill: damping first (the handlers are set back at the end)
    previous = {sig: signal.signal(sig, raise_interrupted) for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)}
    previous[signal.SIGTSTP] = signal.signal(signal.SIGTSTP, signal.SIG_IGN)  # Ctrl-Z would freeze the robot
    previous[signal.SIGINT] = signal.getsignal(signal.SIGINT)
    loop = keyboard = stopped = None
    timing = {}
    try:
        loop = DeployLoop(policy, link, script, stand_s=args.stand_s, selector=selector, epoch=epoch)
        if args.keyboard:
            loop.script = keyboard = Keyboard(loop)
            print("keys: " + Keyboard.KEYS)
        elif args.gamepad:
            loop.script = Gamepad(loop, args.gamepad)
        timing = loop.run(args.seconds)
    except KeyboardInterrupt as err:
        stopped, timing = err, loop.timing() if loop is not None else {}
    finally:  # whatever happened: damping, then the link closed
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut the damping short
        if loop is not None:
            loop.safety.stop(time.monotonic())
            for _ in range(int(round(1.0 / loop.dt))):  # a second of damping before the link closes
                link.write(loop.safety.command(time.monotonic(), link.read()))
                time.sleep(loop.dt)
        link.close()
        if keyboard is not None:
            keyboard.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if loop is not None:
        _emit({"timing": timing, "transitions": [f"t={t:.2f} {a.name} -> {b.name}: {why}"
                                                 for t, a, b, why in loop.safety.transitions], **loop.skill_summary()})
    if stopped is not None:
        stopped.add_note("the robot got a second of damping, then the link was closed" if loop is not None
                         else "the link was closed before the robot was commanded")
        raise stopped
    if loop.faults():  # the safety layer took the robot from the policy before the time was up
        return _unfinished("deploy", f"the safety layer stopped the policy: {loop.faults()[0]}")
    return None


def _terrain(args) -> None:
    from mujica.env import EnvConfig
    from mujica.preview import terrain_preview
    from mujica.skills import grid_rows

    check_output_file(args.out, "--out", (".png",))
    cfg = EnvConfig(ground="grid")
    for item in args.set:
        cfg = cfg.override(item)
    print(terrain_preview(cfg.terrain, grid_rows(cfg.skills), args.out))


def _resolve_names(args) -> None:
    """--policy / --selector / --onnx may name a shipped file (policies/NAME.pt, policies/NAME.onnx)."""
    from mujica.learn.policy import resolve_policy

    if getattr(args, "policy", None):
        args.policy = resolve_policy(args.policy)
    if getattr(args, "selector", None):
        args.selector = resolve_policy(args.selector)
    if getattr(args, "onnx", None):
        args.onnx = resolve_policy(args.onnx, ".onnx")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="mujica", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    positive_int, positive_float, nonnegative_int = _positive(int), _positive(float), _positive(int, zero=True)

    p = sub.add_parser("train", help="train the stage-1 policy")
    p.add_argument("--preset", help="a named configuration (mujica presets lists them; default: paper on a GPU, "
                                    "cpu without one)")
    p.add_argument("--config", help="a JSON TrainConfig (as written to a run's config.json)")
    p.add_argument("--num-envs", type=positive_int)
    p.add_argument("--iterations", type=positive_int, help="total iterations (a resume may raise it)")
    p.add_argument("--minutes", type=positive_float, help="wall-time budget; the last iteration is checkpointed")
    p.add_argument("--resume", help="a run folder (its newest checkpoint) or a checkpoint file to continue")
    p.add_argument("--backend", choices=("cpu", "warp"), help="physics (default: warp when CUDA is available, else cpu)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="e.g. env.skills.move.rewards.action_rate=-0.02")
    p.set_defaults(func=_train)

    p = sub.add_parser("train-selector", help="train the stage-2 skill selector over a frozen stage-1 policy")
    p.add_argument("--policy", help="the stage-1 policy: a policy file, a checkpoint or a shipped name")
    p.add_argument("--preset", help="selector-cpu (default) or selector-paper (mujica presets)")
    p.add_argument("--config", help="a JSON SelectorConfig (as written to a run's config.json)")
    p.add_argument("--num-envs", type=positive_int)
    p.add_argument("--iterations", type=positive_int, help="total iterations (a resume may raise it)")
    p.add_argument("--minutes", type=positive_float, help="wall-time budget; the last iteration is checkpointed")
    p.add_argument("--resume", help="a stage-2 run folder (its newest checkpoint) or a checkpoint file to continue")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="e.g. ppo.entropy_coef=0.005")
    p.set_defaults(func=_train)

    p = sub.add_parser("presets", help="list the named training configurations")
    p.add_argument("--show", metavar="NAME", help="print one preset's whole configuration (JSON)")
    p.set_defaults(func=_presets)

    p = sub.add_parser("eval", help="the paper's evaluation of a policy: success per task and level (or --sequential)")
    p.add_argument("--policy", required=True, help="a policy file (policy.pt), a training checkpoint (P3O or PPO) "
                   "or a shipped policy's name (policies/NAME.pt)")
    p.add_argument("--tasks", nargs="+", metavar="TASK", help="default: all six (the paper's five: stairs_moving "
                   "slope_moving stairs_recovery slope_recovery platform_climbing; and flat_tracking)")
    p.add_argument("--levels", nargs="+", type=int, metavar="L", help="evaluation levels 1-10 (default all)")
    p.add_argument("--seeds", type=positive_int, help="evaluation seeds (default 4)")
    p.add_argument("--robots", type=positive_int, help="robots per task, level and seed (default 64)")
    p.add_argument("--quick", action="store_true", help="one seed, levels 1, 5 and 10, 32 robots")
    p.add_argument("--sequential", action="store_true", help="the sequential test (Table III) instead")
    p.add_argument("--episodes", type=positive_int, default=100, help="sequential: episodes (default 100)")
    p.add_argument("--course-seed", type=nonnegative_int, default=0,
                   help="sequential: the course's seed (default 0; choose checkpoints on another, e.g. 1)")
    p.add_argument("--indicator", help="oracle (default) | none; sequential also: move, climb, recover (fixed)")
    p.add_argument("--selector", help="the stage-2 selector (selector.pt, a stage-2 checkpoint or a shipped name) "
                   "chooses the indicator every step, over the --policy it was trained with")
    p.add_argument("--sampled", action="store_true", help="sample actions with the trained noise (default: the mean)")
    p.add_argument("--backend", choices=("cpu", "warp"))
    p.add_argument("--num-threads", type=int, help="physics threads (default: one per core)")
    p.add_argument("--label", help="the policy's name in reports (default: its run folder)")
    p.add_argument("--out", help="output folder (default ./eval)")
    p.add_argument("--force", action="store_true", help="replace an evaluation in --out (else refused), and one of "
                                                        "another policy there")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="EvalConfig overrides, e.g. "
                   "task.climb_speed=0.8")
    p.set_defaults(func=_eval)

    p = sub.add_parser("report", help="a markdown report with figures from evaluation folders")
    p.add_argument("eval_dirs", nargs="+", help="folders written by mujica eval (and eval --sequential)")
    p.add_argument("--out", default="report", help="output folder (default ./report)")
    p.set_defaults(func=_report)

    p = sub.add_parser("play", help="watch a policy on an evaluation task: an MP4 (offscreen) or the viewer")
    p.add_argument("--policy", required=True)
    p.add_argument("--task", required=True, help="an evaluation task, e.g. platform_climbing")
    p.add_argument("--level", type=int, default=5, help="evaluation level 1-10 (default 5)")
    p.add_argument("--out", help="the .mp4 to write")
    p.add_argument("--viewer", action="store_true", help="MuJoCo's interactive viewer (needs a display)")
    p.add_argument("--seconds", type=positive_float, help="default: the task's episode")
    p.add_argument("--fps", type=int, default=25, help="video frame rate: 50, 25 or 10 (default 25)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--selector", help="the stage-2 selector chooses the skill every step (written on the frames)")
    p.set_defaults(func=_play)

    p = sub.add_parser("export", help="the policy as one ONNX file (estimator, normalizer, actor; spec in its metadata), "
                                      "or the stage-2 selector as another")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--policy", help="a policy file or a training checkpoint")
    what.add_argument("--selector", help="a stage-2 selector (selector.pt) or stage-2 checkpoint: its own ONNX file, "
                                         "run beside its policy's (sim2sim / deploy --selector-onnx)")
    p.add_argument("--out", required=True, help="the .onnx file to write")
    p.set_defaults(func=_export)

    script_help = "commands after the stand-up, 'T:vx,vy,wz[:skill];...' (e.g. '0:0.5,0,0;5:0,0,0.5')"
    selector_help = ("the exported stage-2 selector (mujica export --selector) paired with --onnx: it chooses the "
                     "skill where the script (or a key) names none")
    p = sub.add_parser("sim2sim", help="the deploy loop against MuJoCo's emulator of the robot (stand-up, then the policy)")
    p.add_argument("--onnx", required=True)
    p.add_argument("--selector-onnx", help=selector_help)
    p.add_argument("--script", default="0:0.5,0,0", help=script_help)
    p.add_argument("--seconds", type=positive_float, default=10.0, help="stand-up (2 s) included")
    p.add_argument("--terrain", help="an evaluation task's terrain, e.g. stairs_moving (default flat)")
    p.add_argument("--level", type=int, help="its evaluation level 1-10 (default 1; needs --terrain)")
    p.add_argument("--standing", action="store_true", help="start standing (default: lying, motors off)")
    p.add_argument("--realtime", action="store_true", help="pace the loop at 50 Hz on the wall clock")
    p.add_argument("--viewer", action="store_true", help="MuJoCo's viewer (needs a display)")
    p.add_argument("--out", help="an .mp4 to write")
    p.set_defaults(func=_sim2sim)

    p = sub.add_parser("deploy", help="the deploy loop on a robot over Unitree SDK2 DDS (or `python -m mujica.deploy.dds`)")
    p.add_argument("--onnx", required=True)
    p.add_argument("--selector-onnx", help=selector_help)
    p.add_argument("--interface", default="lo", help="the network interface the robot is on (e.g. eth0); lo: the emulator")
    p.add_argument("--domain", type=int, default=0, help="DDS domain id (0-232)")
    p.add_argument("--script", default="0:0,0,0", help=script_help)
    p.add_argument("--keyboard", action="store_true", help="commands and skill from single keys instead of the script")
    p.add_argument("--gamepad", nargs="?", const="/dev/input/js0", help="commands from a gamepad (Linux joystick device)")
    p.add_argument("--seconds", type=positive_float, default=60.0)
    p.add_argument("--stand-s", type=positive_float, default=2.0, help="stand-up interpolation time")
    p.set_defaults(func=_deploy)

    p = sub.add_parser("bench", help="measure the environment or a learning run")
    p.add_argument("what", choices=("env", "learn", "compare", "constraint", "methods"),
                   help="compare: P3O (kappa=0) vs rsl_rl PPO curves; constraint: violation rates of both; methods: "
                        "the paper's methods (mujica presets) trained at one budget, evaluated, reported")
    p.add_argument("--num-envs", type=positive_int, help="robots (default 1024; methods: each preset's own)")
    p.add_argument("--seconds", type=positive_float, default=10.0, help="env: time for each of the two measurements")
    p.add_argument("--terrain", choices=("flat", "grid"), default="flat", help="env: flat ground or the terrain grid")
    p.add_argument("--backend", choices=("cpu", "warp"), help="env: physics (default: warp when CUDA is available)")
    p.add_argument("--minutes", type=positive_float, default=30.0, help="learn, constraint: training budget")
    p.add_argument("--eval-seconds", type=positive_float, default=20.0, help="learn: evaluation episode length")
    p.add_argument("--preset", help="learn: the preset trained (default flat; flat-ppo for rsl_rl's PPO)")
    p.add_argument("--iterations", type=positive_int, default=150, help="compare: iterations per run (the step budget)")
    p.add_argument("--dc-limit", type=positive_float, default=0.01,
                   help="constraint: P3O's DC-motor limit, joints at the limit per step")
    p.add_argument("--seeds", type=positive_int, default=2, help="compare, methods: training seeds per algorithm / method")
    p.add_argument("--methods", nargs="+", metavar="METHOD", help="methods: which (default all the paper's methods)")
    p.add_argument("--budget-minutes", type=positive_float, help="methods: training time per run (or --steps)")
    p.add_argument("--steps", type=positive_int, help="methods: environment steps per run (or --budget-minutes)")
    p.add_argument("--quick", action="store_true", help="methods: evaluate with eval --quick's protocol")
    p.add_argument("--episodes", type=positive_int, default=100, help="methods: sequential-course episodes (Table III)")
    p.add_argument("--out", help="compare, constraint: the plot (default compare.png, constraint.png); methods: the "
                                 "folder (default methods/: runs/, eval/, report/)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="learn, methods: training config overrides")
    p.set_defaults(func=_bench)

    p = sub.add_parser("curves", help="learning curves by the evaluation protocol: every checkpoint of runs, scored")
    p.add_argument("runs", nargs="+", metavar="[LABEL=]RUN_DIR", help="runs sharing a label are seeds of one curve")
    p.add_argument("--tasks", nargs="+", default=[], metavar="TASK",
                   help="evaluation tasks to score every checkpoint on, e.g. slope_recovery (none: the tags alone)")
    p.add_argument("--levels", nargs="+", type=int, default=[1], metavar="L", help="evaluation levels (default 1)")
    p.add_argument("--robots", type=positive_int, default=32, help="robots per task and level (default 32)")
    p.add_argument("--tags", nargs="*", default=[], help="training scalars beside them; * averages the matches")
    p.add_argument("--sequential", type=positive_int, default=0, metavar="EPISODES",
                   help="also score every checkpoint on this many episodes of the sequential course (Table III; "
                        "a stage-2 run's with its selector choosing), course seed --seed")
    p.add_argument("--every", type=positive_int, default=1, help="score every N-th checkpoint (and the last)")
    p.add_argument("--until", type=positive_int, default=None, metavar="N",
                   help="only iterations up to N: runs of different lengths compared at equal iterations")
    p.add_argument("--smooth", type=positive_int, default=1, metavar="K",
                   help="plot the tags as trailing means over K iterations")
    p.add_argument("--seed", type=nonnegative_int, default=0,
                   help="evaluation seed the checkpoints are scored on (default 0; mujica eval --seeds N uses "
                        "0..N-1, so pick a checkpoint on another, e.g. 100)")
    p.add_argument("--out", default="curves.png", help="the plot; .json and .csv beside it")
    p.set_defaults(func=_curves)

    p = sub.add_parser("ship", help="a trained policy into policies/: policy file, ONNX, card (config, commands, "
                                    "budget), evaluation")
    p.add_argument("source", help="a run folder (its newest checkpoint) or a checkpoint")
    p.add_argument("--name", required=True, help="policies/NAME.pt, NAME.onnx, NAME.json")
    p.add_argument("--eval", dest="eval_dir", help="a mujica eval folder to include (results.json)")
    p.add_argument("--report", help="a mujica report folder to include (report.md and figures)")
    p.add_argument("--note", default="", help="one line for the card: what it can and cannot do yet")
    p.add_argument("--out", default="policies", help="the folder (default policies/)")
    p.add_argument("--force", action="store_true", help="replace a NAME shipped there already (its whole set)")
    p.set_defaults(func=_ship)

    p = sub.add_parser("terrain", help="look at the terrain grid")
    p.add_argument("what", choices=("preview",))
    p.add_argument("--out", default="terrain.png", help="PNG file to write")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="EnvConfig overrides: terrain.num_levels=3, skills.climb.rows=1 (a skill's rows)")
    p.set_defaults(func=_terrain)

    args = parser.parse_args(argv)
    previous = signal.signal(signal.SIGTERM, raise_interrupted)  # a kill stops as Ctrl-C does: outputs kept whole
    try:
        _resolve_names(args)
        status = args.func(args)
    except KeyboardInterrupt as err:  # Ctrl-C, or a signal made one (Interrupted)
        signum = getattr(err, "signum", signal.SIGINT)
        kept = "; ".join(getattr(err, "__notes__", [])) or STOPPED.get(args.command, "it did not finish")
        print(f"mujica {args.command}: stopped by {signal.Signals(signum).name}: {kept}", file=sys.stderr)
        sys.exit(128 + signum)
    except ConfigError as err:  # bad input, found before any work: one line
        sys.exit(f"mujica: {err.label}{err}")
    except JobError as err:  # the job could not go on: one line
        sys.exit(f"mujica {args.command}: {err}")
    finally:
        signal.signal(signal.SIGTERM, previous)
    if status:
        sys.exit(status)


# what an interrupted command leaves, where the code that was stopped added no note of its own
STOPPED = {"eval": "nothing was written to --out (an evaluation is written whole at its end)",
           "report": "the report folder is as it was", "ship": "nothing was shipped: --out is as it was",
           "export": "no file was written", "play": "no video was written", "sim2sim": "no video was written",
           "curves": "nothing was written", "terrain": "nothing was written", "presets": "nothing was written",
           "train": "no run folder was made", "train-selector": "no run folder was made"}


def _unfinished(command: str, why: str, code: int = 1) -> int:
    """A job that ran but did not finish: its summary is out; one line why, and a non-zero status."""
    print(f"mujica {command}: {why}", file=sys.stderr)
    return code


def _emit(result) -> None:
    """A command's result as one line of JSON; a non-finite number (no measurement) is written null."""
    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x

    print(json.dumps(clean(result), allow_nan=False))


if __name__ == "__main__":
    main()
