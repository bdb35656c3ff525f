"""The user-facing commands as a new user meets them (issue 37): a video is replaced only by a whole
one, bad input is one line before any work, the exit status says whether the job finished."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time

import pytest

from mujica import cli

POLICIES = os.path.join(os.path.dirname(__file__), "..", "policies")
FLAT_PT = os.path.join(POLICIES, "flat_move_p3o.pt")
FLAT_ONNX = os.path.join(POLICIES, "flat_move_p3o.onnx")
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _sha(path) -> str:
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def _one_line(exit_: pytest.ExceptionInfo) -> str:
    message = str(exit_.value)
    assert "\n" not in message and "Traceback" not in message, message
    return message


# --- play ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fps", ["7", "0"])
def test_play_refuses_a_frame_rate_the_policy_rate_does_not_divide_in_one_line(tmp_path, fps):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["play", "--policy", FLAT_PT, "--task", "slope_moving", "--fps", fps, "--out", str(tmp_path / "v.mp4")])
    assert _one_line(exit_).startswith(f"mujica: config error: --fps {fps}: fps {fps} must divide the policy rate of 50 Hz")
    assert os.listdir(tmp_path) == []


def test_ctrl_c_during_play_keeps_the_old_video_and_names_the_partial_one(tmp_path):
    video = tmp_path / "v1.mp4"
    video.write_bytes(b"the old video")
    partial = tmp_path / "v1.partial.mp4"
    proc = subprocess.Popen([sys.executable, "-m", "mujica.cli", "play", "--policy", FLAT_PT, "--task", "slope_moving",
                             "--level", "1", "--fps", "10", "--out", str(video)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    deadline = time.monotonic() + 120
    while not (partial.exists() and partial.stat().st_size > 0):  # recording: some frames are out
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1]
        time.sleep(0.1)
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode in (130, -signal.SIGINT) and "Traceback" not in err, err
    assert err.strip().splitlines()[-1] == (f"mujica play: stopped by SIGINT: the partial file is '{partial}'; "
                                            f"'{video}' is as it was")
    assert video.read_bytes() == b"the old video"
    import imageio.v3 as imageio

    assert 0 < imageio.imread(partial).shape[0] < 200  # a playable video of what was recorded, not 20 s


# --- load errors that name the cause -------------------------------------------------------------
def test_a_wrong_file_is_named_for_what_it_is_and_what_to_pass_instead(tiny_runs, tiny_selector, tmp_path):
    import glob

    selector_pt, policy_pt = tiny_selector
    stage2_checkpoint = sorted(glob.glob(os.path.join(os.path.dirname(selector_pt), "model_*.pt")))[-1]
    run = tiny_runs["p3o"].log_dir
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(open(policy_pt, "rb").read()[:20_000])
    cases = [
        (["--policy", policy_pt, "--selector", policy_pt],
         f"'{policy_pt}' is a stage-1 policy file, not a skill selector: give it as --policy"),
        (["--policy", stage2_checkpoint],
         f"'{stage2_checkpoint}' is a stage-2 (skill selector) checkpoint, not a policy: give it as --selector, "
         f"with the policy it drives, '{policy_pt}', as --policy"),
        (["--policy", str(truncated)], f"'{truncated}' cannot be read as a policy file: truncated or corrupt"),
        (["--policy", run], f"'{run}' is a folder, not a policy file: pass its policy.pt "
                            f"('{os.path.join(run, 'policy.pt')}') as --policy"),
    ]
    for args, expected in cases:
        with pytest.raises(SystemExit) as exit_:
            cli.main(["eval", *args, "--out", str(tmp_path / "e")])
        assert _one_line(exit_).startswith(f"mujica: {expected}"), (args, str(exit_.value))
    assert not (tmp_path / "e").exists()
