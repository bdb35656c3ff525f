"""Benchmarks: `mujica bench env` (environment cost against raw physics), `mujica bench learn`
(train flat-ground moving for a time budget, then evaluate tracking and falls), `compare`,
`constraint`, and `methods` (the paper's methods trained at one budget, evaluated and reported)."""

from __future__ import annotations

import time

import torch

from mujica import robot
from mujica.config import ConfigError
from mujica.env import EnvConfig, MujicaEnv
from mujica.evaluate.curves import read_scalars, steps_per_iteration
from mujica.learn.p3o import P3OConfig
from mujica.terrain import TerrainConfig

# the presets a benchmark trains, by its role in it
LEARN_PRESETS = ("flat", "flat-ppo")


def _sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()  # GPU work is asynchronous: time it when it is done


def _timed(step, seconds: float) -> tuple[int, float]:
    """Calls of `step()` made in about `seconds`, and the time they took."""
    n, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        step()
        n += 1
    _sync()
    return n, time.perf_counter() - start


def _rates(steps: dict, num_envs: int, seconds: float, rounds: int = 5) -> dict:
    """Policy steps per second of each callable, measured in alternating slices of seconds/rounds
    each, so that a drift in the machine's speed falls on all of them alike."""
    for step in steps.values():
        for _ in range(3):  # warm-up
            step()
    count = {k: 0 for k in steps}
    spent = {k: 0.0 for k in steps}
    for _ in range(rounds):
        for name, step in steps.items():
            n, t = _timed(step, seconds / rounds)
            count[name] += n
            spent[name] += t
    return {k: count[k] * num_envs / spent[k] for k in steps}


def bench_env(num_envs: int = 1024, seconds: float = 10.0, terrain: str = "flat",
              terrain_cfg: TerrainConfig | None = None, backend: str = "cpu") -> dict:
    """Full environment step (the model's DC motors over 4 substeps, observations, rewards, costs,
    resets) with random actions, against raw stepping of the same simulations, the same one physics
    call per policy step with constant motor targets.
    terrain: 'flat' or 'grid' (the full curriculum grid). On the grid, a flat-ground environment is
    stepped in the same alternating slices, and the result adds its rate and grid_vs_flat."""
    cfg = EnvConfig(num_envs=num_envs, ground=terrain, terrain=terrain_cfg or TerrainConfig(), backend=backend)
    env = MujicaEnv(cfg)
    gen = torch.Generator().manual_seed(0)
    actions = (0.5 * torch.randn(num_envs, env.num_actions, generator=gen)).to(env.device)
    if backend == "cpu":
        batch = env.sim.batch
        raw = lambda: batch.step(nstep=cfg.decimation)  # noqa: E731
    else:
        hold = env.motor.targets(torch.zeros(num_envs, env.num_actions, device=env.device))
        raw = lambda: env.sim.step(hold, cfg.decimation)  # noqa: E731
    steps = {"env": lambda: env.step(actions), "raw": raw}
    if terrain != "flat":
        flat = MujicaEnv(EnvConfig(num_envs=num_envs, backend=backend))
        steps["flat"] = lambda: flat.step(actions)
    with torch.inference_mode():
        rates = _rates(steps, num_envs, seconds)
    env_rate, raw_rate = rates["env"], rates["raw"]
    extra = {}
    if "flat" in rates:
        extra = {"flat_env_steps_per_s": round(rates["flat"], 1), "grid_vs_flat": round(env_rate / rates["flat"], 3)}
    return {
        "num_envs": num_envs,
        "backend": backend,
        "terrain": terrain,
        "env_steps_per_s": round(env_rate, 1),
        "raw_steps_per_s": round(raw_rate, 1),
        "ratio": round(env_rate / raw_rate, 3),
        **extra,
    }


