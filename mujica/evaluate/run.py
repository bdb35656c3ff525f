"""`mujica eval`: the paper's evaluation protocol (Sec. V-B) on any policy file or checkpoint.

For every task (mujica/evaluate/tasks.py) and seed, one environment holds `robots` robots per
requested level, with the training's domain randomization and observation noise, the policy's own
observation and motor specification, and the task's command script. Every robot runs exactly one
episode; its record (mujica/env/success.py: success, fall, tracking error, DC-motor violations) is
the evaluation's data. Cells are (task, level): success is averaged over the robots of each seed,
then mean and standard deviation over the seeds; the other numbers pool the seeds' episodes.

The indicator zeta the policy observes is each task's skill's (oracle), 0 (none), or the stage-2
selector's choice every step (selector, mujica/learn/selector.py): then results.json also says which
selector and, per task, how it chose (mujica/evaluate/switching.py: the share of each skill, its
switches, how fast it answers a fall with recovery and a wall with climbing).

Writes `results.json`, `results.csv` and `torque_speed.npz` (thigh joints' angle, speed, applied and
desired torque, subsampled) into the output folder, all at once at the end (mujica/evaluate/folder.py:
an evaluation there already, or one of another policy, is refused unless forced).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import time

import numpy as np
import torch
from tqdm import tqdm

from mujica import robot
from mujica.config import Config, ConfigError, check_output_dir, nested, param
from mujica.env.config import EnvConfig
from mujica.env.success import fallen
from mujica.evaluate.tasks import (EVAL_LEVELS, FLAT_COMMANDS, TASK, TASKS, TaskConfig, check_tasks, command_script,
                                   flat_command_index, place_robots, task_layout)
from mujica.evaluate.folder import check_out
from mujica.evaluate.switching import ChoiceLog
from mujica.learn.policy import SIM_DT, Policy, load_policy, policy_env_config, policy_fingerprint
from mujica.learn.selector import Selector, check_pairing, load_selector
from mujica.output import staged_set
from mujica.skills import SKILLS, by_name

RESULTS_FORMAT, RESULTS_SCHEMA = "mujica-eval", 1
EVAL_SEED_BASE = 1000  # evaluation seed s runs environment seed 1000 + s: apart from training's seeds
QUICK = {"seeds": 1, "levels": (1, 5, 10), "robots": 32}


@dataclasses.dataclass
class EvalConfig(Config):
    tasks: tuple[str, ...] = param(TASKS)
    levels: tuple[int, ...] = param(EVAL_LEVELS, doc="evaluation levels 1-10 (training levels 2, 4, ..., 20)")
    seeds: int = param(4, ge=1, doc="paper: 4 random seeds (terrain starts, randomization, noise)")
    robots: int = param(64, ge=1, doc="robots (episodes) per task, level and seed")
    backend: str = param("cpu", choices=("cpu", "warp"))
    num_threads: int = param(0, ge=0, doc="physics threads; 0: one per core")
    indicator: str = param("oracle", choices=("oracle", "none", "selector"),
                           doc="oracle: each task's skill indicator; none: zeta = 0 for every robot (policies trained "
                           "without one); selector: the stage-2 selector's choice, every step")
    selector: str = param("", doc="indicator selector: the selector file (selector.pt or a stage-2 checkpoint)")
    sampled: bool = param(False, doc="actions sampled with the trained noise (default: the mean, as deployed)")
    torque_stride: int = param(5, ge=1, doc="policy steps between torque-speed samples of a robot (0.1 s)")
    torque_samples: int = param(100_000, ge=0, doc="torque-speed samples kept per task (a random subset)")
    task: TaskConfig = nested(TaskConfig)

    def validate(self) -> None:
        check_tasks(self.tasks, self.levels)
        if self.indicator == "selector" and not self.selector:
            raise ConfigError("the indicator 'selector' needs a selector file (EvalConfig.selector, --selector)")
        if self.selector and self.indicator != "selector":
            raise ConfigError(f"a selector file chooses the indicator: it cannot be used with the indicator "
                              f"{self.indicator!r}")


def quick(cfg: EvalConfig) -> EvalConfig:
    """The --quick protocol: one seed, levels 1, 5 and 10, 32 robots."""
    return dataclasses.replace(cfg, **QUICK)


def env_config(spec: dict, cfg: EvalConfig, task, num_envs: int, seed: int) -> EnvConfig:
    """The environment a policy was trained for, from its specification; training's randomization."""
    env = policy_env_config(spec, EnvConfig(num_envs=num_envs, seed=EVAL_SEED_BASE + seed, backend=cfg.backend,
                                            num_threads=cfg.num_threads))
    if task.episode_s is not None:
        env = env.override(f"skills.{task.skill}.episode_length_s={task.episode_s(cfg.task)}")
    return env


