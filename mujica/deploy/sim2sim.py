"""`mujica sim2sim`: the deploy loop, unchanged, against the MuJoCo emulator of the MJCF (one plain
MjData, not the batched training environment): stand-up through the safety layer, then the exported
ONNX policy on a command script, its skill chosen by the exported stage-2 selector when one is given,
on flat ground or an evaluation task's terrain; a headless video, MuJoCo's viewer, or just the numbers.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time

import mujoco
import numpy as np

from mujica.config import ConfigError, check_output_file
from mujica.deploy.emulator import Emulator, LocalLink
from mujica.deploy.loop import DeployLoop, Script, command_limits
from mujica.deploy.onnx_policy import OnnxPolicy
from mujica.deploy.onnx_selector import OnnxSelector
from mujica.deploy.safety import Mode
from mujica.motor import MotorConfig
from mujica.output import atomic_file

SETTLE_S = 1.0  # s after each command change that the tracking error does not count


def _body_velocity(data: mujoco.MjData) -> np.ndarray:
    """Base linear velocity in its own frame (the free joint's qvel[0:3] is in the world frame)."""
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, data.qpos[3:7])
    return rot.reshape(3, 3).T @ data.qvel[0:3]


def sim2sim(onnx: str, script: str = "0:0.5,0,0", seconds: float = 10.0, task: str | None = None,
            level: int | None = None, lying: bool = True, stand_s: float = 2.0, out: str | None = None,
            viewer: bool = False, fps: int = 25, realtime: bool = False, seed: int = 0,
            selector_onnx: str | None = None) -> dict:
    """Run `seconds` of the deploy loop (stand-up included) and score the policy's tracking of the
    script's commands: the mean planar speed error after each change's first second. With
    `selector_onnx` the selector chooses the skill where the script names none; the summary gives the
    fraction of policy steps run with each skill and the switches either way. `level`: the terrain's
    (default 1), refused without `task`. The video `out` is renamed into place only when whole."""
    if task is None and level is not None:
        raise ConfigError(f"--level {level} needs --terrain: on flat ground there is no level")
    if out is not None:
        check_output_file(out, "--out", (".mp4",))
    with atomic_file(out, keep_partial=True) if out is not None else contextlib.nullcontext() as video:
        return {**_run(onnx, script, seconds, task, 1 if level is None else level, lying, stand_s, video, viewer, fps,
                       realtime, seed, selector_onnx), "out": out}


def _run(onnx: str, script: str, seconds: float, task: str | None, level: int, lying: bool, stand_s: float,
         out: str | None, viewer: bool, fps: int, realtime: bool, seed: int, selector_onnx: str | None) -> dict:
    from mujica.sim.scene import build_model

    policy = OnnxPolicy(onnx)  # its metadata checked against the robot's first
    plan = Script.parse(script, command_limits(policy.spec))
    selector = OnnxSelector(selector_onnx) if selector_onnx is not None else None
    if selector is not None:
        selector.check_pairing(policy)  # before the scene is built
    start_xy = np.zeros(2)
    if task is None:
        model = build_model(None)
    else:
        from mujica.evaluate.tasks import LEAD, TASK, TaskConfig, check_tasks, task_layout

        check_tasks([task], [level])
        layout = task_layout(TASK[task], [level], TaskConfig())
        model = build_model(layout.ground, pool=False)  # one robot: every box a static geom
        start_xy = layout.point(0, LEAD - 1.0).numpy().astype(np.float64)  # on the flat lead, facing the terrain
    motor_fields = {f.name for f in dataclasses.fields(MotorConfig)}
    motor = MotorConfig.from_dict({k: v for k, v in policy.spec["motor"].items() if k in motor_fields})
    emulator = Emulator(model, lying=lying, seed=seed, motor=motor)  # the envelope the policy was trained with
    emulator.data.qpos[0:2] += start_xy
    mujoco.mj_forward(emulator.model, emulator.data)
    link = LocalLink(emulator, clock=time.monotonic if realtime or viewer else None)
    clock = time.monotonic if realtime or viewer else link.now  # the loop's clock: the one states are stamped with
    loop = DeployLoop(policy, link, plan, stand_s=stand_s, selector=selector)
    errors, speeds = [], []
    recorder = handle = None
    if out is not None:
        from mujica.evaluate.video import VideoRecorder, frame_every

        recorder = VideoRecorder(emulator.model, out, fps=fps)
        every = frame_every(loop.dt, fps)
    if viewer:
        from mujica.evaluate.video import open_viewer

        try:
            handle, view_data = open_viewer(emulator.model)
        except RuntimeError as err:
            raise ConfigError(str(err)) from None

    def on_step(lp: DeployLoop) -> None:
        v = _body_velocity(emulator.data)
        t = None if lp.policy_since is None else clock() - lp.policy_since
        if lp.safety.mode is Mode.POLICY and t is not None:
            segment = plan.at(t)
            if t - segment.start_s >= SETTLE_S:
                errors.append(float(np.linalg.norm(np.array(segment.command[:2]) - v[:2])))
                speeds.append(v[:2].copy())
        if recorder is not None and lp.steps % every == 0:
            seg = plan.at(t) if t is not None else None
            lines = [f"sim2sim  {task or 'flat'}" + (f" level {level}" if task else ""),
                     f"mode: {lp.safety.mode.name}" + (f"  skill: {lp.skill}" if lp.skill else ""),
                     f"command: vx {seg.command[0]:+.2f} vy {seg.command[1]:+.2f} wz {seg.command[2]:+.2f}" if seg else "command: -",
                     f"v: {v[0]:+.2f} {v[1]:+.2f} m/s   t = {emulator.time:5.2f} s"]
            recorder.capture(emulator.data.qpos.copy(), lines)
        if handle is not None:
            view_data.qpos[:] = emulator.data.qpos
            mujoco.mj_kinematics(emulator.model, view_data)
            handle.sync()

    try:
        # real time (or a viewer): paced at the control period on the wall clock; else as fast as it computes
        paced = realtime or viewer
        timing = loop.run(seconds, clock=clock, advance=link.advance, on_step=on_step, pace=paced)
    finally:
        if recorder is not None:
            recorder.close()
        if handle is not None:
            handle.close()
    mean_v = np.mean(speeds, axis=0) if speeds else None  # no policy step after a settled command: none measured
    return {
        "onnx": onnx, "selector_onnx": selector_onnx, "task": task, "level": level if task else None,
        "seconds": seconds,
        "tracking_error": round(float(np.mean(errors)), 4) if errors else None,
        "mean_velocity": None if mean_v is None else [round(float(x), 4) for x in mean_v],
        "final_mode": loop.safety.mode.name, "base_height": round(float(emulator.base_height), 4),
        "transitions": [f"t={t:.2f} {a.name} -> {b.name}: {why}" for t, a, b, why in loop.safety.transitions],
        "faults": loop.faults(),
        "limited_joint_steps": loop.safety.limited_total, **loop.skill_summary(), "timing": timing, "out": out,
    }
