"""`mujica ship`: a trained policy into `policies/`, standing alone: the policy-only file (what
`load_policy` reads, not the resume state), its ONNX export, and a card (NAME.json) with the source
checkpoint, its whole training config, the exact commands of every training session, the budget
(iterations, environment steps, wall time, machine, code revision) and, when given, the evaluation
(results.json and the report, copied under NAME_eval/). `mujica eval|play --policy NAME` finds it.
A stage-2 run ships its selector the same way (NAME.pt the selector file, NAME.onnx its export, the
card naming the stage-1 policy it drives by fingerprint): `--selector NAME` finds it.
A NAME shipped already is never overwritten unless asked (`force`), and then as a whole set; the set
appears whole or not at all, even when the command is interrupted.
"""

from __future__ import annotations

import json
import os
import shutil

from mujica.config import ConfigError, check_output_dir
from mujica.evaluate.report import report_files
from mujica.learn import checkpoint
from mujica.learn.policy import load_policy, save_policy
from mujica.learn.checkpoint import SELECTOR_ALGO
from mujica.learn.selector import load_selector, save_selector
from mujica.output import staged_set

CARD_FORMAT = "mujica-policy-card"


def shipped_set(name: str) -> tuple[str, ...]:
    """The entries of out_dir that make up a shipped NAME, the card last (it says the set is there)."""
    return (f"{name}.pt", f"{name}.onnx", f"{name}_eval", f"{name}.json")


def _describe(out_dir: str, name: str, present: list[str]) -> str:
    """What is shipped under NAME already, from its card if it has one."""
    try:
        with open(os.path.join(out_dir, f"{name}.json")) as f:
            card = json.load(f)
        what = "a skill selector" if "selector" in card.get("files", {}) else "a stage-1 policy"
        return f"{', '.join(present)}: {what} shipped from {card.get('source', 'an unknown source')}"
    except (OSError, ValueError, AttributeError):
        return ", ".join(present)


def ship(source: str, name: str, out_dir: str = "policies", eval_dir: str | None = None,
         report_dir: str | None = None, note: str = "", force: bool = False) -> dict:
    """Ship `source` (a run folder: its newest checkpoint; or a checkpoint file) as out_dir/NAME.*.
    A NAME already shipped there is refused, or with `force` replaced as a whole set (its old
    evaluation too). The set is written whole or not at all (`mujica.output.staged_set`)."""
    if not name or os.sep in name or name.startswith("."):
        raise ConfigError(f"--name {name!r}: a file name, without folders")
    check_output_dir(out_dir, "--out")
    present = [f for f in shipped_set(name) if os.path.lexists(os.path.join(out_dir, f))]
    if present and not force:
        raise ConfigError(f"--name {name}: '{out_dir}' already holds {_describe(out_dir, name, present)}; "
                          f"choose another --name, or pass --force to replace that whole set")
    if os.path.isdir(source):
        found = checkpoint.checkpoint_files(source)
        if not found:
            raise ConfigError(f"run folder '{source}' holds no checkpoint (model_<N>.pt)")
        source = found[-1][1]
    path = source
    for folder, what in ((eval_dir, "results.json"), (report_dir, "report.md")):
        if folder is not None and not os.path.isfile(os.path.join(folder, what)):
            raise ConfigError(f"'{folder}' holds no {what}")
    _, header = checkpoint.load_checkpoint(path)
    stage2 = header["algo"] == SELECTOR_ALGO
    trained = load_selector(path) if stage2 else load_policy(path)  # every check before anything is written
    from mujica.deploy.export import export_onnx, export_selector_onnx

    run_dir = os.path.dirname(os.path.abspath(path))
    commands_file = os.path.join(run_dir, "commands.txt")
    commands = open(commands_file).read().splitlines() if os.path.isfile(commands_file) else []
    card = {"format": CARD_FORMAT, "name": name, "note": note, "source": os.path.abspath(path),
            "iteration": header["iteration"], "budget": trained.budget, "commands": commands,
            "config": header["config"], "files": {"selector" if stage2 else "policy": f"{name}.pt", "onnx": f"{name}.onnx"}}
    if stage2:
        card["drives"] = trained.spec["policy"]  # the stage-1 policy: its path, fingerprint and budget
    with staged_set(out_dir, replace=shipped_set(name), last=(f"{name}.json",)) as stage:
        base = os.path.join(stage, name)
        if stage2:
            save_selector(f"{base}.pt", trained)
            export_selector_onnx(f"{base}.pt", f"{base}.onnx")
        else:
            save_policy(f"{base}.pt", trained, trained.budget)
            export_onnx(f"{base}.pt", f"{base}.onnx")
        if eval_dir is not None or report_dir is not None:
            target = f"{base}_eval"
            os.makedirs(target)
            if eval_dir is not None:
                shutil.copy2(os.path.join(eval_dir, "results.json"), target)
                card["files"]["evaluation"] = f"{name}_eval/results.json"
            if report_dir is not None:
                for f in report_files(report_dir):
                    shutil.copy2(os.path.join(report_dir, f), target)
                card["files"]["report"] = f"{name}_eval/report.md"
        with open(f"{base}.json", "w") as f:
            json.dump(card, f, indent=1)
    base = os.path.join(out_dir, name)
    return {"card": f"{base}.json", **{what: os.path.join(out_dir, f) for what, f in card["files"].items()}}
