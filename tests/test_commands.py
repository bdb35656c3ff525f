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


# --- an export's metadata checked against the robot before anything moves ------------------------
def _edited(tmp_path, name: str, edit) -> str:
    """The shipped flat policy's export with its metadata edited by `edit(doc, plain)`: a real ONNX file."""
    import json

    import onnx

    model = onnx.load(FLAT_ONNX)
    plain = {p.key: p.value for p in model.metadata_props}
    doc = json.loads(plain["mujica"])
    edit(doc, plain)
    plain["mujica"] = json.dumps(doc)
    onnx.helper.set_model_props(model, plain)
    out = str(tmp_path / f"{name}.onnx")
    onnx.save(model, out)
    return out


def _set(section, key, value):
    def edit(doc, plain):
        (doc["spec"] if section is None else doc["spec"][section])[key] = value
    return edit


BAD_METADATA = {
    "dt_100hz": (_set(None, "control_dt", 0.01), "spec.control_dt = 0.01: the Go2-W's policy runs every 0.02 s (50 Hz)"),
    "dt_negative": (_set(None, "control_dt", -0.02), "spec.control_dt = -0.02: outside (0, 1]"),
    "dt_zero": (_set(None, "control_dt", 0), "spec.control_dt = 0: outside (0, 1]"),
    "dt_nan": (_set(None, "control_dt", float("nan")), "spec.control_dt = NaN: not a finite number"),
    "kp_zero": (_set("action", "kp", 0.0), "spec.action.kp = 0.0: outside [10, 100]"),
    "scale_x10": (_set("action", "leg_action_scale", 2.5), "spec.action.leg_action_scale = 2.5: outside (0, 0.5]"),
    "pose": (_set("action", "default_joint_pos", [0.0] * 16), "spec.action.default_joint_pos = [0.0"),
    "plain_joint_order": (lambda doc, plain: plain.update(joint_order='["FL_hip_joint"]'),
                          'joint_order = ["FL_hip_joint"]: not what its spec says'),
    "plain_kp": (lambda doc, plain: plain.update(kp="80.0"), "kp = 80.0: not what its spec says (40.0)"),
}


@pytest.mark.parametrize("case", sorted(BAD_METADATA))
def test_an_export_whose_physical_facts_are_not_the_robot_s_is_refused_naming_the_field(tmp_path, case):
    from mujica.deploy.onnx_policy import OnnxPolicy, OnnxPolicyError

    edit, expected = BAD_METADATA[case]
    path = _edited(tmp_path, case, edit)
    with pytest.raises(OnnxPolicyError) as err:
        OnnxPolicy(path)
    message = str(err.value)
    assert message.startswith(f"'{path}': metadata {expected}") and "\n" not in message, message
    with pytest.raises(SystemExit) as exit_:  # sim2sim: before the scene is built
        cli.main(["sim2sim", "--onnx", path, "--seconds", "0.1"])
    assert expected in _one_line(exit_)


def test_deploy_refuses_bad_metadata_before_it_opens_the_link(tmp_path):
    path = _edited(tmp_path, "dt_zero", BAD_METADATA["dt_zero"][0])
    run = subprocess.run([sys.executable, "-m", "mujica.cli", "deploy", "--onnx", path, "--domain", "7",
                          "--seconds", "1"], capture_output=True, text=True, env=ENV, timeout=60)
    assert run.returncode == 1 and "Traceback" not in run.stderr, run.stderr
    assert run.stderr.strip().splitlines() == [f"mujica: config error: '{path}': metadata spec.control_dt = 0: "
                                               "outside (0, 1]; not a policy for this robot (export it again with "
                                               "this mujica)"]


# --- sim2sim and deploy: commands in range, valid JSON, exit status ------------------------------
@pytest.mark.parametrize("script, why", [
    ("0:nan,0,0", "vx nan is outside the policy's command range [-1, 1]"),
    ("0:inf,0,0", "vx inf is outside the policy's command range [-1, 1]"),
    ("0:100,0,0", "vx 100 is outside the policy's command range [-1, 1]"),
    ("0:0,0,-3", "wz -3 is outside the policy's command range [-1, 1]"),
    ("0:0.9,0.9,0", "planar speed 1.27279 m/s is over the policy's 1 m/s"),
    ("nan:0.5,0,0", "its time nan s must be finite and >= 0"),
])
def test_a_command_script_outside_the_policy_s_range_is_refused_in_one_line(script, why):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["sim2sim", "--onnx", FLAT_ONNX, "--script", script, "--seconds", "0.1"])
    assert _one_line(exit_) == f"mujica: config error: command script segment '{script}': {why}"


