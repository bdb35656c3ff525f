"""The Go2-W as the rest of mujica sees it: joint order, default pose, gains, limits.

One table, used by the simulator, the environment and (later) deploy. Joint order is the Unitree
SDK's: legs FR, FL, RR, RL x (hip, thigh, calf), then wheels FR, FL, RR, RL, so deploy needs no
remapping. Numbers from docs/robot_facts.md (Unitree's go2w_description URDF) unless marked.
"""

from __future__ import annotations

from importlib import resources

LEGS = ("FR", "FL", "RR", "RL")
LEG_JOINTS = tuple(f"{leg}_{part}_joint" for leg in LEGS for part in ("hip", "thigh", "calf"))
WHEEL_JOINTS = tuple(f"{leg}_wheel_joint" for leg in LEGS)
JOINTS = LEG_JOINTS + WHEEL_JOINTS  # SDK motor order 0..15
NUM_JOINTS = len(JOINTS)
NUM_LEG_JOINTS = len(LEG_JOINTS)
HIP_IDS = (0, 3, 6, 9)
THIGH_IDS = (1, 4, 7, 10)
CALF_IDS = (2, 5, 8, 11)
WHEEL_IDS = (12, 13, 14, 15)

# The 18 collision segments of the paper's privileged state (Eq. 3), by MJCF body name.
SEGMENTS = (
    ("base", "head")
    + tuple(f"{leg}_hip" for leg in LEGS)
    + tuple(f"{leg}_thigh" for leg in LEGS)
    + tuple(f"{leg}_calf" for leg in LEGS)
    + tuple(f"{leg}_wheel" for leg in LEGS)
)
SEGMENT_GROUPS = {
    "base": (0,),
    "head": (1,),
    "hip": (2, 3, 4, 5),
    "thigh": (6, 7, 8, 9),
    "calf": (10, 11, 12, 13),
    "wheel": (14, 15, 16, 17),
}
WHEEL_BODIES = tuple(f"{leg}_wheel" for leg in LEGS)
WHEEL_RADIUS = 0.086  # tyre radius, measured from the wheel mesh (facts)

# Default (standing) pose per leg: hip, thigh, calf. robot_lab and HIMLoco-for-Go2W both use
# (0, 0.8, -1.5); the base stands at about 0.40 m with it.
DEFAULT_LEG_POSE = (0.0, 0.8, -1.5)
DEFAULT_JOINT_POS = DEFAULT_LEG_POSE * 4 + (0.0,) * 4

# Leg joint ranges (rad), URDF; front and rear thighs differ. Used to draw random fallen postures.
_HIP_RANGE, _CALF_RANGE = (-1.0472, 1.0472), (-2.7227, -0.83776)
LEG_JOINT_RANGES = (
    (_HIP_RANGE, (-1.5708, 3.4907), _CALF_RANGE) * 2  # FR, FL
    + (_HIP_RANGE, (-0.5236, 4.5379), _CALF_RANGE) * 2  # RR, RL
)

# The policy's control period on the robot (s): 50 Hz, 4 steps of the MJCF's 0.005 s physics; what
# deploy runs and an exported policy must state.
CONTROL_DT = 0.02

# Peak torque (N*m) and no-load speed (rad/s): URDF effort and velocity limits.
PEAK_TORQUE = (23.7, 23.7, 35.55) * 4 + (23.7,) * 4
NO_LOAD_SPEED = (30.1, 30.1, 20.07) * 4 + (30.1,) * 4


def model_path() -> str:
    """Path of the Go2-W MJCF shipped with the package."""
    return str(resources.files("mujica") / "assets" / "go2w.xml")
