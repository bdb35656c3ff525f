"""One Markdown report comparing evaluated policies: the paper's Fig. 6, Fig. 5 and Table III.

`write_report(eval_dirs, out_dir)` reads the folders `mujica eval` wrote (results.json, optional
sequential.json and torque_speed.npz; or a sequential.json alone, from `mujica eval --sequential`),
checks them all before writing anything, then writes report.md with its figures
(success_vs_level.png, torque_speed_<label>.png) into out_dir. Table III has one row per
sequential.json, named by its indicator mode (oracle, the skill selector, a fixed skill, none); the
selector's switching and its responses to falls and walls get a table of their own.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re

import numpy as np

from mujica.config import ConfigError, check_output_dir
from mujica.evaluate import torque_speed
from mujica.evaluate.folder import same_policy
from mujica.output import staged_set
from mujica.skills import SKILLS

FORMAT, SCHEMA = "mujica-eval", 1
LEVELS = range(1, 11)
# Table III's columns, by sequential.json stage name
STAGE_HEADERS = {"stair_recovery": "Stair Recovery", "stair_climbing": "Stair Climbing",
                 "platform_climbing": "High Platform Climbing"}
DASH = "—"
# Table III's row names, by sequential.json indicator
MODES = {"oracle": "oracle indicator", "selector": "with skill selector (ours)", "none": "w/o indicator"}

MEANING = """\
**What each number means.** *Success*: share of episodes that succeed at the task, as defined in
`mujica/env/success.py`, mean ± standard deviation over the evaluation seeds. *Fall rate*: share
of episodes ended by a base collision. *Left lane*: share of episodes in which the robot left its
lane sideways (success stays the paper's velocity tracking, which a slow drift can meet; one that
drives off the layout's edge is not counted as a diverged simulation). *Violation rate*: share of joint-steps at the DC-motor limit
(the PD torque at or beyond the torque-speed envelope). *Tracking error*: mean speed error after
the first second of an episode, m/s. Fall, violation and tracking columns are means over the
evaluation levels. *Outside envelope*: share of thigh-joint samples whose torque lies outside the
DC-motor envelope at that sample's speed (1e-3 N·m tolerance for float32 rounding)."""


@dataclasses.dataclass
class Evaluation:
    """One evaluation folder, read and checked."""

    folder: str
    results: dict | None  # None: a sequential.json alone
    sequential: dict | None
    npz: str | None
    shares: dict | None  # torque_speed.summarize of the npz, or results.json's copy
    label: str = ""
    slug: str = ""  # label made safe for a file name


def _read_json(path: str, folder: str) -> dict:
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, ValueError) as e:
        raise ConfigError(f"{folder}: cannot read {os.path.basename(path)} ({e})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{folder}: {os.path.basename(path)} is not a JSON object")
    return data


def _load(folder: str) -> list[Evaluation]:
    """The folder's evaluation; two when its sequential.json is of another policy than its results.json
    (each row is then credited to the policy its own file names)."""
    path, seq_path = os.path.join(folder, "results.json"), os.path.join(folder, "sequential.json")
    if not os.path.isfile(path):
        if not os.path.isfile(seq_path):
            raise ConfigError(f"{folder}: no results.json or sequential.json (not a `mujica eval` folder)")
        return [Evaluation(folder, None, _load_sequential(seq_path, folder), None, None)]
    results = _read_json(path, folder)
    if results.get("format") != FORMAT or results.get("schema") != SCHEMA:
        raise ConfigError(f"{folder}: results.json is format {results.get('format')!r} schema "
                          f"{results.get('schema')!r}, expected {FORMAT!r} schema {SCHEMA}")
    cells = results.get("cells")
    if not isinstance(cells, list) or not all(isinstance(c, dict) and {"task", "level", "success"} <= c.keys()
                                              for c in cells):
        raise ConfigError(f"{folder}: results.json cells must be a list of {{task, level, success, ...}}")
    sequential = _load_sequential(seq_path, folder) if os.path.isfile(seq_path) else None
    ts = results.get("torque_speed") or {}
    npz = os.path.join(folder, ts.get("file") or "torque_speed.npz")
    if os.path.isfile(npz):
        shares = torque_speed.summarize(npz)  # recomputed: the samples are the ground truth
    else:
        npz, shares = None, ts.get("share_outside") or None
    if sequential is not None and not same_policy(results.get("policy"), sequential.get("policy")):
        return [Evaluation(folder, results, None, npz, shares), Evaluation(folder, None, sequential, None, None)]
    return [Evaluation(folder, results, sequential, npz, shares)]


