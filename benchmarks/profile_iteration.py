"""Where one training iteration of the cpu preset spends its time.

    python benchmarks/profile_iteration.py                    # the cpu preset: 1,024 robots on the grid
    python benchmarks/profile_iteration.py --num-envs 128     # a quicker look

Builds the preset's runner as `mujica train` does (mujica.train._make_runner, no log folder), runs
`--warmup` iterations, then two passes of `--iterations` each:

1. timed: the runner's and environment's methods wrapped in wall-clock timers (a few hundred calls
   per iteration, no measurable overhead). Buckets, in seconds per iteration:
   physics (every simulator method whose name holds "step", and inside it MuJoCo's own batch step
   where it can be wrapped), env step minus physics (observations, rewards, resets, motor, ...),
   policy inference (estimator features + actor/critics), rollout storage, the estimator update and
   the P3O update, each split into autograd backward, gradient clipping, optimizer step and the rest
   (forward passes, losses, minibatching). `tree` gives every wrapped call by its call path, inclusive
   and self time. Names that do not exist in the code being profiled are skipped (listed in
   "missing"), so it runs on whatever environment / simulator API is there.
2. cProfile: the top functions by cumulative time (text), and `by_owner`: every function's own time,
   library calls included, charged to the innermost mujica function that called it (torch's autograd
   backward, optimizers and gradient clipping kept apart), summed by part: mujica/sim, the
   environment (mujica/env, motor, rotations, terrain), each file of mujica/learn. That view needs no
   method names. Where a library function is called from several places its time is split in the
   proportion of its callers' cumulative time (cProfile keeps one caller level), and all of it is
   inflated by cProfile's overhead: read it as shares, pass 1 for seconds.

Prints the JSON line first, then the text tables.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import cProfile
import io
import json
import os
import pstats
import sys
import time

import torch

# ---------------------------------------------------------------------------------------------------
# pass 1: wall-clock timers around named methods


class Timers:
    """Inclusive and self time of wrapped calls, by call path ("iteration/collect/env_step/physics")."""

    def __init__(self) -> None:
        self.inclusive: dict[str, float] = collections.defaultdict(float)
        self.self_time: dict[str, float] = collections.defaultdict(float)
        self.calls: dict[str, int] = collections.defaultdict(int)
        self.stack: list[list] = []  # [name, start, time of wrapped children]
        self._undo: list = []
        self.missing: list[str] = []

    @contextlib.contextmanager
    def section(self, name: str):
        if any(frame[0] == name for frame in self.stack):  # re-entered: counted by the outer call
            yield
            return
        frame = [name, time.perf_counter(), 0.0]
        self.stack.append(frame)
        try:
            yield
        finally:
            self.stack.pop()
            total = time.perf_counter() - frame[1]
            path = "/".join([f[0] for f in self.stack] + [name])
            self.inclusive[path] += total
            self.self_time[path] += total - frame[2]
            self.calls[path] += 1
            if self.stack:
                self.stack[-1][2] += total

    def wrap(self, obj, attr: str, name: str) -> bool:
        """Time obj.attr (a method or callable attribute) as `name`; False when obj has no such attr."""
        original = getattr(obj, attr, None) if obj is not None else None
        if original is None or not callable(original):
            self.missing.append(f"{type(obj).__name__}.{attr}" if obj is not None else f"None.{attr}")
            return False

        def timed(*args, **kwargs):
            with self.section(name):
                return original(*args, **kwargs)

        had_own = isinstance(obj, type) or attr in getattr(obj, "__dict__", {})
        try:
            setattr(obj, attr, timed)
        except (AttributeError, TypeError):
            self.missing.append(f"{type(obj).__name__}.{attr} (cannot be wrapped)")
            return False
        self._undo.append((obj, attr, original if had_own else None))
        return True

    def wrap_callable_attr(self, obj, attr: str, name: str) -> bool:
        """Time calls of obj.attr when it is an object called as a function (env.motor(...))."""
        target = getattr(obj, attr, None)
        if target is None or not callable(target):
            self.missing.append(f"{type(obj).__name__}.{attr}")
            return False
        timers = self

        class Timed:
            def __call__(self, *args, **kwargs):
                with timers.section(name):
                    return target(*args, **kwargs)

            def __getattr__(self, key):
                return getattr(target, key)

        setattr(obj, attr, Timed())
        self._undo.append((obj, attr, target))
        return True

    def unwrap(self) -> None:
        for obj, attr, original in reversed(self._undo):
            if original is None:
                delattr(obj, attr)  # the instance attribute goes; the class's method shows again
            else:
                setattr(obj, attr, original)
        self._undo.clear()

    def total(self, leaf: str, under: str | None = None) -> float:
        """Inclusive time of every path ending in `leaf` (optionally with `under` on the way)."""
        return sum(v for p, v in self.inclusive.items()
                   if p.split("/")[-1] == leaf and (under is None or under in p.split("/")[:-1]))


def instrument(timers: Timers, runner) -> None:
    env, alg = runner.env, runner.alg
    sim = getattr(env, "sim", None)
    timers.wrap(runner, "_collect", "collect")
    timers.wrap(runner, "_update_estimator", "estimator_update")
    timers.wrap(alg, "update", "p3o_update")
    timers.wrap(env, "step", "env_step")
    # the simulator's stepping, whatever it is called: step, step_substeps, ... (not take_failed)
    if sim is not None:
        names = sorted(n for n in dir(type(sim)) if "step" in n.lower() and not n.startswith("__")
                       and callable(getattr(type(sim), n, None)))
        for n in names:
            timers.wrap(sim, n, "physics")
        batch = getattr(sim, "batch", None)
        if batch is not None:
            timers.wrap(batch, "step", "mujoco_batch_step")
    for attr, name in (("_observations", "observations"), ("_rewards", "rewards"), ("reset_envs", "resets"),
                       ("_read_state", "read_state"), ("_episode_log", "episode_log"),
                       ("_update_curriculum", "curriculum"), ("_resample_commands", "commands"),
                       ("_track_air_time", "air_time")):
        timers.wrap(env, attr, name)
    motor = getattr(env, "motor", None)
    if motor is not None:  # the motor model's methods (targets, PD law, envelope, ...) and calls
        for n in sorted(n for n in dir(type(motor)) if not n.startswith("_") and callable(getattr(type(motor), n))):
            timers.wrap(motor, n, "motor")
        if callable(motor):
            timers.wrap_callable_attr(env, "motor", "motor")
    for part, name in (("randomizer", "randomization"), ("success", "success")):
        if getattr(env, part, None) is not None:
            timers.wrap(getattr(env, part), "update" if part == "success" else "step", name)
    timers.wrap(getattr(runner, "policy", None), "features", "estimator_features")
    timers.wrap(alg, "act", "act")
    timers.wrap(alg, "process_env_step", "storage")
    timers.wrap(alg, "compute_returns", "returns")
    timers.wrap(runner, "_track_episodes", "track_episodes")
    timers.wrap(runner, "_log", "log")
    timers.wrap(runner, "_check_finite", "check_finite")
    # where the updates' time goes: autograd, clipping, optimizer steps (looked up at call time)
    timers.wrap(torch.autograd, "backward", "backward")
    timers.wrap(torch.nn.utils, "clip_grad_norm_", "grad_clip")
    for owner in (alg, getattr(runner, "estimator", None)):
        if owner is not None and getattr(owner, "optimizer", None) is not None:
            timers.wrap(owner.optimizer, "step", "optimizer_step")


def buckets(t: Timers, iterations: int) -> dict:
    per = lambda x: None if x is None else x / iterations  # noqa: E731
    it = t.total("iteration")
    collect, env_step, physics = t.total("collect"), t.total("env_step"), t.total("physics")
    raw = t.total("mujoco_batch_step")
    features, act = t.total("estimator_features", "collect"), t.total("act", "collect")
    storage = t.total("storage", "collect") + t.total("returns", "collect")
    est, p3o = t.total("estimator_update"), t.total("p3o_update")
    out = {
        "iteration_s": per(it),
        "collect_s": per(collect),
        "physics_s": per(physics),
        "physics_mujoco_batch_step_s": per(raw) if "mujoco_batch_step" in {p.split("/")[-1] for p in t.inclusive} else None,
        "env_step_s": per(env_step),
        "env_step_minus_physics_s": per(env_step - t.total("physics", "env_step")),
        "physics_outside_env_step_s": per(physics - t.total("physics", "env_step")),
        "env_parts_s": {k: per(t.total(k, "env_step")) for k in
                        ("motor", "observations", "rewards", "resets", "read_state", "randomization", "success",
                         "curriculum", "commands", "episode_log", "air_time")},
        "policy_inference_s": per(features + act),
        "policy_inference_parts_s": {"estimator_features": per(features), "actor_critics_act": per(act)},
        "rollout_storage_s": per(storage),
        "collect_other_s": per(collect - env_step - features - act - storage),
        "estimator_update_s": per(est),
        "p3o_update_s": per(p3o),
        "learn_other_s": per(it - collect - est - p3o),
    }
    for name, key in ((est, "estimator_update"), (p3o, "p3o_update")):
        parts = {k: t.total(k, key) for k in ("backward", "grad_clip", "optimizer_step")}
        parts["forward_and_rest"] = name - sum(parts.values())
        out[f"{key}_parts_s"] = {k: per(v) for k, v in parts.items()}
    return out


# ---------------------------------------------------------------------------------------------------
# pass 2: cProfile, time charged to the innermost mujica function


def _owner(func: tuple, mujica_dir: str) -> str | None:
    filename, _, name = func
    path = filename.replace(os.sep, "/")
    if filename.startswith(mujica_dir):
        return f"mujica/{os.path.relpath(filename, mujica_dir)}:{name}"
    if path.endswith("torch/autograd/__init__.py") and name == "backward":
        return "torch.autograd.backward"
    if "/torch/optim/" in path:
        return "torch.optim"
    if path.endswith("torch/nn/utils/clip_grad.py"):
        return "torch.nn.utils.clip_grad"
    return None


def _part(owner: str) -> str:
    if owner.startswith("mujica/"):
        path = owner.split(":")[0][len("mujica/"):]
        if path.startswith("sim/"):
            return "sim"
        if path.startswith("env/") or path in ("motor.py", "rotations.py", "terrain.py"):
            return "env"
        if path.startswith("learn/"):
            return f"learn/{path[len('learn/'):]}"
        return path
    return {"torch.autograd.backward": "autograd_backward", "torch.optim": "optimizer",
            "torch.nn.utils.clip_grad": "grad_clip"}.get(owner, "other")


def owned_time(stats: pstats.Stats, mujica_dir: str) -> dict[str, float]:
    """Each function's own time charged to owners: itself when it is one (see _owner), else its
    callers' owners, exactly for the direct callers and by cumulative-time share further up."""
    table = stats.stats  # func -> (cc, nc, tt, ct, callers{func: (cc, nc, tt, ct)})
    memo: dict[tuple, dict[str, float]] = {}
    busy: set[tuple] = set()

    def dist(func) -> tuple[dict[str, float], bool]:
        """How the time of a call of func divides over owners, and whether that is complete (a
        caller already on the walk, a recursion, was left out: such a partial answer is not kept)."""
        owner = _owner(func, mujica_dir)
        if owner is not None:
            return {owner: 1.0}, True
        if func in memo:
            return memo[func], True
        callers = table[func][4] if func in table else {}
        if not callers:
            return {"other (top level)": 1.0}, True
        complete = True
        weighted: list[tuple[float, dict[str, float]]] = []
        busy.add(func)
        for g, e in callers.items():
            if g in busy:
                complete = False
                continue
            d, ok = dist(g)
            complete &= ok
            if d:
                weighted.append((e[3] if len(e) > 3 else 0.0, d))
        busy.discard(func)
        total = sum(w for w, _ in weighted)
        if total <= 0:
            weighted = [(1.0, d) for _, d in weighted]
            total = float(len(weighted))
        out: dict[str, float] = collections.defaultdict(float)
        for w, d in weighted:
            for k, v in d.items():
                out[k] += v * w / total
        if complete:
            memo[func] = dict(out)
        return dict(out), complete

    charged: dict[str, float] = collections.defaultdict(float)
    for func, (cc, nc, tt, ct, callers) in table.items():
        owner = _owner(func, mujica_dir)
        if owner is not None or not callers:
            charged[owner or "other (top level)"] += tt
            continue
        edge_tt = {g: e[2] for g, e in callers.items()}
        rest = tt - sum(edge_tt.values())  # should be ~0
        for g, share in edge_tt.items():
            d = dist(g)[0] or {"other (recursion)": 1.0}
            for k, v in d.items():
                charged[k] += share * v
        if rest > 1e-9:
            for k, v in (dist(func)[0] or {"other (recursion)": 1.0}).items():
                charged[k] += rest * v
    return charged


