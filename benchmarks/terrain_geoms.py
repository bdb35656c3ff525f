"""What the terrain's geoms cost the physics: the full default grid (TerrainGrid(TerrainConfig()), as
MujicaEnv builds it) as height fields only (box_terrains=(), the default) and by type
(box_terrains=BOXABLE_TERRAINS: stairs, pits, bumps and the border as boxes, slopes and rough
ground as height fields). JSON lines on stdout, one per measurement.

    OMP_NUM_THREADS=1 python benchmarks/terrain_geoms.py [--robots 256] [--steps 200] [--slice 50]
        [--threads 1] [--groups all stairs_up ...] [--no-sleep] [--persistent] [--warp] [--warp-gpu 4096]

1. "layout": geoms of each kind, model build time (grid + build_model), model and per-robot MjData size.
2. "cpu": mujoco.batch physics per robot-step on `--threads` threads: `--robots` robots dropped from
   0.5 m above the highest ground under them, zero controls, on random tiles of each group ("all":
   every tile; a terrain type: only its tiles). After 100 untimed steps (the landing), `--steps`
   timed steps per layout, in slices of `--slice` alternating between the layouts, so that drift of
   a shared machine falls on all of them. The "+sleep" layouts are the same models with MuJoCo's
   sleeping enabled and the robot never asleep (same trajectories): MuJoCo then skips the static
   geoms' kinematics, most of what a static geom costs. Sleeping needs a persistent batch (one
   MjData per robot); the plain layouts run as mujica.sim.cpu does, unless --persistent.
3. "warp" (--warp, needs the gpu extra): MuJoCo Warp on its CPU device, too slow there for a
   throughput number: four robots dropped on box tiles (stairs up and down, bumps, a pit's rim),
   both layouts: model transfer time and host memory, broadphase kind and candidate pairs per world
   (the NXN broadphase tests every robot geom against every terrain geom), finite state, contacts
   per world, the most contacts one geom pair kept.
4. "warp" on CUDA (--warp-gpu N, a GPU session): N robots on random tiles, both layouts
   alternating as in 2: world-steps per second, GPU memory.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from mujoco import batch as mjbatch  # noqa: E402

from mujica import robot  # noqa: E402
from mujica.sim.layout import layout  # noqa: E402
from mujica.sim.scene import build_model  # noqa: E402
from mujica.terrain import BOXABLE_TERRAINS, ORDINARY_TERRAINS, TerrainConfig, TerrainGrid  # noqa: E402

LAYOUTS = {"hfield": (), "by_type": BOXABLE_TERRAINS}
PERSISTENT = False  # as mujica.sim.cpu's batch; --persistent for all
DROP = 0.5  # m above the highest ground under the robot
FOOTPRINT = torch.stack(torch.meshgrid(torch.linspace(-0.45, 0.45, 7), torch.linspace(-0.35, 0.35, 5),
                                       indexing="ij"), -1).reshape(-1, 2)
T0 = time.perf_counter()


def emit(what: str, **fields) -> None:
    print(json.dumps({"what": what, **fields, "elapsed_s": round(time.perf_counter() - T0, 1)}), flush=True)


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def build(boxes: tuple[str, ...]) -> tuple[TerrainGrid, mujoco.MjModel, float]:
    start = time.perf_counter()
    grid = TerrainGrid(TerrainConfig(box_terrains=boxes))
    model = build_model(grid.map)
    seconds = time.perf_counter() - start
    try:  # MujicaEnv writes the run's motor constants into the model's DC motors, where it has them
        from mujica.motor import MotorConfig, configure_actuators

        configure_actuators(model, MotorConfig())
    except ImportError:
        pass
    return grid, model, seconds


def geom_counts(model: mujoco.MjModel) -> dict:
    world = model.geom_bodyid == 0
    kinds = {"box": mujoco.mjtGeom.mjGEOM_BOX, "hfield": mujoco.mjtGeom.mjGEOM_HFIELD}
    counts = {f"terrain_{k}": int((world & (model.geom_type == v)).sum()) for k, v in kinds.items()}
    counts["robot"] = int((~world).sum())
    counts["ngeom"] = int(model.ngeom)
    data = mujoco.MjData(model)
    counts["model_mb"] = round(model.nbuffer / 2**20, 1)
    counts["mjdata_mb"] = round((data.nbuffer + data.narena) / 2**20, 2)  # each robot's, in a persistent batch
    return counts


def sleeping(model: mujoco.MjModel) -> mujoco.MjModel:
    m = copy.copy(model)
    m.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_SLEEP)
    m.tree_sleep_policy[:] = int(mujoco.mjtSleepPolicy.mjSLEEP_NEVER)
    return m


def drop_poses(grid: TerrainGrid, group: str, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(n, 2) base xy on random tiles of `group`, and (n,) base z DROP above the highest ground under
    the robot's footprint."""
    g = torch.Generator().manual_seed(seed)
    kinds = [k for _, k in grid.rows]
    rows = torch.arange(len(kinds)) if group == "all" else torch.tensor([r for r, k in enumerate(kinds) if k == group])
    row = rows[torch.randint(len(rows), (n,), generator=g)]
    col = torch.randint(len(grid.levels), (n,), generator=g)
    half = grid.cfg.tile_size / 2 - 0.6
    xy = grid.tile_origin(row, col) + (torch.rand(n, 2, generator=g) * 2 - 1) * half
    z = grid.height(xy[:, None, :] + FOOTPRINT).amax(1) + DROP
    return xy, z


