"""Training runs of both stages (stage 1's policy, stage 2's selector): start, resume, branch, stop
on time or on a signal, never lose data.

- A fresh run is checked whole (config, devices, backend, output folder) before any work, and its
  folder is made only once the environment and learner exist: a failed start leaves nothing.
- `resume` takes the run's configuration from its checkpoint and accepts no other change than the
  iteration or time budget. Nothing is written before the checkpoint is accepted. Resuming from a
  checkpoint older than the run's newest continues in a new folder that records where it branched.
- Ctrl-C (SIGINT) or SIGTERM finishes the current iteration, saves it and says how to resume; a
  second one stops at once (the last periodic checkpoint remains).
- A run started by torchrun is data-parallel (mujica/learn/distributed.py): each rank its own robots
  (num_envs per rank) and environment seed (the run's seed + rank), rank 0 alone writes the run folder;
  all ranks stop at the same iteration when any is asked to.
- Every run ends with its policy file (`policy.pt`, what `load_policy` reads; a stage-2 run's
  `selector.pt`, what `load_selector` reads) beside its checkpoints.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import signal
import time

import torch

from mujica.config import ConfigError, Interrupted, check_output_dir
from mujica.learn import checkpoint, distributed
from mujica.learn.config import TrainConfig, learner_device
from mujica.learn.policy import load_policy, read_warm_start, resolve_policy, save_policy
from mujica.learn.checkpoint import SELECTOR_ALGO
from mujica.learn.selector import SelectorConfig, load_selector, read_selector_start, save_selector


def check_runnable(cfg: TrainConfig | SelectorConfig) -> None:
    """What a config cannot tell by itself: this machine's devices and installed extras, and a
    stage-2 run's stage-1 policy file."""
    if isinstance(cfg, SelectorConfig):
        if not cfg.policy:
            raise ConfigError("config field 'SelectorConfig.policy' must name the stage-1 policy (--policy)")
        path = resolve_policy(cfg.policy)
        if not os.path.isfile(path):
            where = checkpoint.folder_hint(path) if os.path.isdir(path) else ""
            raise checkpoint.CheckpointError(f"--policy '{cfg.policy}': no policy file or checkpoint there{where}")
    for field, name in (("device", cfg.device), ("env.sim_device", cfg.env.sim_device)):
        if name.startswith("cuda") and not torch.cuda.is_available():
            raise ConfigError(f"{field}={name!r}: this machine has no CUDA device")
    if cfg.env.backend == "warp" and importlib.util.find_spec("mujoco_warp") is None:
        raise ConfigError("env.backend='warp' needs MuJoCo Warp: pip install -e '.[gpu]'")
    check_output_dir(cfg.log_root, "log_root")


def _new_run_dir(cfg: TrainConfig, suffix: str = "") -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = os.path.join(cfg.log_root, f"{stamp}{'_' + cfg.run_name if cfg.run_name else ''}{suffix}")
    log_dir, n = base, 1
    while os.path.exists(log_dir):  # two runs started in the same second get their own folders
        log_dir, n = f"{base}-{n}", n + 1
    return log_dir


def _write_json(path: str, data: dict) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2)
    os.replace(tmp, path)


def _config_class(header: dict) -> type:
    return SelectorConfig if header["algo"] == SELECTOR_ALGO else TrainConfig


def rank_env(cfg: TrainConfig | SelectorConfig, world: distributed.World):
    """This rank's environment config: its own seed (the run's + rank) and, on CUDA, its own GPU."""
    if not world.distributed:
        return cfg.env
    env = cfg.env.override(f"seed={cfg.env.seed + world.rank}")
    if cfg.env.backend == "warp":
        sim = "cuda" if cfg.env.sim_device == "auto" and torch.cuda.is_available() else cfg.env.sim_device
        env = env.override(f"sim_device={distributed.rank_device(world, sim)!r}")
    return env


def _make_runner(cfg: TrainConfig | SelectorConfig, log_dir: str, world: distributed.World):
    from mujica.env import MujicaEnv

    torch.manual_seed(cfg.env.seed)  # the same on every rank: the networks start equal (and are checked)
    device = distributed.rank_device(world, learner_device(cfg))
    if isinstance(cfg, SelectorConfig):
        from mujica.learn.selector import SelectorRunner

        return SelectorRunner(cfg, log_dir=log_dir, device=device, world=world)
    env = MujicaEnv(rank_env(cfg, world))
    if cfg.algo == "p3o":
        from mujica.learn.runner import P3ORunner

        return P3ORunner(env, cfg, log_dir=log_dir, device=device, world=world)
    from mujica.learn.ppo_baseline import RslRlPPORunner

    return RslRlPPORunner(env, cfg, log_dir=log_dir, device=device, world=world)


def _join(runner, world: distributed.World) -> None:
    """The ranks start from rank 0's networks; then each draws from its own global random stream."""
    runner.join_ranks()
    if world.distributed:
        torch.manual_seed(runner.train_cfg.env.seed + distributed.RANK_STREAM * world.rank)


