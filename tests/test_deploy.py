"""The deploy loop: its observation is the environment's, its targets are training's, it stands the
emulated robot up and the shipped flat-ground policy tracks 0.5 m/s in sim-to-sim, faults reach the
safety layer through it, and over real DDS on loopback the same program stands up and drives."""

import os
import time

import numpy as np
import pytest
import torch

from mujica.config import ConfigError
from mujica.deploy.emulator import Emulator, LocalLink
from mujica.deploy.export import export_onnx
from mujica.deploy.loop import DeployLoop, Script
from mujica.deploy.onnx_policy import OnnxPolicy
from mujica.deploy.safety import Mode
from mujica.deploy.sim2sim import sim2sim
from mujica.deploy.types import LowState
from mujica.env import MujicaEnv
from mujica.motor import Motor
from conftest import EmulatorProcess

SHIPPED = os.path.join(os.path.dirname(__file__), "..", "policies", "flat_move_p3o.onnx")


@pytest.fixture(scope="module")
def tiny_onnx(tiny_runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("onnx") / "tiny.onnx"
    export_onnx(os.path.join(tiny_runs["p3o"].log_dir, "policy.pt"), str(out))
    return str(out)


def test_scripts_parse_and_hold_their_segments():
    script = Script.parse("0:0,0,0; 1.5:0.5,0,0; 4:0,0.2,0.5:climb")
    assert script.at(0.0).command == (0.0, 0.0, 0.0) and script.at(1.49).command == (0.0, 0.0, 0.0)
    assert script.at(1.5).command == (0.5, 0.0, 0.0) and script.at(9.0).skill == "climb"
    for bad, why in (("0:1,2", "expected"), ("x:0,0,0", "expected"), ("0:0,0,0:run", "unknown skill"), ("", "at least")):
        with pytest.raises(ConfigError, match=why):
            Script.parse(bad, skills=("move", "climb", "recover"))


def test_the_loop_builds_the_environments_observation_and_training_s_targets(small_cfg, tiny_onnx):
    env = MujicaEnv(small_cfg)  # no observation noise: the exact observation
    for _ in range(5):
        obs, _, _, _ = env.step(0.3 * torch.randn(8, 16, generator=torch.Generator().manual_seed(1)))
    policy = OnnxPolicy(tiny_onnx)
    loop = DeployLoop(policy, LocalLink(), Script.parse("0:0,0,0"))
    for i in range(3):
        state = LowState(stamp=0.0, joint_pos=env.joint_pos[i].double().numpy(), joint_vel=env.joint_vel[i].double().numpy(),
                         imu_quat=env.base_quat[i].double().numpy(), imu_gyro=env.base_ang_vel_b[i].double().numpy())
        loop.last_action = env.actions[i].double().numpy()
        ours = loop.observation(state, tuple(env.commands[i].tolist()), float(env.zeta[i, 0]))
        np.testing.assert_allclose(ours, obs["policy"][i].numpy(), atol=1e-5)
    action = np.linspace(-1.0, 1.0, 16)
    motor = Motor(small_cfg.motor, 1)
    np.testing.assert_allclose(loop.targets(action), motor.targets(torch.tensor(action, dtype=torch.float32)[None])[0],
                               atol=1e-6)


def test_sim2sim_stands_up_and_the_shipped_flat_policy_tracks_half_a_metre_per_second():
    result = sim2sim(SHIPPED, script="0:0.5,0,0", seconds=8.0, lying=True)
    assert result["final_mode"] == "POLICY" and result["base_height"] > 0.3
    assert result["tracking_error"] is not None and result["tracking_error"] <= 0.15
    assert abs(result["mean_velocity"][0] - 0.5) <= 0.15
    assert [t.split(" ", 1)[1] for t in result["transitions"]] == [
        "ZERO_TORQUE -> STAND_UP: start", "STAND_UP -> POLICY: stand-up done"]


def test_sim2sim_on_an_evaluation_terrain_with_a_video(tiny_onnx, tmp_path):
    import imageio.v2 as imageio

    out = tmp_path / "s2s.mp4"
    result = sim2sim(tiny_onnx, script="0:0.3,0,0", seconds=1.0, task="slope_moving", level=2, lying=False,
                     out=str(out), fps=10, stand_s=0.2)
    assert result["task"] == "slope_moving" and result["timing"]["steps"] == 50
    assert len(imageio.mimread(str(out))) == 10


def test_a_link_that_goes_quiet_puts_the_loop_in_damping(tiny_onnx):
    link = LocalLink(Emulator(), drop_after=0.6)
    loop = DeployLoop(OnnxPolicy(tiny_onnx), link, Script.parse("0:0,0,0"), stand_s=0.2)
    loop.run(1.0, clock=link.now, advance=link.advance)
    assert loop.safety.mode is Mode.DAMPING
    assert "stale state" in loop.safety.transitions[-1][3]
    sent = []
    link.write = sent.append  # what the loop sends from now on
    loop.step(link.now())
    assert np.all(sent[-1].kp == 0) and np.all(sent[-1].kd[:12] == loop.safety.damping_kd)
    assert np.all(sent[-1].kd[12:] == loop.safety.wheel_kd)  # wheels damped at their own gain


def test_non_finite_policy_output_is_damped(tiny_onnx):
    class Broken:
        def __init__(self, policy):
            self.spec, self.reset = policy.spec, policy.reset

        def __call__(self, obs):
            return np.full(16, np.nan)

    link = LocalLink(Emulator())
    loop = DeployLoop(Broken(OnnxPolicy(tiny_onnx)), link, Script.parse("0:0,0,0"), stand_s=0.1)
    loop.run(0.4, clock=link.now, advance=link.advance)
    assert loop.safety.mode is Mode.DAMPING and "non-finite" in loop.safety.transitions[-1][3]


def test_over_dds_on_loopback_the_robot_stands_up_and_drives_forward():
    """The emulator in its own process (as the robot is), the deploy loop here, paced in real time."""
    import re

    try:
        from mujica.deploy import dds
    except ImportError as err:
        pytest.skip(f"DDS unavailable: {err}")
    domain = 100 + (os.getpid() + 50) % 100
    with EmulatorProcess(domain) as server:
        link = dds.DdsLink(domain_id=domain)
        try:
            end = time.monotonic() + 20.0
            while link.read() is None and time.monotonic() < end:
                time.sleep(0.01)
            if link.read() is None:
                pytest.skip("DDS unavailable: no LowState came back on loopback within 20 s")
            loop = DeployLoop(OnnxPolicy(SHIPPED), link, Script.parse("0:0.5,0,0"), stand_s=2.0)
            timing = loop.run(5.0)  # real time: 2 s stand-up, 3 s driving
        finally:
            link.close()
    out = server.output
    summary = re.search(r"(\d+) CRC errors, \d+ slips, base at ([\d.]+) m, x (-?[\d.]+) m", out)
    assert summary, out
    assert loop.safety.mode is Mode.POLICY, loop.safety.transitions
    crc_errors, height, x = int(summary.group(1)), float(summary.group(2)), float(summary.group(3))
    assert crc_errors == 0 and height > 0.3 and x > 0.8, out  # ~0.5 m/s for 3 s, less the start
    assert timing["period_ms_p50"] == pytest.approx(20.0, abs=2.0)


def test_a_gamepad_s_events_become_commands_skills_and_a_stop(tmp_path, tiny_onnx):
    import struct

    from mujica.deploy.loop import Gamepad

    events = [(0, -32767, 2, 1), (0, 16384, 2, 3), (0, 1, 1, 1), (0, 32767, 2 | 0x80, 0)]
    device = tmp_path / "js0"
    device.write_bytes(b"".join(struct.pack(Gamepad.EVENT, *e) for e in events))
    link = LocalLink(Emulator())
    loop = DeployLoop(OnnxPolicy(tiny_onnx), link, Script.parse("0:0,0,0"))
    pad = Gamepad(loop, str(device), max_speed=1.0, max_yaw=1.0)
    pad._thread.join(timeout=5.0)
    segment = pad.at(0.0)
    assert segment.command == pytest.approx((1.0, -1.0, -0.5), abs=1e-3) and segment.skill == "climb"
    loop.safety.start(0.0)
    pad.handle(1, 1, Gamepad.STOP_BUTTON)
    assert loop.safety.mode is Mode.DAMPING
    with pytest.raises(ConfigError, match="no gamepad"):
        Gamepad(loop, str(tmp_path / "none"))


def test_the_loop_feeds_back_the_clipped_action_and_starts_each_engagement_afresh(tiny_onnx):
    class Wild:
        def __init__(self, policy):
            self.spec, self.seen, self.resets = policy.spec, [], 0

        def reset(self):
            self.resets += 1

        def __call__(self, obs):
            self.seen.append(obs.copy())
            return np.where(np.arange(16) % 2 == 0, 50.0, -50.0)  # far past the clip

    link = LocalLink(Emulator())
    policy = Wild(OnnxPolicy(tiny_onnx))
    loop = DeployLoop(policy, link, Script.parse("0:0,0,0"), stand_s=0.1)
    loop.run(0.3, clock=link.now, advance=link.advance)
    actions = slice(6 + 3 + 16 + 16, 6 + 3 + 16 + 16 + 16)  # ang_vel, gravity, commands, joint_pos, joint_vel
    clip = policy.spec["action"]["clip"]
    assert policy.resets == 1 and np.all(policy.seen[0][actions] == 0.0)  # a fresh start: no last action
    assert np.allclose(policy.seen[1][actions], np.where(np.arange(16) % 2 == 0, clip, -clip))


def test_mujica_deploy_waits_for_the_robot_stands_it_up_drives_and_ends_in_damping():
    """The command a robot owner runs, against the emulator on loopback DDS, both as processes."""
    import json
    import re
    import subprocess
    import sys

    pytest.importorskip("cyclonedds", reason="DDS unavailable: the cyclonedds package is not installed")
    domain = 100 + (os.getpid() + 25) % 100
    with EmulatorProcess(domain) as server:  # started at once: the loop must wait for the first LowState itself
        run = subprocess.run([sys.executable, "-m", "mujica.cli", "deploy", "--onnx", SHIPPED, "--domain", str(domain),
                              "--script", "0:0.5,0,0", "--seconds", "5"], capture_output=True, text=True,
                             env=dict(os.environ, OMP_NUM_THREADS="1"), timeout=60)
    out = server.output
    assert run.returncode == 0, run.stderr[-2000:]
    result = json.loads(run.stdout.strip().splitlines()[-1])
    steps = [t.split(" ", 1)[1] for t in result["transitions"]]
    assert steps == ["ZERO_TORQUE -> STAND_UP: start", "STAND_UP -> POLICY: stand-up done", "POLICY -> DAMPING: stop"]
    x = float(re.search(r"x (-?[\d.]+) m", out).group(1))
    assert x > 0.5, out  # it drove forward before the damping