def test_sim2sim_refuses_a_level_without_a_terrain_and_prints_strict_json(capsys):
    import json

    with pytest.raises(SystemExit) as exit_:
        cli.main(["sim2sim", "--onnx", FLAT_ONNX, "--level", "3", "--seconds", "0.1"])
    assert _one_line(exit_) == "mujica: config error: --level 3 needs --terrain: on flat ground there is no level"
    cli.main(["sim2sim", "--onnx", FLAT_ONNX, "--seconds", "0.1"])  # over before the policy runs: nothing measured
    line = capsys.readouterr().out.strip().splitlines()[-1]
    result = json.loads(line, parse_constant=lambda c: pytest.fail(f"{c} is not JSON"))
    assert result["mean_velocity"] is None and result["tracking_error"] is None and result["faults"] == []


def test_deploy_names_a_missing_interface_or_a_bad_domain_in_one_line_and_leaves_the_signals_as_they_were():
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGTSTP)}
    with pytest.raises(SystemExit) as exit_:
        cli.main(["deploy", "--onnx", FLAT_ONNX, "--interface", "nosuch0", "--seconds", "1"])
    assert _one_line(exit_).startswith("mujica: config error: --interface 'nosuch0': no such network interface here (")
    with pytest.raises(SystemExit) as exit_:
        cli.main(["deploy", "--onnx", FLAT_ONNX, "--domain", "999", "--seconds", "1"])
    assert _one_line(exit_) == "mujica: config error: --domain 999: a DDS domain id is 0-232"
    assert {sig: signal.getsignal(sig) for sig in before} == before


def test_deploy_without_a_robot_says_so_in_one_line_exits_1_and_logs_mujica_s_lines_only():
    """No LowState is no config error; the log's times count from the start; MUJOCO_GL's PyOpenGL note stays out."""
    import re

    pytest.importorskip("cyclonedds", reason="DDS unavailable: the cyclonedds package is not installed")
    domain = 100 + (os.getpid() + 75) % 100  # nobody serves it
    run = subprocess.run([sys.executable, "-m", "mujica.cli", "deploy", "--onnx", FLAT_ONNX, "--domain", str(domain),
                          "--seconds", "1"], capture_output=True, text=True, env={**ENV, "MUJOCO_GL": "egl"}, timeout=60)
    assert run.returncode == 1 and "Traceback" not in run.stderr, run.stderr
    lines = run.stderr.strip().splitlines()
    assert lines[-1].startswith("mujica deploy: no LowState from the robot within 5 s"), lines
    assert "config error" not in run.stderr and "OpenGL" not in run.stderr, lines
    times = [float(t) for t in re.findall(r" t=(\d+\.\d+) ", run.stderr)]
    assert times and max(times) < 30.0, lines  # since the program's start, not the machine's boot


def test_deploy_exits_non_zero_when_the_robot_goes_quiet_and_the_safety_layer_damps():
    import json

    pytest.importorskip("cyclonedds", reason="DDS unavailable: the cyclonedds package is not installed")
    from conftest import EmulatorProcess

    domain = 100 + (os.getpid() + 60) % 100
    server = EmulatorProcess(domain)
    deploy = subprocess.Popen([sys.executable, "-m", "mujica.cli", "deploy", "--onnx", FLAT_ONNX, "--domain",
                               str(domain), "--seconds", "8", "--stand-s", "0.5"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        for line in deploy.stderr:  # the robot stands and the policy drives: then the robot dies
            if "STAND_UP -> POLICY" in line:
                break
    finally:
        server.process.kill()
        server.process.wait()
    out, err = deploy.communicate(timeout=60)
    assert deploy.returncode == 1 and "Traceback" not in err, err
    transitions = json.loads(out.strip().splitlines()[-1])["transitions"]
    assert "POLICY -> DAMPING: stale state" in transitions[-1], transitions
    assert err.strip().splitlines()[-1].startswith("mujica deploy: the safety layer stopped the policy: t=")


def test_sim2sim_exits_1_when_the_safety_layer_takes_the_robot_from_the_policy(tmp_path, capsys):
    """A policy whose weights are NaN (a damaged export): its targets are refused, the robot damped, and
    the run says it did not do its job."""
    import json

    import numpy as np
    import onnx
    from onnx import numpy_helper

    model = onnx.load(FLAT_ONNX)
    for init in model.graph.initializer:
        if init.data_type == onnx.TensorProto.FLOAT:
            init.CopyFrom(numpy_helper.from_array(np.full(numpy_helper.to_array(init).shape, np.nan, np.float32),
                                                  init.name))
    broken = str(tmp_path / "nan.onnx")
    onnx.save(model, broken)
    with pytest.raises(SystemExit) as exit_:
        cli.main(["sim2sim", "--onnx", broken, "--standing", "--seconds", "2.2"])
    assert exit_.value.code == 1
    out, err = capsys.readouterr()
    assert json.loads(out.strip().splitlines()[-1])["final_mode"] == "DAMPING"
    assert err.strip().splitlines()[-1].startswith("mujica sim2sim: the safety layer stopped the policy: t=2.")
    assert "non-finite" in err.strip().splitlines()[-1]