def _leaders(value, world: distributed.World):
    """Rank 0's value on every rank (a run folder's name: only rank 0 picks it)."""
    return distributed.gather_objects(value if world.leader else None, world)[0]


def start_world(cfg: TrainConfig | SelectorConfig, world: distributed.World) -> None:
    """Join the other ranks and say, once, how the run is split."""
    distributed.init(world, learner_device(cfg))
    if world.distributed and world.leader:
        print(f"data-parallel: {world.size} ranks x {cfg.env.num_envs} robots = {world.size * cfg.env.num_envs} "
              f"robots per step ({'NCCL' if learner_device(cfg).startswith('cuda') else 'gloo'}); seeds "
              f"{cfg.env.seed}..{cfg.env.seed + world.size - 1}; rank 0 writes the run folder", flush=True)


def _resolve_resume(resume: str) -> tuple[str, dict, dict]:
    """(checkpoint path, state, header) of a run folder's newest checkpoint or of a checkpoint file."""
    if os.path.isdir(resume):
        return checkpoint.latest_checkpoint(resume)
    if os.path.isfile(resume):
        return (resume, *checkpoint.load_checkpoint(resume))
    raise checkpoint.CheckpointError(f"--resume '{resume}': no such run folder or checkpoint file")


COMMANDS_FILE = "commands.txt"
POLICY_FILE, SELECTOR_FILE = "policy.pt", "selector.pt"


def prepare(cfg: TrainConfig | SelectorConfig | None = None, resume: str | None = None, iterations: int | None = None,
            world: distributed.World | None = None):
    """Build a run without training: (runner, log_dir, branched_from). Everything is checked before
    anything is written; a resumed run's configuration comes from its checkpoint."""
    world = world or distributed.world_from_environment()
    branched_from = None
    if resume is None:
        if cfg is None:
            raise ConfigError("a fresh run needs a config")
        if iterations is not None:
            cfg = cfg.override(f"iterations={iterations}")
        check_runnable(cfg)
        warm = None
        if isinstance(cfg, TrainConfig) and cfg.init_from:  # read and checked before the environment is built
            source = resolve_policy(cfg.init_from)  # a path, or a shipped policy's name
            warm = read_warm_start(source, cfg.to_dict())
        elif isinstance(cfg, SelectorConfig) and cfg.init_from:
            source = cfg.init_from
            warm = read_selector_start(source, cfg)
        start_world(cfg, world)
        log_dir = _leaders(_new_run_dir(cfg) if world.leader else None, world)
        runner = _make_runner(cfg, log_dir, world)
        if warm is not None:
            runner.warm_start(source, *warm)
        _join(runner, world)
        if world.leader:
            os.makedirs(log_dir)
            _write_json(os.path.join(log_dir, "config.json"), cfg.to_dict())
        distributed.barrier(world)
        return runner, log_dir, None

    path, _, header = _resolve_resume(resume)
    config_class = _config_class(header)
    if cfg is not None and not isinstance(cfg, config_class):
        raise checkpoint.CheckpointError(f"'{path}' is a {'stage-2' if config_class is SelectorConfig else 'stage-1'} "
                                         f"checkpoint: resume it with "
                                         f"{'mujica train-selector' if config_class is SelectorConfig else 'mujica train'}")
    saved = config_class.from_dict(header["config"])
    if cfg is not None:
        checkpoint.check_compatible(header["config"], cfg.to_dict(), path, config_class=config_class)
    if iterations is not None:
        saved = saved.override(f"iterations={iterations}")
    check_runnable(saved)
    ranks = header.get("world_size", 1)
    if ranks != world.size:
        raise checkpoint.CheckpointError(f"'{path}' was saved by a run of {ranks} rank(s); resume it with as many "
                                         f"(torchrun --nproc_per_node={ranks}), not {world.size}: each rank "
                                         f"continues its own robots")
    start_world(saved, world)
    run_dir = os.path.dirname(os.path.abspath(path))
    newest = checkpoint.checkpoint_files(run_dir)[-1][1]
    log_dir = run_dir
    if os.path.abspath(newest) != os.path.abspath(path):  # continuing would overwrite newer checkpoints
        stem = os.path.basename(run_dir)
        log_dir = _leaders(_new_run_dir(saved.override(f"log_root={os.path.dirname(run_dir)!r}").override("run_name=''"),
                                        f"_from_{stem}_it{header['iteration']}") if world.leader else None, world)
        branched_from = {"checkpoint": os.path.abspath(path), "iteration": header["iteration"]}
    runner = _make_runner(saved, log_dir, world)
    runner.load(path)
    runner.join_ranks()  # (each rank's random streams come from the checkpoint)
    if world.leader:
        os.makedirs(log_dir, exist_ok=True)
        _write_json(os.path.join(log_dir, "config.json"), saved.to_dict())
        if branched_from:
            _write_json(os.path.join(log_dir, "branched_from.json"), branched_from)
    distributed.barrier(world)
    return runner, log_dir, branched_from


