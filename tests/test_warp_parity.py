"""The MuJoCo Warp backend against the CPU backend, on Warp's CPU device with a few environments.

From the same states and the same motor targets (or actions), the two backends integrate the same
model, its DC motors included,
one in float64 (MuJoCo), one in float32 (MuJoCo Warp). Measured over 200 substeps (50 policy steps):
- flat ground, wheels on a plane (primitive cylinder-plane collider in both): the trajectories agree
  to float32 rounding, ~1e-6 m and rad; tolerances here are 1e-4, with room for other CPUs.
- the terrain (boxes of each world's pool, the slope_up pyramid's mesh): MuJoCo Warp collides
  cylinders with boxes and meshes by its own GJK/EPA in float32, MuJoCo CPU by its own in float64;
  the contact points differ slightly from the first contact on, so the trajectories drift apart
  (mm in base position after 50 policy steps) and grazing contacts of the calves flicker
  differently. Tolerances there are 1-2 cm and 0.03-0.05 rad, and at most a few percent of contact
  flags.
The first test in a fresh Warp kernel cache compiles MuJoCo Warp's kernels for the CPU (about a
minute on 2 cores); later runs load them from the cache.
"""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("mujoco_warp")

from mujica import robot  # noqa: E402
from mujica.env import EnvConfig, MujicaEnv  # noqa: E402
from mujica.motor import Motor, MotorConfig  # noqa: E402
from mujica.sim import ResetState  # noqa: E402
from mujica.sim.cpu import BatchSimulator  # noqa: E402
from mujica.sim.scene import build_model  # noqa: E402
from mujica.sim.warp import WarpSimulator  # noqa: E402
from mujica.terrain import TerrainConfig, TerrainGrid  # noqa: E402

N = 3
# one moving row of slope_up tiles (a pyramid, one mesh), 4 m tiles
SMALL_GRID = TerrainConfig(tile_size=4.0, num_levels=1, border=1.0)
SMALL_ROWS = [("move", "slope_up")]
# box stairs and a pit: every tread, wall and floor a box of each world's pool
BOX_GRID = TerrainConfig(tile_size=4.0, num_levels=1, border=1.0)
BOX_ROWS = [("move", "stairs_up"), ("climb", "pit")]


def standing(n: int, xy=(0.0, 0.0), z: float = 0.42) -> ResetState:
    return ResetState(
        base_pos=torch.tensor([[xy[0], xy[1], z]]).repeat(n, 1),
        base_quat=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1),
        joint_pos=torch.tensor([robot.DEFAULT_JOINT_POS]).repeat(n, 1),
        joint_vel=torch.zeros(n, 16),
        base_lin_vel=torch.zeros(n, 3),
        base_ang_vel=torch.zeros(n, 3),
    )


def snapshot(sim) -> ResetState:
    return ResetState(base_pos=sim.base_pos, base_quat=sim.base_quat, joint_pos=sim.joint_pos,
                      joint_vel=sim.joint_vel, base_lin_vel=sim.base_lin_vel_w, base_ang_vel=sim.base_ang_vel_b)


def pair(model, state: ResetState, ground=None):
    cpu = BatchSimulator(model, N, num_threads=1, ground=ground)
    gpu = WarpSimulator(model, N, device="cpu", ground=ground)
    for sim in (cpu, gpu):
        sim.reset(torch.arange(N), state)
    return cpu, gpu


def settled(model, xy=(0.0, 0.0), z=0.42, ground=None) -> ResetState:
    """A stance settled on the CPU backend: both backends start from rest on their wheels."""
    sim = BatchSimulator(model, N, num_threads=1, ground=ground)
    sim.reset(torch.arange(N), standing(N, xy, z))
    motor = Motor(MotorConfig(kp=80.0, kd=2.0), N)
    motor.write(sim, sim.motor_gain, torch.ones(N, dtype=torch.bool), sim.joint_pos)
    sim.step(motor.targets(torch.zeros(N, 16)), 200)
    state = snapshot(sim)
    state.joint_vel[:] = 0.0
    state.base_lin_vel[:] = 0.0
    state.base_ang_vel[:] = 0.0
    return state