def _load_sequential(path: str, folder: str) -> dict:
    sequential = _read_json(path, folder)
    if not isinstance(sequential.get("stage_success"), list):
        raise ConfigError(f"{folder}: sequential.json lacks its stage_success list")
    return sequential


def _label(ev: Evaluation) -> str:
    label = ((ev.results if ev.results is not None else ev.sequential).get("policy") or {}).get("label")
    return str(label) if label else os.path.basename(os.path.normpath(ev.folder))


def _unique(names: list[str], suffix: str = " ({})") -> list[str]:
    """Append a counter (" (2)", " (3)", ...) to repeats, so every policy keeps its own line and file."""
    seen: set[str] = set()
    out = []
    for name in names:
        base, k = name, 1
        while name in seen:
            k += 1
            name = base + suffix.format(k)
        seen.add(name)
        out.append(name)
    return out


def _assign_labels(evals: list[Evaluation]) -> None:
    """Evaluated policies get distinct labels (their own lines, figures and files); a sequential.json
    alone keeps its policy's label unless that policy already has a Table III row in its mode: the
    same policy under other indicators is the point of the table."""
    scored = [ev for ev in evals if ev.results is not None]
    for ev, label in zip(scored, _unique([_label(ev) for ev in scored])):
        ev.label = label
    rows = {(ev.label, ev.sequential.get("indicator")) for ev in scored if ev.sequential}
    for ev in evals:
        if ev.results is None:
            base, mode, k = _label(ev), ev.sequential.get("indicator"), 1
            ev.label = base
            while (ev.label, mode) in rows:
                k += 1
                ev.label = f"{base} ({k})"
            rows.add((ev.label, mode))
    # file names from labels: distinct labels can still sanitize to the same slug
    slugs = [re.sub(r"[^A-Za-z0-9._-]+", "_", ev.label).strip("_") or "policy" for ev in scored]
    for ev, slug in zip(scored, _unique(slugs, suffix="_{}")):
        ev.slug = slug


# ---------------------------------------------------------------- formatting


def _md(value) -> str:
    """A table cell: pipes escaped, newlines flattened."""
    return str(value).replace("|", "\\|").replace("\n", " ")


def _table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(_md(h) for h in header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_md(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _num(x, fmt: str = ".3f") -> str:
    return DASH if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)


def _pct(x) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return DASH
    text = f"{100 * x:.1f}"
    return (text[:-2] if text.endswith(".0") else text) + "%"


def _levels(levels) -> str:
    levels = sorted(levels or [])
    if levels and levels == list(range(levels[0], levels[-1] + 1)) and len(levels) > 2:
        return f"{levels[0]}–{levels[-1]}"
    return ", ".join(map(str, levels)) or DASH


def _mean(values) -> float | None:
    values = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    return float(np.mean(values)) if values else None


def _cells(ev: Evaluation, task: str) -> list[dict]:
    return sorted((c for c in ev.results["cells"] if c["task"] == task), key=lambda c: c["level"])


def _tasks(evals: list[Evaluation]) -> list[str]:
    return torque_speed.task_order(c["task"] for ev in evals for c in ev.results["cells"])


# ---------------------------------------------------------------- figures


def plot_success(evals: list[Evaluation], out_png: str) -> str:
    """Fig. 6 style: one panel per task, success vs evaluation level, a line and ± std band per policy."""
    return _plot_lines(_tasks(evals), {ev.label: {t: _cells(ev, t) for t in _tasks(evals)} for ev in evals}, out_png)


def _plot_lines(tasks: list[str], lines: dict[str, dict[str, list[dict]]], out_png: str) -> str:
    """One panel per task; per label a line through its cells' success and a band of ± their success_std."""
    import matplotlib
    matplotlib.use("Agg")  # files only: no display on training machines
    import matplotlib.pyplot as plt

    tasks = tasks or ["(no tasks)"]
    fig, axes = plt.subplots(1, len(tasks), figsize=(3.4 * len(tasks), 3.2), squeeze=False, sharey=True)
    for ax, task in zip(axes[0], tasks):
        for i, (label, by_task) in enumerate(lines.items()):
            cells = by_task.get(task) or []
            if not cells:
                continue
            x = np.array([c["level"] for c in cells])
            y = np.array([c["success"] for c in cells], dtype=float)
            std = np.array([c.get("success_std") or 0.0 for c in cells], dtype=float)
            colour = f"C{i % 10}"
            ax.plot(x, y, marker="o", ms=3, color=colour, label=label)
            ax.fill_between(x, np.clip(y - std, 0, 1), np.clip(y + std, 0, 1), color=colour, alpha=0.2, lw=0)
        ax.set_title(task.replace("_", " "), fontsize=10)
        ax.set_xticks(list(LEVELS))
        ax.set_xlim(0.5, 10.5)
        ax.set_ylim(-0.02, 1.02)
        ax.set_xlabel("evaluation level")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("success rate")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    for ax in axes[0, 1:]:  # a policy may lack the first task: collect every label once
        for h, l in zip(*ax.get_legend_handles_labels()):
            if l not in labels:
                handles.append(h)
                labels.append(l)
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 6) or 1, frameon=False)
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


