"""`mujica curves`: learning curves by the paper's protocol. Every checkpoint of a run is scored on
evaluation tasks with the mean action (as deployed, unlike training's logged success, which uses
sampled actions: a stand within 0.5 rad and 0.5 rad/s is out of reach with the exploration noise),
and plotted against environment steps beside chosen training scalars.

A stage-2 run's checkpoints are scored the same way with the selector choosing the indicator over
its frozen stage-1 policy, and with the selector's fall response (the share of falls answered by
"recover" within 0.5 s, mujica/evaluate/switching.py) beside each task's success. `sequential`
episodes score each checkpoint on the sequential course too (Table III's stage-wise success, with
the oracle indicator for a stage-1 run, the selector's choice for a stage-2 one): what stage 2 is for.

Runs given as `label=folder` share a curve when their labels match (seeds): the line is their mean,
the band their range. Scalar tags may hold `*`: the mean over the matching tags (one per terrain, say).
"""

from __future__ import annotations

import csv
import dataclasses
import fnmatch
import json
import os
import sys

import numpy as np

from mujica.config import ConfigError
from mujica.evaluate.sequential import STAGES
from mujica.learn.checkpoint import CheckpointError, checkpoint_files
from mujica.output import atomic_file

SEQUENTIAL = "sequential"  # the course's scores among a checkpoint's tasks


def read_scalars(log_dir: str) -> dict[str, tuple[list[int], list[float]]]:
    """Every TensorBoard scalar of a run, tags without a leading '/': {tag: (iterations, values)}."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(log_dir, size_guidance={"scalars": 0})
    acc.Reload()
    out = {}
    for tag in acc.Tags()["scalars"]:
        events = acc.Scalars(tag)
        out[tag.lstrip("/")] = ([e.step for e in events], [e.value for e in events])
    return out


def scalar(scalars: dict, pattern: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(iterations, values) of a tag, or the mean over the tags matching a `*` pattern (over the
    iterations all of them logged); None when nothing matches."""
    tags = sorted(t for t in scalars if fnmatch.fnmatchcase(t, pattern))
    if not tags:
        return None
    common = sorted(set.intersection(*(set(scalars[t][0]) for t in tags)))
    values = [dict(zip(*scalars[t])) for t in tags]
    return np.array(common), np.array([np.mean([v[i] for v in values]) for i in common])


def parse_runs(items: list[str]) -> dict[str, list[str]]:
    """{label: [run folders]} from `label=folder` or bare folders (labelled by their name)."""
    runs: dict[str, list[str]] = {}
    for item in items:
        label, _, folder = item.rpartition("=") if "=" in item else (os.path.basename(item.rstrip("/")), "", item)
        if not os.path.isdir(folder):
            raise ConfigError(f"no run folder '{folder}'")
        if not checkpoint_files(folder):
            raise ConfigError(f"run folder '{folder}' holds no checkpoint (model_<N>.pt)")
        runs.setdefault(label, []).append(folder)
    return runs


def checkpoints(folder: str, every: int = 1, until: int | None = None) -> list[tuple[int, str]]:
    """(iteration, path) of a run's checkpoints up to iteration `until`, oldest first, every
    `every`-th one and the last."""
    found = [c for c in checkpoint_files(folder) if until is None or c[0] <= until]
    return [c for k, c in enumerate(found) if k % every == 0 or k == len(found) - 1]


