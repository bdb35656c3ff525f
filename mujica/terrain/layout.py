"""Explicit layouts: the evaluation's tasks and the sequential course, lanes of features along +x."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from mujica.terrain.ground import FLAT, SLAB, Ground, GroundBuilder, TileParts
from mujica.terrain.grid import EDGES, STEP_WIDTH, ramp_map, slope_grade, stairs_step_height
from mujica.terrain.heightmap import HeightMap

FEATURE_KINDS = ("flat", "stairs_up", "stairs_down", "slope_up", "slope_down", "step")


@dataclasses.dataclass(frozen=True)
class Feature:
    """A stretch of a lane, the same across its width, `length` m along +x from where the previous
    one ended (and at its end height). Levels are training levels (1..20) of the grid's formulas:
    stairs of STEP_WIDTH treads rising stairs_step_height(level) each (risers are vertical box faces),
    slopes of slope_grade(level) (one tilted slab); a "step" is a vertical rise of `height` m
    (negative: a drop) of zero length - a platform's wall."""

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

    @property
    def grade(self) -> float:
        """Rise per m along the lane: a slope's, else 0."""
        if not self.kind.startswith("slope"):
            return 0.0
        return (-1.0 if self.kind.endswith("_down") else 1.0) * slope_grade(self.level)

    def heights(self, x: np.ndarray) -> np.ndarray:
        """Heights at distances x in [0, length] from the feature's start, relative to it."""
        sign = -1.0 if self.kind.endswith("_down") else 1.0
        if self.kind.startswith("stairs"):
            treads = np.minimum(np.floor(x / STEP_WIDTH + 1e-9) + 1.0, round(self.length / STEP_WIDTH))
            return sign * treads * stairs_step_height(self.level)
        return np.asarray(x, dtype=np.float64) * self.grade

    @property
    def rise(self) -> float:
        """End height relative to the start."""
        return self.height if self.kind == "step" else float(self.heights(np.array([self.length]))[0])


class Layout:
    """Lanes side by side along y, each a list of Features along +x; flat (height 0) around them.

    Lane k spans y in [border + k w, border + (k + 1) w) with w = lane_width; its features start at
    x = border, at height 0, and after the last one the lane stays at its end height to the map's
    end. Robots run along a lane's centre line (`point`). Neighbouring lanes may differ in height (a
    vertical wall between them): a robot that leaves its lane (`off_lane`) is counted by the
    evaluation. Every feature starts and ends on a cell edge (a riser where its box face stands).
    `ground`: the Ground, or the former height field (edges "ramp")."""

    def __init__(self, lanes: list[list[Feature]], lane_width: float = 4.0, horizontal_scale: float = 0.1,
                 border: float = 2.0, tail: float = 2.0, edges: str = "vertical"):
        if not lanes:
            raise ValueError("a layout needs at least one lane")
        if edges not in EDGES:
            raise ValueError(f"unknown edges '{edges}' (known: {', '.join(EDGES)})")
        self.lanes = [list(lane) for lane in lanes]
        self.lane_width, self.border, self.scale, self.edges = lane_width, border, horizontal_scale, edges
        self.lengths = [sum(f.length for f in lane) for lane in self.lanes]
        self.length = max(self.lengths) + tail
        s = horizontal_scale
        cells = lambda m, what: _cells(m, s, what)  # noqa: E731
        nx = cells(2 * border + self.length, "the layout's length")
        per_lane, b = cells(lane_width, "lane_width"), cells(border, "border")
        builder = GroundBuilder((nx, 2 * b + per_lane * len(self.lanes)), s)
        x = (np.arange(nx) + 0.5) * s - border  # cell centres, from the lanes' start
        for k, lane in enumerate(self.lanes):
            kind = np.full((nx, per_lane), FLAT, dtype=np.int8)
            part = TileParts(kind, np.repeat(self.profile(lane, x)[:, None], per_lane, 1), [],
                             np.full((nx, per_lane, 2), -1, dtype=np.int64))
            start, base = 0.0, 0.0
            for f in lane:
                if f.grade != 0.0:  # one tilted slab across the lane
                    i0, i1 = cells(border + start, "a slope's start"), cells(border + start + f.length, "a slope's end")
                    kind[i0:i1] = SLAB
                    part.cell_planes[i0:i1] = len(part.planes)
                    part.slabs.append((i0, i1, 0, per_lane, len(part.planes)))
                    part.planes.append((base - f.grade * (border + start), f.grade, 0.0))
                elif f.kind.startswith("stairs") or f.kind == "step":
                    cells(border + start, f"a {f.kind}'s start")  # its first riser stands on a cell edge
                start, base = start + f.length, base + f.rise
            builder.add(0, b + k * per_lane, part)
        self.ground: Ground | HeightMap = builder.build()
        if edges == "ramp":
            self.ground = ramp_map(self.ground)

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
        return self.ground.height(xy)

    def height_at(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return self.ground.height_at(x, y)


def _cells(metres: float, scale: float, what: str) -> int:
    """metres as a whole number of cells; ValueError naming `what` otherwise."""
    n = metres / scale
    if abs(n - round(n)) > 1e-6:
        raise ValueError(f"{what} ({metres:g} m) must fall on a cell edge ({scale:g} m cells)")
    return int(round(n))