@torch.inference_mode()
def evaluate(policy, cfg: EnvConfig, seconds: float = 20.0, settle_s: float = 1.0) -> dict:
    """Run the deterministic policy on fresh robots for `seconds` with commands drawn as in
    training. Tracking errors are means over robot-steps, skipping the first `settle_s` after each
    command change and everything after a robot's first fall; fall_rate is the fraction of robots
    that fell (trunk contact) at least once; violation_rate the fraction of joint-steps at the
    torque-speed limit before a fall. A policy with an estimator (`last_estimate` after each call)
    is also scored on these held-out robots: velocity error against predicting zero, collision
    accuracy against always predicting the majority per segment."""
    env = MujicaEnv(cfg)
    obs = env.get_observations()
    fallen = torch.zeros(env.num_envs, dtype=torch.bool)
    lin_sum = ang_sum = count = at_limit = alive_steps = 0.0
    est = {"v": 0.0, "zero": 0.0, "correct": torch.zeros(len(robot.SEGMENTS)), "contact": torch.zeros(len(robot.SEGMENTS)),
           "n": 0}
    settle_steps = int(round(settle_s / env.dt))
    since_change = torch.zeros(env.num_envs, dtype=torch.long)
    for _ in range(int(round(seconds / env.dt))):
        commands = env.commands.clone()
        true_velocity, true_contact = env.base_lin_vel_b.clone(), env.contact.float()
        actions = policy(obs)
        estimate = getattr(policy, "last_estimate", None)
        if estimate is not None:  # the heads it has (an ablated one is not there)
            if "velocity" in estimate:
                est["v"] += float((estimate["velocity"].cpu() - true_velocity).norm(dim=1).sum())
                est["zero"] += float(true_velocity.norm(dim=1).sum())
            if "collision_logits" in estimate:
                est["correct"] += ((estimate["collision_logits"].cpu() > 0).float() == true_contact).float().sum(0)
                est["contact"] += true_contact.sum(0)
            est["n"] += env.num_envs
            est["heads"] = set(estimate)
        obs, _, dones, extras = env.step(actions)
        if hasattr(policy, "reset"):
            policy.reset(extras["terminal_ids"])
        alive = ~fallen
        at_limit += float(env.at_torque_limit[alive].float().sum())
        alive_steps += float(alive.sum()) * robot.NUM_JOINTS
        # velocities reached under the command that was active for this step
        lin_err = (commands[:, :2] - env.base_lin_vel_b[:, :2]).norm(dim=1)
        ang_err = (commands[:, 2] - env.base_ang_vel_b[:, 2]).abs()
        since_change = torch.where((env.commands != commands).any(1), 0, since_change + 1)
        fallen |= env.terminated
        valid = ~fallen & ~dones.bool() & (since_change > settle_steps)
        lin_sum += float(lin_err[valid].sum())
        ang_sum += float(ang_err[valid].sum())
        count += float(valid.sum())
    result = {
        "lin_vel_error": round(lin_sum / max(count, 1.0), 4),
        "ang_vel_error": round(ang_sum / max(count, 1.0), 4),
        "fall_rate": round(float(fallen.float().mean()), 4),
        "violation_rate": round(at_limit / max(alive_steps, 1.0), 7),  # rare: keep the digits
        "eval_robots": env.num_envs,
        "eval_seconds": seconds,
    }
    if est["n"]:
        n = est["n"]
        rate = est["contact"] / n
        if "velocity" in est["heads"]:
            result.update({"estimator_velocity_error": round(est["v"] / n, 4),
                           "zero_velocity_error": round(est["zero"] / n, 4)})
        if "collision_logits" in est["heads"]:
            result.update({"estimator_collision_accuracy": round(float(est["correct"].sum() / (n * len(rate))), 4),
                           "collision_base_rate": round(float(torch.maximum(rate, 1 - rate).mean()), 4)})
    return result


