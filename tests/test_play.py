"""Offscreen videos of a simulated robot (mujica.evaluate.video) and the simulators' full qpos."""

from __future__ import annotations

import imageio.v3 as imageio
import numpy as np
import pytest
import torch

from mujica import robot
from mujica.evaluate.video import VideoRecorder, frame_every, open_viewer
from mujica.sim import ResetState, make_simulator
from mujica.sim.scene import build_model



def _quick(model):
    """The model with a small shadow map and no multisampling: software GL (CI) renders it fast."""
    model.vis.quality.shadowsize = 512
    model.vis.quality.offsamples = 0
    return model


def _standing(sim, xy=(0.0, 0.0), ground=0.0):
    """Every robot in the default pose just above the ground at xy, and the control that holds it."""
    n = sim.num_envs
    pose = torch.tensor(robot.DEFAULT_JOINT_POS, dtype=torch.float32)
    state = ResetState(
        base_pos=torch.tensor([[*xy, ground + 0.45]]).repeat(n, 1), base_quat=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
        joint_pos=pose.repeat(n, 1), joint_vel=torch.zeros(n, 16), base_lin_vel=torch.zeros(n, 3),
        base_ang_vel=torch.zeros(n, 3),
    )
    sim.reset(torch.arange(n), state)
    ctrl = pose.repeat(n, 1)
    ctrl[:, 12:] = 0.0  # wheel speeds
    return ctrl


def test_video_of_the_robot_on_flat_ground(tmp_path):
    model = _quick(build_model(None))
    sim = make_simulator("cpu", model, 2, num_threads=1)
    ctrl = _standing(sim)
    out = tmp_path / "flat.mp4"
    width, height = 320, 240
    with VideoRecorder(model, str(out), width=width, height=height, fps=50) as rec:
        for i in range(10):
            sim.step(ctrl, 4)
            qpos = sim.qpos[0].numpy()
            rec.capture(qpos, [f"step {i}", "vx 0.00 m/s"])
        plain = rec.render(qpos)  # the last frame without its caption
    assert out.exists() and out.stat().st_size > 1000
    frames = imageio.imread(out)
    assert frames.shape == (10, height, width, 3)
    assert frames.reshape(10, -1).astype(np.float32).std(1).min() > 10.0  # a picture, not a blank
    last = frames[-1].astype(np.float32)
    # the caption box (top left) is there; below it the picture is the uncaptioned one, up to encoding
    box = np.abs(last[:30, :80] - plain[:30, :80]).mean()
    rest = np.abs(last[120:] - plain[120:]).mean()
    assert box > 15.0 and rest < 5.0, (box, rest)


def test_video_on_a_height_field(tmp_path):
    from mujica.terrain import HeightMap

    heights = np.zeros((40, 40), dtype=np.float32)
    heights[25:] = 0.15  # a step across the map
    model = _quick(build_model(HeightMap(heights, 0.1)))
    assert model.nhfield > 0
    sim = make_simulator("cpu", model, 1, num_threads=1)
    ctrl = _standing(sim, xy=(2.0, 2.0))
    out = tmp_path / "terrain.mp4"
    with VideoRecorder(model, str(out), width=320, height=240) as rec:
        for _ in range(2):
            sim.step(ctrl, 4)
            rec.capture(sim.qpos[0].numpy(), ["terrain"])
    frames = imageio.imread(out)
    assert frames.shape == (2, 240, 320, 3)
    assert frames.reshape(2, -1).astype(np.float32).std(1).min() > 10.0


def test_frames_beyond_the_model_framebuffer_and_odd_sizes(tmp_path):
    model = _quick(build_model(None))
    with VideoRecorder(model, str(tmp_path / "big.mp4"), width=800, height=600) as rec:
        assert rec.render(model.qpos0).shape == (600, 800, 3)
    assert model.vis.global_.offwidth == 640  # a copy got the larger framebuffer
    with pytest.raises(ValueError, match="even"):
        VideoRecorder(model, str(tmp_path / "odd.mp4"), width=321, height=240)


def test_recorder_closes_the_file_on_an_exception(tmp_path):
    model = _quick(build_model(None))
    out = tmp_path / "cut.mp4"
    with pytest.raises(KeyboardInterrupt):
        with VideoRecorder(model, str(out), width=160, height=120) as rec:
            rec.capture(model.qpos0)
            rec.capture(model.qpos0)
            raise KeyboardInterrupt
    assert imageio.imread(out).shape == (2, 120, 160, 3)


def test_frame_every():
    assert frame_every(0.02, 50) == 1
    assert frame_every(0.02, 25) == 2
    assert frame_every(0.02, 10) == 5
    for fps in (30, 60, 0):
        with pytest.raises(ValueError, match="policy rate"):
            frame_every(0.02, fps)


def test_viewer_needs_a_display(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RuntimeError, match="no display"):
        open_viewer(build_model(None))


def test_cpu_qpos_is_a_copy_of_the_full_state():
    model = build_model(None)
    sim = make_simulator("cpu", model, 2, num_threads=1)
    sim.step(_standing(sim), 4)
    qpos = sim.qpos
    assert qpos.shape == (2, model.nq) and qpos.dtype == torch.float64 and qpos.device.type == "cpu"
    assert torch.equal(qpos[:, 0:3].float(), sim.base_pos)
    assert torch.equal(qpos[:, 3:7].float(), sim.base_quat)
    assert torch.equal(qpos[:, sim.layout.indices(sim.device).qpos_adr].float(), sim.joint_pos)
    assert sim.model is model
    qpos[:] = 0.0
    assert sim.base_pos[0, 2] > 0.1  # a copy: writing it leaves the simulation alone


def test_warp_qpos():
    pytest.importorskip("mujoco_warp")
    model = build_model(None)
    sim = make_simulator("warp", model, 2, device="cpu")
    sim.step(_standing(sim), 2)
    qpos = sim.qpos
    assert qpos.shape == (2, model.nq) and qpos.dtype == torch.float64 and qpos.device.type == "cpu"
    assert torch.equal(qpos[:, 0:3].float(), sim.base_pos.cpu())
    assert sim.model is model