def episode_steps(spec: dict, cfg: EvalConfig, task) -> int:
    env = env_config(spec, cfg, task, 1, 0)
    return round(env.skills[task.skill].episode_length_s / (env.decimation * SIM_DT))


class _Estimates:
    """Running sums of the estimator's errors on the robots' first episodes, per robot; a head the
    policy does not have (the estimator ablations) stays NaN."""

    PARTS = ("velocity", "collision_logits", "wheel_distance")

    def __init__(self, n: int):
        self.velocity, self.correct, self.wheel = (torch.full((n,), torch.nan) for _ in range(3))
        self.count = torch.zeros(n)

    def add(self, estimate: dict, env, mask: torch.Tensor) -> None:
        m = mask.float()
        errors = {"velocity": lambda e: (e - env.base_lin_vel_b.cpu()).norm(dim=1),
                  "correct": lambda e: ((e > 0) == env.contact.cpu()).float().mean(1),
                  "wheel": lambda e: (e - env.wheel_ground_distance.cpu()).abs().mean(1)}
        for (name, error), part in zip(errors.items(), self.PARTS):
            if part in estimate:
                total = getattr(self, name)
                setattr(self, name, total.nan_to_num(0.0) + error(estimate[part].cpu()) * m)
        self.count += m


def make_task_env(spec: dict, task, cfg: EvalConfig, seed: int):
    """(env, lane of each robot, first observations): cfg.robots robots per level of cfg on the
    task's layout, placed, given the task's skill and command script."""
    from mujica.env import MujicaEnv

    levels = task.levels(cfg.levels)
    n = cfg.robots * len(levels)
    layout = task_layout(task, levels, cfg.task)
    env = MujicaEnv(env_config(spec, cfg, task, n, seed), layout=layout)
    generator = torch.Generator().manual_seed(EVAL_SEED_BASE + seed)
    starts = place_robots(task, levels, cfg.robots, layout, cfg.task, generator)
    env.set_starts(starts["xy"], starts["yaw"], starts["platform_height"])
    env.assign_skills(torch.full((n,), SKILLS.index(task.skill)))
    env.command_script = command_script(task, cfg.task, cfg.robots, len(levels))
    return env, starts["lane"], env.restart()