def bench_learn(
    minutes: float = 30.0, num_envs: int = 1024, eval_seconds: float = 20.0, log_root: str = "runs",
    overrides: tuple[str, ...] = (), preset_name: str = "flat",
) -> dict:
    """Train a flat-ground moving preset from scratch for `minutes`, then evaluate its policy (mean
    action, and sampled as in training) on robots and commands it has not seen."""
    from mujica.learn.policy import load_policy
    from mujica.presets import preset
    from mujica.train import train

    if preset_name not in LEARN_PRESETS:
        raise ConfigError(f"bench learn trains flat-ground moving: --preset must be one of {', '.join(LEARN_PRESETS)}")
    cfg = preset(preset_name)
    for item in (f"env.num_envs={num_envs}", f"log_root={log_root!r}", f"run_name='bench_learn_{preset_name}'",
                 "iterations=1000000", *overrides):  # the time budget ends the run, not the iterations
        cfg = cfg.override(item)
    start = time.perf_counter()
    runner = train(cfg, minutes=minutes)
    trained_s = time.perf_counter() - start
    eval_cfg = cfg.env.override(f"seed={cfg.env.seed + 1}")  # robots and commands the policy has not seen
    policy = load_policy(runner.last_checkpoint, num_envs=eval_cfg.num_envs)
    result = evaluate(policy, eval_cfg, seconds=eval_seconds)
    # the policy as trained, exploration noise included: the one whose expected cost P3O constrains
    sampled = load_policy(runner.last_checkpoint, num_envs=eval_cfg.num_envs, sampled=True, seed=cfg.env.seed + 1)
    drawn = evaluate(sampled, eval_cfg, seconds=eval_seconds)
    return {
        "preset": preset_name,
        "algo": cfg.algo,
        "minutes": round(trained_s / 60.0, 2),
        "iterations": runner.iteration,
        "env_steps": runner.iteration * cfg.num_steps_per_env * num_envs,
        **result,
        "sampled": {k: drawn[k] for k in ("lin_vel_error", "ang_vel_error", "fall_rate", "violation_rate")},
        "log_dir": runner.log_dir,
    }


# --- algorithm comparisons: several training processes side by side, one core each ----------------
def _run_parallel(commands: list[list[str]], parallel: int) -> list[str]:
    """Run `mujica ...` command lines, `parallel` at a time, each on one thread; return their last lines.
    Output goes to temporary files: a pipe nobody reads stalls a chatty process once its buffer fills."""
    import os
    import subprocess
    import sys
    import tempfile

    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    outputs: list[str] = [""] * len(commands)
    running: list[tuple[int, subprocess.Popen, object, object]] = []
    queue = list(enumerate(commands))
    try:
        while queue or running:
            while queue and len(running) < parallel:
                i, cmd = queue.pop(0)
                out, err = tempfile.TemporaryFile(mode="w+"), tempfile.TemporaryFile(mode="w+")
                proc = subprocess.Popen([sys.executable, "-m", "mujica.cli", *cmd], env=env, stdout=out,
                                        stderr=err, text=True)
                running.append((i, proc, out, err))
            time.sleep(1.0)
            for entry in [r for r in running if r[1].poll() is not None]:
                i, proc, out, err = entry
                running.remove(entry)
                if proc.returncode != 0:
                    err.seek(0)
                    tail = [line for line in err.read().strip().splitlines() if line.strip()][-5:]
                    raise RuntimeError(f"'mujica {' '.join(commands[i])}' failed with exit code {proc.returncode}:\n"
                                       + "\n".join(tail))
                out.seek(0)
                lines = out.read().strip().splitlines()
                outputs[i] = lines[-1] if lines else ""
                out.close(), err.close()
    finally:  # a failure stops its siblings: their results would be half a comparison
        for _, proc, *_ in running:
            proc.terminate()
            proc.wait()
    return outputs


