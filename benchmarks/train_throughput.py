"""End-to-end training throughput of two code trees, measured back to back on this machine.

    python benchmarks/train_throughput.py                      # bdae35a vs the working tree, cpu preset
    python benchmarks/train_throughput.py --rounds 2           # before, after, before, after
    python benchmarks/train_throughput.py --iterations 12 --first 2 --num-envs 64   # a small rehearsal

Each side runs `mujica train --preset cpu --iterations N --set env.num_threads=T --set log_root=...`
with the same Python interpreter (this repository's .venv by default), with PYTHONPATH and the working
directory set to that side's tree, so that tree's own `mujica` package is imported (checked before
each run: `mujica.__file__` must resolve into the tree). A revision is checked out once as a detached
git worktree under /tmp (reused when it is already there at that commit); `--after` defaults to the
repository as it is on disk. Runs never overlap: one after the other, alternating sides over
`--rounds` so that drift in the machine's load falls on both.

The rate is the runner's own TensorBoard scalar perf/env_steps_per_s (env steps of one iteration over
its collection + learning time), read for iterations `--first` .. N-1 (0-based steps as logged).
Prints one JSON line per run and a last line with each side's mean rate and the ratio after/before.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WORKTREE = "WORKTREE"  # --after / --before value meaning "the repository as it is on disk"
TAG = "perf/env_steps_per_s"


def git(*args: str, cwd: str = REPO) -> str:
    # --no-optional-locks: never take the index lock of a repository others are working in
    return subprocess.run(["git", "--no-optional-locks", *args], cwd=cwd, check=True, capture_output=True,
                          text=True).stdout.strip()


def code_tree(rev: str, worktree_root: str) -> dict:
    """{'rev', 'commit', 'tree', 'dirty'} of a revision (a worktree under worktree_root) or of WORKTREE."""
    if rev == WORKTREE:
        return {"rev": WORKTREE, "commit": git("rev-parse", "HEAD"), "tree": REPO, **worktree_state()}
    commit = git("rev-parse", "--verify", f"{rev}^{{commit}}")
    path = os.path.join(worktree_root, f"mujica-{commit[:12]}")
    if os.path.isdir(path):
        try:
            there = git("rev-parse", "HEAD", cwd=path)
        except subprocess.CalledProcessError:
            there = None
        if there != commit:
            sys.exit(f"{path} exists but is not a worktree at {commit[:12]} (HEAD {there}): remove it or pass "
                     f"--worktree-root")
        if git("status", "--porcelain", "--untracked-files=no", cwd=path):
            sys.exit(f"{path} has local changes: it would not measure {rev}")
    else:
        os.makedirs(worktree_root, exist_ok=True)
        git("worktree", "add", "--detach", path, commit)
    return {"rev": rev, "commit": commit, "tree": path, "dirty": False}


def worktree_state() -> dict:
    """Whether the repository on disk differs from its HEAD, and a hash of that difference (tracked
    files, and untracked ones under mujica/): two runs of the working tree with the same hash ran the
    same code."""
    diff = subprocess.run(["git", "--no-optional-locks", "diff", "HEAD", "--binary"], cwd=REPO, check=True,
                          capture_output=True).stdout
    for path in git("ls-files", "--others", "--exclude-standard", "--", "mujica").splitlines():  # new modules
        with open(os.path.join(REPO, path), "rb") as f:
            diff += f"\nuntracked {path}\n".encode() + f.read()
    return {"dirty": bool(diff), "diff_sha1": hashlib.sha1(diff).hexdigest()[:12] if diff else None}


def child_env(tree: str) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = tree  # alone: no other tree's package may be found first
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def check_import(python: str, tree: str) -> str:
    """The path of the `mujica` package the child imports; exits when it is not the tree's own."""
    out = subprocess.run([python, "-c", "import mujica, os; print(os.path.realpath(mujica.__file__))"],
                         cwd=tree, env=child_env(tree), check=True, capture_output=True, text=True).stdout.strip()
    root = os.path.realpath(tree) + os.sep
    if not out.startswith(root):
        sys.exit(f"{tree}: the child imported mujica from {out}, not from this tree")
    return out


def read_scalars(run_dir: str, tag: str) -> dict[int, float]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    for name in acc.Tags()["scalars"]:
        if name.lstrip("/") == tag:
            return {e.step: e.value for e in acc.Scalars(name)}
    return {}


