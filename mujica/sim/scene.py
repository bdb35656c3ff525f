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


HFIELD_CHUNK = 160  # samples per side of one hfield geom (16 m at 0.1 m): see build_model


def build_model(terrain: HeightMap | None = None) -> mujoco.MjModel:
    """The robot on its plane, or on `terrain` as hfield geoms of at most HFIELD_CHUNK cells a side.

    Why chunks: MuJoCo Warp blew up far from one large hfield's centre and not on small ones
    (docs/decisions.md, benchmarks/warp_hfield_drop.py). Neighbours share their edge samples, so the
    triangulated surface is the same as one hfield's."""
    spec = mujoco.MjSpec.from_file(robot.model_path())
    if terrain is None:
        return spec.compile()
    ground = spec.geom("ground")
    contype, conaffinity, friction = ground.contype, ground.conaffinity, np.array(ground.friction)
    spec.delete(ground)
    heights = terrain.heights.numpy()
    nx, ny = heights.shape
    origin = terrain.origin.numpy()
    starts_x, starts_y = range(0, max(nx - 1, 1), HFIELD_CHUNK), range(0, max(ny - 1, 1), HFIELD_CHUNK)
    for i, x0 in enumerate(starts_x):
        for j, y0 in enumerate(starts_y):
            part = heights[x0:min(x0 + HFIELD_CHUNK, nx - 1) + 1, y0:min(y0 + HFIELD_CHUNK, ny - 1) + 1]
            name = "ground" if len(starts_x) * len(starts_y) == 1 else f"ground_{i}_{j}"
            _add_hfield(spec, name, part, terrain.scale, origin + np.array([x0, y0]) * terrain.scale,
                        contype, conaffinity, friction)
    return spec.compile()


def _add_hfield(spec, name: str, heights: np.ndarray, scale: float, origin: np.ndarray, contype, conaffinity,
                friction) -> None:
    """One hfield geom whose sample (0, 0) sits at world `origin` (x, y) and height heights[0, 0]."""
    low, high = float(heights.min()), float(heights.max())
    nx, ny = heights.shape
    half_x, half_y = (nx - 1) * scale / 2, (ny - 1) * scale / 2
    # MuJoCo stores rows along y, columns along x, and normalizes the data to [0, 1] * size[2]
    spec.add_hfield(
        name=name, size=[half_x, half_y, max(high - low, 1e-3), HFIELD_BASE_DEPTH],
        nrow=ny, ncol=nx, userdata=np.ascontiguousarray(heights.T).ravel(),
    )
    geom = spec.worldbody.add_geom(
        name=name, type=mujoco.mjtGeom.mjGEOM_HFIELD, pos=[origin[0] + half_x, origin[1] + half_y, low],
        contype=contype, conaffinity=conaffinity, friction=friction,
    )
    geom.hfieldname = name
