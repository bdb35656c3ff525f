"""GPU backend: MuJoCo Warp, all environments as the worlds of one batched simulation.

The same MjModel as the CPU backend (plane or height field, the MJCF's contact sensors) is put on
the device once; every world has its own state and its own copies of the randomized model fields
(friction, base mass and COM, and the constants derived from them). State tensors are torch views
of the Warp arrays (`wp.to_torch`, no copy), so the motor model, the environment and the learner
read and write the simulation in place on the same device. Properties return fresh tensors, as the
CPU backend does: the environment keeps them across steps.

Warp computes in float32 (the CPU backend in float64): trajectories agree closely, not bitwise
(tests/test_warp_parity.py states by how much).

On CUDA, the substep (one `mujoco_warp.step`) is captured in a CUDA graph and replayed; the
solver's iteration loop is a conditional graph node there, so the step never waits on the host.
Warp work is issued on torch's current stream, so torch and Warp operations stay in order without
synchronizing. This is the only module of mujica that imports warp or mujoco_warp.
"""

from __future__ import annotations

import mujoco
import mujoco_warp as mjw
import torch
import warp as wp

from mujica import robot
from mujica import rotations
from mujica.sim.base import ResetState, runaway
from mujica.sim.layout import layout
from mujica.sim.pool import TerrainPool
from mujica.sim.scene import PARKED_HALF, PLACE_SUBSTEPS, pool_ids, pool_table

MAX_ACCELERATION = 1e10  # MuJoCo's mjMAXVAL: its CPU BADQACC check, applied per world here

# Model fields with one copy per world. The first three are what set_params writes; the others are
# the constants set_const derives from mass and COM: unbatched, every world would write its own
# value into one shared slot.
_BATCHED_FIELDS = (
    "geom_friction", "body_mass", "body_ipos", "actuator_gainprm", "actuator_forcerange",
    "body_subtreemass", "body_invweight0", "dof_invweight0", "actuator_acc0",
)
_POOL_FIELDS = ("geom_size", "geom_aabb", "geom_rbound")  # a pool scene's boxes: each world's own sizes


def default_device() -> str:
    return "cuda:0" if torch.cuda.is_available() and wp.is_cuda_available() else "cpu"


def pool_sizes(model: mujoco.MjModel, nconmax: int | None = None, njmax: int | None = None) -> tuple[int, int]:
    """(nconmax, njmax), defaults filled in, for make_data."""
    # a height field brings many more contacts per geom pair (one per prism) than a plane
    nconmax = nconmax or (64 if model.nhfield > 0 else 32)
    njmax = njmax or (4 * nconmax + 32)  # pyramidal condim 3: 4 rows a contact, plus joint limits
    return nconmax, njmax


