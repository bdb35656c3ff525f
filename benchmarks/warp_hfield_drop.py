"""Reproducer: a Go2-W with its motors off, dropped onto the terrain height field, on MuJoCo Warp and on
CPU MuJoCo side by side (base height and contact count every 15 steps). With the ground as one hfield of
168 x 272 m (before mujica/sim/scene.py split it into 16 m hfield geoms), MuJoCo Warp 4.0.0 agreed near the
centre and 80 m off it along x, but blew up within 2-4 steps on tiles 60-132 m off it along y (base z 1.01 ->
2.02 -> -2.5e5 at tile (0, 0)). With 16 m chunks no tile below blows up; base heights end 1.5-11 cm from CPU
MuJoCo's after 0.5 s (the engines part from the first contact: 4-5 cm on the small slope and stairs tiles), and
Warp finds 14-20 contacts where CPU MuJoCo finds 22-44 (at most 4 per geom pair, mujoco_warp #847).
Runs on Warp's CPU device: `python benchmarks/warp_hfield_drop.py` (needs the gpu extra).
"""

import mujoco
import mujoco_warp as mjw
import torch
import warp as wp

from mujica.sim.scene import build_model
from mujica.terrain import TerrainConfig, TerrainGrid


def run(cfg: TerrainConfig, label: str, row: int = 0, col: int = 0, steps: int = 120) -> None:
    grid = TerrainGrid(cfg)
    model = build_model(grid.map)
    centre = grid.tile_origin(torch.tensor([row]), torch.tensor([col]))[0]
    model.qpos0[0:2] = centre.numpy()
    model.qpos0[2] = float(grid.height(centre)) + 0.42
    model.qpos0[7:] = model.key("home").qpos[7:]
    warp_z, warp_contacts = [], []
    with wp.ScopedDevice("cpu"):
        m = mjw.put_model(model)
        d = mjw.make_data(model, nworld=1, nconmax=64, njmax=288)
        for _ in range(steps):
            mjw.step(m, d)
            warp_z.append(float(d.qpos.numpy()[0, 2]))
            warp_contacts.append(int(d.nacon.numpy()[0]))
    data = mujoco.MjData(model)
    cpu_z, cpu_contacts = [], []
    for _ in range(steps):
        mujoco.mj_step(model, data)
        cpu_z.append(float(data.qpos[2]))
        cpu_contacts.append(data.ncon)
    print(label, "ground", round(float(grid.height(centre)), 3), "hfield size", model.hfield_size[0].round(2))
    print("  warp z", [round(z, 3) for z in warp_z[::15]], "contacts", warp_contacts[::15])
    print("  cpu  z", [round(z, 3) for z in cpu_z[::15]], "contacts", cpu_contacts[::15])


if __name__ == "__main__":
    wp.config.quiet = True
    T = TerrainConfig
    run(T(tile_size=4.0, num_levels=1, move_rows=(0, 0, 1, 0, 0, 0), recover_rows=(0,) * 6, climb_rows=0, border=1.0),
        "small slope")
    run(T(num_levels=1, move_rows=(1, 0, 0, 0, 0, 0), recover_rows=(0,) * 6, climb_rows=0), "8 m stairs, 1 tile")
    run(T(num_levels=1), "33 rows, 1 level")
    # the centre, 80 m off along x, then 32-132 m off along y
    for row, col in ((16, 10), (16, 0), (12, 10), (8, 5), (0, 10), (0, 0), (32, 19)):
        run(T(), f"full grid, tile ({row}, {col})", row=row, col=col)
