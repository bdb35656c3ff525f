"""The physics scene: the Go2-W MJCF, on its ground plane or on a terrain height map.

The same MjModel serves every backend. The terrain takes the ground plane's place (same collision
bits and friction) as box geoms over the map's `boxed` cells and height-field geoms over the rest;
both sit exactly where `HeightMap.height` puts the surface, so the physics and the height queries
agree (tests/test_box_terrain.py casts rays to check it).
"""

from __future__ import annotations

import mujoco
import numpy as np

from mujica import robot
from mujica.terrain import HeightMap

HFIELD_BASE_DEPTH = 1.0  # m of solid below the lowest point: keeps deep pits closed underneath
HFIELD_CHUNK = 160  # quads per side of one hfield geom (16 m at 0.1 m): see build_model
# Boxes thin and not huge: MuJoCo Warp collides the cylinder wheels with boxes by float32 GJK/EPA, whose
# error grows with the box (a standing robot 1-5 mm off MuJoCo on 0.2 m thick boxes up to 16 m wide,
# 8-16 mm on 4 m thick ones, 37 mm on a 168 m one).
BOX_MAX_CELLS = HFIELD_CHUNK  # cells per side of one box (16 m)
BOX_DEPTH = 0.2  # m of box below the lowest surface next to it: no gap under a riser, no tunnelling


def build_model(terrain: HeightMap | None = None) -> mujoco.MjModel:
    """The robot on its plane, or on `terrain`: boxes over its boxed cells (`terrain_boxes`), hfield
    geoms of at most HFIELD_CHUNK quads a side over every quad that touches another cell.

    Why chunks: MuJoCo Warp blew up far from one large hfield's centre and not on small ones
    (docs/decisions.md, benchmarks/warp_hfield_drop.py). Neighbouring hfields share their edge
    samples, so the triangulated surface is the same as one hfield's. Every geom costs each
    simulation every step (kinematics, broadphase: benchmarks/terrain_geoms.py), hence few boxes."""
    spec = mujoco.MjSpec.from_file(robot.model_path())
    if terrain is None:
        return spec.compile()
    ground = spec.geom("ground")
    contact = dict(contype=ground.contype, conaffinity=ground.conaffinity, friction=np.array(ground.friction),
                   material=ground.material)  # the plane's checker, so that videos show the terrain's shape
    spec.delete(ground)
    heights = terrain.heights.cpu().numpy()
    nx, ny = heights.shape
    origin = terrain.origin.cpu().numpy().astype(np.float64)
    scale = terrain.scale
    if terrain.boxed is None:
        fields = [(0, nx - 1, 0, ny - 1)]
    else:
        boxed = terrain.boxed.cpu().numpy()
        for k, (i0, i1, j0, j1, top) in enumerate(terrain_boxes(heights, boxed)):
            lo, hi = origin + (np.array([i0, j0]) - 0.5) * scale, origin + (np.array([i1, j1]) - 0.5) * scale
            # down past every neighbour's surface, so that the solids meet under each riser
            floor = float(heights[max(i0 - 1, 0) : i1 + 1, max(j0 - 1, 0) : j1 + 1].min()) - BOX_DEPTH
            spec.worldbody.add_geom(
                name=f"ground_box_{k}", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[*(lo + hi) / 2, (top + floor) / 2],
                size=[*(hi - lo) / 2, (top - floor) / 2], **contact,
            )
        # quad (i, j) spans cell centres i..i+1, j..j+1: a height field wherever a corner is not a box
        field_quads = ~(boxed[:-1, :-1] & boxed[1:, :-1] & boxed[:-1, 1:] & boxed[1:, 1:])
        fields = [(i0, i1, j0, j1) for i0, i1, j0, j1, _ in _cover(np.zeros(field_quads.shape), field_quads, None)]
    even = terrain.boxed is not None  # all height field: the chunks as before boxes came, bit for bit
    chunks = [(a0, a1, b0, b1) for i0, i1, j0, j1 in fields
              for a0, a1 in _split(i0, i1, even) for b0, b1 in _split(j0, j1, even)]
    for k, (i0, i1, j0, j1) in enumerate(chunks):
        name = "ground" if len(chunks) == 1 and not even else f"ground_{k}"
        _add_hfield(spec, name, heights[i0 : i1 + 1, j0 : j1 + 1], scale, origin + np.array([i0, j0]) * scale, contact)
    return spec.compile()


