"""Reproducer: a Go2-W with its motors off, dropped onto the terrain height field, on MuJoCo Warp and on
CPU MuJoCo side by side (base height and contact count every 15 steps). Small grids agree roughly; on the
full 33 x 20 grid MuJoCo Warp 4.0.0 blew up on the first step (base z 1.01 -> 2.02 -> -1.5e7).
Runs on Warp's CPU device: `python benchmarks/warp_hfield_drop.py` (needs the gpu extra).
"""
import mujoco
import mujoco_warp as mjw
import torch
import warp as wp

from mujica.sim.scene import build_model
from mujica.terrain import TerrainConfig, TerrainGrid
wp.config.quiet=True
def run(cfg, label, row=0, col=0, n=120):
    grid = TerrainGrid(cfg)
    model = build_model(grid.map)
    centre = grid.tile_origin(torch.tensor([row]), torch.tensor([col]))[0]
    model.qpos0[0:2] = centre.numpy(); model.qpos0[2] = float(grid.height(centre)) + 0.42
    model.qpos0[7:] = model.key("home").qpos[7:]
    with wp.ScopedDevice("cpu"):
        m = mjw.put_model(model); d = mjw.make_data(model, nworld=1, nconmax=64, njmax=288)
        zs = []; nc = []
        for k in range(n):
            mjw.step(m, d); zs.append(float(d.qpos.numpy()[0, 2])); nc.append(int(d.nacon.numpy()[0]))
    dd = mujoco.MjData(model); zc = []; ncc = []
    for k in range(n): mujoco.mj_step(model, dd); zc.append(dd.qpos[2]); ncc.append(dd.ncon)
    print(label, "ground", round(float(grid.height(centre)),3), "hsize", model.hfield_size[0].round(2))
    print("  warp z", [round(z,3) for z in zs[::15]], "ncon", nc[::15])
    print("  cpu  z", [round(z,3) for z in zc[::15]], "ncon", ncc[::15])
T = TerrainConfig
run(T(tile_size=4.0, num_levels=1, move_rows=(0,0,1,0,0,0), recover_rows=(0,)*6, climb_rows=0, border=1.0), "small slope")
run(T(num_levels=1, move_rows=(1,0,0,0,0,0), recover_rows=(0,)*6, climb_rows=0), "8m stairs 1 tile")
run(T(num_levels=1), "33 rows 1 level")
run(T(), "full grid")
