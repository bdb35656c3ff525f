"""Where the Go2-W's joints, segments and sensors sit in an MjModel: one table for every backend.

Read once from the model as plain ints, tuples and read-only numpy arrays, so that it belongs to no
torch device; `indices` puts the index tables on one.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from mujica import robot


@dataclass(frozen=True)
class LayoutIndices:
    """ModelLayout's index tables as long tensors on one device."""

    qpos_adr: torch.Tensor  # (16,)
    dof_adr: torch.Tensor  # (16,)
    segment_bodies: torch.Tensor  # (18,)
    contact_found: torch.Tensor  # (18,)
    contact_force: torch.Tensor  # (18, 3)


@dataclass(frozen=True, eq=False)  # eq=False: numpy fields have no single truth value
class ModelLayout:
    qpos_adr: tuple[int, ...]  # qpos address of each joint, SDK order (robot.JOINTS)
    dof_adr: tuple[int, ...]  # qvel / dof address of each joint, SDK order
    segment_bodies: tuple[int, ...]  # body id of each segment, robot.SEGMENTS order
    contact_found: tuple[int, ...]  # sensordata index of each segment's contact flag
    contact_force: tuple[tuple[int, int, int], ...]  # sensordata indices of its net contact force
    base_body: int
    nominal_friction: np.ndarray  # (ngeom, 3) the model's geom_friction
    nominal_base_mass: float  # kg
    nominal_base_com: np.ndarray  # (3,) the base's body_ipos, m

    def indices(self, device: torch.device | str) -> LayoutIndices:
        def index(values) -> torch.Tensor:
            return torch.tensor(values, dtype=torch.long, device=device)

        return LayoutIndices(
            qpos_adr=index(self.qpos_adr), dof_adr=index(self.dof_adr), segment_bodies=index(self.segment_bodies),
            contact_found=index(self.contact_found), contact_force=index(self.contact_force),
        )


def _frozen(array: np.ndarray) -> np.ndarray:
    out = np.array(array, dtype=np.float64)  # a copy: the model's own arrays stay writable
    out.setflags(write=False)
    return out


def layout(model: mujoco.MjModel) -> ModelLayout:
    """The layout of a Go2-W model (the MJCF alone or on a scene). Raises ValueError if its actuators
    are not in SDK joint order: both backends write the torque vector as ctrl, unpermuted."""
    m = model
    jids = [m.joint(name).id for name in robot.JOINTS]
    expected = [name.removesuffix("_joint") for name in robot.JOINTS]
    listed = [m.actuator(i).name for i in range(m.nu)]
    if listed != expected:
        raise ValueError(f"the MJCF's actuators must be listed in SDK joint order {expected}, got {listed}")
    driven = [m.joint(int(m.actuator_trnid[i, 0])).name for i in range(m.nu)]
    if driven != list(robot.JOINTS):  # a name is not a transmission: torque i must reach joint i
        raise ValueError(f"the MJCF's actuators must drive the joints {robot.JOINTS} in turn, got {driven}")
    # each contact sensor: found, then the net force (3)
    sensor_adr = [int(m.sensor_adr[m.sensor(f"contact_{name}").id]) for name in robot.SEGMENTS]
    base = m.body("base").id
    return ModelLayout(
        qpos_adr=tuple(int(m.jnt_qposadr[j]) for j in jids),
        dof_adr=tuple(int(m.jnt_dofadr[j]) for j in jids),
        segment_bodies=tuple(m.body(name).id for name in robot.SEGMENTS),
        contact_found=tuple(sensor_adr),
        contact_force=tuple((a + 1, a + 2, a + 3) for a in sensor_adr),
        base_body=base,
        nominal_friction=_frozen(m.geom_friction),
        nominal_base_mass=float(m.body_mass[base]),
        nominal_base_com=_frozen(m.body_ipos[base]),
    )