# ---------------------------------------------------------------- report sections


def _machine(m) -> str:
    """A checkpoint budget's machine (mujica/learn/checkpoint.py): cores and GPU in a few words."""
    if not isinstance(m, dict):
        return DASH if m is None else str(m)
    return f"{m.get('cores', '?')} cores" + (f", {m['gpu']}" if m.get("gpu") else ", no GPU")


def _policy_section(evals: list[Evaluation]) -> str:
    rows = []
    for ev in evals:
        p = ev.results.get("policy") or {}
        b = p.get("budget") or {}
        steps = b.get("env_steps")
        wall = b.get("wall_s")
        rows.append([ev.label, p.get("algo", DASH), f"`{p['path']}`" if p.get("path") else DASH,
                     f"{int(steps):,}" if steps is not None else DASH,
                     f"{wall / 60:.1f} min" if wall is not None else DASH,
                     _machine(b.get("machine")), (b.get("code_revision") or DASH)[:10]])
    header = ["Policy", "Algo", "Checkpoint", "Env steps", "Wall time", "Machine", "Revision"]
    return "## Policies\n\n" + _table(header, rows)


def _protocol_section(evals: list[Evaluation]) -> str:
    rows = []
    for ev in evals:
        p = ev.results.get("protocol") or {}
        t = ev.results.get("time_s")
        quick = p.get("quick")
        rows.append([ev.label, ", ".join(p.get("tasks") or []) or DASH, _levels(p.get("levels")),
                     ", ".join(map(str, p.get("seeds") or [])) or DASH, p.get("robots", DASH),
                     p.get("backend", DASH), p.get("indicator", DASH),
                     DASH if quick is None else ("yes" if quick else "no"),
                     f"{t / 60:.1f} min" if t is not None else DASH])
    header = ["Policy", "Tasks", "Levels", "Seeds", "Robots", "Backend", "Indicator", "Quick", "Eval time"]
    return "## Evaluation protocol\n\n" + _table(header, rows)


def _success_section(evals: list[Evaluation]) -> str:
    parts = ["## Success rate vs. evaluation level (Fig. 6)",
             "![Success rate per task and evaluation level, mean ± std over seeds](success_vs_level.png)"]
    for task in _tasks(evals):
        by_policy = [{c["level"]: c for c in _cells(ev, task)} for ev in evals]
        levels = sorted({lvl for cells in by_policy for lvl in cells})
        rows = []
        for lvl in levels:
            row = [lvl]
            for cells in by_policy:
                c = cells.get(lvl)
                row.append(DASH if c is None else f"{c['success']:.2f} ± {c.get('success_std') or 0.0:.2f}")
            rows.append(row)
        parts += [f"### {task}", _table(["Level"] + [ev.label for ev in evals], rows)]
    return "\n\n".join(parts)


# `mujica bench methods` labels each training seed's evaluation "<method> seed <k>"
SEED_LABEL = re.compile(r"^(?P<method>.+) seed (?P<seed>\d+)$")


def _by_method(evals: list[Evaluation]) -> dict[str, list[Evaluation]]:
    """{method: the evaluations of its training seeds}, by their labels, when some method has more
    than one seed; otherwise {} (each policy is its own line already)."""
    groups: dict[str, list[Evaluation]] = {}
    for ev in evals:
        match = SEED_LABEL.match(ev.label)
        groups.setdefault(match["method"] if match else ev.label, []).append(ev)
    return groups if any(len(g) > 1 for g in groups.values()) else {}


