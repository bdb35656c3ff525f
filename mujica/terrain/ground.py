"""The ground: one description of the terrain's solids, read alike by the physics and the height queries.

The map is a grid of square cells. Every cell is one of four kinds:
- FLAT: a flat top at the cell's height, with vertical edges to its neighbours (stairs, pit walls and
  floors, discrete bumps, flat ground). The physics builds these cells from axis-aligned boxes.
- SLAB: the higher of up to two tilted planes, each the top of a tilted slab (one rotated box):
  slope_down's faces, which meet in valleys, and the evaluation's ramps.
- FACET: the lower of up to two planes, faces of one convex solid (a mesh): slope_up's pyramid,
  whose ridges no union of boxes can make.
- FIELD: a height field on the cells' corners (rough ground). MuJoCo cuts each quad along the
  diagonal from its (-x, -y) corner to its (+x, +y) corner; the query interpolates the same two
  triangles.

`Ground.height_at` answers batched torch queries from these tables (the privileged height scan,
wheel-ground distances, spawn heights), so a point 1 cm before a riser reads the lower tread and 1 cm
after it the upper, exactly where the box's vertical face stands. `boxes`, `solids` and `fields` are
what mujica/sim/scene.py turns into geoms; `pool_table` what each simulation's local pool of boxes is
chosen from (mujica/sim/pool.py).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

FLAT, SLAB, FACET, FIELD = 0, 1, 2, 3
BOX_DEPTH = 0.2  # m of a flat box below the lowest surface next to it: no gap under a riser
SLAB_THICKNESS = 0.2  # m, a tilted slab, normal to its top
SOLID_SKIRT = 0.2  # m a convex solid reaches below its lowest face point
HIDDEN = 0.05  # m below a flat cell, the height-field samples it covers (no coincident surfaces)
BOX_MAX_CELLS = 40  # cells per side of one flat box (4 m at 0.1 m): Warp's float32 GJK loses mm on bigger ones


@dataclasses.dataclass(frozen=True)
class Boxes:
    """World boxes, (K, ...) float64: centre, half sizes, orientation (w, x, y, z), the top face's
    highest point (its colour in pictures), the solid's extent in x and y (lo, hi), and whether it
    is axis-aligned with a flat top."""

    centre: np.ndarray
    half: np.ndarray
    quat: np.ndarray
    top: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    flat: np.ndarray

    def __len__(self) -> int:
        return len(self.centre)


@dataclasses.dataclass(frozen=True)
class PoolTable:
    """What each simulation's box pool holds, by window: a robot whose base is in window (a, b) (the
    `stride` square at origin + (a, b) stride) may touch only geometry within `reach` of that square.
    `floor` (nwx, nwy) is the lowest surface there (a plane carries it); `ids` (nwx, nwy, slots) the
    boxes (indices into Ground.boxes, -1 none) reaching into that region, less the flat ones the
    floor plane already is."""

    origin: np.ndarray  # (2,) world xy of window (0, 0)'s corner
    stride: float
    reach: float
    floor: np.ndarray  # (nwx, nwy) float32
    ids: np.ndarray  # (nwx, nwy, slots) int32

    @property
    def slots(self) -> int:
        return self.ids.shape[2]


@dataclasses.dataclass
class TileParts:
    """One tile's cells, in its own coordinates (x, y in m from its cell (0, 0)'s corner):
    kind (n, m); flat (n, m) heights of its FLAT cells; planes [(z0, gx, gy)]: z = z0 + gx x + gy y;
    cell_planes (n, m, 2) the planes of each SLAB or FACET cell (-1: none; a single plane twice);
    slabs [(i0, i1, j0, j1, plane)]: a tilted box over cells [i0, i1) x [j0, j1) topped by `plane`,
    which rises along x or y only; solids [vertices (k, 3)]: convex solids, the FACET cells' faces;
    corners (n + 1, m + 1) height-field samples of its FIELD cells, or None."""

    kind: np.ndarray
    flat: np.ndarray
    planes: list = dataclasses.field(default_factory=list)
    cell_planes: np.ndarray | None = None
    slabs: list = dataclasses.field(default_factory=list)
    solids: list = dataclasses.field(default_factory=list)
    corners: np.ndarray | None = None


class GroundBuilder:
    """Collects the cells of a map (cell (i, j) spans origin + [i, i+1) x [j, j+1) cells), then `build`s
    the Ground. Tiles add their parts with `add` at a cell offset."""

    def __init__(self, shape: tuple[int, int], scale: float, origin: tuple[float, float] = (0.0, 0.0)):
        self.shape, self.scale, self.origin = tuple(shape), float(scale), np.array(origin, dtype=np.float64)
        # the grid's tables are millions of cells: the narrowest types that hold them (float32 heights: um at 100 m)
        self.kind = np.full(shape, FLAT, dtype=np.int8)
        self.flat = np.zeros(shape, dtype=np.float32)
        self.planes: list[tuple[float, float, float, float, float]] = []  # z0 at (x0, y0), gx, gy, x0, y0
        self.cell_planes: dict[tuple[int, int], np.ndarray] = {}  # tile corner -> its SLAB/FACET cells' planes
        self.slabs: list[tuple[int, int, int, int, int]] = []  # map cells, plane index
        self.solids: list[np.ndarray] = []  # world vertices
        self.corners = np.full((shape[0] + 1, shape[1] + 1), np.nan, dtype=np.float32)
        self.field_rects: list[tuple[int, int, int, int]] = []
        self.rects: list[tuple[int, int, int, int, float]] = []  # flat boxes' cells and tops, covered tile by tile
        self.claimed = np.zeros(shape, dtype=bool)  # cells a tile has covered

    def add(self, i0: int, j0: int, part: TileParts) -> None:
        """Place a tile's parts with its cell (0, 0) at map cell (i0, j0)."""
        n, m = part.flat.shape
        x0, y0 = self.origin + np.array([i0, j0]) * self.scale
        flat = part.kind == FLAT
        self.kind[i0 : i0 + n, j0 : j0 + m] = part.kind
        self.flat[i0 : i0 + n, j0 : j0 + m] = np.where(flat, part.flat, 0.0)
        first = len(self.planes)
        self.planes += [(z0, gx, gy, x0, y0) for z0, gx, gy in part.planes]
        if part.cell_planes is not None:
            self.cell_planes[(i0, j0)] = np.where(part.cell_planes >= 0, part.cell_planes + first, -1).astype(np.int32)
        self.slabs += [(i0 + a0, i0 + a1, j0 + b0, j0 + b1, first + k) for a0, a1, b0, b1, k in part.slabs]
        self.solids += [v + np.array([x0, y0, 0.0]) for v in part.solids]
        if part.corners is not None:
            mine = self.corners[i0 : i0 + n + 1, j0 : j0 + m + 1]
            # a neighbouring field tile's edge samples stand: both height fields then share their edge
            np.copyto(mine, part.corners, where=np.isnan(mine))
            self.field_rects.append((i0, i0 + n, j0, j0 + m))
        heights = np.where(flat, part.flat, -np.inf).astype(np.float32)
        self.rects += [(i0 + a0, i0 + a1, j0 + b0, j0 + b1, h) for a0, a1, b0, b1, h in cover(heights, flat, BOX_MAX_CELLS)]
        self.claimed[i0 : i0 + n, j0 : j0 + m] = True

    def build(self) -> "Ground":
        rest = ~self.claimed & (self.kind == FLAT)  # what no tile covered: the border, flat at its height
        if rest.any():
            self.rects += cover(np.where(rest, self.flat, -np.inf).astype(np.float32), rest, BOX_MAX_CELLS)
        return Ground(self)


