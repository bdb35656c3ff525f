"""The `Simulator` protocol: batched Go2-W physics as torch tensors.

Every quantity is (num_envs, ...) float32 on `device`, joints in SDK order, quaternions (w, x, y, z),
segments in `robot.SEGMENTS` order. Joint and base state is current after `step`; contact and body
position fields come from the collision pass of the last substep, i.e. 5 ms behind (as MuJoCo's
derived fields after mj_step).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch

# Bounds beyond which a simulation is treated as diverged (reset and counted), on both backends.
# MuJoCo's own warnings catch only non-finite or ~1e10 values; a contact blow-up can launch a robot
# at hundreds of m/s without either (seen in training as single episodes with lin_vel_z terms of
# -50 per second). In 1.5 M robot-steps of a trained policy on the grid (sampled actions, drops
# included) the fastest trunk moved at 4.4 m/s and turned at 25 rad/s, the fastest joint at 66 rad/s
MAX_JOINT_SPEED = 1e3  # rad/s, any joint
MAX_BASE_SPEED = 20.0  # m/s, the trunk's linear speed: 4.5x the fastest seen
MAX_BASE_SPIN = 100.0  # rad/s, the trunk's angular speed: 4x the fastest seen


def runaway(base_lin_vel, base_ang_vel, joint_vel):
    """(N,) bool: speeds beyond the bounds (torch tensors or numpy arrays alike; NaN is not caught
    here, check finiteness separately)."""
    lin = (base_lin_vel**2).sum(-1) > MAX_BASE_SPEED**2
    spin = (base_ang_vel**2).sum(-1) > MAX_BASE_SPIN**2
    return lin | spin | (abs(joint_vel) > MAX_JOINT_SPEED).any(-1)


@dataclass
class ResetState:
    """The state a reset puts environments in; each tensor has one row per reset environment."""

    base_pos: torch.Tensor  # (n, 3) world
    base_quat: torch.Tensor  # (n, 4) wxyz
    joint_pos: torch.Tensor  # (n, 16)
    joint_vel: torch.Tensor  # (n, 16)
    base_lin_vel: torch.Tensor  # (n, 3) world
    base_ang_vel: torch.Tensor  # (n, 3) body


class Simulator(Protocol):
    num_envs: int
    device: torch.device
    dt: float  # physics timestep, s
    motor_gain: torch.Tensor  # (N, 16) randomized motor gain multiplier, written into the model by mujica.motor
    actuator_gainprm: torch.Tensor  # (N, 16, 10) per-robot dcmotor parameters (a view of the model's)
    actuator_forcerange: torch.Tensor  # (N, 16, 2) per-robot current-limit torques (a view of the model's)
    diverged_total: int  # environments reset because their simulation failed, since creation
    model: object  # the mujoco.MjModel every environment simulates (rendering, viewers)

    # state
    @property
    def qpos(self) -> torch.Tensor: ...  # (N, nq) float64 CPU copy of every full generalized position (rendering)
    @property
    def joint_pos(self) -> torch.Tensor: ...
    @property
    def joint_vel(self) -> torch.Tensor: ...
    @property
    def base_pos(self) -> torch.Tensor: ...
    @property
    def base_quat(self) -> torch.Tensor: ...
    @property
    def base_lin_vel_w(self) -> torch.Tensor: ...
    @property
    def base_ang_vel_b(self) -> torch.Tensor: ...
    @property
    def base_lin_vel_b(self) -> torch.Tensor: ...
    @property
    def base_ang_vel_w(self) -> torch.Tensor: ...
    @property
    def segment_pos(self) -> torch.Tensor: ...  # (N, 18, 3) body origins, world
    @property
    def contact_force(self) -> torch.Tensor: ...  # (N, 18) net contact force magnitude, N
    @property
    def contact(self) -> torch.Tensor: ...  # (N, 18) bool
    @property
    def applied_torque(self) -> torch.Tensor: ...  # (N, 16) the motors' torque in the last substep
    @property
    def actuator_state(self) -> tuple[torch.Tensor, torch.Tensor]: ...  # (q, qd) that torque was computed from

    def step(self, ctrl: torch.Tensor, nstep: int = 1) -> None:
        """Set the motor targets (N, 16: leg angles, wheel speeds) and advance `nstep` physics substeps
        in one call; the model's DC motors turn targets into torques in every substep."""

    def take_failed(self) -> torch.Tensor:
        """Bool (N,): environments whose simulation failed or went non-finite since the last call.
        The caller must reset them; the flags are cleared."""

    def set_base_force(self, force: torch.Tensor) -> None:
        """External force (N, 3) on every base's centre of mass, world frame, N; held until changed.
        A reset clears it for the reset environments."""

    def add_base_velocity(self, env_ids: torch.Tensor, delta: torch.Tensor) -> None:
        """Add (n, 3) world-frame linear velocity to the bases of env_ids: a push."""

    def state_dict(self) -> dict:
        """Everything needed to continue the simulations exactly (checkpoints)."""

    def load_state_dict(self, state: dict) -> None: ...

    def reset(self, env_ids: torch.Tensor, state: ResetState) -> None:
        """Put the environments env_ids in `state`, with zero controls and fresh solver state."""

    def set_params(
        self,
        env_ids: torch.Tensor,
        friction: torch.Tensor | None = None,
        base_mass_offset: torch.Tensor | None = None,
        base_com_offset: torch.Tensor | None = None,
        motor_gain: torch.Tensor | None = None,
    ) -> None:
        """Per-environment model parameters for domain randomization, relative to the nominal model:
        friction (n,) sliding coefficient of every contact, base mass offset (n,) kg, base COM offset
        (n, 3) m, motor gain multiplier (n, 16)."""
