"""The ground as it was before vertical edges: one height field sampled at the cells' centres, so
every riser and wall is a ramp one cell wide (a 0.15 m wall a 56-degree ramp at 0.1 m). Kept as a
comparison switch (`TerrainConfig.edges = "ramp"`, `TaskConfig.edges`), to show what a policy
learned there does on real edges."""

from __future__ import annotations

import numpy as np
import torch


class HeightMap:
    """Heights on a regular grid of cell centres, queried bilinearly between them (MuJoCo cuts each
    quad of the height field into two triangles: the two differ only inside quads that hold an edge)."""

    def __init__(self, heights: np.ndarray, horizontal_scale: float, origin: tuple[float, float] = (0.0, 0.0)):
        self.heights = torch.from_numpy(np.ascontiguousarray(heights, dtype=np.float32))
        self.scale = float(horizontal_scale)
        self.origin = torch.tensor(origin, dtype=torch.float32)  # world (x, y) of cell (0, 0)'s centre

    def to(self, device: torch.device | str) -> "HeightMap":
        """Move the samples to `device` once (queries from there then copy nothing)."""
        self.heights, self.origin = self.heights.to(device), self.origin.to(device)
        return self

    @property
    def size(self) -> tuple[float, float]:
        """Extent (m) in x and y."""
        return self.heights.shape[0] * self.scale, self.heights.shape[1] * self.scale

    def surface_range(self) -> tuple[float, float]:
        return float(self.heights.min()), float(self.heights.max())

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
        shape, i = i.shape, i.reshape(-1)
        h = self.heights.to(x.device).view(-1)
        # index_select, not h[i]: 0.4 vs 3.0 ms per gather of the scan's 190,000 points on CPU
        h00, h10, h01, h11 = (torch.index_select(h, 0, k).view(shape) for k in (i, i + cols, i + 1, i + cols + 1))
        out = (h00 * (1 - fx) + h10 * fx) * (1 - fy) + (h01 * (1 - fx) + h11 * fx) * fy
        return out.to(dtype)