def terrain_boxes(heights: np.ndarray, boxed: np.ndarray) -> list[tuple[int, int, int, int, float]]:
    """Boxes (i0, i1, j0, j1, top) covering cells [i0, i1) x [j0, j1) of the map up to `top`: the
    boxed cells' surface exactly, from few boxes.

    Built from the height map, not from the generator's parameters, so every boxable map works and
    the surface is the map's by construction. Greedy, per height from the lowest: each box starts at
    the first uncovered cell of that height and grows as far as the cells of that height (not yet
    covered) or higher ones allow. Boxes may reach under higher cells, where they are hidden: a
    stair pyramid is one nested box per step, a stepped pit four per ring (a ring has a hole)."""
    return _cover(heights, boxed, BOX_MAX_CELLS)


def _cover(heights: np.ndarray, mask: np.ndarray, max_cells: int | None) -> list[tuple[int, int, int, int, float]]:
    """Rectangles of cells [i0, i1) x [j0, j1) at height h: every masked cell of height h in exactly
    one rectangle of height h, each rectangle inside masked cells of height >= h, sides <= max_cells."""
    cap = max_cells or max(heights.shape)
    out = []
    cells = np.flatnonzero(mask)
    values = heights.ravel()[cells]
    order = np.argsort(values, kind="stable")
    cells, values = cells[order], values[order]
    levels, starts = np.unique(values, return_index=True)
    for h, start, stop in zip(levels, starts, [*starts[1:], len(values)]):
        i, j = np.divmod(cells[start:stop], heights.shape[1])
        a, b = i.min(), j.min()
        window = np.s_[a : i.max() + 1, b : j.max() + 1]  # a rectangle reaching past the level's cells gains none
        mine = np.zeros((i.max() + 1 - a, j.max() + 1 - b), dtype=bool)
        mine[i - a, j - b] = True
        todo = mine.copy()
        free = mask[window] & (heights[window] >= h)
        r = 0
        while True:
            while r < len(todo) and not todo[r].any():
                r += 1
            if r == len(todo):
                break
            c = int(np.argmax(todo[r]))
            best = None
            for j_first in (True, False):  # grow along one axis, then the other; keep what covers more
                if j_first:
                    c1 = c + _run(free[r, c : c + cap])
                    r1 = r + _run(free[r : r + cap, c:c1].all(1))
                else:
                    r1 = r + _run(free[r : r + cap, c])
                    c1 = c + _run(free[r:r1, c : c + cap].all(0))
                gain = int(todo[r:r1, c:c1].sum())
                if best is None or gain > best[0]:
                    best = (gain, r1, c1)
            _, r1, c1 = best
            todo[r:r1, c:c1] = False
            free[r:r1, c:c1] &= ~mine[r:r1, c:c1]  # cells of this height get one box; higher ones may get more
            out.append((int(a + r), int(a + r1), int(b + c), int(b + c1), float(h)))
    return out


def _run(flags: np.ndarray) -> int:
    """Length of the leading run of True."""
    return len(flags) if flags.all() else int(np.argmin(flags))


def _split(q0: int, q1: int, even: bool) -> list[tuple[int, int]]:
    """[q0, q1) in pieces of at most HFIELD_CHUNK: near-equal ones, or full ones and the rest."""
    if even:
        n = -(-(q1 - q0) // HFIELD_CHUNK)
        edges = [q0 + round(k * (q1 - q0) / n) for k in range(n + 1)]
    else:
        edges = [*range(q0, q1, HFIELD_CHUNK), q1]
    return list(zip(edges[:-1], edges[1:]))


def _add_hfield(spec, name: str, heights: np.ndarray, scale: float, origin: np.ndarray, contact: dict) -> None:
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
        name=name, type=mujoco.mjtGeom.mjGEOM_HFIELD, pos=[origin[0] + half_x, origin[1] + half_y, low], **contact,
    )
    geom.hfieldname = name