def plot_curves(runs: dict[str, list[dict]], tags: tuple[str, ...], steps_per_iteration: int, out: str) -> dict:
    """One panel per tag: for each label, the mean over its runs (`read_scalars` dicts) against
    environment steps, shaded between their min and max. Returns {(label, tag): [each run's mean of
    its last 10 values]}; a tag a run never logged (no episode ended: tiny smoke runs) is skipped."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(tags), figsize=(5 * len(tags), 4))
    finals = {}
    for ax, tag in zip(axes, tags):
        for (label, scalars), colour in zip(runs.items(), ("tab:blue", "tab:orange", "tab:green")):
            if any(tag not in run for run in scalars):
                continue
            series = [run[tag] for run in scalars]
            n = min(len(v) for _, v in series)
            values = torch.tensor([v[:n] for _, v in series])
            x = (torch.tensor(series[0][0][:n]) + 1) * steps_per_iteration
            ax.plot(x, values.mean(0), color=colour, label=label)
            ax.fill_between(x, values.min(0).values, values.max(0).values, color=colour, alpha=0.25)
            finals[(label, tag)] = [round(float(v), 4) for v in values[:, -10:].mean(1)]
        ax.set_title(tag)
        ax.set_xlabel("environment steps")
        ax.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return finals


COMPARED = ("reward/move/track_lin_vel", "reward/move/track_ang_vel", "cost/move/dc_motor", "episode/move/fall_rate")


COMPARE_PRESETS = {"p3o": "flat-kappa0", "ppo": "flat-ppo"}


def bench_compare(iterations: int = 150, seeds: int = 2, num_envs: int = 1024, log_root: str = "runs/compare",
                  out: str = "compare.png", overrides: tuple[str, ...] = (), parallel: int = 2) -> dict:
    """Our P3O with kappa = 0 against rsl_rl's PPO on flat-ground moving (presets flat-kappa0 and
    flat-ppo): same environment, seeds and steps. Plots the per-iteration curves (mean and range
    over seeds) and returns the final values (mean of each run's last 10 iterations)."""
    import json

    keys = [(algo, s) for algo in COMPARE_PRESETS for s in range(seeds)]
    commands = []
    for algo, s in keys:
        sets = [f"env.seed={s}", "env.num_threads=1", f"log_root={log_root!r}", f"run_name='{algo}_seed{s}'",
                f"save_interval={iterations}", *overrides]
        commands.append(["train", "--preset", COMPARE_PRESETS[algo], "--num-envs", str(num_envs),
                         "--iterations", str(iterations), *sum((["--set", x] for x in sets), [])])
    lines = _run_parallel(commands, parallel)
    curves = {}
    for key, line in zip(keys, lines):
        run_dir = json.loads(line)["run_dir"]  # `mujica train` ends with its run folder
        curves[key] = read_scalars(run_dir)
        per_iteration = steps_per_iteration(run_dir)  # its own name: the function's would make it a local
    result = {"iterations": iterations, "seeds": seeds, "env_steps": iterations * per_iteration,
              "log_root": log_root}
    labels = {"p3o": "p3o (kappa=0)", "ppo": "ppo (rsl_rl)"}
    finals = plot_curves({labels[a]: [curves[(a, s)] for s in range(seeds)] for a in labels}, COMPARED,
                         per_iteration, out)
    result.update({f"{a}/{tag}": finals[(label, tag)] for a, label in labels.items() for tag in COMPARED
                   if (label, tag) in finals})
    result["plot"] = out
    return result


CONSTRAINED = ("reward/move/track_lin_vel", "cost/move/dc_motor", "episode/move/fall_rate")


def bench_constraint(minutes: float = 30.0, num_envs: int = 1024, eval_seconds: float = 20.0, dc_limit: float = 0.01,
                     out: str = "constraint.png", overrides: tuple[str, ...] = ()) -> dict:
    """P3O (with its constraint) against rsl_rl's PPO on flat-ground moving, the envelope on, for the
    same wall time side by side on one core each: violation rates and tracking of both on unseen robots,
    with the mean action (deployment) and with actions sampled as in training (what P3O constrains).

    dc_limit: P3O's DC-motor limit in joints at the limit per step: one the baseline does not meet on
    its own, or the benchmark could not tell them apart (docs/decisions.md)."""
    collision_limit = P3OConfig().cost_limits[1]
    sets = ("env.num_threads=1", f"p3o.cost_limits=({dc_limit}, {collision_limit})", *overrides)
    sets = sum((["--set", x] for x in sets), [])
    base = ["bench", "learn", "--minutes", str(minutes), "--num-envs", str(num_envs), "--eval-seconds", str(eval_seconds)]
    lines = _run_parallel([[*base, "--preset", "flat", *sets], [*base, "--preset", "flat-ppo", *sets]], parallel=2)
    import json

    p3o, ppo = (json.loads(line) for line in lines)
    runs = {f"p3o (limit {dc_limit})": [read_scalars(p3o["log_dir"])], "ppo (rsl_rl)": [read_scalars(ppo["log_dir"])]}
    plot_curves(runs, CONSTRAINED, steps_per_iteration(p3o["log_dir"]), out)
    ratio = lambda a, b: round(a / max(b, 1e-9), 4)  # noqa: E731
    return {"dc_limit": dc_limit, "plot": out, "p3o": p3o, "ppo": ppo,
            "violation_ratio": ratio(p3o["violation_rate"], ppo["violation_rate"]),
            "sampled_violation_ratio": ratio(p3o["sampled"]["violation_rate"], ppo["sampled"]["violation_rate"])}


# --- the paper's methods side by side (issue 16) ---------------------------------------------------------
SEQUENTIAL_METHODS = ("mujica", "no-indicator-shared", "no-indicator-separate")  # Table III's rows (ours: oracle zeta)


def _method_run(log_root: str) -> str | None:
    """The run folder of one (method, seed): the newest folder under its log_root with a checkpoint."""
    import os

    from mujica.learn.checkpoint import checkpoint_files

    if not os.path.isdir(log_root):
        return None
    folders = [os.path.join(log_root, name) for name in sorted(os.listdir(log_root))]  # time-stamped: oldest first
    folders = [f for f in folders if os.path.isdir(f) and checkpoint_files(f)]
    return folders[-1] if folders else None


def method_configs(methods: tuple[str, ...], seeds: int, out: str, steps: int | None = None,
                   overrides: tuple[str, ...] = ()) -> dict:
    """{(method, seed): TrainConfig}, every one built (and so checked) before anything trains: each
    method's preset with the overrides, its seed, its own log_root under out/runs, and for a step budget
    the iterations that reach it."""
    import math
    import os

    from mujica.presets import METHODS, preset

    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ConfigError(f"unknown method '{unknown[0]}' (methods: {', '.join(METHODS)})")
    configs = {}
    for method in methods:
        for seed in range(seeds):
            cfg = preset(method)
            log_root = os.path.join(out, "runs", f"{method}-seed{seed}")
            for item in (*overrides, f"env.seed={seed}", f"log_root={log_root!r}"):
                cfg = cfg.override(item)
            if steps is not None:  # the same environment steps for every method, whatever its batch
                cfg = cfg.override(f"iterations={math.ceil(steps / (cfg.env.num_envs * cfg.num_steps_per_env))}")
            configs[(method, seed)] = cfg
    return configs


def bench_methods(methods: tuple[str, ...] | None = None, budget_minutes: float | None = None,
                  steps: int | None = None, seeds: int = 2, out: str = "methods", overrides: tuple[str, ...] = (),
                  eval_cfg=None, sequential_episodes: int = 100, quiet: bool = False,
                  command: str | None = None) -> dict:
    """Train each method (mujica/presets.py METHODS) at the same budget, `budget_minutes` of training
    time or `steps` environment steps, one run after another; then `mujica eval` each policy (and the
    sequential course for Table III's methods) and `mujica report` across all into out/report.

    Resumable: each (method, seed) trains in its own folder out/runs/<method>-seed<k>; called again, a
    run that has its budget is left as it is, one that has not resumes (refused if its configuration
    changed), an evaluation of the policy as it is now is kept. A signal stops after the current run's
    checkpoint, before the next one starts."""
    import os

    from mujica.config import check_output_dir
    from mujica.evaluate.report import write_report
    from mujica.evaluate.run import EvalConfig, evaluate_policy
    from mujica.evaluate.sequential import run_sequential
    from mujica.learn import checkpoint
    from mujica.learn.policy import load_policy, save_policy
    from mujica.presets import METHODS
    from mujica.train import train

    if (budget_minutes is None) == (steps is None):
        raise ConfigError("bench methods needs one budget: --budget-minutes M or --steps S")
    check_output_dir(out, "--out")
    configs = method_configs(tuple(methods or METHODS), seeds, out, steps, overrides)
    eval_cfg = eval_cfg or EvalConfig()
    result = {"budget": {"minutes": budget_minutes, "env_steps": steps}, "seeds": seeds, "runs": {}}
    for (method, seed), cfg in configs.items():
        key = f"{method}-seed{seed}"
        run_dir = _method_run(cfg.log_root)
        header = checkpoint.latest_checkpoint(run_dir)[2] if run_dir else None
        spent = header["budget"]["wall_s"] / 60.0 if header else 0.0
        done = header is not None and (header["iteration"] >= cfg.iterations
                                       or (budget_minutes is not None and spent >= budget_minutes))
        if not done:
            minutes = None if budget_minutes is None else budget_minutes - spent
            runner = train(cfg, resume=run_dir, iterations=cfg.iterations if run_dir else None, minutes=minutes,
                           command=f"{command or 'mujica bench methods'}  # {key}")
            run_dir = runner.log_dir
            if runner.signalled:
                result["stopped"], result["signal"] = key, runner.signalled
                return result
        policy_path = os.path.join(run_dir, "policy.pt")
        if not os.path.isfile(policy_path):  # a session killed between its last checkpoint and its policy file
            policy = load_policy(checkpoint.latest_checkpoint(run_dir)[0])
            save_policy(policy_path, policy, policy.budget)
        result["runs"][key] = {"method": method, "seed": seed, "run_dir": run_dir, "policy": policy_path,
                               "budget": load_policy(policy_path).budget}
    eval_dirs = []
    for key, run in result["runs"].items():
        eval_dir = os.path.join(out, "eval", key)
        eval_dirs.append(eval_dir)
        sequential = run["method"] in SEQUENTIAL_METHODS and sequential_episodes > 0
        if _evaluated(eval_dir, run["budget"], sequential):
            continue
        label = f"{run['method']} seed {run['seed']}"
        # not of the policy as it is now (_evaluated): replaced
        evaluate_policy(run["policy"], eval_dir, eval_cfg, label=label, quiet=quiet, force=True)
        if sequential:
            run_sequential(run["policy"], eval_dir, episodes=sequential_episodes, cfg=eval_cfg, label=label,
                           quiet=quiet, force=True)
    result["eval_dirs"] = eval_dirs
    result["report"] = write_report(eval_dirs, os.path.join(out, "report"))
    return result


def _evaluated(eval_dir: str, budget: dict, sequential: bool) -> bool:
    """An evaluation (and, where asked for, the sequential course) of the policy at this budget."""
    import json
    import os

    names = ("results.json", "sequential.json") if sequential else ("results.json",)
    for name in names:
        try:
            with open(os.path.join(eval_dir, name)) as f:
                saved = json.load(f)
        except (OSError, ValueError):
            return False
        if saved.get("policy", {}).get("budget", {}).get("env_steps") != budget["env_steps"]:
            return False
    return True