def run_task(policy_path: str, spec: dict, task, cfg: EvalConfig, seed: int, progress=None) -> dict:
    """One task at every level of cfg for one seed: per-robot records, estimator sums, torque samples,
    and with the selector choosing zeta, its choices' `Switching` (robots' first episodes, motors on)."""
    env, lane, obs = make_task_env(spec, task, cfg, seed)
    n = env.num_envs
    policy = load_policy(policy_path, num_envs=n, device=str(env.device), sampled=cfg.sampled, seed=seed)
    zeta = 0.0 if cfg.indicator == "none" else None
    selector = load_selector(cfg.selector, num_envs=n, device=str(env.device)) if cfg.indicator == "selector" else None
    choices = ChoiceLog()
    recorded = torch.zeros(n, dtype=torch.bool)
    records: dict[str, torch.Tensor] = {}
    estimates = _Estimates(n) if policy.estimator is not None else None
    samples = {k: [] for k in ("q", "qd", "tau", "desired")}
    thighs = list(robot.THIGH_IDS)
    lane_on_device = lane.to(env.device)
    left_lane = torch.zeros(n, dtype=torch.bool, device=env.device)  # left its lane sideways in its first episode
    for t in range(env.max_episode_length):
        first = (~recorded).to(env.device)
        left_lane |= first & env.terrain.off_lane(lane_on_device, env.base_pos[:, :2])
        motors_on = first & (env.episode_length_buf >= env.passive_steps)  # this step's, for the state obs came from
        if selector is not None:
            skill = selector(obs)
            zeta = selector.indicator(skill)
            choices.add(skill, motors_on, fallen(env), motors_on if task.climbing_command else None)
        actions = policy(obs, skill_indicator=zeta)
        if estimates is not None:
            estimates.add(policy.last_estimate, env, motors_on.cpu())
        obs, _, _, extras = env.step(actions)
        policy.reset(extras["terminal_ids"])
        if selector is not None:
            selector.reset(extras["terminal_ids"])
        if t % cfg.torque_stride == 0:
            keep = first & ~env.passive
            keep[extras["terminal_ids"]] = False  # respawned: their state is the next episode's
            keep = keep.cpu()
            q, qd = (x.cpu()[keep][:, thighs] for x in env.sim.actuator_state)
            for key, value in (("q", q), ("qd", qd), ("tau", env.applied_torque.cpu()[keep][:, thighs]),
                               ("desired", env.desired_torque.cpu()[keep][:, thighs])):
                samples[key].append(value)
        episodes = extras["episodes"]
        ids = episodes["env_ids"].cpu()
        new = ~recorded[ids]
        for key, value in _off_lane_counted(episodes, left_lane[episodes["env_ids"]]).items():
            if key != "env_ids":
                records.setdefault(key, torch.zeros(n, dtype=value.dtype))[ids[new]] = value.cpu()[new]
        recorded[ids] = True
        if progress is not None:
            progress.update(1)
        if bool(recorded.all()):
            break
    if not bool(recorded.all()):
        raise RuntimeError(f"{task.name}: {int((~recorded).sum())} robots did not end their episode")
    return {"records": records, "lane": lane, "estimates": estimates,
            "samples": {k: torch.cat(v).numpy() if v else np.zeros((0, 4), np.float32) for k, v in samples.items()},
            "diverged_total": env.sim.diverged_total,
            "switching": choices.measure(env.dt) if selector is not None else None}


def _off_lane_counted(episodes: dict, left_lane: torch.Tensor) -> dict:
    """The ended episodes' records with `off_lane`, the robots that left their lane sideways. Success
    stays the paper's (velocity tracking: a 2 m drift in 20 s is 0.1 m/s of error, within the
    tolerance), so `off_lane` is reported beside it; a robot that drove off the layout's edge into free
    fall (ended by the runaway bound) did not diverge: it left the course."""
    return {**episodes, "diverged": episodes["diverged"] & ~left_lane, "off_lane": left_lane}


def _mean(values: torch.Tensor) -> float | None:
    values = values[torch.isfinite(values)]
    return round(float(values.mean()), 6) if len(values) else None


