"""The 50 Hz deploy loop: read the robot's state, build the observation with the environment's own
functions (mujica/env/observations.py), run the exported policy, turn its action into leg position
and wheel velocity targets with the file's own scales, pass them through the safety layer and send.

The same loop drives the MuJoCo emulator (sim-to-sim, `mujica sim2sim`) and the real robot (over
DDS): only the `RobotInterface` differs. Every number it uses comes from the ONNX file's metadata
(joint order, default pose, PD gains, action and observation scales, control period), never retyped.

Commands come from a `Script` (time-stamped segments), or in `mujica deploy` from single keys or a
gamepad. The skill indicator zeta comes from the stage-2 selector (`OnnxSelector`) when one is given,
every policy step; an explicit skill from the operator (a script segment's, a key's, a button's)
wins over it; with neither, the skill is the policy's first (moving).
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import time

import numpy as np
import torch

from mujica import robot, rotations
from mujica.config import ConfigError, JobError
from mujica.deploy.safety import Mode, SafetyLayer
from mujica.deploy.types import LowCmd, LowState, RobotInterface
from mujica.env import observations
from mujica.env.config import CommandConfig, ObsConfig



def check_layout(spec: dict) -> None:
    """The file's joint order and observation layout must be this code's: the loop builds one from the other."""
    if list(spec["action"]["joint_order"]) != list(robot.JOINTS):
        raise ConfigError("the policy's joint order differs from mujica.robot.JOINTS: it was exported by another version")
    if [list(t) for t in spec["observation"]["terms"]] != [list(t) for t in observations.POLICY_TERMS]:
        raise ConfigError("the policy's observation terms differ from this mujica's (mujica/env/observations.py)")
    if not np.allclose(spec["action"]["default_joint_pos"], robot.DEFAULT_JOINT_POS):
        raise ConfigError("the policy's default pose differs from mujica.robot.DEFAULT_JOINT_POS")


@dataclasses.dataclass(frozen=True)
class Segment:
    start_s: float  # from the moment the policy is engaged
    command: tuple[float, float, float]  # vx, vy (m/s), wz (rad/s), body frame
    skill: str | None = None  # the operator's explicit skill; None: the selector's choice (the first skill without one)


@dataclasses.dataclass(frozen=True)
class CommandLimits:
    """The commands a policy was trained on: each axis's range and the planar speed's cap."""

    vx: tuple[float, float]
    vy: tuple[float, float]
    wz: tuple[float, float]
    max_speed: float

    def why_not(self, command: tuple[float, float, float]) -> str | None:
        """Why a command is outside them, or None."""
        for name, value, (low, high) in zip(("vx", "vy", "wz"), command, (self.vx, self.vy, self.wz)):
            if not math.isfinite(value) or not low <= value <= high:
                return f"{name} {value:g} is outside the policy's command range [{low:g}, {high:g}]"
        if math.hypot(command[0], command[1]) > self.max_speed + 1e-9:
            return f"planar speed {math.hypot(command[0], command[1]):g} m/s is over the policy's {self.max_speed:g} m/s"
        return None


def command_limits(spec: dict) -> CommandLimits:
    """The policy's command ranges, from its spec (files written before it recorded them: training's defaults)."""
    c = CommandConfig.from_dict(spec["commands"]) if spec.get("commands") else CommandConfig()
    return CommandLimits(tuple(c.lin_vel_x), tuple(c.lin_vel_y), tuple(c.ang_vel_z), c.max_lin_speed)


class Script:
    """Commands and skill over time: the segment whose start is the latest before t holds."""

    def __init__(self, segments: list[Segment]):
        if not segments:
            raise ConfigError("a command script needs at least one segment")
        self.segments = sorted(segments, key=lambda s: s.start_s)

    def check_skills(self, skills) -> None:
        """Refuse a segment's skill that is none of `skills` (the policy's), in one line."""
        unknown = [s.skill for s in self.segments if s.skill is not None and s.skill not in skills]
        if unknown:
            raise ConfigError(f"unknown skill '{unknown[0]}' in the command script (skills: {', '.join(skills)})")

    @classmethod
    def parse(cls, text: str, limits: CommandLimits | None = None, skills=None) -> "Script":
        """'T:vx,vy,wz[:skill];...', e.g. '0:0,0,0;1:0.5,0,0;6:0.5,0,0.5:climb' (a segment without a
        skill leaves it to the selector, or to the policy's first skill without one). T: seconds, finite
        and >= 0; the commands within `limits` (default: training's command ranges); the skills among
        `skills` (the policy's: `DeployLoop` checks them when not given here)."""
        limits = limits or command_limits({})
        segments = []
        for part in filter(None, (p.strip() for p in text.split(";"))):
            fields = part.split(":")
            try:
                command = tuple(float(v) for v in fields[1].split(","))
                if len(fields) not in (2, 3) or len(command) != 3:
                    raise ValueError
                segments.append(Segment(float(fields[0]), command, fields[2] if len(fields) == 3 else None))
            except (ValueError, IndexError):
                raise ConfigError(f"command script segment '{part}': expected 'T:vx,vy,wz[:skill]'") from None
            start = segments[-1].start_s
            why = (f"its time {start:g} s must be finite and >= 0" if not (math.isfinite(start) and start >= 0)
                   else limits.why_not(command))
            if why:
                raise ConfigError(f"command script segment '{part}': {why}")
        script = cls(segments)
        if skills is not None:
            script.check_skills(skills)
        return script

    def at(self, t: float) -> Segment:
        current = self.segments[0]
        for segment in self.segments:
            if segment.start_s <= t:
                current = segment
        return current


class DeployLoop:
    """One control step per `step(now)`; `run` paces the steps in real time or as fast as the link allows.

    `selector` (an `OnnxSelector` paired with `policy`, checked here): every policy step it reads the
    observation and chooses the skill whose zeta the policy observes. The rule: an explicit skill from
    the operator (the script segment's, the key's or button's) wins; else the selector's choice; else
    the policy's first skill (`skills`, the order of its spec's skill_indicators). The selector reads every step even while overridden, so its window is current when the
    operator hands the choice back. Each step's skill counts in `skill_steps`; a change of skill is
    logged as one line "t=... skill FROM -> TO (by whom)" and kept in `skill_switches`."""

    def __init__(self, policy, link: RobotInterface, script: Script, safety: SafetyLayer | None = None,
                 stand_s: float = 2.0, selector=None, epoch: float = 0.0):
        spec = policy.spec
        check_layout(spec)
        if selector is not None:
            selector.check_pairing(policy)
        self.policy, self.link, self.script, self.spec, self.selector = policy, link, script, spec, selector
        self.safety = safety or SafetyLayer(spec, stand_s=stand_s, epoch=epoch)
        self.epoch = self.safety.epoch  # logged times count from it (a robot's clock: the program's start)
        self.dt = float(spec["control_dt"])
        self.obs_cfg = ObsConfig.from_dict(spec["observation"]["scales"])
        action = spec["action"]
        n = action["size"]
        legs = n - 4
        self.default = np.asarray(action["default_joint_pos"], dtype=np.float64)
        self.scale = np.array([action["leg_action_scale"]] * legs + [action["wheel_action_scale"]] * 4)
        self.is_leg = np.arange(n) < legs
        self.clip = float(action["clip"])
        self.indicators = spec["skill_indicators"]
        self.skills = tuple(self.indicators)  # the policy's skills, in training's order
        if isinstance(script, Script):
            script.check_skills(self.skills)
        self.last_action = np.zeros(n)
        self.policy_since: float | None = None
        self.steps = 0
        self.overruns = 0  # control steps that started more than a period late (the schedule then restarts)
        self.periods: list[float] = []
        self.skill: str | None = None  # the last policy step's; None before an engagement's first
        self.skill_steps: collections.Counter[str] = collections.Counter()
        self.skill_switches: list[tuple[float, str, str, str]] = []  # (t, from, to, by whom)
        self._log = logging.getLogger("mujica.deploy.loop").info

    # --- the pieces, each a pure function of its inputs ------------------------------------------------
    def observation(self, state: LowState, command: tuple[float, float, float], zeta: float) -> np.ndarray:
        """The policy observation (58,) from a LowState, exactly as the environment builds it."""
        t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float32))[None]  # noqa: E731
        quat = t(state.imu_quat)
        gravity = rotations.rotate_inverse(quat, torch.tensor([[0.0, 0.0, -1.0]]))
        obs = observations.policy_observation(
            self.obs_cfg, ang_vel=t(state.imu_gyro), gravity=gravity, commands=t(command),
            joint_pos=observations.relative_joint_pos(t(state.joint_pos)), joint_vel=t(state.joint_vel),
            actions=t(self.last_action), skill_indicator=t([zeta]))
        return obs[0].numpy().astype(np.float32)

    def targets(self, action: np.ndarray) -> np.ndarray:
        """Leg position targets (rad) and wheel velocity targets (rad/s) from an action, as training's."""
        return np.where(self.is_leg, self.default + self.scale * action, self.scale * action)

    def choose_skill(self, now: float, segment: Segment, obs: np.ndarray) -> str:
        """This step's skill by the class's rule, counted and its changes logged."""
        chosen = self.selector(obs) if self.selector is not None else None
        if segment.skill is not None:
            skill, by = segment.skill, "operator"
        elif chosen is not None:
            skill, by = self.selector.skills[chosen], "selector"
        else:
            skill, by = self.skills[0], "default"
        t = now - self.epoch
        if self.skill is None:
            self._log(f"t={t:.2f} skill {skill} ({by})")
        elif skill != self.skill:
            self.skill_switches.append((t, self.skill, skill, by))
            self._log(f"t={t:.2f} skill {self.skill} -> {skill} ({by})")
        self.skill = skill
        self.skill_steps[skill] += 1
        return skill

    def faults(self) -> list[str]:
        """The safety layer's stops that were not the operator's (a stale link, a non-finite number, an
        emergency stop): when there is one, the job did not finish."""
        return [f"t={t:.2f} {a.name} -> {b.name}: {why}" for t, a, b, why in self.safety.transitions
                if b in (Mode.DAMPING, Mode.ESTOP) and why != "stop"]

    def skill_summary(self) -> dict:
        """The fraction of policy steps run with each skill and the switches between them."""
        total = sum(self.skill_steps.values())
        return {"skills": {s: round(self.skill_steps[s] / total, 4) for s in self.skills if self.skill_steps[s]},
                "skill_switches": [f"t={t:.2f} {a} -> {b} ({by})" for t, a, b, by in self.skill_switches]}

    # --- the loop --------------------------------------------------------------------------------------
    def step(self, now: float) -> LowCmd:
        state = self.link.read()
        targets = None
        if self.safety.mode is Mode.POLICY and state is not None:
            if self.policy_since is None:  # the policy's first step: fresh windows, no last action
                self.policy_since = now
                self.policy.reset()
                if self.selector is not None:
                    self.selector.reset()
                self.last_action[:] = 0.0
                self.skill = None
            segment = self.script.at(now - self.policy_since)
            obs = self.observation(state, segment.command, 0.0)  # zeta follows the skill, chosen from the rest
            if np.isfinite(obs).all():
                skill = self.choose_skill(now, segment, obs)
                if self.obs_cfg.skill_indicator:  # as policy_observation: a policy trained without zeta reads 0
                    obs[observations.INDICATOR_INDEX] = self.indicators[skill]
                action = np.clip(np.asarray(self.policy(obs), dtype=np.float64), -self.clip, self.clip)
                self.last_action = action
                targets = self.targets(action)
            else:
                targets = np.full(len(self.default), np.nan)  # the safety layer damps on it, and logs why
        elif self.safety.mode is not Mode.POLICY:
            self.policy_since = None
        cmd = self.safety.command(now, state, targets)
        self.link.write(cmd)
        self.steps += 1
        return cmd

    def run(self, seconds: float, clock=time.monotonic, sleep=time.sleep, advance=None, on_step=None,
            pace: bool | None = None) -> dict:
        """Start the stand-up and run `seconds` of control steps. advance(dt): a simulated link's own
        physics, called after each step. pace: sleep to the next period's deadline on `clock` (default:
        when there is no `advance`, i.e. on a real robot); a simulated link unpaced runs as fast as it
        computes, its `clock` then reading the simulation's time. The control periods are kept."""
        pace = advance is None if pace is None else pace
        self.wait_for_state(clock, sleep, advance)
        start = clock()
        self.safety.start(start)
        next_at = start
        last = None
        for _ in range(int(round(seconds / self.dt))):
            now = clock()
            if last is not None:
                self.periods.append(now - last)
            last = now
            self.step(now)
            if on_step is not None:
                on_step(self)
            if advance is not None:
                advance(self.dt)
            if pace:
                next_at += self.dt  # absolute deadlines: a slightly late step does not delay the next ones
                if clock() - next_at > self.dt:  # a stall: restart the schedule rather than race to catch up
                    self.overruns += 1
                    next_at = clock()
                sleep(max(0.0, next_at - clock()))
        return self.timing()

    def wait_for_state(self, clock=time.monotonic, sleep=time.sleep, advance=None, timeout_s: float = 5.0) -> None:
        """Send zero torque until a fresh LowState arrives (DDS discovery takes up to a second):
        the stand-up must start from a state, not fault on the first step's missing one."""
        end = clock() + timeout_s
        while True:
            state = self.link.read()
            if state is not None and clock() - state.stamp <= self.safety.stale_s:
                return
            if clock() > end:
                raise JobError(f"no LowState from the robot within {timeout_s:g} s: check --interface and --domain, "
                               "and that the robot (or `python -m mujica.deploy.dds`) is running")
            self.link.write(LowCmd.zero_torque())
            if advance is not None:
                advance(self.dt)
            else:
                sleep(self.dt)

    def timing(self) -> dict:
        """Control-period statistics (ms) of the steps run so far."""
        if not self.periods:
            return {"steps": self.steps}
        p = np.array(self.periods) * 1e3
        return {"steps": self.steps, "overruns": self.overruns, "period_ms_p50": round(float(np.percentile(p, 50)), 3),
                "period_ms_p99": round(float(np.percentile(p, 99)), 3), "period_ms_max": round(float(p.max()), 3),
                "jitter_ms_p99": round(float(np.percentile(np.abs(p - self.dt * 1e3), 99)), 3)}


class Keyboard:
    """Single keys from the terminal, read in a thread, turned into a live script segment and safety
    calls: w/s vx +-0.1 m/s, a/d vy +-0.1, q/e wz +-0.2 rad/s, 0 all commands to zero, 1/2/3 the policy's
    first, second, third skill (move / climb / recover; the operator's, over the selector's), 4 the skill
    back to the selector (the first skill without one), space stop (damping), x emergency stop, Ctrl-C
    quits (damping first)."""

    KEYS = "w/s vx, a/d vy, q/e wz, 0 zero, 1/2/3 skill 1/2/3, 4 selector's skill, space damping, x e-stop"
    LIMITS = (1.0, 1.0, 1.0)  # m/s, m/s, rad/s: training's command ranges

    def __init__(self, loop: DeployLoop):
        import sys
        import threading

        import termios

        self.loop, self.command, self.skill = loop, [0.0, 0.0, 0.0], None
        if not sys.stdin.isatty():
            raise ConfigError("--keyboard needs a terminal (stdin is not one); use --script instead")
        self._fd = sys.stdin.fileno()
        self._saved = termios.tcgetattr(self._fd)  # restored by close(), from the main thread
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def at(self, t: float) -> Segment:  # the Script interface: what holds now
        return Segment(0.0, tuple(self.command), self.skill)

    def _read(self) -> None:
        import sys
        import termios
        import tty

        steps = {"w": (0, 0.1), "s": (0, -0.1), "a": (1, 0.1), "d": (1, -0.1), "q": (2, 0.2), "e": (2, -0.2)}
        try:
            tty.setcbreak(self._fd)
            while True:
                key = sys.stdin.read(1)
                now = time.monotonic()
                if not key:  # the terminal closed: no way left to command the robot
                    self.loop.safety.stop(now)
                    return
                if key in steps:
                    axis, delta = steps[key]
                    limit = self.LIMITS[axis]
                    self.command[axis] = round(min(max(self.command[axis] + delta, -limit), limit), 3)
                elif key == "0":
                    self.command = [0.0, 0.0, 0.0]
                elif key in "123" and "123".index(key) < len(self.loop.skills):
                    self.skill = self.loop.skills["123".index(key)]
                elif key == "4":
                    self.skill = None
                elif key == " ":
                    self.loop.safety.stop(now)
                elif key == "x":
                    self.loop.safety.emergency_stop(now)
        finally:
            termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved)

    def close(self) -> None:
        """Give the terminal its settings back (the reading thread may never get to)."""
        import termios

        termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved)