@contextlib.contextmanager
def _stop_on_signals():
    """A first SIGINT / SIGTERM asks the run to stop after the current iteration; a second one
    stops at once. Yields the test 'asked to stop by which signal' (0: not asked)."""
    asked = []

    def handler(signum, frame):
        if asked:
            raise KeyboardInterrupt if signum == signal.SIGINT else Interrupted(signum)
        asked.append(signum)
        print(f"\n{signal.Signals(signum).name}: saving after this iteration (again to stop at once)", flush=True)

    previous = {}
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, handler)
    except ValueError:  # not the main thread: signals stay as they are
        previous = {}
    try:
        yield lambda: asked[0] if asked else 0
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def train(cfg: TrainConfig | SelectorConfig | None = None, resume: str | None = None, iterations: int | None = None,
          minutes: float | None = None, command: str | None = None, world: distributed.World | None = None):
    """Train (stage 1, or stage 2 for a SelectorConfig) until cfg.iterations are done in total, or for `minutes` of wall time, or until
    a signal; checkpoint the last iteration and write the policy file. `resume` is a run folder or
    checkpoint to continue (its own configuration is used; `iterations` may raise the total).
    `command`: the command line, appended to the run's commands.txt with the time and iteration.
    Returns the runner; `runner.stopped` is True when it ended early (time or signal), `runner.signalled`
    the number of the signal that stopped it (0: none)."""
    if minutes is not None and not minutes > 0:
        raise ConfigError(f"--minutes must be > 0, got {minutes}")
    world = world or distributed.world_from_environment()
    try:
        runner, log_dir, branched_from = prepare(cfg, resume, iterations, world)
    except KeyboardInterrupt as err:  # building the environment takes a while: the run folder comes after it
        err.add_note("stopped before the run began: no run folder was made" if resume is None
                     else f"stopped before the resume began: '{resume}' is as it was")
        raise
    if command is not None and world.leader:  # every session of a run, as typed: what a shipped policy cites
        with open(os.path.join(log_dir, COMMANDS_FILE), "a") as f:
            f.write(f"{time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}  iteration {runner.iteration}  {command}\n")
    if branched_from and world.leader:
        print(f"resuming from {branched_from['checkpoint']} (iteration {branched_from['iteration']}) into a new "
              f"run folder, so the newer checkpoints stay: {log_dir}")
    elif resume is not None and world.leader:
        print(f"resuming {log_dir} at iteration {runner.iteration}")
    total = runner.train_cfg.iterations
    deadline = None if minutes is None else time.monotonic() + 60.0 * minutes
    with _stop_on_signals() as signalled:
        def should_stop() -> bool:  # asked after each iteration; every rank stops at the same one
            asked = bool(signalled()) or (deadline is not None and time.monotonic() >= deadline)
            return bool(distributed.total(torch.tensor([int(asked)]), world).item() > 0)

        try:
            stopped = runner.learn_until(total, should_stop)
        except distributed.RankLost as err:  # another rank is gone: this one cannot go on alone
            raise distributed.RankLost(f"{err}; the last checkpoint is {runner.last_checkpoint or 'none yet'}") from err
        except KeyboardInterrupt as err:  # the second signal: no checkpoint of this iteration
            last = runner.last_checkpoint
            err.add_note(f"stopped at once: the last checkpoint is {last} (mujica "
                         f"{'train-selector' if isinstance(runner.train_cfg, SelectorConfig) else 'train'} --resume "
                         f"{log_dir})" if last else f"stopped at once, before the first checkpoint: {log_dir} holds none")
            raise
        runner.stopped, runner.signalled = stopped, signalled()
    runner.log_dir = log_dir
    if not world.leader:
        return runner
    if runner.last_checkpoint is not None and isinstance(runner.train_cfg, SelectorConfig):
        save_selector(os.path.join(log_dir, SELECTOR_FILE), load_selector(runner.last_checkpoint))
    elif runner.last_checkpoint is not None:
        policy = load_policy(runner.last_checkpoint)
        save_policy(os.path.join(log_dir, POLICY_FILE), policy, policy.budget)
    return runner


def summary(runner) -> list[str]:
    """What a finished `mujica train` prints: where the run is and how to look at it."""
    log_dir = runner.log_dir
    lines = []
    if runner.signalled:
        lines.append(f"stopped by a signal ({signal.Signals(runner.signalled).name}) after iteration {runner.iteration}")
    stage2 = isinstance(runner.train_cfg, SelectorConfig)
    launcher = f"torchrun --nproc_per_node={runner.world.size} -m " if runner.world.distributed else ""
    lines += [f"run folder:  {log_dir}", f"checkpoint:  {runner.last_checkpoint}",
              f"{'selector:' if stage2 else 'policy:':<13}{os.path.join(log_dir, SELECTOR_FILE if stage2 else POLICY_FILE)}",
              f"look at it:  tensorboard --logdir {log_dir}",
              f"continue:    {launcher}mujica{'.cli' if launcher else ''} {'train-selector' if stage2 else 'train'} "
              f"--resume {log_dir} --iterations N   (or --minutes M)"]
    return lines