def summarize_cells(task: str, levels: list[int], runs: list[dict]) -> list[dict]:
    """One cell per level from the seeds' runs of a task."""
    cells = []
    for k, level in enumerate(levels):
        per_seed = []
        pooled = {}
        est = {"velocity": 0.0, "correct": 0.0, "wheel": 0.0, "count": 0.0}
        for run in runs:
            mine = run["lane"] == k
            rec = {key: value[mine] for key, value in run["records"].items()}
            per_seed.append(float(rec["success"].float().mean()))
            for key, value in rec.items():
                pooled.setdefault(key, []).append(value)
            if run["estimates"] is not None:
                e = run["estimates"]
                for name in ("velocity", "correct", "wheel", "count"):
                    est[name] += float(getattr(e, name)[mine].sum())
        pooled = {key: torch.cat(v) for key, v in pooled.items()}
        moving = by_name(TASK[task].skill).goal is None  # the velocity tracking rule: its error is reported
        cells.append({
            "task": task, "level": level,
            "success": round(float(np.mean(per_seed)), 6),
            "success_std": round(float(np.std(per_seed, ddof=1)) if len(per_seed) > 1 else 0.0, 6),
            "success_per_seed": [round(s, 6) for s in per_seed],
            "fall_rate": round(float(pooled["fall"].float().mean()), 6),
            "off_lane_rate": round(float(pooled["off_lane"].float().mean()), 6),
            "violation_rate": round(float(pooled["violation_rate"].mean()), 7),
            "tracking_error": _mean(pooled["tracking_error"]) if moving else None,
            "estimator": None if est["count"] == 0 else {
                key: None if math.isnan(est[name]) else round(est[name] / est["count"], 6)
                for key, name in (("velocity_error", "velocity"), ("collision_accuracy", "correct"),
                                  ("wheel_distance_error", "wheel"))},
            "episodes": int(len(pooled["success"])),
            "diverged": int(pooled["diverged"].sum()),
        })
        if task == "flat_tracking":  # robot r of a level has command r % len(FLAT_COMMANDS), every seed alike
            robots = [int((run["lane"] == k).sum()) for run in runs]
            command = torch.cat([flat_command_index(r, 1) for r in robots])
            cells[-1]["commands"] = flat_tracking_summary(pooled, command)
            cells[-1]["stand_drift"] = cells[-1]["commands"][0]["tracking_error"]
    return cells


def flat_tracking_summary(records: dict, command: torch.Tensor) -> list[dict]:
    """Per command of FLAT_COMMANDS: its robots' success, falls, planar and yaw-rate errors."""
    out = []
    for k, (name, cmd) in enumerate(FLAT_COMMANDS):
        mine = command == k
        out.append({"name": name, "command": list(cmd), "episodes": int(mine.sum()),
                    "success": round(float(records["success"][mine].float().mean()), 6) if mine.any() else None,
                    "fall_rate": round(float(records["fall"][mine].float().mean()), 6) if mine.any() else None,
                    "tracking_error": _mean(records["tracking_error"][mine]),
                    "yaw_error": _mean(records["yaw_error"][mine])})
    return out


def check_inputs(policy_path: str, out_dir: str, cfg: EvalConfig, piece: str = "results",
                 force: bool = False) -> tuple[Policy, Selector | None, list[str]]:
    """Everything that can be wrong, before any work: the policy file, the tasks, the folder (an
    evaluation there already, or another policy's: refused unless `force`), and the selector's file and
    its pairing with the policy. Returns the policy, the selector and the entries of the folder the
    evaluation will replace."""
    check_tasks(cfg.tasks, cfg.levels)
    check_output_dir(out_dir, "--out")
    policy = load_policy(policy_path)
    replace = check_out(out_dir, piece, policy_record(policy_path, policy), force)
    return policy, check_selector(cfg.selector, policy, policy_path) if cfg.selector else None, replace


def check_selector(selector_path: str, policy: Policy, policy_path: str) -> Selector:
    """The selector file, read, and refused when trained over another stage-1 policy than this one."""
    selector = load_selector(selector_path)
    check_pairing(selector, policy, policy_path)
    return selector


def selector_record(path: str, selector: Selector) -> dict:
    """What an evaluation file says of its selector: path, training budget, the stage-1 policy it was trained over."""
    return {"path": os.path.abspath(path), "budget": selector.budget, "history": selector.spec["history"],
            "trained_over": selector.spec["policy"]["path"]}


