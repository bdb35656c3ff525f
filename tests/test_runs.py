"""Runs never lose data: refused resumes write nothing, resumes take the run's own configuration,
older checkpoints branch, signals save, divergence stops with a message, bad input is refused before
any work, checkpoint discovery, bench children, and what a finished run prints."""

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest
import torch

from mujica import bench, cli
from mujica.learn import checkpoint
from mujica.learn.runner import TrainingDiverged
from mujica.presets import preset
from mujica.train import train

TINY = ("env.num_envs=16", "env.num_threads=1", "num_steps_per_env=8", "iterations=3", "save_interval=1",
        "device='cpu'", "env.terrain.num_levels=2", "env.skills.move.rows=(1, 0, 0, 0, 0, 0)",
        "env.skills.recover.rows=(1, 0, 0, 0, 0, 0)", "env.skills.climb.rows=1")


def tiny(tmp_path, *more, name="cpu"):
    cfg = preset(name)
    for item in (*TINY, f"log_root={str(tmp_path / 'runs')!r}", *more):
        cfg = cfg.override(item)
    return cfg


def snapshot(folder) -> dict:
    """Every file under folder with its content hash: what 'nothing was written' compares."""
    out = {}
    for root, _, files in os.walk(folder):
        for f in files:
            path = os.path.join(root, f)
            with open(path, "rb") as fh:
                out[os.path.relpath(path, folder)] = hashlib.sha256(fh.read()).hexdigest()
    return out


