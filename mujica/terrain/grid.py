"""The training grid of the paper's curriculum terrains (Sec. V-A), and its level formulas.

Square tiles, one column per curriculum level l = 1..20 and one row per (skill, terrain) pair (the
skills say which rows they have: mujica/skills/), surrounded by a flat border. Every tile has a flat spawn area at its centre. Each tile is made of the
ground's cell kinds (mujica/terrain/ground.py):

  stairs    step width 0.3 m, step height 0.05 + 0.18 l/20 m, up (pyramid) or down (pit of steps);
            training may start lower (`TerrainConfig.stairs_first_rise`), the evaluation does not.
            Flat cells: every riser a vertical box face.
  slope     grade 0.5 l/20 (up to 50 %). slope_down, the robot at the bottom of an inverted pyramid:
            four tilted slabs and a flat floor, exact. slope_up, the robot on top of a pyramid: a
            height field on the cells' corners (a pyramid's convex ridges are no union of boxes, and
            a slope has no vertical edge a height field would miss), its flat top a box.
  discrete  30 rectangular bumps 1-2 m wide, height 0.05 + 0.17 l/20 m; flat cells.
  rough     heights uniform in [0, a] on the cells' corners, a from 0.04 m at l = 1 to 0.12 m at
            l = 20 (the paper gives the [0.04, 0.12] m range only; we spread it over the levels so the
            curriculum has a slope); a height field, its flat spawn area a box.
  pit       2 m x 4 m, depth 0.05 + l/20 m (up to 1.05 m); the robot starts inside. Flat cells.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from mujica.config import Config, ConfigError, param
from mujica.terrain.ground import FACET, FIELD, FLAT, HIDDEN, SLAB, SOLID_SKIRT, Ground, GroundBuilder, TileParts
from mujica.terrain.heightmap import HeightMap

ORDINARY_TERRAINS = ("stairs_up", "stairs_down", "slope_up", "slope_down", "discrete", "rough")
NUM_TRAIN_LEVELS = 20
STEP_WIDTH = 0.3
NUM_BUMPS = 30
PIT_SIZE = (2.0, 4.0)  # length (x) x width (y), m
EDGES = ("vertical", "ramp")

STAIRS_FIRST_RISE, STAIRS_LAST_RISE = 0.05, 0.23  # m, step heights at levels 0 and NUM_TRAIN_LEVELS


def stairs_step_height(level: float, first: float = STAIRS_FIRST_RISE) -> float:
    """Step height at `level`; the evaluation's stairs always start at STAIRS_FIRST_RISE, the training
    grid's from `TerrainConfig.stairs_first_rise`."""
    return first + (STAIRS_LAST_RISE - first) * level / NUM_TRAIN_LEVELS


def slope_grade(level: float) -> float:
    return 0.5 * level / NUM_TRAIN_LEVELS


def bump_height(level: float) -> float:
    return 0.05 + 0.17 * level / NUM_TRAIN_LEVELS


def rough_amplitude(level: float) -> float:
    return 0.04 + 0.08 * (level - 1) / (NUM_TRAIN_LEVELS - 1)


def pit_depth(level: float) -> float:
    return 0.05 + level / NUM_TRAIN_LEVELS


def eval_levels(num: int = 10) -> list[int]:
    """The evaluation's levels: 10 levels with the gaps between them doubled (training levels 2, 4, ..., 20)."""
    return [2 * (k + 1) for k in range(num)]


@dataclasses.dataclass
class TerrainConfig(Config):
    """The terrain grid's tiles and levels; its rows are the skills' (`EnvConfig.skills.<skill>.rows`:
    the paper fixes 33 rows x 20 levels)."""

    REMOVED = ("box_terrains",)  # static boxes by type: every flat-topped cell is a box now (edges)

    tile_size: float = param(8.0, gt=0, doc="m; legged_gym's tiles")
    num_levels: int = param(20, ge=1, doc="paper: 20 curriculum levels (columns)")
    horizontal_scale: float = param(0.1, gt=0, doc="m per cell: treads (0.3 m), the spawn area and the pit fall on cell "
                                    "edges; the height queries' tables and rough ground's samples are this fine")
    border: float = param(4.0, ge=0, doc="m of flat ground around the grid")
    spawn_size: float = param(2.0, gt=0, doc="m; the flat square at each tile's centre")
    stairs_first_rise: float = param(STAIRS_FIRST_RISE, gt=0, lt=STAIRS_LAST_RISE,
                                     doc="m, the training grid's level-0 step height (the top level's stays 0.23); "
                                         "a 0.086 m wheel rolls up ~0.02 m, not 0.05 (docs/decisions.md); the "
                                         "evaluation's stairs keep 0.05")
    edges: str = param("vertical", choices=EDGES, absent="ramp",
                       doc="vertical: risers, walls and bumps are box faces (real stairs; Isaac Lab's meshes). ramp: "
                           "the former ground, one height field at the cells' centres, every edge a one-cell ramp "
                           "(a comparison switch: policies trained there roll up ramps and stop at real edges)")
    seed: int = param(0, ge=0)

    def validate(self) -> None:
        if self.spawn_size >= self.tile_size:
            raise ConfigError("config field 'TerrainConfig.spawn_size' must be smaller than tile_size")
        for name in ("tile_size", "spawn_size", "border"):
            cells = getattr(self, name) / (2 * self.horizontal_scale if name == "spawn_size" else self.horizontal_scale)
            if abs(cells - round(cells)) > 1e-6:
                raise ConfigError(f"config field 'TerrainConfig.{name}' must be a whole number of cells "
                                  f"({'two ' if name == 'spawn_size' else ''}horizontal_scale = {self.horizontal_scale} m)")


