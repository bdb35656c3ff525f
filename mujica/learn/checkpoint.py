"""Training checkpoints: one atomic save, one load, one compatibility check, and discovery.

Every checkpoint, P3O's or the rsl_rl baseline's, carries a `mujica_checkpoint` header: the schema
version, the algorithm, the run's whole TrainConfig, the iterations done and the training budget
(environment steps, wall time, machine, code revision). Only files named model_<N>.pt with that
header count as checkpoints.
"""

from __future__ import annotations

import functools
import os
import platform
import re
import subprocess

import torch

from mujica.config import ConfigError
from mujica.learn.config import TrainConfig

SCHEMA = 1
HEADER = "mujica_checkpoint"
# what each schema changed, for the message that refuses an older file
CHANGES = {
    0: "checkpoints before schema 1 had no header (config, budget, schema) and are not read any more; "
       "retrain, or load the policy with the mujica version that wrote it",
}
_NAME = re.compile(r"^model_(\d+)\.pt$")


class CheckpointError(ConfigError):
    """A checkpoint is missing, unreadable, foreign, of another schema or does not fit the run."""

    label = ""  # the message names the file and what is wrong with it


def atomic_save(obj, path: str) -> None:
    """Write `obj` with torch.save so that `path` holds the old file or the whole new one, on disk
    (fsync) before the rename, so a crash or power cut cannot leave half a file behind."""
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    folder = os.open(os.path.dirname(os.path.abspath(path)), os.O_RDONLY)
    try:
        os.fsync(folder)  # the rename itself is on disk
    finally:
        os.close(folder)