class Gamepad:
    """A gamepad through Linux's joystick device (/dev/input/js*: 8-byte events, time u32 ms, value
    s16, type u8 (1 button, 2 axis, 0x80 initial state), number u8), read in a thread: left stick
    vx (up +) and vy (left +), right stick wz (left +), buttons 0 / 1 / 2 pick the policy's first,
    second, third skill (move / climb / recover; the operator's, over the selector's), button 3 stops (damping); `max_speed` m/s and
    `max_yaw` rad/s at full deflection. Axis and button numbers are those of common XInput pads
    (Logitech F710, Xbox); change AXES / BUTTONS for others."""

    AXES = {1: (0, -1.0), 0: (1, -1.0), 3: (2, -1.0)}  # axis number -> (command index, sign)
    BUTTONS = {0: 0, 1: 1, 2: 2}  # button number -> the policy's skill of that index
    STOP_BUTTON = 3
    EVENT = "IhBB"

    def __init__(self, loop: DeployLoop, device: str = "/dev/input/js0", max_speed: float = 1.0, max_yaw: float = 1.0):
        import os
        import threading

        if not os.path.exists(device):
            raise ConfigError(f"no gamepad at '{device}' (Linux joystick device); use --keyboard or --script")
        self.loop, self.device = loop, device
        self.limits = (max_speed, max_speed, max_yaw)
        self.command, self.skill = [0.0, 0.0, 0.0], None  # None: no button yet, the selector's skill
        self._file = open(device, "rb")
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def at(self, t: float) -> Segment:  # the Script interface
        return Segment(0.0, tuple(self.command), self.skill)

    def handle(self, value: int, kind: int, number: int) -> None:
        """One joystick event."""
        kind &= ~0x80  # the initial-state flag: the same meaning
        if kind == 2 and number in self.AXES:
            axis, sign = self.AXES[number]
            self.command[axis] = round(sign * value / 32767.0 * self.limits[axis], 3)
        elif kind == 1 and value == 1:
            if number in self.BUTTONS and self.BUTTONS[number] < len(self.loop.skills):
                self.skill = self.loop.skills[self.BUTTONS[number]]
            elif number == self.STOP_BUTTON:
                self.loop.safety.stop(time.monotonic())

    def _read(self) -> None:
        import struct

        size = struct.calcsize(self.EVENT)
        while chunk := self._file.read(size):
            if len(chunk) == size:
                _, value, kind, number = struct.unpack(self.EVENT, chunk)
                self.handle(value, kind, number)
