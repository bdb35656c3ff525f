"""The physics scene: the Go2-W MJCF, on its ground plane or on a terrain height field.

The same MjModel serves every backend. A terrain height map becomes an <hfield> geom that takes the
ground plane's place (same collision bits and friction); its samples sit exactly where
`HeightMap.height` puts them, so the physics and the height queries agree.
"""

from __future__ import annotations

import mujoco
import numpy as np

from mujica import robot
from mujica.terrain import HeightMap

HFIELD_BASE_DEPTH = 1.0  # m of solid below the lowest point: keeps deep pits closed underneath


def build_model(terrain: HeightMap | None = None) -> mujoco.MjModel:
    spec = mujoco.MjSpec.from_file(robot.model_path())
    if terrain is None:
        return spec.compile()
    ground = spec.geom("ground")
    contype, conaffinity, friction = ground.contype, ground.conaffinity, np.array(ground.friction)
    spec.delete(ground)
    heights = terrain.heights.numpy()
    low, high = float(heights.min()), float(heights.max())
    nx, ny = heights.shape
    half_x, half_y = (nx - 1) * terrain.scale / 2, (ny - 1) * terrain.scale / 2
    # MuJoCo stores rows along y, columns along x, and normalizes the data to [0, 1] * size[2]
    spec.add_hfield(
        name="terrain", size=[half_x, half_y, max(high - low, 1e-3), HFIELD_BASE_DEPTH],
        nrow=ny, ncol=nx, userdata=np.ascontiguousarray(heights.T).ravel(),
    )
    origin = terrain.origin.numpy()
    geom = spec.worldbody.add_geom(
        name="ground", type=mujoco.mjtGeom.mjGEOM_HFIELD,
        pos=[origin[0] + half_x, origin[1] + half_y, low],
        contype=contype, conaffinity=conaffinity, friction=friction,
    )
    geom.hfieldname = "terrain"
    return spec.compile()