def tile(terrain: str, level: float, cfg: TerrainConfig, rng: np.random.Generator) -> TileParts:
    """One tile's cells (n x n, n = tile_size / horizontal_scale; x along axis 0, y along axis 1)."""
    n = int(round(cfg.tile_size / cfg.horizontal_scale))
    h = cfg.horizontal_scale
    half, spawn = cfg.tile_size / 2, cfg.spawn_size / 2
    centre = (np.arange(n) + 0.5) * h - half  # cell centres relative to the tile centre
    x, y = np.meshgrid(centre, centre, indexing="ij")
    ring = np.maximum(np.abs(x), np.abs(y))  # square "radius": pyramids and spawn area
    flat = np.zeros((n, n), dtype=np.float64)
    kind = np.full((n, n), FLAT, dtype=np.int8)
    if terrain in ("stairs_up", "stairs_down"):
        steps = np.floor(np.maximum(ring - spawn, 0.0) / STEP_WIDTH + 1e-9)
        steps = np.where(ring <= spawn, 0.0, steps + 1.0)
        top = steps.max()
        rise = stairs_step_height(level, cfg.stairs_first_rise)
        # up: the spawn platform is the top of a pyramid of steps; down: the bottom of a stepped pit
        flat = (top - steps) * rise if terrain == "stairs_up" else -(top - steps) * rise
    elif terrain in ("slope_up", "slope_down") and slope_grade(level) > 0:
        return _pyramid(terrain == "slope_up", slope_grade(level), cfg)
    elif terrain == "rough":
        corner = np.arange(n + 1) * h - half
        cx, cy = np.meshgrid(corner, corner, indexing="ij")
        corner_ring = np.maximum(np.abs(cx), np.abs(cy))
        corners = rng.uniform(0.0, rough_amplitude(level), size=(n + 1, n + 1))
        corners[corner_ring <= spawn + 1e-9] = 0.0
        corners[corner_ring < spawn - 1e-9] -= HIDDEN  # under the spawn area's box: no coincident surfaces
        kind[:] = FIELD
        kind[ring <= spawn] = FLAT
        return TileParts(kind, flat, corners=corners)
    elif terrain == "discrete":
        top = bump_height(level)
        for _ in range(NUM_BUMPS):
            size = rng.uniform(1.0, 2.0, size=2)
            cx, cy = rng.uniform(-half, half, size=2)
            inside = (np.abs(x - cx) <= size[0] / 2) & (np.abs(y - cy) <= size[1] / 2)
            flat[inside] = top
        flat[ring <= spawn] = 0.0
    elif terrain == "pit":
        inside = (np.abs(x) <= PIT_SIZE[0] / 2) & (np.abs(y) <= PIT_SIZE[1] / 2)
        flat[inside] = -pit_depth(level)
    elif terrain not in ("flat", "slope_up", "slope_down"):
        raise ValueError(f"unknown terrain '{terrain}' (known: {', '.join(ORDINARY_TERRAINS)}, pit, flat)")
    return TileParts(kind, flat)