def smoothed(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over `window` points (fewer at the start): noisy training scalars made readable."""
    if window <= 1 or len(values) == 0:
        return values
    sums = np.cumsum(np.insert(np.asarray(values, dtype=float), 0, 0.0))
    counts = np.minimum(np.arange(1, len(values) + 1), window)
    return (sums[1:] - sums[np.arange(1, len(values) + 1) - counts]) / counts


def score_checkpoint(path: str, tasks: list[str], levels: list[int], robots: int, seed: int = 0,
                     sequential: int = 0) -> dict:
    """{task: {"success": [per level], "violation_rate": [...], "fall_rate": [...]}} and the budget, on
    evaluation seed `seed`; a stage-2 checkpoint's tasks also hold "fall_response" (its share within
    0.5 s, all levels pooled). `sequential` > 0: also {"sequential": {"success": [per stage],
    "fall_response": ...}} from that many course episodes (course seed `seed`)."""
    from mujica.evaluate.run import EvalConfig, run_task, summarize_cells
    from mujica.evaluate.tasks import TASK
    from mujica.learn.checkpoint import SELECTOR_ALGO, load_checkpoint
    from mujica.learn.policy import load_policy

    state, header = load_checkpoint(path)
    cfg = EvalConfig(**({"tasks": tuple(tasks)} if tasks else {}), levels=tuple(levels), seeds=1, robots=robots,
                     num_threads=1)
    policy_path = path
    if header["algo"] == SELECTOR_ALGO:  # the selector chooses zeta for the stage-1 policy it was trained over
        policy_path = state["spec"]["policy"]["path"]
        cfg = dataclasses.replace(cfg, indicator="selector", selector=path)
    policy = load_policy(policy_path)
    out = {"steps": header["budget"].get("env_steps"), "wall_s": header["budget"].get("wall_s")}
    for name in tasks:
        run = run_task(policy_path, policy.spec, TASK[name], cfg, seed=seed)
        cells = summarize_cells(name, levels, [run])
        out[name] = {k: [c[k] for c in cells] for k in ("success", "violation_rate", "fall_rate")}
        if run.get("switching") is not None:
            out[name]["fall_response"] = run["switching"].summary()["fall_response"]["share_within"]
    if sequential:
        import tempfile

        from mujica.evaluate.sequential import run_sequential

        with tempfile.TemporaryDirectory() as tmp:
            course = run_sequential(policy_path, tmp, episodes=sequential, indicator=cfg.indicator, cfg=cfg,
                                    seed=seed, quiet=True, selector=cfg.selector or None)
        chooser = course["selector"]
        out[SEQUENTIAL] = {"success": course["stage_success"], "failures": course["failures"],
                           "fall_response": chooser["fall_response"]["share_within"] if chooser else None}
    return out


def learning_curves(runs: dict[str, list[str]], tasks: list[str], levels: list[int], robots: int,
                    tags: list[str], out: str, every: int = 1, until: int | None = None, smooth: int = 1,
                    seed: int = 0, sequential: int = 0) -> dict:
    """Score every checkpoint (none without tasks) on evaluation seed `seed`, plot success per task
    (one panel per task and level) and the tags (trailing mean over `smooth` iterations) against
    environment steps, up to iteration `until`; writes `out` (.png), and beside it .json and .csv with
    the numbers, those two after every checkpoint scored (a stop keeps what was scored). A checkpoint
    that cannot be read is skipped with a warning (`skipped`). A tag no run logged is refused before any
    work. A checkpoint chosen by these scores is then evaluated on other seeds: `mujica eval --seeds N`
    uses 0..N-1, so choosing on seed 0 would choose on the report's own episodes."""
    from tqdm import tqdm

    curves = {"tasks": tasks, "levels": levels, "robots": robots, "scores": [], "skipped": [],
              "tags": tag_series(runs, tags, until, smooth), "labels": list(runs), "until": until, "smooth": smooth,
              "seed": seed, "sequential": sequential}
    stem = os.path.splitext(out)[0]
    todo = [(label, folder, it, path) for label, folders in runs.items() for folder in folders
            for it, path in (checkpoints(folder, every, until) if tasks or sequential else [])]
    try:
        for label, folder, it, path in tqdm(todo, desc="checkpoints", unit="ckpt"):
            try:
                score = score_checkpoint(path, tasks, levels, robots, seed, sequential)
            except CheckpointError as err:  # one bad file does not cost the others' scores
                tqdm.write(f"mujica curves: skipped iteration {it} of {folder}: {err}", file=sys.stderr)
                curves["skipped"].append({"label": label, "run": folder, "iteration": it, "why": str(err)})
                continue
            curves["scores"].append({"label": label, "run": folder, "iteration": it, **score})
            _write_numbers(curves, stem)
    except KeyboardInterrupt as err:
        if curves["scores"]:
            err.add_note(f"the scores of {len(curves['scores'])} checkpoints are in {stem}.json and {stem}.csv; "
                         f"no plot was written")
        raise
    _plot(curves, out)
    _write_numbers(curves, stem)
    return curves


def tag_series(runs: dict[str, list[str]], tags: list[str], until: int | None, smooth: int) -> dict:
    """{tag: [{label, run, steps, values}]} of every run that logged it; a tag none logged is refused."""
    series: dict[str, list] = {}
    logged: set[str] = set()
    for label, folders in runs.items():
        for folder in folders if tags else []:
            scalars = read_scalars(folder)
            logged |= set(scalars)
            steps = steps_per_iteration(folder)
            for tag in tags:
                found = scalar(scalars, tag)
                if found is not None:
                    keep = found[0] <= until if until is not None else np.ones(len(found[0]), dtype=bool)
                    series.setdefault(tag, []).append(
                        {"label": label, "run": folder, "steps": ((found[0][keep] + 1) * steps).tolist(),
                         "values": smoothed(found[1][keep], smooth).tolist()})
    missing = [t for t in tags if t not in series]
    if missing:
        known = sorted(logged)
        raise ConfigError(f"--tags {missing[0]!r}: no run logged it (they log e.g. {', '.join(known[:4])}"
                          f"{', ...' if len(known) > 4 else ''})")
    return series