class Ground:
    """See the module's docstring. Queries run on the tables' device (`to`)."""

    def __init__(self, b: GroundBuilder):
        self.scale, self.shape = b.scale, b.shape
        self.origin_np = b.origin.copy()
        self.kind = b.kind
        # one plane per flat height, then the tiles' planes: z = z0 + gx (x - x0) + gy (y - y0)
        flat = self.kind == FLAT
        heights = np.unique(b.flat[flat])
        planes = [(float(h), 0.0, 0.0, 0.0, 0.0) for h in heights] + list(b.planes)
        ids = np.full((*self.shape, 2), -1, dtype=np.int32)
        for r in range(0, self.shape[0], 256):  # in slices of rows: the grid is 4.6 million cells
            rows = np.s_[r : r + 256]
            found = np.searchsorted(heights, b.flat[rows]).astype(np.int32)
            ids[rows] = np.where(flat[rows], found, -1)[..., None]
        for (i0, j0), own in b.cell_planes.items():  # a tile's SLAB and FACET cells
            n, m = own.shape[:2]
            kind = self.kind[i0 : i0 + n, j0 : j0 + m]
            tilted = (kind == SLAB) | (kind == FACET)
            own = np.where(own >= 0, own + len(heights), -1)
            if (own[tilted, 0] < 0).any():
                raise ValueError("a SLAB or FACET cell has no plane")
            own[..., 1] = np.where(own[..., 1] < 0, own[..., 0], own[..., 1])
            # a cell's pair in ascending order means the higher plane, in descending order the lower
            low, high = own.min(-1), own.max(-1)
            block = ids[i0 : i0 + n, j0 : j0 + m]
            block[kind == SLAB] = np.stack([low, high], -1)[kind == SLAB]
            block[kind == FACET] = np.stack([high, low], -1)[kind == FACET]
        if (((self.kind == SLAB) | (self.kind == FACET)) & (ids[..., 0] < 0)).any():
            raise ValueError("a SLAB or FACET cell has no plane")
        self.planes = np.array(planes or [(0.0,) * 5], dtype=np.float64)  # one row at least: every query gathers
        self.cell_planes = ids
        field = self.kind == FIELD
        if np.isnan(b.corners[:-1, :-1][field]).any() or np.isnan(b.corners[1:, 1:][field]).any():
            raise ValueError("a FIELD cell has a corner without a sample")
        np.nan_to_num(b.corners, copy=False, nan=0.0)
        self.corners = b.corners
        self.field_rects = list(b.field_rects)
        self.solids = list(b.solids)
        self.cell_min = self._cell_min(b.flat)
        self.boxes = self._boxes(b)
        self._tables = None  # torch copies, made on first query
        self._device = torch.device("cpu")
        self._pool: dict = {}

    # --- queries --------------------------------------------------------------------------
    def to(self, device: torch.device | str) -> "Ground":
        self._device = torch.device(device)
        self._tables = None
        return self

    @property
    def origin(self) -> torch.Tensor:
        return torch.tensor(self.origin_np, dtype=torch.float32)

    @property
    def size(self) -> tuple[float, float]:
        """Extent (m) in x and y."""
        return self.shape[0] * self.scale, self.shape[1] * self.scale

    def _torch(self):
        if self._tables is None:
            dev = self._device
            planes = torch.tensor(self.planes, dtype=torch.float32, device=dev)
            planes[:, 3:5] -= torch.tensor(self.origin_np, dtype=torch.float32, device=dev)  # relative to the map
            self._tables = (
                torch.from_numpy(self.cell_planes).to(dev).view(-1).view(torch.int64),  # a cell's two ids as one item
                torch.nan_to_num(planes, nan=0.0),
                torch.from_numpy(self.corners).to(dev),
            )
        return self._tables

    def height(self, xy: torch.Tensor) -> torch.Tensor:
        """Heights (...,) under world points xy (..., 2); points off the map take the edge's height."""
        return self.height_at(xy[..., 0], xy[..., 1])

    def height_at(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """`height` of points given as separate coordinate tensors (broadcast together)."""
        pairs, planes, corners = self._torch()
        dtype = x.dtype
        nx, ny = self.shape
        s = self.scale
        ox, oy = (float(v) for v in self.origin_np)
        lx = (x.to(torch.float32) - ox).clamp(0.0, nx * s - 1e-4)  # map coordinates, on the map
        ly = (y.to(torch.float32) - oy).clamp(0.0, ny * s - 1e-4)
        i, j = (lx / s).floor(), (ly / s).floor()
        lx, ly = torch.broadcast_tensors(lx, ly)
        i, j = torch.broadcast_tensors(i, j)
        shape = i.shape
        k = (i.long() * ny + j.long()).reshape(-1)
        ids = torch.index_select(pairs, 0, k).view(torch.int32).view(-1, 2)
        field = ids[:, 0] < 0
        p = torch.index_select(planes, 0, ids.clamp(min=0).reshape(-1)).view(-1, 2, 5)
        px, py = lx.reshape(-1, 1), ly.reshape(-1, 1)
        tops = p[..., 0] + p[..., 1] * (px - p[..., 3]) + p[..., 2] * (py - p[..., 4])
        out = torch.where(ids[:, 0] <= ids[:, 1], tops.amax(1), tops.amin(1))  # a slab's union, a solid's faces
        if self.field_rects:
            c = corners.view(-1)
            k0 = i.long().reshape(-1) * (ny + 1) + j.long().reshape(-1)
            c00, c10, c01, c11 = (torch.index_select(c, 0, kk) for kk in (k0, k0 + ny + 1, k0 + 1, k0 + ny + 2))
            u, v = lx.reshape(-1) / s - i.reshape(-1), ly.reshape(-1) / s - j.reshape(-1)
            lower = c00 + u * (c10 - c00) + v * (c11 - c10)  # the triangle with the quad's +x corner
            upper = c00 + v * (c01 - c00) + u * (c11 - c01)
            out = torch.where(field, torch.where(u >= v, lower, upper), out)
        return out.view(shape).to(dtype)

    def _cell_min(self, flat: np.ndarray) -> np.ndarray:
        """(nx, ny) float32, the lowest surface point of every cell (planes reach their lowest at a corner)."""
        out = np.where(self.kind == FLAT, flat, np.float32(np.inf))
        c = self.corners
        i, j = np.nonzero(self.kind == FIELD)
        out[i, j] = np.minimum(np.minimum(c[i, j], c[i + 1, j]), np.minimum(c[i, j + 1], c[i + 1, j + 1]))
        cells = np.flatnonzero((self.kind == SLAB) | (self.kind == FACET))
        for start in range(0, len(cells), 65536):  # in slices: the grid has ~750,000 tilted cells
            i, j = np.divmod(cells[start : start + 65536], self.shape[1])
            ids = self.cell_planes[i, j]
            p = self.planes[ids]  # (k, 2, 5)
            low = np.full(len(i), np.inf)
            for di in (0, 1):
                for dj in (0, 1):
                    x = self.origin_np[0] + (i + di)[:, None] * self.scale
                    y = self.origin_np[1] + (j + dj)[:, None] * self.scale
                    z = p[..., 0] + p[..., 1] * (x - p[..., 3]) + p[..., 2] * (y - p[..., 4])
                    low = np.minimum(low, np.where(ids[:, 0] <= ids[:, 1], z.max(-1), z.min(-1)))
            out[i, j] = low
        return out

    # --- the solids -----------------------------------------------------------------------
    def _boxes(self, b: GroundBuilder) -> Boxes:
        s, o = self.scale, self.origin_np
        centre, half, quat, top, flat = [], [], [], [], []
        for i0, i1, j0, j1, h in b.rects:
            # down past every neighbour's lowest point, so that the solids meet under each riser
            bottom = float(self.cell_min[max(i0 - 1, 0) : i1 + 1, max(j0 - 1, 0) : j1 + 1].min()) - BOX_DEPTH
            lo, hi = o + np.array([i0, j0]) * s, o + np.array([i1, j1]) * s
            centre.append([*(lo + hi) / 2, (h + bottom) / 2])
            half.append([*(hi - lo) / 2, (h - bottom) / 2])
            quat.append([1.0, 0.0, 0.0, 0.0])
            top.append(h)
            flat.append(True)
        for i0, i1, j0, j1, k in b.slabs:
            z_at, gx, gy, px, py = b.planes[k]
            if gx != 0.0 and gy != 0.0:
                raise ValueError("a tilted slab rises along x or along y, not both")
            lo, hi = o + np.array([i0, j0]) * s, o + np.array([i1, j1]) * s
            z0 = z_at + gx * (lo[0] - px) + gy * (lo[1] - py)  # at the footprint's (-x, -y) corner
            along_x = gx != 0.0
            grade = gx if along_x else gy
            theta = math.atan(grade)
            run = (hi - lo)[0 if along_x else 1]
            width = (hi - lo)[1 if along_x else 0]
            mid = (lo + hi) / 2
            z_mid = z0 + grade * run / 2
            if along_x:  # local x up the slope: a turn of -theta about y
                q = [math.cos(-theta / 2), 0.0, math.sin(-theta / 2), 0.0]
                normal = np.array([-math.sin(theta), 0.0, math.cos(theta)])
                h3 = [run / (2 * math.cos(theta)), width / 2, SLAB_THICKNESS / 2]
            else:  # local y up the slope: a turn of theta about x
                q = [math.cos(theta / 2), math.sin(theta / 2), 0.0, 0.0]
                normal = np.array([0.0, -math.sin(theta), math.cos(theta)])
                h3 = [width / 2, run / (2 * math.cos(theta)), SLAB_THICKNESS / 2]
            centre.append(list(np.array([*mid, z_mid]) - normal * SLAB_THICKNESS / 2))
            half.append(h3)
            quat.append(q)
            top.append(z0 + max(grade * run, 0.0))
            flat.append(False)
        centre, half, quat = (np.array(a, dtype=np.float64).reshape(-1, n) for a, n in ((centre, 3), (half, 3), (quat, 4)))
        lo, hi = _box_extent(centre, half, quat)
        return Boxes(centre, half, quat, np.array(top, dtype=np.float64), lo, hi, np.array(flat, dtype=bool))

    def fields(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(world xy of sample (0, 0), samples (n + 1, m + 1)) of each height field, x along axis 0."""
        return [(self.origin_np + np.array([i0, j0]) * self.scale, self.corners[i0 : i1 + 1, j0 : j1 + 1])
                for i0, i1, j0, j1 in self.field_rects]

    def surface_range(self) -> tuple[float, float]:
        """(lowest, highest) surface point."""
        highest = float(self.boxes.top.max()) if len(self.boxes) else -np.inf
        if self.field_rects:
            highest = max(highest, float(max(c.max() for _, c in self.fields())))
        if self.solids:
            highest = max(highest, float(max(v[:, 2].max() for v in self.solids)))
        return float(self.cell_min.min()), highest

    # --- the local pools --------------------------------------------------------------------
    def pool_table(self, reach: float, stride: float = 0.5) -> PoolTable:
        """The boxes every window's pool holds (see PoolTable), its slot count the most any window
        needs: so no window ever lacks one. Cached per (reach, stride)."""
        key = (round(reach, 6), round(stride, 6))
        if key not in self._pool:
            self._pool[key] = self._pool_table(reach, stride)
        return self._pool[key]

    def _pool_table(self, reach: float, stride: float) -> PoolTable:
        sx, sy = self.size
        nwx, nwy = math.ceil(sx / stride), math.ceil(sy / stride)
        # each window's floor: the lowest cell its region touches (a sliding minimum, strided)
        per = stride / self.scale
        if abs(per - round(per)) > 1e-6:
            raise ValueError(f"the pool's stride {stride} m must be a whole number of {self.scale} m cells")
        per = int(round(per))
        pad = math.ceil(reach / self.scale)
        cells = torch.from_numpy(-self.cell_min).float()[None, None]
        right = (nwx * per - self.shape[0], nwy * per - self.shape[1])
        cells = torch.nn.functional.pad(cells, (pad, pad + right[1], pad, pad + right[0]), value=-math.inf)
        floor = -torch.nn.functional.max_pool2d(cells, kernel_size=per + 2 * pad, stride=per)[0, 0].numpy()
        floor = floor[:nwx, :nwy].astype(np.float32)
        # the windows each box reaches into: a region is [a stride - reach, (a + 1) stride + reach]
        b = self.boxes
        lo, hi = b.lo - self.origin_np, b.hi - self.origin_np
        a0 = np.clip(np.ceil((lo - reach) / stride - 1.0), 0, [nwx - 1, nwy - 1]).astype(np.int64)
        a1 = np.clip(np.floor((hi + reach) / stride), 0, [nwx - 1, nwy - 1]).astype(np.int64)
        counts = (a1 - a0 + 1).prod(1)
        box = np.repeat(np.arange(len(b), dtype=np.int32), counts)
        offset = (np.arange(len(box)) - np.repeat(np.cumsum(counts) - counts, counts)).astype(np.int32)
        width = np.repeat((a1[:, 1] - a0[:, 1] + 1).astype(np.int32), counts)
        wa = np.repeat(a0[:, 0].astype(np.int32), counts) + offset // width
        wb = np.repeat(a0[:, 1].astype(np.int32), counts) + offset % width
        del offset, width
        # a flat box whose top is the window's floor is the floor plane there
        keep = ~(b.flat[box] & (b.top[box] <= floor[wa, wb] + 1e-6))
        box, window = box[keep], wa[keep] * nwy + wb[keep]
        del wa, wb, keep
        order = np.argsort(window.astype(np.int64) * len(b) + box, kind="stable")  # by window, then box
        box, window = box[order], window[order]
        slots = int(np.bincount(window, minlength=nwx * nwy).max()) if len(box) else 0
        first = np.searchsorted(window, window, side="left")
        ids = np.full((nwx * nwy, max(slots, 1)), -1, dtype=np.int32)
        ids[window, np.arange(len(window)) - first] = box
        return PoolTable(self.origin_np.copy(), float(stride), float(reach), floor, ids.reshape(nwx, nwy, -1))


def _box_extent(centre: np.ndarray, half: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (K, 2): the xy extent of each box's solid, from its 8 corners."""
    if len(centre) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    w, x, y, z = quat.T
    rot = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], 1)  # (K, 3, 3)
    reach = np.abs(rot) @ half[..., None]  # (K, 3, 1): half extent of the rotated box along each world axis
    return centre[:, :2] - reach[:, :2, 0], centre[:, :2] + reach[:, :2, 0]


def cover(heights: np.ndarray, mask: np.ndarray, max_cells: int | None,
          nested: bool = False) -> list[tuple[int, int, int, int, float]]:
    """Rectangles of cells [i0, i1) x [j0, j1) at height h: every masked cell of height h in exactly
    one rectangle of height h, each rectangle inside masked cells of height h (nested: >= h), sides
    <= max_cells.

    Greedy, per height from the lowest: each rectangle starts at the first uncovered cell of that
    height and grows as far as the cells of that height (not yet covered) allow - or, nested, higher
    ones too, where it is hidden: a stair pyramid is then one nested box per step. Not nested (the
    default), no two rectangles overlap: MuJoCo's broadphase pairs every two bodies whose bounds
    overlap, boxes of the same pool too, and 34 nested boxes doubled the physics' cost of a robot."""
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
        free = mask[window] & ((heights[window] >= h) if nested else (heights[window] == h))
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


class FlatGround:
    """The MJCF's ground plane at z = 0."""

    def height(self, xy: torch.Tensor) -> torch.Tensor:
        """Ground height (...,) under points xy (..., 2)."""
        return torch.zeros(xy.shape[:-1], dtype=xy.dtype, device=xy.device)

    def height_at(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return torch.zeros_like(x)