def _pyramid(up: bool, grade: float, cfg: TerrainConfig) -> TileParts:
    """legged_gym's pyramid slopes. Up: the spawn area is the flat top of a pyramid, one convex solid
    whose four faces meet in ridges (FACET cells: the lower face holds). Down: the spawn area is the
    floor of an inverted pyramid, four tilted slabs meeting in valleys (SLAB cells: the higher holds)."""
    n = int(round(cfg.tile_size / cfg.horizontal_scale))
    h, length = cfg.horizontal_scale, cfg.tile_size
    c, s = length / 2, cfg.spawn_size / 2
    peak = (c - s) * grade
    k0, k1 = int(round((c - s) / h)), int(round((c + s) / h))  # the spawn area's cells
    sign = -1.0 if up else 1.0  # the faces fall (up) or rise (down) away from the spawn area
    top = peak if up else -peak
    # +x, -x, +y, -y faces: z = top + sign g (distance beyond the spawn area's edge)
    planes = [(top - sign * grade * (c + s), sign * grade, 0.0), (top + sign * grade * (c - s), -sign * grade, 0.0),
              (top - sign * grade * (c + s), 0.0, sign * grade), (top + sign * grade * (c - s), 0.0, -sign * grade)]
    kind = np.full((n, n), FACET if up else SLAB, dtype=np.int8)
    kind[k0:k1, k0:k1] = FACET if up else FLAT  # up: the solid's top face, no box on it
    flat = np.full((n, n), top)
    cell_planes = np.full((n, n, 2), -1, dtype=np.int64)
    if up:  # each cell's faces: the lowest at four points inside it (two on a ridge)
        planes.append((peak, 0.0, 0.0))
        at = (np.arange(n)[:, None] + np.array([0.25, 0.75])) * h  # (n, 2) sub-points per cell, along one axis
        x, y = at[:, None, :, None], at[None, :, None, :]
        z = np.stack([z0 + gx * x + gy * y + 0 * (x + y) for z0, gx, gy in planes], -1)  # (n, n, 2, 2, 5)
        lowest = z.argmin(-1).reshape(n, n, 4)
        cell_planes[..., 0], cell_planes[..., 1] = lowest.min(-1), lowest.max(-1)
        corners = np.array([[x, y] for x in (0.0, length) for y in (0.0, length)])
        inner = np.array([[x, y] for x in (c - s, c + s) for y in (c - s, c + s)])
        solids = [np.concatenate([np.c_[inner, np.full(4, peak)], np.c_[corners, np.zeros(4)],
                                  np.c_[corners, np.full(4, -SOLID_SKIRT)]])]
        return TileParts(kind, flat, planes, cell_planes, solids=solids)
    slabs = [(k1, n, 0, n, 0), (0, k0, 0, n, 1), (0, n, k1, n, 2), (0, n, 0, k0, 3)]
    for i0, i1, j0, j1, k in slabs:  # each cell under one face or two (a valley)
        block = cell_planes[i0:i1, j0:j1]
        free = block[..., 0] < 0
        block[..., 0] = np.where(free, k, block[..., 0])
        block[..., 1] = np.where(free, -1, k)
    cell_planes[kind == FLAT] = -1
    return TileParts(kind, flat, planes, cell_planes, slabs=slabs)


def tile_heights(terrain: str, level: float, cfg: TerrainConfig, rng: np.random.Generator) -> np.ndarray:
    """Surface heights (n, n) of one tile at its cells' centres."""
    part = tile(terrain, level, cfg, rng)
    n = part.flat.shape[0]
    builder = GroundBuilder((n, n), cfg.horizontal_scale)
    builder.add(0, 0, part)
    centre = (torch.arange(n, dtype=torch.float64) + 0.5) * cfg.horizontal_scale
    x, y = torch.meshgrid(centre, centre, indexing="ij")
    return builder.build().height_at(x.float(), y.float()).numpy()


class TerrainGrid:
    """The whole grid: tile (row, level) has its centre at `tile_origin(row, level)`; levels run
    along x (a robot that improves moves to the next column), rows along y, `rows` (skill, terrain)
    of each, top to bottom (the skills' rows: mujica.skills.grid_rows). `ground` is what the physics
    is built from and the height queries read: the Ground, or the former height field
    (cfg.edges == "ramp")."""

    def __init__(self, cfg: TerrainConfig, rows: list[tuple[str, str]], levels: list[float] | None = None):
        if not rows:
            raise ConfigError("config fields 'EnvConfig.skills.*.rows': the terrain grid has no rows")
        self.cfg = cfg
        self.rows = list(rows)
        self.levels = list(levels) if levels is not None else [float(l + 1) for l in range(cfg.num_levels)]
        n = int(round(cfg.tile_size / cfg.horizontal_scale))
        border = int(round(cfg.border / cfg.horizontal_scale))
        rng = np.random.default_rng(cfg.seed)
        shape = (2 * border + n * len(self.levels), 2 * border + n * len(self.rows))
        builder = GroundBuilder(shape, cfg.horizontal_scale)
        for r, (_, kind) in enumerate(self.rows):
            for c, level in enumerate(self.levels):
                builder.add(border + c * n, border + r * n, tile(kind, level, cfg, rng))
        self.tile_cells = n
        self.border_cells = border
        self.ground: Ground | HeightMap = builder.build()
        if cfg.edges == "ramp":
            self.ground = ramp_map(self.ground)

    def tile_origin(self, row: torch.Tensor, column: torch.Tensor) -> torch.Tensor:
        """World (x, y) of the centres of tiles (row, column), (n, 2)."""
        cfg = self.cfg
        x = cfg.border + (column.float() + 0.5) * cfg.tile_size
        y = cfg.border + (row.float() + 0.5) * cfg.tile_size
        return torch.stack([x, y], -1)

    def height(self, xy: torch.Tensor) -> torch.Tensor:
        return self.ground.height(xy)

    def height_at(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return self.ground.height_at(x, y)


def ramp_map(ground: Ground) -> HeightMap:
    """The ground sampled at its cells' centres as one height field (the former ground: edges.ramp)."""
    nx, ny = ground.shape
    s = ground.scale
    x = ground.origin_np[0] + (torch.arange(nx, dtype=torch.float64) + 0.5) * s
    y = ground.origin_np[1] + (torch.arange(ny, dtype=torch.float64) + 0.5) * s
    heights = ground.height_at(x[:, None].float(), y[None, :].float()).numpy()
    return HeightMap(heights, s, origin=tuple(ground.origin_np + s / 2))
