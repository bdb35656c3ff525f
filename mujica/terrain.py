"""Terrain: height maps of the paper's curriculum terrains, and batched height queries.

The grid (paper, Sec. V-A): square tiles, one column per curriculum level l = 1..20 and one row per
(skill, terrain) pair, surrounded by a flat border. Every tile has a flat spawn area at its centre.
Heights are a single float32 map of `horizontal_scale` cells; `HeightMap.height(xy)` answers batched
queries in torch (the privileged height scan, wheel-ground distances), and the same map becomes the
physics' ground (mujica/sim/scene.py): height fields, or by type: tiles of the types in
`TerrainConfig.box_terrains` (stairs, pits, discrete bumps: flat-topped cells) and the border as box
geoms, the others (slopes, rough ground) as height fields. The map marks which cells are boxes, so
its queries follow the physics either way.

Level formulas (paper, Sec. V-A), l in [1, 20]:
  stairs    step width 0.3 m, step height 0.05 + 0.18 l/20 m, up (pyramid) or down (pit of steps);
            training may start lower (`TerrainConfig.stairs_first_rise`), the evaluation does not
  slope     grade 0.5 l/20 (up to 50 %), up or down
  discrete  30 rectangular bumps 1-2 m wide, height 0.05 + 0.17 l/20 m
  rough     heights uniform in [0, a], a from 0.04 m at l = 1 to 0.12 m at l = 20 (the paper gives the
            [0.04, 0.12] m range only; we spread it over the levels so the curriculum has a slope)
  pit       2 m x 4 m, depth 0.05 + l/20 m (up to 1.05 m); the robot starts inside
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from mujica.config import Config, ConfigError, param

ORDINARY_TERRAINS = ("stairs_up", "stairs_down", "slope_up", "slope_down", "discrete", "rough")
NUM_TRAIN_LEVELS = 20
STEP_WIDTH = 0.3
NUM_BUMPS = 30
PIT_SIZE = (2.0, 4.0)  # length (x) x width (y), m
BOXABLE_TERRAINS = ("stairs_up", "stairs_down", "discrete", "pit")  # flat-topped cells only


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


class FlatGround:
    """The MJCF's ground plane at z = 0."""

    def height(self, xy: torch.Tensor) -> torch.Tensor:
        """Ground height (...,) under points xy (..., 2)."""
        return torch.zeros(xy.shape[:-1], dtype=xy.dtype, device=xy.device)

    def height_at(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """`height` of points given as separate coordinate tensors (no interleaved (..., 2) copy)."""
        return torch.zeros_like(x)


@dataclasses.dataclass
class TerrainConfig(Config):
    """The terrain grid. The paper fixes 33 rows x 20 levels; it does not say how rows split among
    skills and terrains: moving gets 16 rows (3 each on stairs up/down, discrete and rough, which are
    the hardest to walk; 2 each on the slopes), recovery 8 (getting up hardly depends on the terrain
    type, so fewer robots suffice), climbing 9 pit rows (its own terrain, and the hardest skill)."""

    tile_size: float = param(8.0, gt=0, doc="m; legged_gym's tiles")
    num_levels: int = param(20, ge=1, doc="paper: 20 curriculum levels (columns)")
    move_rows: tuple[int, ...] = param((3, 3, 2, 2, 3, 3), doc="rows per ORDINARY_TERRAINS type, moving")
    recover_rows: tuple[int, ...] = param((1, 1, 1, 1, 2, 2), doc="rows per ORDINARY_TERRAINS type, recovery")
    climb_rows: int = param(9, ge=0, doc="pit rows, climbing")
    horizontal_scale: float = param(0.1, gt=0, doc="m per cell (legged_gym's): a tread is 3 cells, a riser still stops a wheel "
                                    "(tests/test_scene.py); 0.05 m made the grid step 0.35x flat, 0.1 m 0.51x")
    border: float = param(4.0, ge=0, doc="m of flat ground around the grid")
    spawn_size: float = param(2.0, gt=0, doc="m; the flat square at each tile's centre")
    box_terrains: tuple[str, ...] = param(
        (), doc="terrains (and then the border) built from box geoms, e.g. BOXABLE_TERRAINS; the others are height "
        "fields. Boxes give exact risers and cheaper contacts per robot, but the grid's 7,300 boxes cost every "
        "simulation every step: 2.2x the CPU physics of the all-height-field grid (benchmarks/terrain_geoms.py)")
    stairs_first_rise: float = param(STAIRS_FIRST_RISE, gt=0, lt=STAIRS_LAST_RISE,
                                     doc="m, the training grid's level-0 step height (the top level's stays 0.23); "
                                         "a 0.086 m wheel rolls up ~0.02 m, not 0.05 (docs/decisions.md); the "
                                         "evaluation's stairs keep 0.05")
    seed: int = param(0, ge=0)

    def validate(self) -> None:
        for name in ("move_rows", "recover_rows"):
            rows = getattr(self, name)
            if len(rows) != len(ORDINARY_TERRAINS) or any(r < 0 for r in rows):
                raise ConfigError(
                    f"config field 'TerrainConfig.{name}' needs {len(ORDINARY_TERRAINS)} counts >= 0 "
                    f"(one per {', '.join(ORDINARY_TERRAINS)}), got {rows}"
                )
        if self.num_rows == 0:
            raise ConfigError("config field 'TerrainConfig.move_rows/recover_rows/climb_rows': the grid has no rows")
        if self.spawn_size >= self.tile_size:
            raise ConfigError("config field 'TerrainConfig.spawn_size' must be smaller than tile_size")
        odd = [t for t in self.box_terrains if t not in BOXABLE_TERRAINS]
        if odd:
            raise ConfigError(f"config field 'TerrainConfig.box_terrains': '{odd[0]}' cannot be built from boxes "
                              f"(flat-topped cells only: {', '.join(BOXABLE_TERRAINS)})")

    @property
    def num_rows(self) -> int:
        return sum(self.move_rows) + sum(self.recover_rows) + self.climb_rows

    def row_layout(self) -> list[tuple[str, str]]:
        """(skill, terrain) of every row, top to bottom."""
        rows = []
        for skill, counts in (("move", self.move_rows), ("recover", self.recover_rows)):
            for terrain, count in zip(ORDINARY_TERRAINS, counts):
                rows += [(skill, terrain)] * count
        return rows + [("climb", "pit")] * self.climb_rows


def tile_heights(terrain: str, level: float, cfg: TerrainConfig, rng: np.random.Generator) -> np.ndarray:
    """Height map (n, n) of one tile, n = tile_size / horizontal_scale; x along axis 0, y along axis 1."""
    n = int(round(cfg.tile_size / cfg.horizontal_scale))
    h = cfg.horizontal_scale
    centre = (np.arange(n) + 0.5) * h - cfg.tile_size / 2  # cell centres relative to the tile centre
    x, y = np.meshgrid(centre, centre, indexing="ij")
    spawn = cfg.spawn_size / 2
    ring = np.maximum(np.abs(x), np.abs(y))  # square "radius": pyramids and spawn area
    heights = np.zeros((n, n), dtype=np.float64)
    if terrain in ("stairs_up", "stairs_down"):
        steps = np.floor(np.maximum(ring - spawn, 0.0) / STEP_WIDTH + 1e-9)
        steps = np.where(ring <= spawn, 0.0, steps + 1.0)
        top = steps.max()
        rise = stairs_step_height(level, cfg.stairs_first_rise)
        # up: the spawn platform is the top of a pyramid of steps; down: the bottom of a stepped pit
        heights = (top - steps) * rise if terrain == "stairs_up" else -(top - steps) * rise
    elif terrain in ("slope_up", "slope_down"):
        grade = slope_grade(level)
        fall = np.maximum(ring - spawn, 0.0) * grade
        peak = (cfg.tile_size / 2 - spawn) * grade
        heights = peak - fall if terrain == "slope_up" else fall - peak
    elif terrain == "discrete":
        top = bump_height(level)
        for _ in range(NUM_BUMPS):
            size = rng.uniform(1.0, 2.0, size=2)
            cx, cy = rng.uniform(-cfg.tile_size / 2, cfg.tile_size / 2, size=2)
            inside = (np.abs(x - cx) <= size[0] / 2) & (np.abs(y - cy) <= size[1] / 2)
            heights[inside] = top
        heights[ring <= spawn] = 0.0
    elif terrain == "rough":
        heights = rng.uniform(0.0, rough_amplitude(level), size=(n, n))
        heights[ring <= spawn] = 0.0
    elif terrain == "pit":
        inside = (np.abs(x) <= PIT_SIZE[0] / 2) & (np.abs(y) <= PIT_SIZE[1] / 2)
        heights[inside] = -pit_depth(level)
    elif terrain != "flat":
        raise ValueError(f"unknown terrain '{terrain}' (known: {', '.join(ORDINARY_TERRAINS)}, pit, flat)")
    return heights.astype(np.float32)


class HeightMap:
    """A height map on a regular grid, queried in batches. Heights are bilinear between cell centres
    (as the physics' height field triangulates between its samples), except over cells marked
    `boxed` (the physics builds them from boxes): there a point takes its cell's height, with a
    vertical step at the cell's edge. Where a height-field quad reaches over a boxed cell (the half
    cell along a box region's edge), the higher of the two surfaces holds, as the solids do."""

    def __init__(self, heights: np.ndarray, horizontal_scale: float, origin: tuple[float, float] = (0.0, 0.0),
                 boxed: np.ndarray | None = None):
        self.heights = torch.from_numpy(np.ascontiguousarray(heights, dtype=np.float32))
        self.scale = float(horizontal_scale)
        self.origin = torch.tensor(origin, dtype=torch.float32)  # world (x, y) of cell (0, 0)'s centre
        self.boxed = None  # (nx, ny) bool, or None: all height field
        if boxed is not None and np.any(boxed):
            if np.shape(boxed) != self.heights.shape:
                raise ValueError(f"boxed mask {np.shape(boxed)} does not match the heights {tuple(self.heights.shape)}")
            self.boxed = torch.from_numpy(np.array(boxed, dtype=bool))
            # each cell's height and box top (-inf: no box) side by side: one gather fetches both
            self._cells = torch.stack([self.heights, torch.where(self.boxed, self.heights, -torch.inf)], -1)

    def to(self, device: torch.device | str) -> "HeightMap":
        """Move the samples to `device` once (queries from there then copy nothing)."""
        self.heights, self.origin = self.heights.to(device), self.origin.to(device)
        if self.boxed is not None:
            self.boxed, self._cells = self.boxed.to(device), self._cells.to(device)
        return self

    @property
    def size(self) -> tuple[float, float]:
        """Extent (m) in x and y."""
        return self.heights.shape[0] * self.scale, self.heights.shape[1] * self.scale

    def height(self, xy: torch.Tensor) -> torch.Tensor:
        """Heights (...,) under world points xy (..., 2); points off the map take the edge's height."""
        return self.height_at(xy[..., 0], xy[..., 1])

    def height_at(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """`height` of points given as separate coordinate tensors (broadcast together): contiguous
        ones skip torch's slow strided path (the height scan's 187 points per robot)."""
        dtype, origin = x.dtype, self.origin.to(x.device)
        rows, cols = self.heights.shape
        gx = ((x.to(torch.float32) - origin[0]) / self.scale).clamp(0.0, rows - 1.0)
        gy = ((y.to(torch.float32) - origin[1]) / self.scale).clamp(0.0, cols - 1.0)
        x0 = gx.floor().clamp(max=rows - 2)
        y0 = gy.floor().clamp(max=cols - 2)
        fx, fy = gx - x0, gy - y0
        i = x0.long() * cols + y0.long()  # flat index of the quad's first corner: gathers from one dimension
        shape, i = i.shape, i.reshape(-1)  # x and y may broadcast: the points' shape is the index's
        # index_select, not h[i]: 0.4 vs 3.0 ms per gather of the scan's 190,000 points on CPU
        gather = lambda table, k: torch.index_select(table, 0, k).view(shape)  # noqa: E731
        if self.boxed is None:
            h = self.heights.to(x.device).view(-1)
            h00, h10, h01, h11 = (gather(h, k) for k in (i, i + cols, i + 1, i + cols + 1))
        else:
            c = self._cells.to(x.device).view(-1).view(torch.int64)  # a cell's pair as one 8-byte item
            c00, c10, c01, c11 = (gather(c, k).unsqueeze(-1).view(torch.float32) for k in (i, i + cols, i + 1, i + cols + 1))
            h00, h10, h01, h11 = c00[..., 0], c10[..., 0], c01[..., 0], c11[..., 0]
        out = (h00 * (1 - fx) + h10 * fx) * (1 - fy) + (h01 * (1 - fx) + h11 * fx) * fy
        if self.boxed is not None:
            b00, b10, b01, b11 = c00[..., 1], c10[..., 1], c01[..., 1], c11[..., 1]
            up = fy >= 0.5  # the cell under the point: the quad's nearest corner
            box = torch.where(fx >= 0.5, torch.where(up, b11, b10), torch.where(up, b01, b00))
            field = torch.minimum(torch.minimum(b00, b10), torch.minimum(b01, b11)) == -torch.inf  # a corner is no box
            out = torch.where(field, torch.maximum(box, out), box)
        return out.to(dtype)


class TerrainGrid:
    """The whole grid: tile (row, level) has its centre at `tile_origin(row, level)`; levels run
    along x (a robot that improves moves to the next column), rows along y."""

    def __init__(self, cfg: TerrainConfig, levels: list[float] | None = None):
        self.cfg = cfg
        self.rows = cfg.row_layout()
        self.levels = list(levels) if levels is not None else [float(l + 1) for l in range(cfg.num_levels)]
        n = int(round(cfg.tile_size / cfg.horizontal_scale))
        border = int(round(cfg.border / cfg.horizontal_scale))
        rng = np.random.default_rng(cfg.seed)
        heights = np.zeros((2 * border + n * len(self.levels), 2 * border + n * len(self.rows)), dtype=np.float32)
        for r, (_, kind) in enumerate(self.rows):
            for c, level in enumerate(self.levels):
                x0, y0 = border + c * n, border + r * n
                heights[x0 : x0 + n, y0 : y0 + n] = tile_heights(kind, level, cfg, rng)
        boxed = np.full(heights.shape, bool(cfg.box_terrains))  # the flat border: boxes when any tile is
        for r, (_, kind) in enumerate(self.rows):
            if kind not in cfg.box_terrains:
                boxed[border : border + n * len(self.levels), border + r * n : border + (r + 1) * n] = False
        self.tile_cells = n
        self.border_cells = border
        self.map = HeightMap(heights, cfg.horizontal_scale, origin=(0.5 * cfg.horizontal_scale,) * 2, boxed=boxed)

    def tile_origin(self, row: torch.Tensor, column: torch.Tensor) -> torch.Tensor:
        """World (x, y) of the centres of tiles (row, column), (n, 2)."""
        cfg = self.cfg
        x = cfg.border + (column.float() + 0.5) * cfg.tile_size
        y = cfg.border + (row.float() + 0.5) * cfg.tile_size
        return torch.stack([x, y], -1)

    def height(self, xy: torch.Tensor) -> torch.Tensor:
        return self.map.height(xy)

    def height_at(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return self.map.height_at(x, y)


# --- explicit layouts: evaluation tasks and courses ------------------------------------------------
FEATURE_KINDS = ("flat", "stairs_up", "stairs_down", "slope_up", "slope_down", "step")


@dataclasses.dataclass(frozen=True)
class Feature:
    """A stretch of a lane, the same across its width, `length` m along +x from where the previous
    one ended (and at its end height). Levels are training levels (1..20) of the formulas above:
    stairs of STEP_WIDTH treads rising stairs_step_height(level) each, slopes of slope_grade(level);
    a "step" is a vertical rise of `height` m (negative: a drop) of zero length - a platform's wall."""

    kind: str
    length: float = 0.0
    level: float = 1.0
    height: float = 0.0

    def __post_init__(self):
        if self.kind not in FEATURE_KINDS:
            raise ValueError(f"unknown feature '{self.kind}' (known: {', '.join(FEATURE_KINDS)})")
        if self.length < 0 or (self.kind == "step") != (self.length == 0):
            raise ValueError(f"feature '{self.kind}' needs a length {'of 0' if self.kind == 'step' else '> 0'}, "
                             f"got {self.length}")
        if self.kind.startswith("stairs") and abs(self.length / STEP_WIDTH - round(self.length / STEP_WIDTH)) > 1e-6:
            raise ValueError(f"stairs need a whole number of {STEP_WIDTH} m treads, got {self.length} m")

    def heights(self, x: np.ndarray) -> np.ndarray:
        """Heights at distances x in [0, length] from the feature's start, relative to it."""
        sign = -1.0 if self.kind.endswith("_down") else 1.0
        if self.kind.startswith("stairs"):
            treads = np.minimum(np.floor(x / STEP_WIDTH + 1e-9) + 1.0, round(self.length / STEP_WIDTH))
            return sign * treads * stairs_step_height(self.level)
        if self.kind.startswith("slope"):
            return sign * np.asarray(x, dtype=np.float64) * slope_grade(self.level)
        return np.zeros_like(x, dtype=np.float64)

    @property
    def rise(self) -> float:
        """End height relative to the start."""
        return self.height if self.kind == "step" else float(self.heights(np.array([self.length]))[0])


class Layout:
    """Lanes side by side along y, each a list of Features along +x; flat (height 0) around them.

    Lane k spans y in [border + k w, border + (k + 1) w) with w = lane_width; its features start at
    x = border, at height 0, and after the last one the lane stays at its end height to the map's
    end. Robots run along a lane's centre line (`point`). Neighbouring lanes may differ in height:
    a robot that leaves its lane (`off_lane`) is counted by the evaluation."""

    def __init__(self, lanes: list[list[Feature]], lane_width: float = 4.0, horizontal_scale: float = 0.1,
                 border: float = 2.0, tail: float = 2.0):
        if not lanes:
            raise ValueError("a layout needs at least one lane")
        self.lanes = [list(lane) for lane in lanes]
        self.lane_width, self.border, self.scale = lane_width, border, horizontal_scale
        self.lengths = [sum(f.length for f in lane) for lane in self.lanes]
        self.length = max(self.lengths) + tail
        nx = int(round((2 * border + self.length) / horizontal_scale))
        cells_per_lane = int(round(lane_width / horizontal_scale))
        b = int(round(border / horizontal_scale))
        heights = np.zeros((nx, 2 * b + cells_per_lane * len(lanes)), dtype=np.float32)
        x = (np.arange(nx) + 0.5) * horizontal_scale - border  # cell centres, from the lanes' start
        for k, lane in enumerate(self.lanes):
            heights[:, b + k * cells_per_lane : b + (k + 1) * cells_per_lane] = self.profile(lane, x)[:, None]
        self.map = HeightMap(heights, horizontal_scale, origin=(0.5 * horizontal_scale,) * 2)

    @staticmethod
    def profile(lane: list[Feature], x: np.ndarray) -> np.ndarray:
        """Heights of a lane at distances x from its start (height 0 before it)."""
        out = np.zeros_like(x, dtype=np.float64)
        start, base = 0.0, 0.0
        for f in lane:
            inside = (x >= start) & (x < start + f.length) if f.length else np.zeros_like(x, dtype=bool)
            out[inside] = base + f.heights(x[inside] - start)
            start, base = start + f.length, base + f.rise
            out[x >= start] = base
        return out

    def point(self, lane: torch.Tensor | int, distance: torch.Tensor | float) -> torch.Tensor:
        """World (x, y) (..., 2) on lane's centre line, `distance` m along it from its start."""
        lane = torch.as_tensor(lane, dtype=torch.float32)
        distance = torch.as_tensor(distance, dtype=torch.float32)
        lane, distance = torch.broadcast_tensors(lane, distance)
        return torch.stack([self.border + distance, self.border + (lane + 0.5) * self.lane_width], -1)

    def off_lane(self, lane: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
        """(N,) bool: (x, y) (N, 2) outside lane `lane` (N,) sideways: past its edge, on a neighbour's
        terrain or the border (and beyond the border there is no ground)."""
        centre = self.border + (lane.to(xy.dtype) + 0.5) * self.lane_width
        return (xy[:, 1] - centre).abs() > 0.5 * self.lane_width

    def feature_start(self, lane: int, index: int) -> float:
        """Distance along lane `lane` at which its feature `index` begins."""
        return sum(f.length for f in self.lanes[lane][:index])

    def height(self, xy: torch.Tensor) -> torch.Tensor:
        return self.map.height(xy)

    def height_at(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return self.map.height_at(x, y)
