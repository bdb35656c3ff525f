"""`mujica ship`: a trained policy into `policies/`, standing alone: the policy-only file (what
`load_policy` reads, not the resume state), its ONNX export, and a card (NAME.json) with the source
checkpoint, its whole training config, the exact commands of every training session, the budget
(iterations, environment steps, wall time, machine, code revision) and, when given, the evaluation
(results.json and the report, copied under NAME_eval/). `mujica eval|play --policy NAME` finds it.
A stage-2 run ships its selector the same way (NAME.pt the selector file, NAME.onnx its export, the
card naming the stage-1 policy it drives by fingerprint): `--selector NAME` finds it.
"""

from __future__ import annotations

import json
import os
import shutil

from mujica.config import ConfigError
from mujica.learn import checkpoint
from mujica.learn.policy import load_policy, save_policy
from mujica.learn.selector import SELECTOR_ALGO, load_selector, save_selector

CARD_FORMAT = "mujica-policy-card"


def ship(source: str, name: str, out_dir: str = "policies", eval_dir: str | None = None,
         report_dir: str | None = None, note: str = "") -> dict:
    """Ship `source` (a run folder: its newest checkpoint; or a checkpoint file) as out_dir/NAME.*."""
    if not name or os.sep in name or name.startswith("."):
        raise ConfigError(f"--name {name!r}: a file name, without folders")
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
    os.makedirs(out_dir, exist_ok=True)
    base = os.path.join(out_dir, name)
    from mujica.deploy.export import export_onnx, export_selector_onnx

    if stage2:
        save_selector(f"{base}.pt", trained)
        export_selector_onnx(f"{base}.pt", f"{base}.onnx")
    else:
        save_policy(f"{base}.pt", trained, trained.budget)
        export_onnx(f"{base}.pt", f"{base}.onnx")
    run_dir = os.path.dirname(os.path.abspath(path))
    commands_file = os.path.join(run_dir, "commands.txt")
    commands = open(commands_file).read().splitlines() if os.path.isfile(commands_file) else []
    card = {"format": CARD_FORMAT, "name": name, "note": note, "source": os.path.abspath(path),
            "iteration": header["iteration"], "budget": trained.budget, "commands": commands,
            "config": header["config"], "files": {"selector" if stage2 else "policy": f"{name}.pt", "onnx": f"{name}.onnx"}}
    if stage2:
        card["drives"] = trained.spec["policy"]  # the stage-1 policy: its path, fingerprint and budget
    if eval_dir is not None or report_dir is not None:
        target = f"{base}_eval"
        os.makedirs(target, exist_ok=True)
        if eval_dir is not None:
            shutil.copy2(os.path.join(eval_dir, "results.json"), target)
            card["files"]["evaluation"] = f"{name}_eval/results.json"
        if report_dir is not None:
            for f in os.listdir(report_dir):
                if f.endswith((".md", ".png")):
                    shutil.copy2(os.path.join(report_dir, f), target)
            card["files"]["report"] = f"{name}_eval/report.md"
    tmp = f"{base}.json.tmp"
    with open(tmp, "w") as f:
        json.dump(card, f, indent=1)
    os.replace(tmp, f"{base}.json")
    return {"card": f"{base}.json", **{what: os.path.join(out_dir, f) for what, f in card["files"].items()}}