@functools.lru_cache(maxsize=1)
def code_revision() -> str:
    """The git commit of the mujica source, '+dirty' when it has uncommitted changes; 'unknown'
    outside a git checkout (an installed wheel)."""
    where = os.path.dirname(os.path.abspath(__file__))
    try:
        rev = subprocess.run(["git", "-C", where, "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", where, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return rev + ("+dirty" if dirty else "")


def machine() -> dict:
    """Where a run trained: host, CPU, cores, accelerator, torch."""
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    return {"host": platform.node(), "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
            "gpu": gpu, "torch": torch.__version__, "python": platform.python_version()}


def budget(iterations: int, env_steps: int, wall_s: float, init_from: dict | None = None) -> dict:
    """The training budget a checkpoint or policy file records; a warm-started run's also holds its
    source's (`init_from`: checkpoint and budget), so a policy's whole cost stays on its card."""
    from mujica import __version__

    out = {"iterations": int(iterations), "env_steps": int(env_steps), "wall_s": round(float(wall_s), 1),
           "machine": machine(), "code_revision": code_revision(), "mujica_version": __version__}
    if init_from is not None:
        out["init_from"] = init_from
    return out


# what a warm start's source must share with the new run: the networks' shapes and what their
# inputs and outputs mean (the rest of the config, rewards and terrains included, may change)
WARM_START_FIELDS = ("actor_hidden_dims", "critic_hidden_dims", "cost_critic_hidden_dims", "constraints",
                     "estimator.model", "estimator.history", "estimator.heads", "estimator.memory",
                     "estimator.frame_dims", "estimator.gru_hidden", "estimator.latent_dim",
                     "estimator.reference_dims", "estimator.num_prototypes")


def load_warm_start(path: str, current: dict, state: dict | None = None) -> tuple[dict, dict]:
    """(state, header) of the P3O checkpoint a fresh run starts from (TrainConfig.init_from), `state`
    the file as already read if it was; CheckpointError in one line when it is not one or its
    networks do not fit `current`."""
    if state is None:
        state, header = load_checkpoint(path)
    else:
        header = checked_header(state, path)
    if header["algo"] != "p3o":
        raise CheckpointError(f"init_from '{path}' was trained with algo={header['algo']}, not p3o")
    saved = TrainConfig.from_dict(header["config"]).to_dict()
    changed = [f for f in WARM_START_FIELDS if _get(saved, f) != _get(current, f)]
    if changed:
        shown = ", ".join(f"{f}={_get(saved, f)!r} -> {_get(current, f)!r}" for f in changed[:3])
        raise CheckpointError(f"init_from '{path}' has other networks than this run: {shown}")
    return state, header


def save_checkpoint(path: str, state: dict, *, algo: str, config: dict, iteration: int, budget: dict,
                    world_size: int = 1) -> None:
    """Atomically write a training checkpoint: `state` (the algorithm's own) plus the header.
    `world_size`: the ranks of a data-parallel run (a resume needs as many)."""
    header = {"schema": SCHEMA, "algo": algo, "config": config, "iteration": int(iteration), "budget": budget}
    if world_size > 1:  # one-process checkpoints stay as they were
        header["world_size"] = int(world_size)
    state = {**state, HEADER: header}
    atomic_save(state, path)


SELECTOR_FORMAT = "mujica-selector"  # a stage-2 selector file (learn/selector/io.py), which a policy reader refuses by name
SELECTOR_ALGO = "selector"  # a stage-2 checkpoint's header algo, likewise
RUN_FILES = {"policy.pt": "--policy", "selector.pt": "--selector"}  # what a finished run folder holds, for which option


def folder_hint(path: str) -> str:
    """What to pass instead of a folder: its policy or selector file, else its newest checkpoint."""
    found = [f"its {name} ('{os.path.join(path, name)}') as {option}" for name, option in RUN_FILES.items()
             if os.path.isfile(os.path.join(path, name))]
    if not found and (files := checkpoint_files(path)):
        found = [f"one of its checkpoints, e.g. '{files[-1][1]}'"]
    return f": pass {' or '.join(found)}" if found else ""


def read_file(path: str, what: str, map_location=None):
    """The object torch saved in one of our own files; CheckpointError in one line when it is missing,
    a folder (naming the file in it to pass), or unreadable (truncated, or no file torch wrote)."""
    if os.path.isdir(path):
        raise CheckpointError(f"'{path}' is a folder, not a {what} file{folder_hint(path)}")
    if not os.path.isfile(path):
        raise CheckpointError(f"no {what} file '{path}'")
    try:
        return torch.load(path, weights_only=False, map_location=map_location)  # our own files only
    except Exception as err:  # torch raises many kinds for a truncated or foreign file
        with open(path, "rb") as f:
            head = f.read(4)
        begun = head == b"PK\x03\x04" or head[:1] == b"\x80"  # torch's zip archive, or its older pickle
        why = ("empty" if not head else "truncated or corrupt (copied or written only in part?)" if begun
               else "not a file torch saved")
        detail = str(err).strip().splitlines()[0].split(". ")[0][:120] if str(err).strip() else ""
        raise CheckpointError(f"'{path}' cannot be read as a {what} file: {why} ({type(err).__name__}"
                              f"{': ' + detail if detail else ''})") from err


def load_checkpoint(path: str, map_location=None) -> tuple[dict, dict]:
    """(state, header) of a checkpoint; CheckpointError with one line saying why it cannot be used."""
    state = read_file(path, "checkpoint", map_location)
    return state, checked_header(state, path)


def checked_header(state, path: str) -> dict:
    """The header of `state`, a file `path` torch read; CheckpointError when it is no checkpoint this
    mujica reads."""
    if not isinstance(state, dict):
        raise CheckpointError(f"'{path}' is not a mujica checkpoint")
    header = state.get(HEADER)
    if header is None:
        if "p3o" in state or "mujica" in state:  # the layouts written before the header existed
            raise CheckpointError(f"checkpoint '{path}' is of schema 0, this mujica reads {SCHEMA}: {CHANGES[0]}")
        raise CheckpointError(f"'{path}' was not written by mujica train")
    if header["schema"] != SCHEMA:
        why = CHANGES.get(header["schema"], "written by a newer mujica: update this one")
        raise CheckpointError(f"checkpoint '{path}' is of schema {header['schema']}, this mujica reads {SCHEMA}: {why}")
    return header


def checkpoint_files(run_dir: str) -> list[tuple[int, str]]:
    """(iteration, path) of the files in run_dir named as mujica names checkpoints, oldest first."""
    found = []
    for name in os.listdir(run_dir):
        match = _NAME.match(name)
        if match and os.path.isfile(os.path.join(run_dir, name)):
            found.append((int(match.group(1)), os.path.join(run_dir, name)))
    return sorted(found)


def latest_checkpoint(run_dir: str, map_location=None) -> tuple[str, dict, dict]:
    """(path, state, header) of the newest checkpoint of a run. If the newest cannot be used, say so
    and name the one before it (the user decides: nothing resumes from an older file silently)."""
    if not os.path.isdir(run_dir):
        raise CheckpointError(f"no run folder '{run_dir}'")
    files = checkpoint_files(run_dir)
    if not files:
        raise CheckpointError(f"no checkpoint (model_<N>.pt) in '{run_dir}'")
    path = files[-1][1]
    try:
        state, header = load_checkpoint(path, map_location)
    except CheckpointError as err:
        older = f"; the one before it is '{files[-2][1]}': pass it to --resume" if len(files) > 1 else ""
        raise CheckpointError(f"the newest checkpoint cannot be used: {err}{older}") from err
    return path, state, header


def config_differences(saved: dict, current: dict, prefix: str = "") -> list[str]:
    """Dotted names of the fields whose values differ between two config dicts."""
    out = []
    for key in sorted(set(saved) | set(current)):
        a, b = saved.get(key), current.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}")
    return out


def check_compatible(saved: dict, current: dict, path: str, may_change: tuple[str, ...] = ("iterations",),
                     config_class: type = TrainConfig) -> None:
    """A resume continues the run as it was configured: refuse a config that changes anything
    else, naming the fields. `saved` is compared as read, so a field an older file lacks counts with
    the value it meant then (estimator.memory: "window")."""
    saved = config_class.from_dict(saved).to_dict()
    changed = [f for f in config_differences(saved, current) if f not in may_change]
    if changed:
        shown = ", ".join(f"{f}={_get(saved, f)!r} -> {_get(current, f)!r}" for f in changed[:3])
        more = f" and {len(changed) - 3} more" if len(changed) > 3 else ""
        raise CheckpointError(f"checkpoint '{path}' cannot be resumed with another configuration: {shown}{more} "
                              f"(a resume takes the run's own configuration; only {', '.join(may_change)} may change)")


def _get(config: dict, dotted: str):
    for key in dotted.split("."):
        config = config.get(key) if isinstance(config, dict) else None
    return config