def cli_args(tmp_path, *more):
    return [x for item in (*TINY, f"log_root={str(tmp_path / 'runs')!r}", *more) for x in ("--set", item)]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A 3-iteration P3O run on a tiny grid, checkpoints model_1..3."""
    tmp = tmp_path_factory.mktemp("run")
    return train(tiny(tmp)).log_dir


# --- resume ----------------------------------------------------------------------------------------
def test_a_refused_resume_writes_nothing(finished_run, tmp_path):
    before = snapshot(finished_run)
    with pytest.raises(checkpoint.CheckpointError, match="env.num_envs=16 -> 8"):
        train(tiny(tmp_path, "env.num_envs=8"), resume=finished_run)
    with pytest.raises(SystemExit, match="--num-envs cannot be used with --resume"):
        cli.main(["train", "--resume", finished_run, "--num-envs", "8"])
    assert snapshot(finished_run) == before  # no config.json rewritten, no events file added


def test_a_mistyped_resume_path_writes_into_no_folder(finished_run):
    parent = os.path.dirname(finished_run)
    before = snapshot(parent)
    with pytest.raises(SystemExit, match="no such run folder or checkpoint file"):
        cli.main(["train", "--resume", os.path.join(finished_run, "typo")])
    assert snapshot(parent) == before


def test_resume_takes_the_runs_own_configuration(tmp_path):
    run = train(tiny(tmp_path, "iterations=1", "env.skills.move.rewards.action_rate=-0.02")).log_dir
    # the run is not the cpu preset: only the run itself knows its grid, sizes and reward weights
    cli.main(["train", "--resume", run, "--iterations", "2"])
    path, state, header = checkpoint.latest_checkpoint(run)
    assert header["iteration"] == 2 and path.endswith("model_2.pt")
    assert header["config"]["env"]["skills"]["move"]["rewards"]["action_rate"] == -0.02
    assert header["config"]["env"]["num_envs"] == 16


def test_resuming_an_older_checkpoint_branches_and_keeps_the_newer_ones(finished_run):
    before = snapshot(finished_run)
    older = os.path.join(finished_run, "model_1.pt")
    runner = train(resume=older, iterations=2)
    assert snapshot(finished_run) == before  # model_2 and model_3 untouched
    assert runner.log_dir != finished_run and os.path.basename(runner.log_dir).endswith(
        f"_from_{os.path.basename(finished_run)}_it1")
    with open(os.path.join(runner.log_dir, "branched_from.json")) as f:
        assert json.load(f) == {"checkpoint": os.path.abspath(older), "iteration": 1}
    assert sorted(os.listdir(runner.log_dir)) == sorted(
        ["branched_from.json", "config.json", "model_2.pt", "policy.pt", *[f for f in os.listdir(runner.log_dir)
                                                                          if f.startswith("events.")]])
    # the branch continued from iteration 1 exactly as the original did
    a = torch.load(os.path.join(finished_run, "model_2.pt"), weights_only=False)["p3o"]["model"]
    b = torch.load(os.path.join(runner.log_dir, "model_2.pt"), weights_only=False)["p3o"]["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


# --- checkpoint discovery --------------------------------------------------------------------------
def test_discovery_counts_only_our_files_and_names_the_older_one_when_the_newest_is_broken(finished_run, tmp_path):
    run = tmp_path / "copy"
    run.mkdir()
    for name in ("model_1.pt", "model_2.pt"):
        with open(os.path.join(finished_run, name), "rb") as src, open(run / name, "wb") as dst:
            dst.write(src.read())
    for stray in ("model_best.pt", "model_9.pt.tmp", "notes_model_12.pt"):
        (run / stray).write_bytes(b"not a checkpoint")
    (run / "model_7.pt").mkdir()  # a folder is no checkpoint either
    assert [i for i, _ in checkpoint.checkpoint_files(str(run))] == [1, 2]
    assert checkpoint.latest_checkpoint(str(run))[0].endswith("model_2.pt")
    (run / "model_3.pt").write_bytes(b"\x80\x02truncated")  # the newest, cut short
    with pytest.raises(checkpoint.CheckpointError, match=r"newest checkpoint cannot be used.*model_3.pt.*cannot be "
                                                         r"read.*the one before it is '.*model_2.pt'"):
        checkpoint.latest_checkpoint(str(run))
    with pytest.raises(SystemExit, match="model_2.pt"):
        cli.main(["train", "--resume", str(run)])
    torch.save({"weights": 1}, run / "model_4.pt")  # well formed, but not ours
    with pytest.raises(checkpoint.CheckpointError, match="not written by mujica train"):
        checkpoint.latest_checkpoint(str(run))


def test_checkpoints_are_written_atomically(tmp_path, monkeypatch):
    path = str(tmp_path / "model_1.pt")
    checkpoint.atomic_save({"a": 1}, path)

    def crash(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(OSError):
        checkpoint.atomic_save({"a": 2}, path)
    assert torch.load(path) == {"a": 1}  # the old file, whole


# --- stopping: signals, time, divergence -----------------------------------------------------------
SHIPPED_POLICY = os.path.join(os.path.dirname(__file__), "..", "policies", "flat_move_p3o.pt")


@pytest.mark.parametrize("command, sig", [("train", signal.SIGINT), ("train", signal.SIGTERM),
                                          ("train-selector", signal.SIGTERM)])
def test_a_signal_saves_a_checkpoint_says_how_to_resume_and_exits_non_zero(tmp_path, command, sig):
    """Stopped by a signal, the run is saved and resumable, but not the iterations asked for: 128 + signum."""
    policy = ["--policy", SHIPPED_POLICY] if command == "train-selector" else []
    args = [sys.executable, "-m", "mujica.cli", command, *policy,
            *cli_args(tmp_path, "iterations=100000", "save_interval=1000")]
    err = open(tmp_path / "stderr", "w+")
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=err, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.monotonic() + 120
    while max(map(int, re.findall(r"(\d+)/100000", open(tmp_path / "stderr").read())), default=0) < 2:
        assert proc.poll() is None and time.monotonic() < deadline, open(tmp_path / "stderr").read()
        time.sleep(0.2)  # tqdm's bar: at least two iterations done
    proc.send_signal(sig)
    out, _ = proc.communicate(timeout=120)
    stderr = open(tmp_path / "stderr").read()
    assert proc.returncode == 128 + sig, stderr
    assert "Traceback" not in stderr and "stopped by a signal" in out and f"mujica {command} --resume" in out
    run_dir = json.loads(out.strip().splitlines()[-1])["run_dir"]
    path, _, header = checkpoint.latest_checkpoint(run_dir)
    assert header["iteration"] >= 2
    assert os.path.exists(os.path.join(run_dir, "selector.pt" if command == "train-selector" else "policy.pt"))


def test_a_second_signal_before_the_first_checkpoint_says_there_is_none(tmp_path):
    """Stopped at once in its first iteration, a stage-2 run names its folder and says it holds no checkpoint
    (not 'the last periodic checkpoint is in the run folder')."""
    args = [sys.executable, "-m", "mujica.cli", "train-selector", "--policy", SHIPPED_POLICY,
            *cli_args(tmp_path, "iterations=100000", "save_interval=1000", "num_steps_per_env=400")]
    err = open(tmp_path / "stderr", "w+")
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=err, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.monotonic() + 120
    while "0/100000" not in open(tmp_path / "stderr").read():  # the first iteration is under way
        assert proc.poll() is None and time.monotonic() < deadline, open(tmp_path / "stderr").read()
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=120)
    stderr = open(tmp_path / "stderr").read()
    assert proc.returncode in (130, -signal.SIGINT) and "Traceback" not in stderr, stderr
    (run_dir,) = [os.path.join(tmp_path, "runs", d) for d in os.listdir(tmp_path / "runs")]
    assert stderr.strip().splitlines()[-1] == ("mujica train-selector: stopped by SIGINT: stopped at once, before the "
                                               f"first checkpoint: {run_dir} holds none")
    assert checkpoint.checkpoint_files(run_dir) == []


def test_minutes_is_a_wall_time_budget_with_a_final_checkpoint(tmp_path):
    runner = train(tiny(tmp_path, "iterations=100000", "save_interval=1000"), minutes=0.001)
    assert runner.stopped and runner.iteration == 1
    assert runner.last_checkpoint.endswith("model_1.pt") and os.path.exists(runner.last_checkpoint)


def test_a_run_whose_robots_all_diverge_stops_naming_the_last_good_checkpoint(tmp_path, monkeypatch):
    from mujica.sim.cpu import BatchSimulator

    original = BatchSimulator.take_failed
    calls = {"n": 0}

    def all_fail_from_the_second_iteration(self):
        calls["n"] += 1
        failed = original(self)
        return torch.ones_like(failed) if calls["n"] > 8 else failed  # 8 steps per iteration

    monkeypatch.setattr(BatchSimulator, "take_failed", all_fail_from_the_second_iteration)
    with pytest.raises(TrainingDiverged, match=r"iteration 2: every robot's simulation failed.*last good checkpoint "
                                               r"is .*model_1.pt"):
        train(tiny(tmp_path))


@pytest.mark.parametrize("name", ["cpu", "ppo"])
def test_non_finite_losses_stop_the_run(tmp_path, monkeypatch, name):
    cfg = tiny(tmp_path, "iterations=2", name=name)
    # poison the critic: the value loss becomes NaN in the first update
    from rsl_rl.modules import MLP

    forward = MLP.forward
    monkeypatch.setattr(MLP, "forward", lambda self, x: forward(self, x) * float("nan") if x.shape[-1] == 270 else
                        forward(self, x))
    with pytest.raises(TrainingDiverged, match=r"iteration 1: non-finite .*last good checkpoint is none yet"):
        train(cfg)


# --- bad input, refused before any work ------------------------------------------------------------
@pytest.mark.parametrize("argv, message", [
    (["--set", "actor_hidden_dims=()"], "'TrainConfig.actor_hidden_dims' must hold at least one value"),
    (["--set", "critic_hidden_dims=(64, 0)"], "out of range: must be >= 1"),
    (["--set", "estimator.frame_dims=()"], "'EstimatorConfig.frame_dims' must hold at least one value"),
    (["--set", "device='tpu'"], "not a device"),
    (["--set", "env.sim_device='gpu0'"], "not a device"),
    (["--preset", "bogus"], "unknown preset 'bogus'"),
    (["--config", "/nonexistent/cfg.json"], "--config '/nonexistent/cfg.json': No such file"),
])
def test_bad_train_input_is_one_line_and_leaves_no_run_folder(tmp_path, argv, message):
    with pytest.raises(SystemExit, match=message) as err:
        cli.main(["train", *cli_args(tmp_path), *argv])
    assert "\n" not in str(err.value)
    assert not os.path.exists(tmp_path / "runs")


def test_bad_config_files_and_non_finite_values_are_refused(tmp_path):
    (tmp_path / "broken.json").write_text("{not json")
    with pytest.raises(SystemExit, match="is not JSON"):
        cli.main(["train", "--config", str(tmp_path / "broken.json")])
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(SystemExit, match="must hold a JSON object"):
        cli.main(["train", "--config", str(tmp_path / "list.json")])
    data = tiny(tmp_path).to_dict()
    data["p3o"]["learning_rate"] = float("nan")
    (tmp_path / "nan.json").write_text(json.dumps(data))  # json writes NaN, and reads it back
    with pytest.raises(SystemExit, match="'P3OConfig.learning_rate' = nan must be finite"):
        cli.main(["train", "--config", str(tmp_path / "nan.json")])
    assert not os.path.exists(tmp_path / "runs")


def test_unwritable_outputs_missing_devices_and_extras_are_refused(tmp_path, monkeypatch):
    (tmp_path / "a_file").write_text("")
    with pytest.raises(SystemExit, match="log_root .*a_file' is a file, not a folder"):
        cli.main(["train", *cli_args(tmp_path, f"log_root={str(tmp_path / 'a_file' / 'runs')!r}")])
    for what in ("compare", "constraint"):
        with pytest.raises(SystemExit, match="--out .*is a file, not a folder"):
            cli.main(["bench", what, "--out", str(tmp_path / "a_file" / "plot.png")])
    with pytest.raises(SystemExit, match="--out .*must end in .png"):
        cli.main(["bench", "compare", "--out", str(tmp_path / "plot.jpg")])
    with pytest.raises(SystemExit, match="--out .*is a folder"):
        cli.main(["terrain", "preview", "--out", str(tmp_path)])
    if not torch.cuda.is_available():
        with pytest.raises(SystemExit, match="device='cuda': this machine has no CUDA device"):
            cli.main(["train", *cli_args(tmp_path, "device='cuda'")])
    import importlib.util

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "mujoco_warp" else find_spec(name, *a))
    with pytest.raises(SystemExit, match="env.backend='warp' needs MuJoCo Warp"):
        cli.main(["train", *cli_args(tmp_path, "env.backend='warp'")])
    assert not os.path.exists(tmp_path / "runs")


@pytest.mark.parametrize("argv", [["bench", "env", "--seconds", "0"], ["bench", "compare", "--seeds", "0"],
                                  ["bench", "env", "--num-envs", "-4"], ["train", "--minutes", "nan"],
                                  ["train", "--iterations", "0"]])
def test_non_positive_counts_and_durations_are_refused_by_the_parser(argv, capsys):
    with pytest.raises(SystemExit):
        cli.main(argv)
    assert "must be > 0" in capsys.readouterr().err


# --- what a run tells its user, and the benchmark children -----------------------------------------
def test_a_finished_train_prints_where_the_run_is_and_how_to_look_at_it(tmp_path, capsys):
    cli.main(["train", *cli_args(tmp_path, "iterations=1")])
    out = capsys.readouterr().out
    run_dir = json.loads(out.strip().splitlines()[-1])["run_dir"]
    assert f"run folder:  {run_dir}" in out and f"tensorboard --logdir {run_dir}" in out
    assert f"mujica train --resume {run_dir}" in out and os.path.exists(os.path.join(run_dir, "policy.pt"))


def test_bench_compare_twice_in_one_folder(tmp_path):
    kw = dict(iterations=1, seeds=1, num_envs=8, log_root=str(tmp_path / "compare"),
              overrides=("num_steps_per_env=4",))
    first = bench.bench_compare(out=str(tmp_path / "a.png"), **kw)
    second = bench.bench_compare(out=str(tmp_path / "b.png"), **kw)  # same names, same folder
    assert first["env_steps"] == second["env_steps"] == 32 and os.path.exists(tmp_path / "b.png")
    assert len(os.listdir(tmp_path / "compare")) == 4


def test_a_failing_benchmark_child_is_shown_and_its_sibling_stopped(tmp_path):
    slow = ["train", "--preset", "flat", "--num-envs", "8", "--iterations", "100000",
            "--set", f"log_root={str(tmp_path / 'slow')!r}"]
    start = time.monotonic()
    with pytest.raises(RuntimeError, match="unknown config field 'env.bogus'"):
        bench._run_parallel([slow, ["train", "--set", "env.bogus=1"]], parallel=2)
    assert time.monotonic() - start < 60  # the slow sibling did not run on
    time.sleep(0.5)
    ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    assert str(tmp_path / "slow") not in ps