def _seed_std(values: list[float]) -> float:
    """Sample standard deviation across training seeds (as the evaluation's across its seeds); 0 for one."""
    return float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def _method_cells(group: list[Evaluation], task: str) -> list[dict]:
    """Per level evaluated for every seed of the group: the mean of the seeds' success rates and
    their standard deviation across the training seeds."""
    by_seed = [{c["level"]: c["success"] for c in _cells(ev, task)} for ev in group]
    levels = sorted(set.intersection(*(set(d) for d in by_seed)))
    return [{"level": lvl, "success": float(np.mean([d[lvl] for d in by_seed])),
             "success_std": _seed_std([d[lvl] for d in by_seed]), "seeds": len(group)} for lvl in levels]


def _method_section(groups: dict[str, list[Evaluation]], tasks: list[str]) -> str:
    parts = ["## Success by method, over its training seeds (Fig. 6)",
             "One line per method: the mean over its training seeds of each seed's success rate, the band ± "
             "their sample standard deviation across seeds (the spread training gives, not the evaluation's).",
             "![Success rate per task and evaluation level, one line per method](success_vs_level_by_method.png)"]
    header = ["Method", "Seeds", *(t.replace("_", " ") for t in tasks)]
    rows = []
    for method, group in groups.items():
        row = [method, len(group)]
        for task in tasks:
            by_seed = [{c["level"]: c["success"] for c in _cells(ev, task)} for ev in group]
            shared = set.intersection(*(set(d) for d in by_seed))  # the levels of the figure's line
            per_seed = [float(np.mean([d[lvl] for lvl in shared])) for d in by_seed] if shared else []
            spread = f" ± {_seed_std(per_seed):.2f}" if len(per_seed) > 1 else ""
            row.append(f"{np.mean(per_seed):.2f}{spread}" if per_seed else DASH)
        rows.append(row)
    parts += ["Mean success over the levels every seed was evaluated at, mean ± sample std over training seeds:",
              _table(header, rows)]
    return "\n\n".join(parts)


def _safety_section(evals: list[Evaluation]) -> str:
    rows = []
    for task in _tasks(evals):
        for ev in evals:
            cells = _cells(ev, task)
            if cells:
                rows.append([task, ev.label, _pct(_mean(c.get("fall_rate") for c in cells)),
                             _pct(_mean(c.get("off_lane_rate") for c in cells)),
                             _pct(_mean(c.get("violation_rate") for c in cells)),
                             _num(_mean(c.get("tracking_error") for c in cells))])
    header = ["Task", "Policy", "Fall rate", "Left lane", "DC-motor violation rate", "Tracking error (m/s)"]
    return "## Falls, DC-motor violations and tracking (mean over levels)\n\n" + _table(header, rows)


def _tracking_section(evals: list[Evaluation]) -> str | None:
    """Flat-ground command tracking (not the paper's): each command's planar and yaw-rate errors per
    policy, and the drift under the zero command."""
    found = [(ev, c) for ev in evals for c in _cells(ev, "flat_tracking") if c.get("commands")]
    if not found:
        return None
    names = [k["name"] for k in found[0][1]["commands"]]
    rows = []
    for i, name in enumerate(names):
        command = found[0][1]["commands"][i]["command"]
        row = [name, "(" + ", ".join(f"{v:g}" for v in command) + ")"]
        for _, cell in found:
            k = cell["commands"][i]
            row.append(f"{_num(k['tracking_error'])} / {_num(k['yaw_error'])}" + (
                f" ({_pct(k['fall_rate'])} falls)" if k.get("fall_rate") else ""))
        rows.append(row)
    drift = ", ".join(f"{ev.label} {_num(c['stand_drift'])} m/s" for ev, c in found)
    note = ("Each robot one constant body-frame command (vx m/s, vy m/s, wz rad/s) for 20 s on flat ground; "
            "the mean planar speed error (m/s) / yaw-rate error (rad/s) after the first second. Under the zero "
            f"command the planar error is the drift: {drift}.")
    header = ["Command", "(vx, vy, wz)"] + [ev.label for ev, _ in found]
    return "## Flat-ground command tracking (not in the paper)\n\n" + note + "\n\n" + _table(header, rows)


def _estimator_section(evals: list[Evaluation]) -> str | None:
    keys = ("velocity_error", "collision_accuracy", "wheel_distance_error")
    rows = []
    for task in _tasks(evals):
        for ev in evals:
            est = [c["estimator"] for c in _cells(ev, task) if c.get("estimator")]
            if est:
                rows.append([task, ev.label, *(_num(_mean(e.get(k) for e in est)) for k in keys)])
    if not rows:
        return None
    header = ["Task", "Policy", "Velocity error (m/s)", "Collision accuracy", "Wheel distance error (m)"]
    return "## State estimator (mean over levels)\n\n" + _table(header, rows)


