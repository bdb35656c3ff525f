"""The policy observation (paper Eq. 2) and the privileged one (Eq. 3), as pure functions of named
state tensors.

The environment calls them with the simulator's state; a deploy loop calls them with a robot's.
Importing this module loads no simulator and no environment class. Every tensor is (N, ...) in
SDK joint order; angular velocity, gravity and linear velocity are in the base frame.
"""

from __future__ import annotations

import torch

from mujica import robot, rotations
from mujica.env.config import ObsConfig

# (name, size) in the order they are concatenated: the layout a deployed policy reads
POLICY_TERMS = (
    ("ang_vel", 3), ("gravity", 3), ("commands", 3), ("joint_pos", robot.NUM_JOINTS),
    ("joint_vel", robot.NUM_JOINTS), ("actions", robot.NUM_JOINTS), ("skill_indicator", 1),
)
NUM_POLICY_OBS = sum(size for _, size in POLICY_TERMS)  # 58
INDICATOR_INDEX = NUM_POLICY_OBS - 1  # zeta is the last value
SELECTOR_OBS = INDICATOR_INDEX  # the stage-2 selector reads o_t without zeta (its last value): 57

# The privileged height scan: legged_gym's 17 x 11 grid, 0.1 m spacing, yaw-aligned around the base
# (x in [-0.8, 0.8], y in [-0.5, 0.5]): 187 points.
SCAN_X = torch.linspace(-0.8, 0.8, 17)
SCAN_Y = torch.linspace(-0.5, 0.5, 11)
SCAN_POINTS = torch.stack(torch.meshgrid(SCAN_X, SCAN_Y, indexing="ij"), -1).reshape(-1, 2)
SCAN_REFERENCE_HEIGHT = 0.5  # m below the base: legged_gym's offset, so a standing robot reads ~0
PRIVILEGED_TERMS = POLICY_TERMS + (
    ("lin_vel", 3), ("contact", len(robot.SEGMENTS)), ("wheel_distance", 4), ("height_scan", len(SCAN_POINTS)),
)
NUM_CRITIC_OBS = sum(size for _, size in PRIVILEGED_TERMS)  # 270

# a wheel's angle is unbounded and says nothing: it is observed as 0
JOINT_POS_MASK = torch.tensor([0.0 if i in robot.WHEEL_IDS else 1.0 for i in range(robot.NUM_JOINTS)])
DEFAULT_JOINT_POS = torch.tensor(robot.DEFAULT_JOINT_POS)
_NOISY = ("ang_vel", "gravity", "joint_pos", "joint_vel")


def relative_joint_pos(joint_pos: torch.Tensor) -> torch.Tensor:
    """Leg joint angles relative to the default pose; wheels masked to 0."""
    return (joint_pos - DEFAULT_JOINT_POS.to(joint_pos.device)) * JOINT_POS_MASK.to(joint_pos.device)


def add_noise(cfg: ObsConfig, generator: torch.Generator, **state: torch.Tensor) -> dict[str, torch.Tensor]:
    """Uniform sensor noise (legged_gym's levels, physical units) on ang_vel, gravity, joint_pos
    (relative) and joint_vel; the masked wheel angles stay 0."""
    levels = {"ang_vel": cfg.ang_vel_noise, "gravity": cfg.gravity_noise,
              "joint_pos": cfg.joint_pos_noise, "joint_vel": cfg.joint_vel_noise}
    noisy = {k: state[k] + levels[k] * (2.0 * torch.rand(state[k].shape, generator=generator) - 1.0) for k in _NOISY}
    noisy["joint_pos"] = noisy["joint_pos"] * JOINT_POS_MASK.to(noisy["joint_pos"].device)
    return noisy


def policy_observation(cfg: ObsConfig, *, ang_vel: torch.Tensor, gravity: torch.Tensor, commands: torch.Tensor,
                       joint_pos: torch.Tensor, joint_vel: torch.Tensor, actions: torch.Tensor,
                       skill_indicator: torch.Tensor, clip: bool = True) -> torch.Tensor:
    """Eq. 2, (N, 58): scaled base angular velocity, projected gravity, commands (vx, vy, wz),
    relative joint positions, joint velocities, the last actions and the skill indicator (N, 1),
    held at 0 when the config does not observe it (`ObsConfig.skill_indicator`)."""
    scale = torch.tensor(cfg.command_scale, device=commands.device)
    if not cfg.skill_indicator:
        skill_indicator = torch.zeros_like(skill_indicator)
    obs = torch.cat([
        ang_vel * cfg.ang_vel_scale, gravity, commands * scale, joint_pos * cfg.joint_pos_scale,
        joint_vel * cfg.joint_vel_scale, actions, skill_indicator,
    ], 1)
    return obs.clamp(-cfg.clip, cfg.clip) if clip else obs


def selector_input(policy_obs: torch.Tensor) -> torch.Tensor:
    """o_t (N, 58) -> what the stage-2 selector reads of it (N, 57): everything but zeta."""
    return policy_obs[..., :SELECTOR_OBS]


def scan_points(base_pos: torch.Tensor, base_quat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """World x and y (N, 187) each of the scan points, rotated by the base's yaw only. Two contiguous
    tensors, not one (N, 187, 2): interleaving them costs more than computing them (at 1,024 robots)."""
    offsets = SCAN_POINTS.to(base_pos.device)
    heading = rotations.yaw(base_quat)
    cos, sin = torch.cos(heading)[:, None], torch.sin(heading)[:, None]
    px, py = offsets[:, 0].contiguous(), offsets[:, 1].contiguous()  # strided columns take torch's slow path
    x = base_pos[:, None, 0] + cos * px - sin * py
    y = base_pos[:, None, 1] + sin * px + cos * py
    return x, y


def privileged_observation(cfg: ObsConfig, exact_policy_obs: torch.Tensor, *, lin_vel: torch.Tensor,
                           contact: torch.Tensor, wheel_distance: torch.Tensor, base_height: torch.Tensor,
                           ground_at_scan: torch.Tensor) -> torch.Tensor:
    """Eq. 3, (N, 270): the noise-free policy observation (unclipped), base linear velocity, the
    18 segment contacts, the 4 wheel-ground distances and the height scan: base height (world z)
    minus 0.5 m minus the ground at each scan point, clipped to +-1 m."""
    heights = base_height[:, None] - SCAN_REFERENCE_HEIGHT - ground_at_scan
    critic = torch.cat([
        exact_policy_obs, lin_vel * cfg.lin_vel_scale, contact.float(), wheel_distance * cfg.wheel_distance_scale,
        heights.clamp(-1.0, 1.0) * cfg.height_scale,
    ], 1)
    return critic.clamp(-cfg.clip, cfg.clip)