def _write_numbers(curves: dict, stem: str) -> None:
    """The scores (and tags) as .json and as .csv rows, each file replaced whole."""
    tasks, sequential = curves["tasks"], curves["sequential"]
    with atomic_file(f"{stem}.json") as tmp, open(tmp, "w") as f:
        json.dump(curves, f, indent=1)
    with atomic_file(f"{stem}.csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["label", "run", "iteration", "env_steps", "task", "level", "success", "violation_rate", "fall_rate",
                    "fall_response"])
        for s in curves["scores"]:
            for task in tasks:
                for k, level in enumerate(curves["levels"]):
                    w.writerow([s["label"], s["run"], s["iteration"], s["steps"], task, level, s[task]["success"][k],
                                s[task]["violation_rate"][k], s[task]["fall_rate"][k], s[task].get("fall_response")])
            if sequential:  # one row per course stage, its stage-wise success
                for k, stage in enumerate(STAGES):
                    w.writerow([s["label"], s["run"], s["iteration"], s["steps"], SEQUENTIAL, stage,
                                s[SEQUENTIAL]["success"][k], "", "", s[SEQUENTIAL]["fall_response"]])


def steps_per_iteration(run_dir: str) -> int:
    """Environment steps per iteration of a run, from the config.json `mujica train` wrote there (a
    stage-2 run's choices each hold `decision_steps` policy steps)."""
    with open(os.path.join(run_dir, "config.json")) as f:
        cfg = json.load(f)
    return cfg["env"]["num_envs"] * cfg["num_steps_per_env"] * cfg.get("decision_steps", 1)


def _band(ax, series: list[tuple[np.ndarray, np.ndarray]], label: str, colour: str) -> None:
    """Mean over runs on the first run's x (the runs of one label share their checkpoint steps)."""
    n = min(len(x) for x, _ in series)
    x = series[0][0][:n]
    y = np.array([v[:n] for _, v in series], dtype=float)
    ax.plot(x, y.mean(0), color=colour, label=f"{label} ({len(series)} run{'s' if len(series) > 1 else ''})")
    if len(series) > 1:
        ax.fill_between(x, y.min(0), y.max(0), color=colour, alpha=0.25)


def _plot(curves: dict, out: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scored = list(curves["tasks"]) + ([SEQUENTIAL] if curves.get("sequential") else [])
    panels = [(t, k) for t in curves["tasks"] for k in range(len(curves["levels"]))]
    panels += [(SEQUENTIAL, k) for k in range(len(STAGES)) if curves.get("sequential")]
    panels += [(t, "fall_response") for t in scored
               if any(s[t].get("fall_response") is not None for s in curves["scores"])]
    panels += list(curves["tags"])
    cols = min(3, len(panels))
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.6 * rows), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    labels = curves["labels"]
    for ax, panel in zip(axes.flat, panels):
        for label, colour in zip(labels, colours):
            if isinstance(panel, tuple):
                task, k = panel
                value = ((lambda s: s[task].get("fall_response")) if k == "fall_response"
                         else (lambda s: s[task]["success"][k]))
                by_run: dict[str, list] = {}
                for s in curves["scores"]:
                    if s["label"] == label and value(s) is not None:
                        by_run.setdefault(s["run"], []).append((s["steps"], value(s)))
                series = [(np.array([p[0] for p in v]), np.array([p[1] for p in v])) for v in by_run.values()]
                ax.set_title(f"{task}: falls answered by 'recover' within 0.5 s" if k == "fall_response"
                             else f"course stage {k + 1} ({STAGES[k]}): stage-wise success, {curves['sequential']} "
                                  f"episodes" if task == SEQUENTIAL
                             else f"{task}, level {curves['levels'][k]}: success (mean action)", fontsize=9)
                ax.set_ylim(-0.03, 1.03)
            else:
                series = [(np.array(r["steps"]), np.array(r["values"])) for r in curves["tags"][panel]
                          if r["label"] == label]
                ax.set_title(panel if curves.get("smooth", 1) <= 1 else f"{panel} (mean of {curves['smooth']} iterations)",
                             fontsize=9)
            if series:
                _band(ax, series, label, colour)
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    fig.tight_layout()
    tmp = f"{out}.tmp.png"
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, out)
