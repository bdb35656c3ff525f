"""Training runs, atomic checkpoints, resume, refusal of a foreign checkpoint, and the CLI."""

import glob
import json
import os

import pytest
import torch

from mujica import cli
from mujica.config import ConfigError
from mujica.train import TrainConfig, latest_checkpoint, preset, train


def tiny(tmp_path, **over) -> TrainConfig:
    cfg = preset("cpu")
    for item in (
        "env.num_envs=16", "env.num_threads=1", "num_steps_per_env=8", "iterations=3", "save_interval=2",
        f"log_root={str(tmp_path)!r}", "device='cpu'",
    ):
        cfg = cfg.override(item)
    for k, v in over.items():
        cfg = cfg.override(f"{k}={v!r}")
    return cfg


def test_train_writes_whole_checkpoints_and_resumes(tmp_path):
    cfg = tiny(tmp_path)
    runner = train(cfg)
    run_dir = runner.logger.log_dir
    files = sorted(os.path.basename(f) for f in glob.glob(os.path.join(run_dir, "model_*.pt")))
    assert files == ["model_0.pt", "model_2.pt"]
    assert not glob.glob(os.path.join(run_dir, "*.tmp"))
    assert glob.glob(os.path.join(run_dir, "events.out.tfevents.*"))  # TensorBoard log
    state = torch.load(latest_checkpoint(run_dir), weights_only=False)
    assert state["iter"] == 2 and "optimizer_state_dict" in state and "env_rng" in state["mujica"]
    # the actor's observation normalizer travels with it
    assert any("obs_normalizer" in k for k in state["actor_state_dict"])

    longer = cfg.override("iterations=5")
    resumed = train(longer, resume=run_dir)
    assert resumed.current_learning_iteration == 4
    assert os.path.exists(os.path.join(run_dir, "model_4.pt"))
    for key, value in state["actor_state_dict"].items():  # it learned on from the checkpoint
        if key.endswith("weight"):
            assert not torch.equal(value, resumed.alg.get_policy().state_dict()[key])


def test_foreign_checkpoint_refused(tmp_path):
    runner = train(tiny(tmp_path))
    other = tiny(tmp_path, actor_hidden_dims=(64, 64))
    with pytest.raises(ConfigError, match="actor_hidden_dims"):
        train(other, resume=runner.logger.log_dir)
    torch.save({"actor_state_dict": {}}, tmp_path / "alien.pt")
    with pytest.raises(ConfigError, match="not written by mujica train"):
        train(tiny(tmp_path), resume=str(tmp_path / "alien.pt"))


def test_cli_bench_env_prints_json(capsys):
    cli.main(["bench", "env", "--num-envs", "16", "--seconds", "0.3"])
    last = capsys.readouterr().out.strip().splitlines()[-1]
    result = json.loads(last)
    assert set(result) == {"num_envs", "terrain", "env_steps_per_s", "raw_steps_per_s", "ratio"}
    assert result["num_envs"] == 16 and result["env_steps_per_s"] > 0 and 0 < result["ratio"]


def test_cli_config_error_is_clear(tmp_path):
    with pytest.raises(SystemExit, match="config error: .*unknown config field 'env.bogus'"):
        cli.main(["train", "--set", "env.bogus=1"])


def test_bench_env_on_grid_compares_with_flat():
    from mujica import bench
    from mujica.terrain import TerrainConfig

    small = TerrainConfig(move_rows=(1, 0, 0, 0, 0, 0), recover_rows=(0,) * 6, climb_rows=1, num_levels=2)
    result = bench.bench_env(8, seconds=0.3, terrain="grid", terrain_cfg=small)
    assert result["terrain"] == "grid" and result["grid_vs_flat"] > 0 and result["flat_env_steps_per_s"] > 0