class WarpSimulator:
    """`Simulator` on mujoco_warp.

    nconmax: contacts per world on average (the pool holds num_envs * nconmax, shared by all worlds);
    njmax: constraint rows per world (a world with more has failed: take_failed reports it).
    graph: capture the substep in a CUDA graph (CUDA only; ignored on the CPU device).
    ground: the Ground a pool scene was built from (mujica/sim/scene.py): each world's pool is placed
    from it, as on the CPU backend.
    """

    def __init__(
        self,
        model: mujoco.MjModel | str,
        num_envs: int,
        device: str | torch.device | None = None,
        nconmax: int | None = None,
        njmax: int | None = None,
        graph: bool = True,
        num_threads: int = 0,  # accepted for make_simulator's common signature; Warp's CPU device has its own
        ground=None,
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.model = mujoco.MjModel.from_xml_path(model) if isinstance(model, str) else model
        m = self.model
        self.num_envs = num_envs
        self.device = torch.device(device or default_device())
        if self.device.type == "cuda" and self.device.index is None:
            self.device = torch.device("cuda", torch.cuda.current_device())
        self.dt = float(m.opt.timestep)
        wp.config.quiet = True
        wp.init()
        self._wp_device = wp.device_from_torch(self.device)
        # Warp follows torch's current stream, so a torch write (ctrl) is seen by the next step
        self._stream = wp.stream_from_torch(self.device) if self.device.type == "cuda" else None

        nconmax, njmax = pool_sizes(m, nconmax, njmax)
        self.layout = layout(m)  # first: a model in the wrong order is refused before it goes on the device
        ids = pool_ids(m)
        batched = _BATCHED_FIELDS + (_POOL_FIELDS if ids is not None else ())
        with self._scope():
            self.m = mjw.put_model(m, batch_sizes={name: num_envs for name in batched})
            self.d = mjw.make_data(m, nworld=num_envs, nconmax=nconmax, njmax=njmax)

        dev = self.device
        # the contact indices read the MJCF's contact sensors, which MuJoCo Warp computes (found, net
        # force): the same flags and forces as on CPU, with no contact bookkeeping of ours
        self._ix = self.layout.indices(dev)
        self._base_body = self.layout.base_body

        d = self.d
        self._qpos = wp.to_torch(d.qpos)  # (N, nq)
        self._qvel = wp.to_torch(d.qvel)  # (N, nv)
        self._qacc = wp.to_torch(d.qacc)
        self._ctrl = wp.to_torch(d.ctrl)
        self._xpos = wp.to_torch(d.xpos)  # (N, nbody, 3)
        self._sensordata = wp.to_torch(d.sensordata)
        self._base_force = wp.to_torch(d.xfrc_applied)[:, self._base_body, 0:3]  # (force, torque) per body
        self._overflow = wp.to_torch(d.overflow)  # per-world bit flags, mjw.OverflowType
        # the rest of the integration state, for checkpoints
        self._state_fields = {
            "qpos": self._qpos, "qvel": self._qvel, "ctrl": self._ctrl,
            "qacc_warmstart": wp.to_torch(d.qacc_warmstart), "time": wp.to_torch(d.time),
            "xfrc_applied": wp.to_torch(d.xfrc_applied),
            # derived fields read before the next step (5 ms behind the state, as after mj_step)
            "xpos": self._xpos, "sensordata": self._sensordata,
        }
        self._friction = wp.to_torch(self.m.geom_friction)  # (N, ngeom, 3)
        self._body_mass = wp.to_torch(self.m.body_mass)  # (N, nbody)
        self._body_ipos = wp.to_torch(self.m.body_ipos)  # (N, nbody, 3)
        self._nominal_friction = torch.tensor(self.layout.nominal_friction, dtype=torch.float32, device=dev)
        self._nominal_base_mass = self.layout.nominal_base_mass
        self._nominal_base_ipos = torch.tensor(self.layout.nominal_base_com, dtype=torch.float32, device=dev)
        self.motor_gain = torch.ones(num_envs, robot.NUM_JOINTS, device=dev)
        # per-world motor parameters (randomized gains, motors off, the calf limit), written by mujica.motor
        self.actuator_gainprm = wp.to_torch(self.m.actuator_gainprm)  # (N, nu, 10)
        self.actuator_forcerange = wp.to_torch(self.m.actuator_forcerange)  # (N, nu, 2)
        # what the last substep's dcmotor forces were computed from (derived fields, as after mj_step)
        self._actuator_force = wp.to_torch(d.actuator_force)
        self._actuator_length = wp.to_torch(d.actuator_length)
        self._actuator_velocity = wp.to_torch(d.actuator_velocity)
        self._failed = torch.zeros(num_envs, dtype=torch.bool, device=dev)
        self._reported = torch.zeros(num_envs, dtype=torch.bool, device=dev)  # failed, not reset since
        self._diverged_total = torch.zeros((), dtype=torch.long, device=dev)  # on device: no sync to count
        self._reset_mask = torch.zeros(num_envs, dtype=torch.bool, device=dev)
        self._reset_mask_wp = wp.from_torch(self._reset_mask)
        self._pool = None
        if ids is not None:
            table = pool_table(ground)
            if table is None or table.slots != len(ids["geom"]):
                raise ValueError("this model is a pool scene: pass the Ground it was built from (ground=...)")
            self._pool_ids = {k: torch.as_tensor(v, device=dev) for k, v in ids.items() if k not in ("bvh", "body")}
            self._mocap_pos, self._mocap_quat = wp.to_torch(d.mocap_pos), wp.to_torch(d.mocap_quat)
            self._geom_size, self._geom_aabb = wp.to_torch(self.m.geom_size), wp.to_torch(self.m.geom_aabb)
            self._geom_rbound = wp.to_torch(self.m.geom_rbound)
            self._pool = TerrainPool(table, ground.boxes, num_envs, dev, dtype=torch.float32, parked_half=PARKED_HALF)

        with self._scope():
            mjw.step(self.m, self.d)  # compiles (or loads) every kernel of the step before any capture
        self._graph = graph and self.device.type == "cuda"
        self._step_graphs: dict[int, object] = {}  # one graph per substep count: a policy step is one launch
        self._forward_graph = self._capture(lambda: mjw.forward(self.m, self.d)) if self._graph else None
        # keyframe-free defaults; the environment resets every robot before use
        self.reset(torch.arange(num_envs, device=dev), None)

    # --- Warp plumbing -----------------------------------------------------------------------
    def _scope(self):
        """Warp calls on our device, on torch's current stream (CUDA)."""
        if self._stream is not None:
            return wp.ScopedStream(self._stream, sync_enter=False)
        return wp.ScopedDevice(self._wp_device)

    def _capture(self, fn):
        # CUDA cannot capture the legacy default stream torch uses: capture on a stream of our
        # own, replay on torch's (a graph launches on any stream)
        wp.synchronize_device(self._wp_device)
        stream = wp.Stream(self._wp_device)
        with wp.ScopedStream(stream, sync_enter=False), wp.ScopedCapture(device=self._wp_device, stream=stream) as capture:
            fn()
        wp.synchronize_device(self._wp_device)
        return capture.graph

    def _run(self, fn, graph) -> None:
        if graph is not None:
            wp.capture_launch(graph, stream=self._stream)
        else:
            with self._scope():
                fn(self.m, self.d)

    def _place(self, rows: torch.Tensor | None = None, windows: torch.Tensor | None = None) -> None:
        """Place the pools of `rows` (None: every world, which rewrites unchanged ones as they were and
        spares a host sync) for their bases' squares or the given ones: per-world mocap poses and box
        sizes, on the device."""
        pool = self._pool
        if pool is None:
            return
        base = self._qpos[:, 0:2]
        if rows is None:
            rows = torch.arange(self.num_envs, device=self.device)
        if windows is None:
            windows = pool.windows(base[rows], rows)
        p = pool.placement(rows, windows)
        r, ids = rows[:, None], self._pool_ids
        self._mocap_pos[rows, ids["floor_mocap"]] = p["floor"]
        self._mocap_pos[r, ids["mocap"]] = p["pos"]
        self._mocap_quat[r, ids["mocap"]] = p["quat"]
        self._geom_size[r, ids["geom"]] = p["half"]
        self._geom_aabb[r, ids["geom"], 1] = p["half"]  # (centre, half size) in the geom's frame
        self._geom_rbound[r, ids["geom"]] = p["half"].norm(dim=-1)

    # --- state -------------------------------------------------------------------------------
    @property
    def qpos(self) -> torch.Tensor:
        return self._qpos.to("cpu", torch.float64, copy=True)

    @property
    def joint_pos(self) -> torch.Tensor:
        return self._qpos[:, self._ix.qpos_adr]

    @property
    def joint_vel(self) -> torch.Tensor:
        return self._qvel[:, self._ix.dof_adr]

    @property
    def base_pos(self) -> torch.Tensor:
        return self._qpos[:, 0:3].clone()  # a snapshot: the view would follow the simulation

    @property
    def base_quat(self) -> torch.Tensor:
        return self._qpos[:, 3:7].clone()

    @property
    def base_lin_vel_w(self) -> torch.Tensor:
        return self._qvel[:, 0:3].clone()  # free joint: linear velocity in the world frame

    @property
    def base_ang_vel_b(self) -> torch.Tensor:
        return self._qvel[:, 3:6].clone()  # free joint: angular velocity in the body frame

    @property
    def base_lin_vel_b(self) -> torch.Tensor:
        return rotations.rotate_inverse(self._qpos[:, 3:7], self._qvel[:, 0:3])

    @property
    def base_ang_vel_w(self) -> torch.Tensor:
        return rotations.rotate(self._qpos[:, 3:7], self._qvel[:, 3:6])

    @property
    def segment_pos(self) -> torch.Tensor:
        return self._xpos[:, self._ix.segment_bodies]

    @property
    def contact(self) -> torch.Tensor:
        return self._sensordata[:, self._ix.contact_found] > 0

    @property
    def contact_force(self) -> torch.Tensor:
        return torch.linalg.vector_norm(self._sensordata[:, self._ix.contact_force], dim=-1)

    @property
    def applied_torque(self) -> torch.Tensor:
        return self._actuator_force.clone()

    @property
    def actuator_state(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(joint angle, joint speed) the last substep's motor torques were computed from."""
        return self._actuator_length.clone(), self._actuator_velocity.clone()

    @property
    def diverged_total(self) -> int:
        return int(self._diverged_total)  # reading it synchronizes; counting does not

    # --- stepping ----------------------------------------------------------------------------
    def step(self, ctrl: torch.Tensor, nstep: int = 1) -> None:
        self._ctrl.copy_(ctrl)
        done = 0
        while done < nstep:  # a pool holds what a robot reaches in PLACE_SUBSTEPS: placed again after as many
            n = min(nstep - done, PLACE_SUBSTEPS)
            self._place()
            self._substeps(n)
            done += n

    def _substeps(self, n: int) -> None:
        if self._graph and n not in self._step_graphs:
            self._step_graphs[n] = self._capture(lambda: [mjw.step(self.m, self.d) for _ in range(n)])
        if self._graph:
            wp.capture_launch(self._step_graphs[n], stream=self._stream)
        else:
            with self._scope():
                for _ in range(n):
                    mjw.step(self.m, self.d)

    def take_failed(self) -> torch.Tensor:
        """Non-finite or runaway state, MuJoCo's CPU acceleration check, or more constraints than
        njmax (the world dropped some, its physics is wrong): all per world, on the device."""
        qpos, qvel, qacc = self._qpos, self._qvel, self._qacc
        failed = self._failed | ~torch.isfinite(qpos).all(1) | ~torch.isfinite(qvel).all(1)
        failed |= runaway(qvel[:, 0:3], qvel[:, 3:6], qvel[:, 6:]) | ~(qacc.abs() <= MAX_ACCELERATION).all(1)
        failed |= (self._overflow & int(mjw.OverflowType.NEFC)) != 0
        self._overflow.zero_()  # pool-wide overflows (contacts) are flagged in every world: not a failure
        # a failed world keeps its non-finite state until the caller resets it: report it once
        failed &= ~self._reported
        self._reported |= failed
        self._failed = torch.zeros_like(self._failed)
        self._diverged_total += failed.sum()
        return failed

    def set_base_force(self, force: torch.Tensor) -> None:
        self._base_force.copy_(force)

    def add_base_velocity(self, env_ids: torch.Tensor, delta: torch.Tensor) -> None:
        rows = env_ids.to(self.device, torch.long)
        self._qvel[rows, 0:3] += delta.to(self.device, torch.float32)

    def _forward_only(self, rows: torch.Tensor) -> None:
        """Derived fields (body positions, contact sensors) at the current state of `rows` only.
        mujoco_warp's forward runs every world: the others get their fields back, so that no world
        depends on another's resets. forward leaves the integration state (and warm start) alone."""
        keep = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        keep[rows] = False
        xpos, sensordata = self._xpos.clone(), self._sensordata.clone()
        self._run(mjw.forward, self._forward_graph)
        self._xpos.copy_(torch.where(keep[:, None, None], xpos, self._xpos))
        self._sensordata.copy_(torch.where(keep[:, None], sensordata, self._sensordata))

    def reset(self, env_ids: torch.Tensor, state: ResetState | None) -> None:
        """`state` None: the model's defaults (qpos0, at rest)."""
        if len(env_ids) == 0:
            return
        rows = env_ids.to(self.device, torch.long)
        self._reset_mask.zero_()
        self._reset_mask[rows] = True
        with self._scope():
            # zero velocities, controls, applied forces, warm start and sensors of those worlds
            mjw.reset_data(self.m, self.d, reset=self._reset_mask_wp)
        if state is not None:
            f32 = lambda x: x.to(self.device, torch.float32)  # noqa: E731
            qpos = self._qpos[rows]
            qpos[:, 0:3] = f32(state.base_pos)
            qpos[:, 3:7] = f32(state.base_quat)
            qpos[:, self._ix.qpos_adr] = f32(state.joint_pos)
            qvel = torch.zeros(len(rows), self.model.nv, device=self.device)
            qvel[:, 0:3] = f32(state.base_lin_vel)
            qvel[:, 3:6] = f32(state.base_ang_vel)
            qvel[:, self._ix.dof_adr] = f32(state.joint_vel)
            self._qpos[rows] = qpos
            self._qvel[rows] = qvel
        self._failed[rows] = False
        self._reported[rows] = False
        self._place(rows)  # the reset cleared their pools; the ground at the new place, before any contact
        self._forward_only(rows)

    def state_dict(self) -> dict:
        """The integration state of every world, the per-world model values, and the derived fields
        an observation reads before the next step: a restored simulator continues exactly."""
        state = {name: t.clone() for name, t in self._state_fields.items()}
        state.update({
            "friction": self._friction.clone(), "body_mass": self._body_mass.clone(), "body_ipos": self._body_ipos.clone(),
            "motor_gain": self.motor_gain.clone(), "gainprm": self.actuator_gainprm.clone(),
            "forcerange": self.actuator_forcerange.clone(), "diverged_total": self.diverged_total,
            "pool": None if self._pool is None else self._pool.state_dict(),
        })
        return state

    def load_state_dict(self, state: dict) -> None:
        if state["qpos"].shape != self._qpos.shape:
            raise ValueError(f"simulator checkpoint holds {tuple(state['qpos'].shape)} states, this one {tuple(self._qpos.shape)}")
        self._friction.copy_(state["friction"])
        self._body_mass.copy_(state["body_mass"])
        self._body_ipos.copy_(state["body_ipos"])
        self._set_const()
        for name, t in self._state_fields.items():
            t.copy_(state[name])
        self.motor_gain = state["motor_gain"].to(self.device).clone()
        self.actuator_gainprm.copy_(state["gainprm"])
        self.actuator_forcerange.copy_(state["forcerange"])
        self._failed.zero_()
        self._reported.zero_()
        self._overflow.zero_()
        self._diverged_total.fill_(int(state["diverged_total"]))
        if self._pool is not None:  # the squares the pools were placed for
            self._pool.load_state_dict(state["pool"])
            placed = (self._pool.window[:, 0] >= 0).nonzero().flatten()
            self._place(placed, self._pool.window[placed])

    def _set_const(self) -> None:
        """Constants derived from mass and COM (subtree masses, inverse weights of the contact
        regularization), as mj_setConst on CPU; for every world at once. set_const evaluates
        kinematics at qpos0 in place: body positions are kept and put back."""
        xpos = self._xpos.clone()
        with self._scope():
            mjw.set_const(self.m, self.d, groups=mjw.SetConstGroup.FIXED | mjw.SetConstGroup.INERT0, restore=False)
        self._xpos.copy_(xpos)

    def set_params(self, env_ids, friction=None, base_mass_offset=None, base_com_offset=None, motor_gain=None) -> None:
        rows = env_ids.to(self.device, torch.long)
        f32 = lambda x: x.to(self.device, torch.float32)  # noqa: E731
        if friction is not None:
            # every geom gets the same sliding coefficient, so MuJoCo's max() rule gives exactly it
            values = self._nominal_friction.expand(len(rows), -1, -1).clone()
            values[:, :, 0] = f32(friction)[:, None]
            self._friction[rows] = values
        if base_mass_offset is not None:
            self._body_mass[rows, self._base_body] = self._nominal_base_mass + f32(base_mass_offset)
        if base_com_offset is not None:
            self._body_ipos[rows, self._base_body] = self._nominal_base_ipos + f32(base_com_offset)
        if motor_gain is not None:
            self.motor_gain[rows] = f32(motor_gain)
        if base_mass_offset is not None or base_com_offset is not None:
            self._set_const()

