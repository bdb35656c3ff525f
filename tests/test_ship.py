"""`mujica ship`: a trained policy into policies/ with what it needs to stand alone and be cited."""

import json
import os

import pytest
import torch

from mujica.config import ConfigError
from mujica.learn.policy import load_policy
from mujica.presets import preset
from mujica.ship import ship
from mujica.train import train

from conftest import TINY_RUN


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    cfg = preset("cpu")
    for item in (*TINY_RUN, "iterations=1", f"log_root={str(tmp_path_factory.mktemp('runs'))!r}"):
        cfg = cfg.override(item)
    runner = train(cfg, command="mujica train --preset cpu --iterations 1")
    return runner.log_dir


def test_every_training_session_records_its_command(run_dir):
    lines = open(os.path.join(run_dir, "commands.txt")).read().splitlines()
    assert len(lines) == 1 and lines[0].endswith("iteration 0  mujica train --preset cpu --iterations 1")
    train(resume=run_dir, iterations=2, command="mujica train --resume R --iterations 2")
    lines = open(os.path.join(run_dir, "commands.txt")).read().splitlines()
    assert len(lines) == 2 and lines[1].endswith("iteration 1  mujica train --resume R --iterations 2")


def test_ship_writes_the_policy_its_export_and_its_card(run_dir, tmp_path):
    evals, report = tmp_path / "eval", tmp_path / "report"
    evals.mkdir(), report.mkdir()
    (evals / "results.json").write_text("{}")
    (report / "report.md").write_text("# r")
    (report / "fig.png").write_bytes(b"png")
    out = ship(run_dir, "tiny", str(tmp_path / "policies"), str(evals), str(report), note="two iterations")
    card = json.loads(open(out["card"]).read())
    newest = sorted(f for f in os.listdir(run_dir) if f.startswith("model_"))[-1]
    assert card["source"] == os.path.join(run_dir, newest)
    assert card["note"] == "two iterations" and card["commands"][0].endswith("--iterations 1")
    assert card["budget"]["env_steps"] > 0 and card["config"]["env"]["num_envs"] == 16
    for f in ("tiny.pt", "tiny.onnx", "tiny_eval/results.json", "tiny_eval/report.md", "tiny_eval/fig.png"):
        assert os.path.isfile(tmp_path / "policies" / f)
    shipped = load_policy(out["policy"], num_envs=2)
    source = load_policy(card["source"], num_envs=2)
    obs = torch.randn(2, shipped.num_obs)
    assert torch.equal(shipped(obs), source(obs))  # the same policy, without its resume state
    assert os.path.getsize(out["policy"]) < os.path.getsize(card["source"]) / 2


def test_ship_refuses_bad_input_before_writing(run_dir, tmp_path):
    with pytest.raises(ConfigError, match="a file name"):
        ship(run_dir, "a/b", str(tmp_path / "p"))
    with pytest.raises(ConfigError, match="holds no checkpoint"):
        ship(str(tmp_path), "x", str(tmp_path / "p"))
    with pytest.raises(ConfigError, match="holds no results.json"):
        ship(run_dir, "x", str(tmp_path / "p"), eval_dir=str(tmp_path))
    assert not os.path.exists(tmp_path / "p")


def test_ship_writes_a_selector_its_export_and_its_card(tiny_selector, tmp_path):
    from mujica.deploy.onnx_selector import OnnxSelector
    from mujica.learn.selector import load_selector

    selector_pt, policy_pt = tiny_selector
    out = ship(os.path.dirname(selector_pt), "sel", out_dir=str(tmp_path))
    shipped = load_selector(out["selector"])
    assert shipped.spec["policy"]["fingerprint"] == load_selector(selector_pt).spec["policy"]["fingerprint"]
    assert OnnxSelector(out["onnx"]).policy["fingerprint"] == shipped.spec["policy"]["fingerprint"]
    with open(out["card"]) as f:
        card = json.load(f)
    assert card["drives"]["path"] == policy_pt and card["files"] == {"selector": "sel.pt", "onnx": "sel.onnx"}