def run_side(python: str, side: str, tree: dict, args, round_index: int, out_root: str) -> dict:
    log_root = os.path.join(out_root, f"r{round_index}_{side}")
    os.makedirs(log_root)
    cmd = [python, "-m", "mujica.cli", "train", "--preset", args.preset, "--iterations", str(args.iterations),
           "--set", f"env.num_threads={args.threads}", "--set", f"log_root={log_root!r}"]
    if args.num_envs is not None:
        cmd += ["--num-envs", str(args.num_envs)]
    for item in args.set:
        cmd += ["--set", item]
    # output to files: an unread pipe could stall the child
    stdout_path, stderr_path = os.path.join(log_root, "stdout.txt"), os.path.join(log_root, "stderr.txt")
    state = worktree_state() if tree["rev"] == WORKTREE else {"dirty": tree["dirty"], "diff_sha1": None}
    load_start = os.getloadavg()[0]
    start = time.perf_counter()
    with open(stdout_path, "w") as out, open(stderr_path, "w") as err:
        rc = subprocess.run(cmd, cwd=tree["tree"], env=child_env(tree["tree"]), stdout=out, stderr=err).returncode
    wall = time.perf_counter() - start
    if rc != 0:
        with open(stderr_path) as f:
            tail = f.read()[-3000:]
        sys.exit(f"{side} run failed (exit {rc}): {' '.join(cmd)}\n{tail}")
    with open(stdout_path) as f:
        last = [line for line in f.read().splitlines() if line.startswith("{")][-1]
    run_dir = json.loads(last)["run_dir"]
    rates = read_scalars(run_dir, TAG)
    collect, learn = read_scalars(run_dir, "perf/collection_s"), read_scalars(run_dir, "perf/learning_s")
    steps = list(range(args.first, args.iterations))
    missing = [s for s in steps if s not in rates]
    if missing:
        sys.exit(f"{side}: {run_dir} has no {TAG} at iterations {missing[:5]}")
    values = [rates[s] for s in steps]
    measured_s = sum(collect.get(s, float("nan")) + learn.get(s, float("nan")) for s in steps)
    return {
        "round": round_index, "side": side, "rev": tree["rev"], "commit": tree["commit"][:12], **state,
        "run_dir": run_dir, "iterations": [args.first, args.iterations - 1],
        "mean_env_steps_per_s": statistics.fmean(values), "median_env_steps_per_s": statistics.median(values),
        "min_env_steps_per_s": min(values), "max_env_steps_per_s": max(values),
        "mean_collection_s": statistics.fmean(collect[s] for s in steps) if collect else None,
        "mean_learning_s": statistics.fmean(learn[s] for s in steps) if learn else None,
        "measured_s": measured_s, "process_wall_s": wall,
        # 1-minute load average before and after (this run itself adds ~threads): others' work shows here
        "loadavg_1m": [round(load_start, 2), round(os.getloadavg()[0], 2)], "rates": values,
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--before", default="bdae35a", help="a git revision, or WORKTREE (default: bdae35a, the code at "
                                                       "issue 12's start)")
    p.add_argument("--after", default=WORKTREE, help="a git revision, or WORKTREE: the repository as it is on disk "
                                                     "(default)")
    p.add_argument("--rounds", type=int, default=1, help="before/after pairs, alternating (default 1)")
    p.add_argument("--iterations", type=int, default=30)
    p.add_argument("--first", type=int, default=10, help="first iteration measured, 0-based (default 10)")
    p.add_argument("--num-envs", type=int, default=None, help="default: the preset's (cpu: 1024)")
    p.add_argument("--threads", type=int, default=2, help="env.num_threads (physics threads), default 2")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="more config overrides, both sides")
    p.add_argument("--python", default=None, help="interpreter for both sides (default: this repository's .venv)")
    p.add_argument("--worktree-root", default="/tmp", help="where revisions are checked out (default /tmp)")
    p.add_argument("--out", default=None, help="folder for the runs (default /tmp/mujica-throughput/<time>)")
    args = p.parse_args(argv)
    if not 0 <= args.first < args.iterations:
        p.error(f"--first must be in [0, --iterations), got {args.first}")
    if args.rounds < 1:
        p.error("--rounds must be >= 1")

    python = args.python or os.path.join(REPO, ".venv", "bin", "python")
    if not os.path.exists(python):
        python = sys.executable
    out_root = args.out or os.path.join("/tmp", "mujica-throughput", time.strftime("%Y%m%d-%H%M%S"))
    os.makedirs(out_root, exist_ok=True)
    trees = {"before": code_tree(args.before, args.worktree_root), "after": code_tree(args.after, args.worktree_root)}
    for side, tree in trees.items():
        tree["mujica"] = check_import(python, tree["tree"])
        print(json.dumps({"side": side, **tree, "python": python}), flush=True)

    runs = []
    for r in range(args.rounds):
        for side in ("before", "after"):
            result = run_side(python, side, trees[side], args, r, out_root)
            runs.append(result)
            print(json.dumps(result), flush=True)

    summary = {"preset": args.preset, "num_envs": args.num_envs, "threads": args.threads, "rounds": args.rounds,
               "iterations": [args.first, args.iterations - 1], "set": args.set, "out": out_root}
    for side in ("before", "after"):
        mine = [x for x in runs if x["side"] == side]
        rates = [v for x in mine for v in x["rates"]]
        summary[side] = {
            "rev": trees[side]["rev"], "commit": trees[side]["commit"][:12],
            "dirty": any(x["dirty"] for x in mine), "diff_sha1": sorted({x["diff_sha1"] for x in mine}, key=str),
            "mean_env_steps_per_s": statistics.fmean(rates),  # mean of the logged per-iteration rates
            "run_means": [x["mean_env_steps_per_s"] for x in mine],
            # all steps over all the time of the same iterations; each has the same number of steps,
            # so this is the harmonic mean of the rates
            "pooled_env_steps_per_s": len(rates) / sum(1.0 / v for v in rates),
            "measured_s": sum(x["measured_s"] for x in mine),
        }
    if len(summary["after"]["diff_sha1"]) > 1 or len(summary["before"]["diff_sha1"]) > 1:
        summary["warning"] = "the working tree changed between runs of the same side: they ran different code"
    summary["ratio"] = summary["after"]["mean_env_steps_per_s"] / summary["before"]["mean_env_steps_per_s"]
    summary["ratio_pooled"] = summary["after"]["pooled_env_steps_per_s"] / summary["before"]["pooled_env_steps_per_s"]
    print(json.dumps(summary), flush=True)


if __name__ == "__main__":
    main()