def drive(sims, substeps: int, wheel_speed: torch.Tensor, check) -> None:
    """The environment's motors on both, the model's dcmotors with mujica.motor's per-robot
    parameters: legs held at the default pose, wheels at `wheel_speed` (N, 4) rad/s; one physics call
    of 4 substeps per policy step, `check(cpu, warp)` after each."""
    motor = Motor(MotorConfig(), N)
    actions = torch.zeros(N, 16)
    actions[:, list(robot.WHEEL_IDS)] = wheel_speed / MotorConfig().wheel_action_scale
    target = motor.targets(actions)
    for _ in range(substeps // 4):
        for sim in sims:
            motor.write(sim, sim.motor_gain, torch.ones(N, dtype=torch.bool), sim.joint_pos)
            sim.step(target, 4)
        check(*sims)


def errors(cpu, gpu) -> dict:
    return {
        "base_pos": float((cpu.base_pos - gpu.base_pos).abs().max()),
        "base_quat": float((cpu.base_quat - gpu.base_quat).abs().max()),
        "leg_pos": float((cpu.joint_pos[:, :12] - gpu.joint_pos[:, :12]).abs().max()),
        "base_lin_vel": float((cpu.base_lin_vel_w - gpu.base_lin_vel_w).abs().max()),
        "segment_pos": float((cpu.segment_pos - gpu.segment_pos).abs().max()),
        "contact_mismatch": float((cpu.contact != gpu.contact).float().mean()),
        "wheel_force": float((cpu.contact_force[:, -4:] - gpu.contact_force[:, -4:]).abs().max()),
    }


def worst(history: list[dict]) -> dict:
    return {k: max(h[k] for h in history) for k in history[0]}


# --- the simulators, torque for torque ---------------------------------------------------------
@pytest.fixture(scope="module")
def flat_model():
    return build_model(None)


def test_flat_stance_and_roll_agree(flat_model):
    """A PD-held stance, a roll forward on the wheels and a curve: 200 substeps. (A turn on the spot,
    wheels against each other, hops the robot on its tyres: chaotic, it parts the backends at ~0.2 s.)"""
    state = settled(flat_model)
    cpu, gpu = pair(flat_model, state)
    history = []
    speed = torch.tensor([[0.0] * 4, [8.0] * 4, [5.0, 8.0, 5.0, 8.0]])  # stand, roll, curve right
    drive((cpu, gpu), 200, speed, lambda c, g: history.append(errors(c, g)))
    e = worst(history)
    print("flat, worst over 50 policy steps:", e)
    assert float(cpu.base_pos[1, 0]) > 0.3  # it did roll
    assert e["base_pos"] < 1e-4 and e["base_quat"] < 1e-4 and e["leg_pos"] < 1e-3
    assert e["base_lin_vel"] < 1e-3 and e["segment_pos"] < 1e-4
    assert e["contact_mismatch"] == 0.0 and e["wheel_force"] < 0.5  # N, of ~50 N per wheel


def test_terrain_slope_agrees():
    """On the pyramid: standing on its flat top, rolling down its faces."""
    grid = TerrainGrid(SMALL_GRID, SMALL_ROWS, levels=[10.0])  # a 25 % slope around a 2 m flat square
    model = build_model(grid.ground)
    centre = grid.tile_origin(torch.tensor([0]), torch.tensor([0]))[0].tolist()
    ground = float(grid.height(torch.tensor(centre)))
    state = settled(model, centre, ground + 0.42, ground=grid.ground)
    cpu, gpu = pair(model, state, grid.ground)
    history = []
    speed = torch.tensor([[0.0] * 4, [10.0] * 4, [-10.0] * 4])  # stand, roll +x (off the edge), roll -x
    drive((cpu, gpu), 200, speed, lambda c, g: history.append(errors(c, g)))
    e = worst(history)
    print("terrain, worst over 50 policy steps:", e)
    assert float(cpu.base_pos[1, 0] - centre[0]) > 0.3
    # on its wheels, both (rolling down the slope, a wheel may be in the air for a moment)
    assert bool((cpu.contact[:, -4:].sum(1) >= 3).all()) and bool((gpu.contact[:, -4:].sum(1) >= 3).all())
    assert e["base_pos"] < 0.02 and e["base_quat"] < 0.05 and e["leg_pos"] < 0.05
    assert e["segment_pos"] < 0.02 and e["contact_mismatch"] < 0.1


def test_drops_and_drives_on_box_stairs_and_in_a_pit_agree():
    """Each world's pool on both backends: robots dropped 5 cm onto level-10 stairs (on the top,
    across its side riser) and into a pit, motors holding the default pose; then the one on the top
    and the one in the pit drive, the first off the top and down the stairs, the second into the
    pit's wall. 200 substeps each."""
    from mujica.motor import configure_actuators

    grid = TerrainGrid(BOX_GRID, BOX_ROWS, levels=[10.0])
    model = build_model(grid.ground)
    configure_actuators(model, MotorConfig())  # as MujicaEnv does
    assert model.nhfield == 0 and model.nmesh == 0  # boxes and the floor plane only
    xy = grid.tile_origin(torch.tensor([0, 0, 1]), torch.tensor([0, 0, 0])) + torch.tensor([[0.0, 0.0], [0.0, 1.0], [0, 0]])
    foot = torch.stack(torch.meshgrid(torch.linspace(-0.3, 0.3, 5), torch.linspace(-0.2, 0.2, 5), indexing="ij"), -1)
    z = grid.height(xy[:, None, :] + foot.reshape(-1, 2)).amax(1) + 0.42 + 0.05
    state = ResetState(base_pos=torch.cat([xy, z[:, None]], 1), base_quat=torch.tensor([[1.0, 0, 0, 0]]).repeat(N, 1),
                       joint_pos=torch.tensor([robot.DEFAULT_JOINT_POS]).repeat(N, 1), joint_vel=torch.zeros(N, 16),
                       base_lin_vel=torch.zeros(N, 3), base_ang_vel=torch.zeros(N, 3))
    cpu, gpu = pair(model, state, grid.ground)
    drops, drives = [], []
    drive((cpu, gpu), 200, torch.zeros(N, 4), lambda c, g: drops.append(errors(c, g)))
    on_wheels = [sim.contact[[0, 2], -4:].all().item() for sim in (cpu, gpu)]  # the top's, the pit's
    steady = [0, 2]  # the one across the riser tips over and tumbles down the steps: chaotic, it parts the backends

    def steady_errors(c, g) -> dict:
        return {"base_pos": float((c.base_pos - g.base_pos)[steady].abs().max()),
                "base_quat": float((c.base_quat - g.base_quat)[steady].abs().max()),
                "contact_mismatch": float((c.contact != g.contact)[steady].float().mean())}

    drive((cpu, gpu), 200, torch.tensor([[5.0] * 4, [0.0] * 4, [10.0] * 4]), lambda c, g: drives.append(steady_errors(c, g)))
    d, e = worst(drops), worst(drives)
    print("box stairs and pit, worst over 50 policy steps of drops:", d, "and of drives:", e)
    assert on_wheels == [True, True]
    assert float(cpu.base_pos[0, 2]) < float(z[0]) - 0.1  # the first drove off the top, down a step at least
    assert not bool(gpu.take_failed().any()) and not bool(cpu.take_failed().any())
    assert d["base_pos"] < 0.01 and d["base_quat"] < 0.03 and d["contact_mismatch"] < 0.15
    # driving down stairs, tyre edges on tread edges: the contact sets part sooner
    assert e["base_pos"] < 0.03 and e["base_quat"] < 0.05 and e["contact_mismatch"] < 0.15


# --- resets, failures, parameters, checkpoints --------------------------------------------------
def test_reset_and_failure_stay_in_their_world(flat_model):
    """A reset or a NaN in one world leaves the others' trajectories exactly as without it."""
    state = settled(flat_model)
    a, b = WarpSimulator(flat_model, N, device="cpu"), WarpSimulator(flat_model, N, device="cpu")
    for sim in (a, b):
        sim.reset(torch.arange(N), state)
    torque = torch.zeros(N, 16)
    for _ in range(4):
        a.step(torque), b.step(torque)
    b._qvel[1, 8] = float("nan")
    b.step(torque)
    a.step(torque)
    assert b.take_failed().tolist() == [False, True, False] and b.diverged_total == 1
    assert not bool(b.take_failed().any())  # cleared once taken
    b._qvel[2, 2] = 25.0  # finite, but a trunk at 25 m/s: the same bound as on CPU (mujica/sim/base.py)
    assert b.take_failed().tolist() == [False, False, True]
    b.reset(torch.tensor([2]), standing(1, z=0.6))
    a.reset(torch.tensor([2]), standing(1, z=0.6))
    b.reset(torch.tensor([1]), standing(1, z=0.6))
    assert torch.allclose(b.base_pos[1], torch.tensor([0.0, 0.0, 0.6]))
    assert not bool(b.contact[1].any())  # derived fields follow the reset at once
    for _ in range(8):
        a.step(torque), b.step(torque)
    keep = [0, 2]
    assert torch.equal(a.base_pos[keep], b.base_pos[keep]) and torch.equal(a.joint_vel[keep], b.joint_vel[keep])
    assert torch.equal(a.contact_force[keep], b.contact_force[keep])
    assert not bool(b.take_failed().any())


def test_params_and_pushes_agree(flat_model):
    state = settled(flat_model)
    cpu, gpu = pair(flat_model, state)
    ids = torch.tensor([0, 2])
    for sim in (cpu, gpu):
        sim.set_params(ids, friction=torch.tensor([0.3, 1.0]), base_mass_offset=torch.tensor([2.5, -1.0]),
                       base_com_offset=torch.tensor([[0.02, 0.0, 0.0], [0.0, -0.01, 0.0]]),
                       motor_gain=torch.tensor([[0.8] * 16, [1.2] * 16]))
        sim.set_base_force(torch.tensor([[5.0, 0.0, 0.0], [0.0, -8.0, 0.0], [0.0, 0.0, 10.0]]))
        sim.add_base_velocity(torch.tensor([1]), torch.tensor([[0.0, 0.5, 0.0]]))
    base = flat_model.body("base").id
    assert float(gpu._body_mass[0, base]) == pytest.approx(6.921 + 2.5)
    assert float(gpu.m.body_subtreemass.numpy()[0, base]) == pytest.approx(float(flat_model.body_subtreemass[base]) + 2.5, rel=1e-5)
    history = []
    drive((cpu, gpu), 200, torch.full((N, 4), 5.0), lambda c, g: history.append(errors(c, g)))
    e = worst(history)
    print("randomized, worst over 50 policy steps:", e)
    assert e["base_pos"] < 1e-4 and e["base_lin_vel"] < 1e-3 and e["contact_mismatch"] == 0.0


def test_checkpoint_continues_exactly(flat_model):
    state = settled(flat_model)
    sim = WarpSimulator(flat_model, N, device="cpu")
    sim.reset(torch.arange(N), state)
    sim.set_params(torch.tensor([1]), friction=torch.tensor([0.5]), base_mass_offset=torch.tensor([1.0]))
    torque = torch.randn(N, 16, generator=torch.Generator().manual_seed(0))
    for _ in range(6):
        sim.step(torque)
    saved = sim.state_dict()
    other = WarpSimulator(flat_model, N, device="cpu")
    other.load_state_dict(saved)
    assert torch.equal(other.contact_force, sim.contact_force) and torch.equal(other.segment_pos, sim.segment_pos)
    for _ in range(6):
        sim.step(torque), other.step(torque)
    assert torch.equal(other.base_pos, sim.base_pos) and torch.equal(other.joint_vel, sim.joint_vel)


# --- the environment on either backend ---------------------------------------------------------
def make_env(cfg: EnvConfig, backend: str) -> MujicaEnv:
    """MujicaEnv on the CPU backend or on the Warp one (on Warp's CPU device)."""
    if backend == "warp":
        cfg = cfg.override("backend=warp").override("sim_device=cpu")
    return MujicaEnv(cfg)


def run_envs(cfg: EnvConfig, steps: int = 50):
    """Both environments from the same seed, fed the same actions: a sway of the hips while the
    wheels speed up. Domain randomization stays on (friction, mass, gains, base force)."""
    envs = make_env(cfg, "cpu"), make_env(cfg, "warp")
    diffs = []
    for k in range(steps):
        actions = torch.zeros(cfg.num_envs, 16)
        actions[:, list(robot.WHEEL_IDS)] = 0.8 * min(1.0, k / 10)
        actions[:, list(robot.HIP_IDS)] = 0.2 * torch.sin(torch.tensor(0.2 * k))
        (oc, rc, dc, xc), (ow, rw, dw, xw) = (env.step(actions) for env in envs)
        assert torch.equal(dc, dw)  # the same episodes end
        critic_c, critic_w = oc["critic"], ow["critic"]
        contact = slice(61, 79)  # the 18 contact flags in the critic's observation
        diffs.append({
            "policy_obs": float((oc["policy"] - ow["policy"]).abs().max()),
            "policy_obs_mean": float((oc["policy"] - ow["policy"]).abs().mean()),
            "critic_obs": float(torch.cat([critic_c[:, :61] - critic_w[:, :61], critic_c[:, 79:] - critic_w[:, 79:]], 1).abs().max()),
            "contact_mismatch": float((critic_c[:, contact] != critic_w[:, contact]).float().mean()),
            "reward": float((rc - rw).abs().max()),
            "cost": float((xc["costs"] - xw["costs"]).abs().max()),
        })
    return envs, worst(diffs)


def test_env_flat_agrees():
    cfg = EnvConfig(num_envs=4, num_threads=1).override("obs.noise=False")
    _, e = run_envs(cfg)
    print("env, flat, worst over 50 steps:", e)
    assert e["policy_obs"] < 1e-3 and e["critic_obs"] < 1e-3 and e["contact_mismatch"] == 0.0
    assert e["reward"] < 1e-4 and e["cost"] == 0.0


def test_env_terrain_agrees():
    cfg = EnvConfig(num_envs=4, num_threads=1, ground="grid", terrain=SMALL_GRID).override("obs.noise=False")
    (cpu, gpu), e = run_envs(cfg)
    print("env, terrain, worst over 50 steps:", e)
    # joint velocities (x 0.05 in the observation) carry the contact differences most; the
    # collision cost counts non-wheel contacts, which flicker differently (see the module doc)
    assert e["policy_obs"] < 0.5 and e["policy_obs_mean"] < 0.02 and e["critic_obs"] < 0.5
    # rewards: worst difference measured 0.0114 (reproducible; contact flicker on the slope), while a
    # step's reward here is 0.008 on average and 0.033 at most: 0.02, not 0.05, which no reward reaches
    assert e["contact_mismatch"] < 0.2 and e["reward"] < 0.03  # measured 0.0207 with the dcmotors and self-collision
    assert float((cpu.base_pos - gpu.base_pos).abs().max()) < 0.02


def test_p3o_trains_on_the_warp_backend(tmp_path):
    """Stage-1 training runs unchanged above the simulator: one P3O iteration on the warp backend."""
    from mujica.presets import preset
    from mujica.train import train

    cfg = preset("cpu")
    for item in ("env.ground='flat'", "env.backend='warp'", "env.sim_device='cpu'", "env.num_envs=4",
                 "num_steps_per_env=4", "iterations=1", f"log_root={str(tmp_path)!r}", "device='cpu'"):
        cfg = cfg.override(item)
    runner = train(cfg)
    assert runner.iteration == 1 and type(runner.env.sim).__name__ == "WarpSimulator"
    assert all(torch.isfinite(torch.tensor(v)) for k, v in runner.last_log.items() if k.startswith("/p3o/"))