def _sequential_section(evals: list[Evaluation]) -> str | None:
    with_seq = [ev for ev in evals if ev.sequential]
    if not with_seq:
        return None
    stages = list(STAGE_HEADERS)
    for ev in with_seq:  # stages beyond the paper's three get their own columns
        stages += [s for s in ev.sequential.get("stages") or [] if s not in stages]
    rows = []
    for ev in with_seq:
        seq = ev.sequential
        got = dict(zip(seq.get("stages") or list(STAGE_HEADERS), seq["stage_success"]))
        rows.append([_mode(seq.get("indicator")), ev.label, *(_pct(got.get(s)) for s in stages),
                     seq.get("episodes", DASH)])
    header = ["Indicator", "Policy", *(_stage_header(s) for s in stages), "Episodes"]
    note = ("Stage-wise success on the chained terrains: the share of episodes that completed every "
            "stage up to and including that column's. Indicator: what set the skill indicator the policy "
            "observed - the course stage's skill (oracle), the stage-2 skill selector's choice every step, "
            "one skill's throughout (fixed), or zero (w/o indicator).")
    return "## Sequential terrains (Table III)\n\n" + note + "\n\n" + _table(header, rows)


def _mode(indicator: str | None) -> str:
    """Table III's name of a sequential.json indicator mode."""
    return DASH if not indicator else MODES.get(indicator, f"fixed {indicator}")


def _stage_header(stage: str) -> str:
    return STAGE_HEADERS.get(stage, stage.replace("_", " ").title())


def _response(r: dict | None) -> str:
    """A switching response (mujica/evaluate/switching.py): answered within its time, median delay, events."""
    if not r or not r.get("events"):
        return DASH
    median = "never" if r.get("median_delay_s") is None else f"{r['median_delay_s']:.2f} s"
    return f"{_pct(r.get('share_within'))} within {r.get('within_s', 0.5):g} s, median {median} (of {r['events']})"


def _chosen(choice: dict | None) -> str:
    return DASH if not choice else " / ".join(_pct(choice.get(s)) for s in SKILLS)


def _selector_name(record: dict) -> str:
    """A selector's name in the report: its run folder, or the file's name."""
    folder, name = os.path.split(record.get("path") or "")
    return os.path.basename(folder) if name == "selector.pt" or name.startswith("model_") else os.path.splitext(name)[0]


def _selector_rows(ev: Evaluation) -> list[list]:
    """Per task of results.json, then the sequential course and each stage it reached (choices only)."""
    evaluated = (ev.results or {}).get("selector") or {}
    measured = [(evaluated, task, s) for task, s in (evaluated.get("tasks") or {}).items()]
    seq = (ev.sequential or {}).get("selector")
    if seq:
        measured.append((seq, "sequential course", seq))
    rows = [[ev.label, _selector_name(record), where, _chosen(s.get("choice")),
             _num(s.get("switches_per_episode"), ".2f"), _num(s.get("switches_per_s"), ".2f"),
             _response(s.get("fall_response")), _response(s.get("climb_response"))] for record, where, s in measured]
    for stage, choice in ((seq or {}).get("stage_choice") or {}).items():
        if choice:
            rows.append([ev.label, _selector_name(seq), f"sequential: {_stage_header(stage)}", _chosen(choice),
                         DASH, DASH, DASH, DASH])
    return rows


def _selector_section(evals: list[Evaluation]) -> str | None:
    rows = [r for ev in evals for r in _selector_rows(ev)]
    if not rows:
        return None
    note = ("Counted over the robot-steps with the motors on, in each robot's measured episode. *Chosen*: "
            f"share of them choosing {' / '.join(SKILLS)}. *Switches*: changes of the chosen skill from one "
            "step to the next, per episode and per second (the choice is not smoothed). *Falls → recover*: "
            "for each fall onset (tilt over 1 rad or the base on the ground, after a step upright; or still "
            "down when a dropped robot's passive fall ends), the share answered by choosing recover within "
            "the time, and the median delay (never: not chosen before the robot was up again or its "
            "episode ended, in half the falls or more). *Climbing command → climb*: the same from the start "
            "of a climbing command at the wall.")
    header = ["Policy", "Selector", "Where", f"Chosen ({' / '.join(SKILLS)})", "Switches / episode", "Switches / s",
              "Falls → recover", "Climbing command → climb"]
    return "## Skill selector: choices, switching and responses\n\n" + note + "\n\n" + _table(header, rows)


