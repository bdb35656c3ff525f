"""Training throughput of one process against data-parallel ranks on this machine, back to back.

    python benchmarks/ranks_throughput.py                        # 1 process x 2 threads vs 2 ranks x 1 thread
    python benchmarks/ranks_throughput.py --robots 1024 --iterations 14 --first 2 --rounds 2

Both sides train the cpu preset on the grid with the same total number of robots: one process with
`--robots` robots and `env.num_threads=T`, or `torchrun --nproc_per_node=N` with robots / N each and
one thread each (OMP_NUM_THREADS=1). The rate is the runner's perf/env_steps_per_s (a data-parallel
run logs the steps of all ranks), read for iterations `--first` .. N-1 and averaged. One JSON line per
run, then each side's mean and the ratio ranks / one process.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

TAG = "perf/env_steps_per_s"


def rate(run_root: str, first: int) -> float:
    (run,) = os.listdir(run_root)
    acc = EventAccumulator(os.path.join(run_root, run), size_guidance={"scalars": 0})
    acc.Reload()
    return statistics.mean(e.value for e in acc.Scalars(TAG) if e.step >= first)


def run(ranks: int, robots: int, threads: int, iterations: int, root: str) -> None:
    train = ["-m", "mujica.cli", "train", "--preset", "cpu", "--num-envs", str(robots // ranks),
             "--iterations", str(iterations), "--set", f"env.num_threads={threads}", "--set", f"log_root={root!r}"]
    env = dict(os.environ)
    if ranks == 1:
        command = [sys.executable, *train]
    else:
        command = [sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={ranks}", *train]
        env["OMP_NUM_THREADS"] = str(threads)
    subprocess.run(command, check=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=1024, help="robots in all (split between the ranks)")
    p.add_argument("--ranks", type=int, default=2)
    p.add_argument("--threads", type=int, default=2, help="the one process's simulation threads")
    p.add_argument("--iterations", type=int, default=14)
    p.add_argument("--first", type=int, default=2, help="iterations before this one are warm-up")
    p.add_argument("--rounds", type=int, default=1)
    args = p.parse_args()
    if args.robots % args.ranks:
        sys.exit(f"--robots {args.robots} must split evenly over --ranks {args.ranks}")
    rates: dict[str, list[float]] = {"one_process": [], "ranks": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for side, ranks, threads in (("one_process", 1, args.threads), ("ranks", args.ranks, 1)):
                root = os.path.join(tmp, f"{side}-{r}")
                run(ranks, args.robots, threads, args.iterations, root)
                rates[side].append(rate(root, args.first))
                print(json.dumps({"side": side, "round": r, "ranks": ranks, "threads_each": threads,
                                  "robots": args.robots, "env_steps_per_s": round(rates[side][-1], 1)}), flush=True)
    one, many = statistics.mean(rates["one_process"]), statistics.mean(rates["ranks"])
    print(json.dumps({"one_process": round(one, 1), "ranks": round(many, 1), "ratio": round(many / one, 3)}))


if __name__ == "__main__":
    main()
