"""An evaluation folder holds one policy's evaluation: `mujica eval`'s results (results.json,
results.csv, torque_speed.npz) and `mujica eval --sequential`'s course (sequential.json), each
naming the policy it evaluated (`policy`: path, label, fingerprint of its networks, budget).

What writes the folder (`check_out`: never replace, never mix two policies) and what reads it
(`mujica report`: a piece of another policy is that policy's row) agree on that here.
"""

from __future__ import annotations

import json
import os

from mujica.config import ConfigError

PIECES = {"results": ("results.json", "results.csv", "torque_speed.npz"), "sequential": ("sequential.json",)}
WHAT = {"results": "an evaluation", "sequential": "a sequential test"}


def same_policy(a: dict | None, b: dict | None) -> bool:
    """Whether two `policy` records name the same policy: by fingerprint where both have one, else by
    path; a record that names nothing (written before records did) is taken as the same."""
    a, b = a or {}, b or {}
    if a.get("fingerprint") and b.get("fingerprint"):
        return a["fingerprint"] == b["fingerprint"]
    if a.get("path") and b.get("path"):
        return os.path.abspath(a["path"]) == os.path.abspath(b["path"])
    return True


def read_policy(path: str) -> dict | None:
    """The `policy` record of an evaluation file, or None when it is unreadable or has none."""
    try:
        with open(path) as f:
            record = json.load(f).get("policy")
    except (OSError, ValueError, AttributeError):
        return None
    return record if isinstance(record, dict) else None


def check_out(out_dir: str, piece: str, policy: dict, force: bool = False) -> list[str]:
    """The entries of `out_dir` writing `piece` of `policy`'s evaluation would replace: refused in one
    line (ConfigError) unless `force` when the folder holds that piece already, or a piece of another
    policy's evaluation (one policy per folder; `force` replaces those too)."""
    if not os.path.isdir(out_dir):
        return []
    mine = [f for f in PIECES[piece] if os.path.exists(os.path.join(out_dir, f))]
    others = []
    for other, files in PIECES.items():
        record = read_policy(os.path.join(out_dir, files[0]))
        if other != piece and record is not None and not same_policy(record, policy):
            others += [f for f in files if os.path.exists(os.path.join(out_dir, f))]
            if not force:
                raise ConfigError(f"--out '{out_dir}' holds {WHAT[other]} of another policy ({files[0]} of "
                                  f"'{record.get('path')}'): one policy per folder; choose another --out, or "
                                  f"--force to replace it")
    if mine and not force:
        record = read_policy(os.path.join(out_dir, PIECES[piece][0])) or {}
        raise ConfigError(f"--out '{out_dir}' holds {WHAT[piece]} already ({', '.join(mine)} of "
                          f"'{record.get('path', 'an unknown policy')}'): choose another --out, or --force to "
                          f"replace it")
    return mine + others
