"""CPU backend: `mujoco.batch.Batch`, one MuJoCo simulation per environment on a thread pool.

State rows are float64 numpy arrays; torch views share their memory, so reading joint state or
writing torques is a copy of (N, 16) values and nothing else: no Python loop over environments.
"""

from __future__ import annotations

import os
import warnings

import mujoco
import numpy as np
import torch
from mujoco import batch as mjbatch

from mujica import robot
from mujica import rotations
from mujica.sim.base import ResetState, runaway
from mujica.sim.layout import layout
from mujica.sim.pool import TerrainPool
from mujica.sim.scene import PARKED_HALF, PLACE_SUBSTEPS, pool_ids, pool_table

# MuJoCo resets a simulation by itself on these warnings: we treat them as failures too.
_DIVERGENCE_WARNINGS = (
    int(mujoco.mjtWarning.mjWARN_BADQPOS),
    int(mujoco.mjtWarning.mjWARN_BADQVEL),
    int(mujoco.mjtWarning.mjWARN_BADQACC),
)


def _view(array: np.ndarray) -> torch.Tensor:
    """A torch tensor sharing memory with a (possibly read-only) batch array."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # read-only outputs: we never write them
        return torch.from_numpy(array)


class BatchSimulator:
    """`Simulator` on mujoco.batch.Batch. `ground`: the Ground a pool scene was built from
    (mujica/sim/scene.py build_model): each simulation's pool is placed from it."""

    def __init__(self, model: mujoco.MjModel | str, num_envs: int, num_threads: int = 0, ground=None):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.model = mujoco.MjModel.from_xml_path(model) if isinstance(model, str) else model
        m = self.model
        self.num_envs = num_envs
        self.device = torch.device("cpu")
        self.dt = float(m.opt.timestep)
        self.layout = layout(m)  # first: a model in the wrong order is refused before the batch is made
        self.batch = mjbatch.Batch(m, num_envs, num_threads or os.cpu_count() or 1)
        self.diverged_total = 0

        self._ix = self.layout.indices(self.device)
        self._base_body = self.layout.base_body

        b = self.batch
        self._qpos = _view(b.bind("qpos"))
        self._qvel = _view(b.bind("qvel"))
        self._ctrl = _view(b.bind("ctrl"))
        self._xpos = _view(b.bind("xpos"))
        self._base_force = _view(b.bind("xfrc_applied"))[:, self._base_body, 0:3]
        self._sensordata = _view(b.bind("sensordata"))
        self._warnings = b.warning
        self._warning_count = self._warnings[:, _DIVERGENCE_WARNINGS, 1].sum(axis=1).copy()
        self._failed = torch.zeros(num_envs, dtype=torch.bool)
        # what the last substep's dcmotor forces were computed from (derived fields, as after mj_step)
        self._actuator_force = _view(b.bind("actuator_force"))
        self._actuator_length = _view(b.bind("actuator_length"))
        self._actuator_velocity = _view(b.bind("actuator_velocity"))

        # nominal model values, and per-environment copies for randomization
        self._friction = _view(b.expand("geom_friction"))
        self._body_mass = _view(b.expand("body_mass"))
        self._body_ipos = _view(b.expand("body_ipos"))
        self._nominal_friction = torch.tensor(self.layout.nominal_friction)  # float64, as the batch's
        self._nominal_base_mass = self.layout.nominal_base_mass
        self._nominal_base_ipos = torch.tensor(self.layout.nominal_base_com)
        self.motor_gain = torch.ones(num_envs, robot.NUM_JOINTS)
        # per-robot motor parameters (randomized gains, motors off, the calf limit), written by mujica.motor
        self.actuator_gainprm = _view(b.expand("actuator_gainprm"))
        self.actuator_forcerange = _view(b.expand("actuator_forcerange"))

        self._pool = self._make_pool(ground)
        b.reset()  # keyframe-free defaults; the environment resets every robot before use

    def _make_pool(self, ground) -> TerrainPool | None:
        """The pool of a pool scene, and the per-simulation fields it writes (None: no pool)."""
        ids = pool_ids(self.model)
        if ids is None:
            return None
        table = pool_table(ground)
        if table is None or table.slots != len(ids["geom"]):
            raise ValueError("this model is a pool scene: pass the Ground it was built from (ground=...)")
        b = self.batch
        self._pool_ids = ids
        self._mocap_pos, self._mocap_quat = b.bind("mocap_pos"), b.bind("mocap_quat")
        self._geom_size, self._geom_aabb = b.expand("geom_size"), b.expand("geom_aabb")
        self._geom_rbound, self._bvh_aabb = b.expand("geom_rbound"), b.expand("bvh_aabb")
        # an unused slot's body is no collider at all: MuJoCo's broadphase then skips it (a body each costs)
        self._body_contype, self._body_conaffinity = b.expand("body_contype"), b.expand("body_conaffinity")
        body = ids["body"]
        self._collides = (int(self.model.body_contype[body[0]]), int(self.model.body_conaffinity[body[0]]))
        return TerrainPool(table, ground.boxes, self.num_envs, "cpu", parked_half=PARKED_HALF)

    def _place(self, rows: torch.Tensor | None = None, windows: torch.Tensor | None = None) -> None:
        """Place the pools of `rows` (None: those whose base changed square) for their bases' squares
        or the given ones."""
        pool = self._pool
        if pool is None:
            return
        base = self._qpos[:, 0:2]
        if rows is None:
            rows, windows = pool.due(base)
        elif windows is None:
            windows = pool.windows(base[rows], rows)
        if len(rows) == 0:
            return
        p = {k: v.numpy() for k, v in pool.placement(rows, windows).items()}
        r, ids = rows.numpy()[:, None], self._pool_ids
        self._mocap_pos[r[:, 0], ids["floor_mocap"]] = p["floor"]
        self._mocap_pos[r, ids["mocap"]] = p["pos"]
        self._mocap_quat[r, ids["mocap"]] = p["quat"]
        self._geom_size[r, ids["geom"]] = p["half"]
        self._geom_aabb[r, ids["geom"], 3:6] = p["half"]
        self._geom_rbound[r, ids["geom"]] = np.linalg.norm(p["half"], axis=-1)
        self._bvh_aabb[r, ids["bvh"], 3:6] = p["half"]
        used = p["used"]
        self._body_contype[r, ids["body"]] = np.where(used, self._collides[0], 0)
        self._body_conaffinity[r, ids["body"]] = np.where(used, self._collides[1], 0)

    # --- state -------------------------------------------------------------------------------
    @property
    def qpos(self) -> torch.Tensor:
        return self._qpos.clone()

    @property
    def joint_pos(self) -> torch.Tensor:
        return self._qpos[:, self._ix.qpos_adr].float()

    @property
    def joint_vel(self) -> torch.Tensor:
        return self._qvel[:, self._ix.dof_adr].float()


    @property
    def base_pos(self) -> torch.Tensor:
        return self._qpos[:, 0:3].float()

    @property
    def base_quat(self) -> torch.Tensor:
        return self._qpos[:, 3:7].float()

    @property
    def base_lin_vel_w(self) -> torch.Tensor:
        return self._qvel[:, 0:3].float()  # free joint: linear velocity in the world frame

    @property
    def base_ang_vel_b(self) -> torch.Tensor:
        return self._qvel[:, 3:6].float()  # free joint: angular velocity in the body frame

    @property
    def base_lin_vel_b(self) -> torch.Tensor:
        return rotations.rotate_inverse(self.base_quat, self.base_lin_vel_w)

    @property
    def base_ang_vel_w(self) -> torch.Tensor:
        return rotations.rotate(self.base_quat, self.base_ang_vel_b)

    @property
    def segment_pos(self) -> torch.Tensor:
        return self._xpos[:, self._ix.segment_bodies].float()

    @property
    def contact(self) -> torch.Tensor:
        return self._sensordata[:, self._ix.contact_found] > 0

    @property
    def contact_force(self) -> torch.Tensor:
        return torch.linalg.vector_norm(self._sensordata[:, self._ix.contact_force], dim=-1).float()

    @property
    def applied_torque(self) -> torch.Tensor:
        return self._actuator_force.float()

    @property
    def actuator_state(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(joint angle, joint speed) the last substep's motor torques were computed from."""
        return self._actuator_length.float(), self._actuator_velocity.float()

    # --- stepping ----------------------------------------------------------------------------
    def step(self, ctrl: torch.Tensor, nstep: int = 1) -> None:
        self._ctrl.copy_(ctrl)
        done = 0
        while done < nstep:  # a pool holds what a robot reaches in PLACE_SUBSTEPS: placed again after as many
            n = min(nstep - done, PLACE_SUBSTEPS)
            self._place()
            try:
                self.batch.step(nstep=n)
            except mjbatch.SimulationError as err:  # those simulations kept their previous state
                self._failed[torch.from_numpy(np.asarray(err.ids, dtype=np.int64))] = True
            done += n

    def take_failed(self) -> torch.Tensor:
        count = self._warnings[:, _DIVERGENCE_WARNINGS, 1].sum(axis=1)
        failed = self._failed | torch.from_numpy(count > self._warning_count)
        self._warning_count = count.copy()
        qpos, qvel = self._qpos.numpy(), self._qvel.numpy()  # numpy: isfinite 18x faster than torch on these strided rows
        bad = ~np.isfinite(qpos).all(1) | ~np.isfinite(qvel).all(1)
        with np.errstate(invalid="ignore", over="ignore"):  # NaN and inf are caught as non-finite above
            bad |= runaway(qvel[:, 0:3], qvel[:, 3:6], qvel[:, 6:])
        failed |= torch.from_numpy(bad)
        self._failed = torch.zeros_like(self._failed)
        self.diverged_total += int(failed.sum())
        return failed

    def set_base_force(self, force: torch.Tensor) -> None:
        self._base_force.copy_(force)

    def add_base_velocity(self, env_ids: torch.Tensor, delta: torch.Tensor) -> None:
        rows = env_ids.cpu().long()
        self._qvel[rows, 0:3] += delta.double()

    def reset(self, env_ids: torch.Tensor, state: ResetState) -> None:
        if len(env_ids) == 0:
            return
        ids = env_ids.cpu().numpy()
        self.batch.reset(ids, stage=mujoco.mjtStage.mjSTAGE_NONE)  # clears warm start, ctrl, forces
        rows = env_ids.cpu().long()
        qpos = self._qpos[rows]
        qpos[:, 0:3] = state.base_pos.double()
        qpos[:, 3:7] = state.base_quat.double()
        qpos[:, self._ix.qpos_adr] = state.joint_pos.double()
        qvel = torch.zeros(len(rows), self.model.nv, dtype=torch.float64)
        qvel[:, 0:3] = state.base_lin_vel.double()
        qvel[:, 3:6] = state.base_ang_vel.double()
        qvel[:, self._ix.dof_adr] = state.joint_vel.double()
        self._qpos[rows] = qpos
        self._qvel[rows] = qvel
        self._place(rows)  # the reset cleared their pools; the ground at the new place, before any contact
        self.batch.forward(ids)  # derived fields (contacts, body positions) at the new state
        # a reset clears the simulations' warning counters: count new warnings from here
        self._warning_count[ids] = self._warnings[ids][:, _DIVERGENCE_WARNINGS, 1].sum(axis=1)

    def state_dict(self) -> dict:
        """The full integration state of every simulation and the per-environment model values."""
        return {
            "state": self.batch.state.copy(), "friction": self._friction.clone(), "body_mass": self._body_mass.clone(),
            "body_ipos": self._body_ipos.clone(), "motor_gain": self.motor_gain.clone(),
            "gainprm": self.actuator_gainprm.clone(), "forcerange": self.actuator_forcerange.clone(),
            "warning_count": self._warning_count.copy(), "diverged_total": self.diverged_total,
            "pool": None if self._pool is None else self._pool.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        if state["state"].shape != self.batch.state.shape:
            raise ValueError(f"simulator checkpoint holds {state['state'].shape} states, this one {self.batch.state.shape}")
        self.batch.state[:] = state["state"]
        self._friction.copy_(state["friction"])
        self._body_mass.copy_(state["body_mass"])
        self._body_ipos.copy_(state["body_ipos"])
        self.batch.set_const(np.arange(self.num_envs))
        self.motor_gain = state["motor_gain"].clone()
        self.actuator_gainprm.copy_(state["gainprm"])
        self.actuator_forcerange.copy_(state["forcerange"])
        self._warning_count = state["warning_count"].copy()
        self.diverged_total = state["diverged_total"]
        if self._pool is not None:  # the squares the pools were placed for (mocap poses are in the state)
            self._pool.load_state_dict(state["pool"])
            placed = (self._pool.window[:, 0] >= 0).nonzero().flatten()
            self._place(placed, self._pool.window[placed])
        self.batch.forward(np.arange(self.num_envs))  # derived fields at the restored state

    def set_params(self, env_ids, friction=None, base_mass_offset=None, base_com_offset=None, motor_gain=None) -> None:
        rows = env_ids.cpu().long()
        if friction is not None:
            # every geom gets the same sliding coefficient, so MuJoCo's max() rule gives exactly it
            values = self._nominal_friction.expand(len(rows), -1, -1).clone()
            values[:, :, 0] = friction.double()[:, None]
            self._friction[rows] = values
        if base_mass_offset is not None:
            self._body_mass[rows, self._base_body] = self._nominal_base_mass + base_mass_offset.double()
        if base_com_offset is not None:
            self._body_ipos[rows, self._base_body] = self._nominal_base_ipos + base_com_offset.double()
        if motor_gain is not None:
            self.motor_gain[rows] = motor_gain.float()
        if base_mass_offset is not None or base_com_offset is not None:
            self.batch.set_const(env_ids.cpu().numpy())  # derived inertia constants follow the new mass