def evaluate_policy(policy_path: str, out_dir: str, cfg: EvalConfig | None = None, label: str | None = None,
                    quiet: bool = False, force: bool = False) -> dict:
    """Run the protocol; write results.json, results.csv and torque_speed.npz into out_dir, together at
    the end (nothing, not even the folder, when it is stopped). An evaluation there already, or one of
    another policy, is refused before any work unless `force` (then replaced)."""
    from mujica.evaluate.torque_speed import summarize

    cfg = cfg or EvalConfig()
    policy, selector, replace = check_inputs(policy_path, out_dir, cfg, "results", force)
    spec = policy.spec
    tasks = [TASK[name] for name in cfg.tasks]
    total = sum(episode_steps(spec, cfg, task) for task in tasks) * cfg.seeds
    start = time.perf_counter()
    cells, arrays = [], {}
    rng = np.random.default_rng(0)
    diverged = 0
    switching = {}
    with tqdm(total=total, desc="eval", unit="step", disable=quiet, dynamic_ncols=True) as progress:
        for task in tasks:
            runs = []
            levels = task.levels(cfg.levels)  # flat tracking has one
            task_cfg = dataclasses.replace(cfg, levels=tuple(levels))
            for seed in range(cfg.seeds):
                progress.set_postfix_str(f"{task.name} seed {seed}")
                runs.append(run_task(policy_path, spec, task, task_cfg, seed, progress))
                diverged += runs[-1]["diverged_total"]
            cells += summarize_cells(task.name, levels, runs)
            if selector is not None:  # pooled over seeds and levels
                switching[task.name] = sum((r["switching"] for r in runs[1:]), runs[0]["switching"]).summary()
            pooled = {k: np.concatenate([r["samples"][k] for r in runs]) for k in ("q", "qd", "tau", "desired")}
            count = len(pooled["q"])
            keep = np.sort(rng.choice(count, size=min(count, cfg.torque_samples), replace=False))
            for key, value in pooled.items():
                arrays[f"{task.name}/{key}"] = value[keep].astype(np.float32)
    with staged_set(out_dir, replace, last=("results.json",)) as stage:  # the folder's set, whole or not at all
        npz = os.path.join(stage, "torque_speed.npz")
        np.savez_compressed(npz, **arrays)
        results = {
            "format": RESULTS_FORMAT, "schema": RESULTS_SCHEMA,
            "policy": policy_record(policy_path, policy, label),
            "protocol": {"tasks": list(cfg.tasks), "levels": list(cfg.levels), "seeds": list(range(cfg.seeds)),
                         "robots": cfg.robots, "backend": cfg.backend, "indicator": cfg.indicator, "sampled": cfg.sampled,
                         "quick": (cfg.seeds, tuple(cfg.levels), cfg.robots) == (QUICK["seeds"], QUICK["levels"], QUICK["robots"]),
                         "config": cfg.to_dict()},
            "time_s": round(time.perf_counter() - start, 1),
            "diverged": diverged,
            "cells": cells,
            "torque_speed": {"file": "torque_speed.npz", "share_outside": summarize(npz)},
            "selector": None if selector is None else {**selector_record(cfg.selector, selector), "tasks": switching},
        }
        with open(os.path.join(stage, "results.json"), "w") as f:
            f.write(json.dumps(results, indent=1))
        _write_csv(os.path.join(stage, "results.csv"), cells)
    return results


def policy_record(path: str, policy: Policy, label: str | None = None) -> dict:
    """What an evaluation file says of its policy: path, label, algorithm, the fingerprint of its
    networks (what tells two policies apart, whatever their paths), training budget."""
    return {"path": os.path.abspath(path), "label": label or _label(path), "algo": policy.spec.get("algo"),
            "fingerprint": policy_fingerprint(policy), "budget": policy.budget}


def _label(path: str) -> str:
    """A policy's name in reports: its run folder, or the file's name."""
    folder, name = os.path.split(os.path.abspath(path))
    return os.path.basename(folder) if name in ("policy.pt",) or name.startswith("model_") else os.path.splitext(name)[0]


CSV_FIELDS = ("task", "level", "success", "success_std", "fall_rate", "off_lane_rate", "violation_rate", "tracking_error",
              "velocity_error", "collision_accuracy", "wheel_distance_error", "episodes", "diverged")


def _write_csv(path: str, cells: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        writer.writeheader()
        for cell in cells:
            row = {k: cell.get(k) for k in CSV_FIELDS}
            row.update(cell["estimator"] or {})
            writer.writerow({k: ("" if v is None or (isinstance(v, float) and math.isnan(v)) else v)
                             for k, v in row.items() if k in CSV_FIELDS})