def _share_rows(ev: Evaluation) -> list[list]:
    rows = []
    for task in torque_speed.task_order(ev.shares or {}):
        s = ev.shares[task]

        def pooled(kind: str, legs: tuple[int, int]) -> str:
            vals = s.get(kind) or []
            return _pct(_mean(vals[i] for i in legs if i < len(vals)))

        rows.append([task, ev.label, pooled("applied", (0, 1)), pooled("desired", (0, 1)),
                     pooled("applied", (2, 3)), pooled("desired", (2, 3)),
                     f"{s['samples']:,}" if s.get("samples") is not None else DASH])
    return rows


def _torque_section(evals: list[Evaluation], figures: dict[str, str]) -> str | None:
    rows = [r for ev in evals for r in _share_rows(ev)]
    if not rows and not figures:
        return None
    parts = ["## Thigh torque vs. speed (Fig. 5)",
             "Applied torque (what the simulated motor gave) and desired torque (the PD law before the "
             "envelope) of the thigh joints, over the DC-motor envelope's feasible region; the torque axis "
             "is truncated to ±100 N·m like the paper's, so larger outliers are not shown."]
    parts += [f"![Thigh torque vs speed, {label} (torque axis truncated to ±100 N·m)]({png})"
              for label, png in figures.items()]
    if rows:
        header = ["Task", "Policy", "Front applied outside", "Front desired outside",
                  "Rear applied outside", "Rear desired outside", "Samples"]
        parts.append(_table(header, rows))
    return "\n\n".join(parts)


# ---------------------------------------------------------------- entry point


def report_files(report_dir: str) -> list[str]:
    """report.md and the figures it shows: what a report is (older figures in its folder are not)."""
    with open(os.path.join(report_dir, "report.md")) as f:
        text = f.read()
    figures = dict.fromkeys(re.findall(r"!\[[^\]]*\]\(([^)\s]+)\)", text))
    return ["report.md", *(f for f in figures if os.path.basename(f) == f and os.path.isfile(os.path.join(report_dir, f)))]

def write_report(eval_dirs: list[str], out_dir: str) -> str:
    """Read every evaluation folder, then write report.md and its figures into out_dir.
    Returns the path of report.md. Bad folders raise ConfigError before anything is written."""
    if not eval_dirs:
        raise ConfigError("no evaluation folders given")
    evals = [ev for d in eval_dirs for ev in _load(d)]  # all checks first: a bad folder writes nothing
    _assign_labels(evals)
    scored = [ev for ev in evals if ev.results is not None]  # the others hold a sequential.json alone
    check_output_dir(out_dir, "--out")
    old = report_files(out_dir) if os.path.isfile(os.path.join(out_dir, "report.md")) else []
    with staged_set(out_dir, replace=old, last=("report.md",)) as stage:  # an older report's figures go with it
        _write(evals, scored, stage)
    return os.path.join(out_dir, "report.md")


def _write(evals: list[Evaluation], scored: list[Evaluation], out_dir: str) -> None:

    figures = {}
    groups = _by_method(scored)
    if scored:
        plot_success(scored, os.path.join(out_dir, "success_vs_level.png"))
    if groups:
        tasks = _tasks(scored)
        _plot_lines(tasks, {m: {t: _method_cells(g, t) for t in tasks} for m, g in groups.items()},
                    os.path.join(out_dir, "success_vs_level_by_method.png"))
    for ev in scored:
        if ev.npz:
            png = f"torque_speed_{ev.slug}.png"
            torque_speed.plot_torque_speed(ev.npz, os.path.join(out_dir, png), title=ev.label)
            figures[ev.label] = png

    by_task = [_policy_section(scored), _protocol_section(scored), _success_section(scored),
               _method_section(groups, _tasks(scored)) if groups else None, _safety_section(scored),
               _tracking_section(scored), _estimator_section(scored)] if scored else []
    sections = [
        "# MUJICA evaluation report",
        MEANING,
        *by_task,
        _sequential_section(evals),
        _selector_section(evals),
        _torque_section(scored, figures),
    ]
    with open(os.path.join(out_dir, "report.md"), "w") as f:
        f.write("\n\n".join(s for s in sections if s) + "\n")