def make_batch(model: mujoco.MjModel, xy: torch.Tensor, z: torch.Tensor, threads: int) -> mjbatch.Batch:
    asleep = bool(model.opt.enableflags & mujoco.mjtEnableBit.mjENBL_SLEEP)  # sleeping needs a persistent batch
    b = mjbatch.Batch(model, len(xy), threads, persistent=asleep or PERSISTENT)
    b.reset()
    b.bind("sensordata")  # registered before stepping, so that the batch copies it out (as mujica.sim.cpu)
    lay = layout(model)
    qpos = b.bind("qpos")
    qpos[:, 0:2] = xy.double().numpy()
    qpos[:, 2] = z.double().numpy()
    qpos[:, 3:7] = (1.0, 0.0, 0.0, 0.0)
    qpos[:, list(lay.qpos_adr)] = robot.DEFAULT_JOINT_POS
    b.forward()
    return b


def measure_cpu(models: dict, grids: dict, group: str, args) -> None:
    batches = {}
    for name, model in models.items():
        xy, z = drop_poses(grids[name.split("+")[0]], group, args.robots, seed=1)  # the same xy; its map's heights
        batches[name] = make_batch(model, xy, z, args.threads)
    for b in batches.values():
        b.step(nstep=100)  # the landing, untimed
    spent = {name: 0.0 for name in batches}
    for _ in range(max(1, args.steps // args.slice)):
        for name, b in batches.items():
            start = time.perf_counter()
            b.step(nstep=args.slice)
            spent[name] += time.perf_counter() - start
    steps = max(1, args.steps // args.slice) * args.slice
    found = list(layout(models["hfield"]).contact_found)  # contacts per segment, from its contact sensor
    for name, b in batches.items():
        qpos = torch.from_numpy(b.bind("qpos").copy())
        height = qpos[:, 2] - grids[name.split("+")[0]].height(qpos[:, :2]).double()
        emit("cpu", layout=name, group=group, robots=args.robots, threads=args.threads, steps=steps,
             us_per_robot_step=round(spent[name] / steps / args.robots * 1e6 * args.threads, 2),
             segment_contacts_mean=round(float(b.bind("sensordata")[:, found].sum(1).mean()), 2),
             base_height_mean=round(float(height.mean()), 3),
             finite=bool(torch.isfinite(qpos).all()))


def device_used() -> float:
    """Bytes in use on the current CUDA device (torch's and Warp's allocations alike)."""
    free, total = torch.cuda.mem_get_info()
    return float(total - free)


def warp_sim(model, xy: torch.Tensor, z: torch.Tensor, device: str):
    from mujica.sim import ResetState
    from mujica.sim.warp import WarpSimulator

    n = len(xy)
    gpu = device.startswith("cuda")
    before, used, start = rss_mb(), device_used() if gpu else 0.0, time.perf_counter()
    sim = WarpSimulator(model, n, device=device)
    made, host = time.perf_counter() - start, rss_mb() - before
    device_mb = (device_used() - used) / 2**20 if gpu else 0.0
    sim.reset(torch.arange(n, device=sim.device), ResetState(
        base_pos=torch.cat([xy, z[:, None]], 1), base_quat=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
        joint_pos=torch.tensor([robot.DEFAULT_JOINT_POS]).repeat(n, 1), joint_vel=torch.zeros(n, 16),
        base_lin_vel=torch.zeros(n, 3), base_ang_vel=torch.zeros(n, 3)))
    info = {"put_model_s": round(made, 1), "host_mb": round(host, 1), "broadphase": str(sim.m.opt.broadphase),
            "nxn_pairs_per_world": int(sim.m.nxn_geom_pair_filtered.shape[0])}
    if gpu:
        info["device_mb"] = round(device_mb)
    return sim, info


def contacts_by_world(sim) -> tuple[np.ndarray, int]:
    """Contacts per world, and the most that one geom pair of one world holds."""
    n = int(sim.d.nacon.numpy()[0])
    world, geoms = sim.d.contact.worldid.numpy()[:n], sim.d.contact.geom.numpy()[:n]
    pair_max = int(np.unique(np.c_[world, geoms], axis=0, return_counts=True)[1].max()) if n else 0
    return np.bincount(world, minlength=sim.num_envs), pair_max


def check_warp_cpu(models: dict, grids: dict, robots: int = 4, steps: int = 100) -> None:
    """A few robots dropped on box tiles (stairs up and down, bumps, a pit's rim), both layouts."""
    kinds = [k for _, k in grids["by_type"].rows]
    rows = torch.tensor([kinds.index(k) for k in BOXABLE_TERRAINS][:robots])
    cols = torch.tensor([19, 10, 5, 1][:robots])
    for name in ("hfield", "by_type"):
        grid = grids[name]
        xy = grid.tile_origin(rows, cols) + torch.tensor([1.4, 0.3])  # past the spawn square
        z = grid.height(xy[:, None, :] + FOOTPRINT).amax(1) + DROP
        sim, info = warp_sim(models[name], xy, z, "cpu")
        ctrl = torch.zeros(len(xy), models[name].nu)
        start, contacts, pair_max = time.perf_counter(), [], 0
        for _ in range(steps):
            sim.step(ctrl)
            per_world, most = contacts_by_world(sim)
            contacts.append(per_world)
            pair_max = max(pair_max, most)
        stepping = time.perf_counter() - start
        base = sim.base_pos.cpu()
        emit("warp", layout=name, device="cpu", robots=len(xy), steps=steps, **info,
             finite=bool(torch.isfinite(base).all()),
             base_height=[round(float(v), 3) for v in base[:, 2] - grid.height(base[:, :2])],
             contacts_per_world_last=contacts[-1].tolist(), contacts_per_world_max=int(np.max(contacts)),
             most_contacts_one_pair=pair_max, failed=int(sim.take_failed().sum()),
             step_ms=round(stepping / steps * 1e3, 1))
        del sim


def measure_warp_gpu(models: dict, grids: dict, robots: int, steps: int, slice_: int) -> None:
    """World-steps per second on CUDA: robots dropped on random tiles, both layouts alternating."""
    sims = {}
    for name in ("hfield", "by_type"):
        xy, z = drop_poses(grids[name], "all", robots, seed=1)
        sims[name], info = warp_sim(models[name], xy, z, "cuda")
        emit("warp_layout", layout=name, robots=robots, **info)
    ctrl = torch.zeros(robots, models["hfield"].nu, device="cuda")
    for sim in sims.values():
        for _ in range(100):  # the landing, and the graph captures
            sim.step(ctrl)
    torch.cuda.synchronize()
    spent = {name: 0.0 for name in sims}
    rounds = max(1, steps // slice_)
    for _ in range(rounds):
        for name, sim in sims.items():
            start = time.perf_counter()
            for _ in range(slice_):
                sim.step(ctrl)
            torch.cuda.synchronize()
            spent[name] += time.perf_counter() - start
    for name, sim in sims.items():
        per_world, pair_max = contacts_by_world(sim)
        emit("warp", layout=name, device="cuda", robots=robots, steps=rounds * slice_,
             world_steps_per_s=round(robots * rounds * slice_ / spent[name]),
             us_per_substep=round(spent[name] / (rounds * slice_) * 1e6, 1),
             contacts_per_world_mean=round(float(per_world.mean()), 2),
             most_contacts_one_pair=pair_max, failed=int(sim.take_failed().sum()))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", type=int, default=256)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--slice", type=int, default=50)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--groups", nargs="+", default=["all", *ORDINARY_TERRAINS, "pit"])
    parser.add_argument("--no-sleep", action="store_true", help="leave out the +sleep layouts")
    parser.add_argument("--persistent", action="store_true", help="persistent batches for every layout")
    parser.add_argument("--warp", action="store_true", help="also check the box terrain on MuJoCo Warp's CPU device")
    parser.add_argument("--warp-gpu", type=int, default=0, metavar="ROBOTS",
                        help="also measure MuJoCo Warp on CUDA with this many robots (a GPU session)")
    args = parser.parse_args(argv)
    global PERSISTENT
    PERSISTENT = args.persistent

    grids, models = {}, {}
    for name, boxes in LAYOUTS.items():
        grids[name], models[name], seconds = build(boxes)
        emit("layout", layout=name, box_terrains=list(boxes), build_s=round(seconds, 2), **geom_counts(models[name]))
    if not args.no_sleep:
        for name in LAYOUTS:
            models[f"{name}+sleep"] = sleeping(models[name])
    for group in args.groups:
        measure_cpu(models, grids, group, args)
    if args.warp:
        check_warp_cpu(models, grids)
    if args.warp_gpu:
        measure_warp_gpu(models, grids, args.warp_gpu, args.steps, args.slice)


if __name__ == "__main__":
    main()
