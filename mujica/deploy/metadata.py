"""The physical facts an exported policy's metadata states, checked against the robot's before
anything moves: the deploy loop and the safety layer take every number from the file (period, gains,
scales, pose), so a file that was edited, damaged or exported for another robot must not reach them.

Checked against `mujica.robot` (joint order, default pose, peak torques, no-load speeds, the 50 Hz
control period) and the MJCF (its actuators' joint order, its timestep); gains, scales and the clip
must lie in the ranges below; the plain keys beside the "mujica" document must say what its spec
says. One line names the field. Like onnx_policy.py this module imports no torch.
"""

from __future__ import annotations

import functools
import json
import math
import xml.etree.ElementTree as ElementTree

from mujica import robot
from mujica.config import ConfigError

# (low, high, low included): outside them a file is not a policy for this robot
RANGES = {
    "kp": (10.0, 100.0, True),  # N*m/rad: robot_lab 25, trained 40, Unitree's stand-up 70; below, the legs cannot hold
    # the robot up; above, 0.24 rad of error already asks for the 23.7 N*m peak
    "kd": (0.0, 10.0, True),  # N*m*s/rad: trained 1, Unitree's stand-up 5
    "wheel_kd": (0.0, 5.0, False),  # both Go2-W references: 0.5
    "leg_action_scale": (0.0, 0.5, False),  # rad per unit action: legged_gym's 0.25, at most twice that
    "wheel_action_scale": (0.0, max(robot.NO_LOAD_SPEED), False),  # rad/s per unit action: up to the no-load speed
    "clip": (0.0, 100.0, False),  # actions: trained 10
}


@functools.lru_cache(maxsize=1)
def mjcf_facts() -> tuple[float, tuple[str, ...]]:
    """(timestep, the joints of its actuators in order) of the Go2-W MJCF."""
    root = ElementTree.parse(robot.model_path()).getroot()
    option = root.find("option")
    timestep = float(option.get("timestep", 0.002)) if option is not None else 0.002  # MuJoCo's default
    actuators = root.find("actuator")
    return timestep, tuple(a.get("joint") for a in (actuators if actuators is not None else []))


def check_policy_metadata(meta: dict, plain: dict[str, str], path: str, error: type[ConfigError] = ConfigError) -> None:
    """Refuse (`error`, one line naming the field) metadata whose physical facts are not the robot's:
    `meta` the "mujica" document, `plain` the model's other metadata keys (JSON strings)."""
    def bad(field: str, value, why: str):
        shown = json.dumps(value, default=str)
        raise error(f"'{path}': metadata {field} = {shown[:80]}: {why}; not a policy for this robot (export it "
                    f"again with this mujica)")

    def number(field: str, value, low: float, high: float, low_in: bool = True) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            bad(field, value, "not a finite number")
        if not (value >= low if low_in else value > low) or value > high:
            bad(field, value, f"outside {'[' if low_in else '('}{low:g}, {high:g}]")
        return float(value)

    def same(field: str, value, expected, what: str) -> None:
        ok = isinstance(value, list) and len(value) == len(expected) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and abs(v - e) <= 1e-6
            for v, e in zip(value, expected))
        if not ok:
            bad(field, value, f"not {what} {list(expected)}")

    spec = meta.get("spec")
    if not isinstance(spec, dict) or not all(isinstance(spec.get(k), dict) for k in ("action", "observation", "motor")):
        bad("spec", spec, "no action, observation and motor sections")
    action, motor, observation = spec["action"], spec["motor"], spec["observation"]
    timestep, mjcf_joints = mjcf_facts()
    if mjcf_joints != robot.JOINTS:  # the installation itself: the MJCF and the table disagree
        raise error(f"the MJCF's actuators {list(mjcf_joints)} are not in mujica.robot.JOINTS' order")
    if action.get("joint_order") != list(robot.JOINTS):
        bad("spec.action.joint_order", action.get("joint_order"), "not the Go2-W's SDK order (mujica.robot.JOINTS)")
    if action.get("size") != robot.NUM_JOINTS or meta.get("outputs", {}).get("actions") != [robot.NUM_JOINTS]:
        bad("spec.action.size", action.get("size"), f"not the robot's {robot.NUM_JOINTS} motors")
    same("spec.action.default_joint_pos", action.get("default_joint_pos"), robot.DEFAULT_JOINT_POS,
         "the stand pose of mujica.robot.DEFAULT_JOINT_POS")
    dt = number("spec.control_dt", spec.get("control_dt"), 0.0, 1.0, low_in=False)
    if abs(dt - robot.CONTROL_DT) > 1e-9:
        bad("spec.control_dt", dt, f"the Go2-W's policy runs every {robot.CONTROL_DT:g} s "
                                   f"({1 / robot.CONTROL_DT:g} Hz)")
    if abs(dt / timestep - round(dt / timestep)) > 1e-6:
        bad("spec.control_dt", dt, f"not a whole number of the MJCF's {timestep:g} s steps")
    for name, (low, high, low_in) in RANGES.items():
        number(f"spec.action.{name}", action.get(name), low, high, low_in)
    for name in ("kp", "kd", "wheel_kd", "leg_action_scale", "wheel_action_scale"):
        if name in motor and motor[name] != action[name]:
            bad(f"spec.motor.{name}", motor[name], f"not spec.action.{name} ({action[name]})")
    if number("spec.motor.knee_fraction", motor.get("knee_fraction"), 0.0, 1.0, low_in=False) == 1.0:
        bad("spec.motor.knee_fraction", 1.0, "must be below 1: the envelope's flat part ends before no-load speed")
    for name, expected in (("peak_torque", robot.PEAK_TORQUE), ("no_load_speed", robot.NO_LOAD_SPEED)):
        if name in motor:
            same(f"spec.motor.{name}", motor[name], expected, f"the Go2-W's (mujica.robot.{name.upper()})")
    indicators = spec.get("skill_indicators")
    if not isinstance(indicators, dict) or not indicators or not all(isinstance(s, str) for s in indicators):
        bad("spec.skill_indicators", indicators, "not one value per skill name")
    for skill in indicators:
        number(f"spec.skill_indicators.{skill}", indicators[skill], -10.0, 10.0)
    if len(set(indicators.values())) != len(indicators):
        bad("spec.skill_indicators", indicators, "two skills share a value: the policy cannot tell them apart")
    terms = observation.get("terms")
    sizes = [t[1] for t in terms if isinstance(t, list) and len(t) == 2] if isinstance(terms, list) else []
    if not sizes or len(sizes) != len(terms) or observation.get("size") != sum(sizes):
        bad("spec.observation.size", observation.get("size"), "not the sum of its terms' sizes")
    window = meta.get("inputs", {}).get("window")
    if not (isinstance(window, list) and len(window) == 2 and isinstance(window[0], int) and window[0] >= 1
            and window[1] == observation["size"]):
        bad("inputs.window", window, f"not [history >= 1, {observation['size']}]")
    for key, value in (("joint_order", action["joint_order"]), ("default_joint_pos", action["default_joint_pos"]),
                       ("kp", action["kp"]), ("kd", action["kd"]), ("wheel_kd", action["wheel_kd"]),
                       ("control_dt", spec["control_dt"]), ("skill_indicators", indicators)):
        if key in plain:  # what a reader of the plain keys alone would take
            try:
                theirs = json.loads(plain[key])
            except ValueError:
                theirs = plain[key]
            if theirs != value:
                bad(key, theirs, f"not what its spec says ({json.dumps(value)[:60]})")
