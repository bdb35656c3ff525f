"""`mujica play`: watch a policy on an evaluation task - an offscreen MP4, or MuJoCo's viewer.

The robot runs the evaluation's own environment (mujica/evaluate/run.py `make_task_env`: the task's
layout, start, commands and randomization) for one episode; the video shows the task, the level, the
command, the active skill and the time, and at the end the episode's result. With a stage-2 selector
the skill is the selector's choice every step (its probabilities on the frame too), and the result
says how it chose (mujica/evaluate/switching.py).
"""

from __future__ import annotations

import contextlib
import dataclasses
import time

from mujica.config import ConfigError, check_output_file
from mujica.skills import SKILLS
from mujica.env.success import fallen
from mujica.evaluate.run import EvalConfig, check_selector, make_task_env
from mujica.evaluate.switching import ChoiceLog
from mujica.evaluate.tasks import TASK, check_tasks, training_level
from mujica.learn.policy import load_policy
from mujica.learn.selector import load_selector
from mujica.output import atomic_file


def play(policy_path: str, task: str, level: int, out: str | None = None, viewer: bool = False, seed: int = 0,
         fps: int = 25, seconds: float | None = None, width: int = 640, height: int = 480,
         cfg: EvalConfig | None = None, selector: str | None = None) -> dict:
    """One episode of `task` at evaluation `level`; returns its record (success, fall, ...). `selector`:
    a selector file that chooses the skill indicator (default: the task's skill). The video `out` is
    written as NAME.partial.mp4 and renamed onto `out` once the episode is whole: a stopped one leaves
    `out` as it was and the partial video named so."""
    if out is not None:
        check_output_file(out, "--out", (".mp4",))
    with atomic_file(out, keep_partial=True) if out is not None else contextlib.nullcontext() as video:
        return {**_episode(policy_path, task, level, video, viewer, seed, fps, seconds, width, height, cfg, selector),
                "out": out}


def check_fps(fps: int, policy_dt: float) -> None:
    """A video frame rate the policy's steps divide (50, 25, 10, ... at 50 Hz), refused in one line."""
    from mujica.evaluate.video import frame_every

    try:
        frame_every(policy_dt, fps)
    except ValueError as err:
        raise ConfigError(f"--fps {fps}: {err}") from None


def _episode(policy_path: str, task: str, level: int, out: str | None = None, viewer: bool = False, seed: int = 0,
             fps: int = 25, seconds: float | None = None, width: int = 640, height: int = 480,
             cfg: EvalConfig | None = None, selector: str | None = None) -> dict:
    from mujica.evaluate.video import VideoRecorder, frame_every, open_viewer

    check_tasks([task], [level])
    if out is None and not viewer:
        raise ConfigError("play needs --out FILE.mp4 or --viewer")
    stage1 = load_policy(policy_path)
    if out is not None:
        check_fps(fps, stage1.spec["control_dt"])
    if selector:
        check_selector(selector, stage1, policy_path)
    cfg = dataclasses.replace(cfg or EvalConfig(), levels=(level,), robots=1, num_threads=1)
    env, _, obs = make_task_env(stage1.spec, TASK[task], cfg, seed)
    policy = load_policy(policy_path, num_envs=1, device=str(env.device), sampled=cfg.sampled, seed=seed)
    chooser = load_selector(selector, num_envs=1, device=str(env.device)) if selector else None
    choices = ChoiceLog()
    every = frame_every(env.dt, fps)
    steps = env.max_episode_length if seconds is None else round(seconds / env.dt)
    skill_of = {round(cfg.indicator, 6): s for s, cfg in env.cfg.skills.items()}
    view = env.view_model()  # the task's every box, coloured by height: its edges show
    recorder = VideoRecorder(view, out, width=width, height=height, fps=fps) if out else None
    handle = data = None
    if viewer:
        import mujoco

        try:
            handle, data = open_viewer(view)
        except RuntimeError as err:  # no display: one line, as for any bad input
            raise ConfigError(str(err)) from None
    result: dict = {}
    try:
        for step in range(steps):
            chosen = None  # the task's skill's indicator, in the observation already
            if chooser is not None:
                skill = chooser(obs)
                chosen = chooser.indicator(skill)
                if not result:  # the episode the result is of, motors on
                    on = env.episode_length_buf >= env.passive_steps
                    choices.add(skill, on, fallen(env), on if TASK[task].climbing_command else None)
            zeta = float(env.zeta[0, 0] if chosen is None else chosen[0])
            c = env.commands[0].tolist()
            lines = [f"{task}  level {level} (training {training_level(level)})",
                     f"skill: {skill_of.get(round(zeta, 6), '?')} (zeta {zeta:+.0f})"
                     + (", the selector's choice" if chooser is not None else ""),
                     f"command: vx {c[0]:+.2f} vy {c[1]:+.2f} m/s  wz {c[2]:+.2f} rad/s",
                     f"t = {step * env.dt:5.2f} s" + ("  motors off" if bool(env.passive[0]) else "")]
            if chooser is not None:
                probs = chooser.last_probs[0].tolist()
                lines.insert(2, "selector: " + "  ".join(f"{s} {p:.2f}" for s, p in zip(SKILLS, probs)))
            if result:
                lines.append("result: " + ("success" if result["success"] else "fall" if result["fall"] else "failed"))
            if recorder is not None and step % every == 0:
                recorder.capture(env.sim.qpos[0].numpy(), lines)
            if handle is not None:
                if not handle.is_running():
                    break
                data.qpos[:] = env.sim.qpos[0].numpy()
                mujoco.mj_kinematics(view, data)
                handle.sync()
                time.sleep(env.dt)
            obs, _, _, extras = env.step(policy(obs, skill_indicator=chosen))
            policy.reset(extras["terminal_ids"])
            if chooser is not None:
                chooser.reset(extras["terminal_ids"])
            episodes = extras["episodes"]
            if len(episodes["env_ids"]) and not result:
                result = {k: float(v[0]) for k, v in episodes.items() if k not in ("env_ids", "skill")}
    finally:
        if recorder is not None:
            recorder.close()
        if handle is not None:
            handle.close()
    record = {"task": task, "level": level, "seed": seed, "out": out, **result}
    if chooser is not None:
        record["selector"] = choices.measure(env.dt).summary() if len(choices) else None
    return record