# ---------------------------------------------------------------------------------------------------


def build_runner(cfg):
    """The runner `mujica train` builds, without a log folder."""
    import mujica.train as train

    if hasattr(train, "_make_runner"):
        return train._make_runner(cfg, None)
    from mujica.env import MujicaEnv
    from mujica.learn.config import learner_device
    from mujica.learn.runner import P3ORunner

    torch.manual_seed(cfg.env.seed)
    return P3ORunner(MujicaEnv(cfg.env), cfg, log_dir=None, device=learner_device(cfg))


def run_iterations(runner, count: int, rates: list | None = None) -> None:
    learn = getattr(runner, "learn_until", None) or runner.learn
    for _ in range(count):
        learn(runner.iteration + 1)
        if rates is not None and getattr(runner, "last_log", None):
            rates.append(runner.last_log.get("/perf/env_steps_per_s"))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="cpu")
    p.add_argument("--num-envs", type=int, default=None, help="default: the preset's (cpu: 1024)")
    p.add_argument("--threads", type=int, default=2, help="env.num_threads (physics threads), default 2")
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--iterations", type=int, default=2, help="iterations per pass (default 2)")
    p.add_argument("--profile-iterations", type=int, default=None, help="cProfile pass (default: --iterations; 0 skips it)")
    p.add_argument("--top", type=int, default=15)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--dump", default=None, help="write the cProfile stats here (for snakeviz, pstats)")
    args = p.parse_args(argv)
    profile_iterations = args.iterations if args.profile_iterations is None else args.profile_iterations

    import mujica
    from mujica.presets import preset

    cfg = preset(args.preset).override(f"env.num_threads={args.threads}")
    if args.num_envs is not None:
        cfg = cfg.override(f"env.num_envs={args.num_envs}")
    for item in args.set:
        cfg = cfg.override(item)
    if cfg.algo != "p3o":
        sys.exit(f"--preset {args.preset}: algo={cfg.algo}; this profiles the P3O runner")

    load_start = os.getloadavg()[0]
    start = time.perf_counter()
    runner = build_runner(cfg)
    build_s = time.perf_counter() - start
    run_iterations(runner, args.warmup)

    timers = Timers()
    instrument(timers, runner)
    rates: list = []
    for _ in range(args.iterations):
        with timers.section("iteration"):
            run_iterations(runner, 1, rates)
    timers.unwrap()
    result = {
        "mujica": os.path.dirname(os.path.realpath(mujica.__file__)), "preset": args.preset,
        "num_envs": runner.env.num_envs, "threads": args.threads, "torch_threads": torch.get_num_threads(),
        "steps_per_iteration": runner.cfg.num_steps_per_env * runner.env.num_envs, "build_s": build_s,
        "warmup": args.warmup, "iterations": args.iterations, "env_steps_per_s_logged": rates,
        "loadavg_1m": [round(load_start, 2), round(os.getloadavg()[0], 2)],  # others' work shows here
        **buckets(timers, args.iterations),
        "missing": sorted(set(timers.missing)),
        "tree": {path: {"s": timers.inclusive[path] / args.iterations, "self_s": timers.self_time[path] / args.iterations,
                        "calls": timers.calls[path] / args.iterations}
                 for path in sorted(timers.inclusive)},
    }

    text = ""
    if profile_iterations > 0:
        profiler = cProfile.Profile()
        profiler.enable()
        run_iterations(runner, profile_iterations)
        profiler.disable()
        stats = pstats.Stats(profiler)
        if args.dump:
            stats.dump_stats(args.dump)
        mujica_dir = os.path.dirname(os.path.abspath(mujica.__file__)) + os.sep
        sys.setrecursionlimit(max(10000, sys.getrecursionlimit()))
        charged = owned_time(stats, mujica_dir)
        total = sum(charged.values())
        parts: dict[str, float] = collections.defaultdict(float)
        for owner, s in charged.items():
            parts[_part(owner)] += s
        result["cprofile"] = {
            "iterations": profile_iterations, "profiled_s_per_iteration": total / profile_iterations,
            "by_part_s": {k: v / profile_iterations for k, v in sorted(parts.items(), key=lambda kv: -kv[1])},
            "by_part_share": {k: v / total for k, v in sorted(parts.items(), key=lambda kv: -kv[1])},
            "top_owners_s": {k: v / profile_iterations
                             for k, v in sorted(charged.items(), key=lambda kv: -kv[1])[: args.top]},
        }
        for key in ("cumulative", "tottime"):
            buf = io.StringIO()
            pstats.Stats(profiler, stream=buf).sort_stats(key).print_stats(args.top)
            body = buf.getvalue()
            body = body[body.find("   ncalls"):] if "   ncalls" in body else body
            text += f"\n--- top {args.top} by {key} time, {profile_iterations} iterations under cProfile ---\n{body}"
    print(json.dumps(result), flush=True)
    print(text, flush=True)


if __name__ == "__main__":
    main()
