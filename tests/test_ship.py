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
    (report / "report.md").write_text("# r\n\n![a figure](fig.png)\n")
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


# --- nothing overwritten, nothing half-written (issue 37) ----------------------------------------
def _hashes(folder) -> dict:
    import hashlib

    return {os.path.relpath(os.path.join(root, f), folder): hashlib.sha256(open(os.path.join(root, f), "rb").read()).hexdigest()
            for root, _, files in os.walk(folder) for f in files}


def test_shipping_a_name_twice_is_refused_naming_what_is_there_and_force_replaces_the_whole_set(
        run_dir, tiny_selector, tmp_path):
    out = tmp_path / "policies"
    evals = tmp_path / "eval"
    evals.mkdir()
    (evals / "results.json").write_text("{}")
    ship(run_dir, "a", str(out), eval_dir=str(evals))
    before = _hashes(out)
    selector_run = os.path.dirname(tiny_selector[0])
    with pytest.raises(ConfigError, match=r"already holds a\.pt, a\.onnx, a_eval, a\.json: a stage-1 policy shipped "
                                          r"from .*--force"):
        ship(selector_run, "a", str(out))
    assert _hashes(out) == before  # refused before any work
    ship(selector_run, "a", str(out), force=True)
    assert sorted(os.listdir(out)) == ["a.json", "a.onnx", "a.pt"]  # the old policy's evaluation went with it
    with open(out / "a.json") as f:
        assert "selector" in json.load(f)["files"]


def test_an_interrupted_ship_leaves_the_old_set_whole(run_dir, tiny_selector, tmp_path, monkeypatch):
    """Ctrl-C while the new set is written (here: during its export): the old set stays, whole."""
    import mujica.deploy.export as export

    out = tmp_path / "policies"
    ship(run_dir, "a", str(out))
    before = _hashes(out)

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(export, "export_selector_onnx", interrupted)
    with pytest.raises(KeyboardInterrupt) as caught:
        ship(os.path.dirname(tiny_selector[0]), "a", str(out), force=True)
    assert _hashes(out) == before and sorted(os.listdir(out)) == ["a.json", "a.onnx", "a.pt"]  # no staging left
    assert "is as it was" in caught.value.__notes__[0]


def test_ship_refuses_an_output_folder_it_cannot_write_in_one_line(run_dir, tmp_path, capsys):
    from mujica import cli

    (tmp_path / "a_file").write_text("")
    with pytest.raises(SystemExit, match="--out .*is a file, not a folder"):
        cli.main(["ship", run_dir, "--name", "x", "--out", str(tmp_path / "a_file")])
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        read_only = str(locked) if not os.access(locked, os.W_OK) else "/proc"  # root writes anywhere but /proc
        with pytest.raises(SystemExit, match="not writable"):
            cli.main(["ship", run_dir, "--name", "x", "--out", read_only])
    finally:
        locked.chmod(0o700)


def test_ship_copies_the_report_not_the_stale_figures_beside_it(run_dir, tmp_path):
    report = tmp_path / "report"
    report.mkdir()
    (report / "report.md").write_text("# r\n\n![fig](fig.png)\n")
    (report / "fig.png").write_bytes(b"png")
    (report / "stale.png").write_bytes(b"old")  # an older report's figure
    out = ship(run_dir, "r", str(tmp_path / "policies"), report_dir=str(report))
    assert sorted(os.listdir(os.path.dirname(out["report"]))) == ["fig.png", "report.md"]


def test_ctrl_c_while_ship_starts_is_one_line_and_exit_130(tmp_path):
    """A Ctrl-C in the first seconds (the imports) is no traceback: one line saying what was kept."""
    import signal
    import subprocess
    import sys
    import time

    proc = subprocess.Popen([sys.executable, "-m", "mujica.cli", "ship", str(tmp_path), "--name", "x",
                             "--out", str(tmp_path / "p")], stderr=subprocess.PIPE, text=True)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    # 130, or killed by SIGINT where Python saw the interrupt pass through C code (a shell reads both as 130)
    assert proc.returncode in (130, -signal.SIGINT) and "Traceback" not in err, err
    assert err.strip() == "mujica ship: stopped by SIGINT: nothing was shipped: --out is as it was"
    assert not (tmp_path / "p").exists()
