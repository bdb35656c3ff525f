"""Ground height as a batched function of world (x, y).

Only flat ground for now; the terrain grid of stairs, slopes, discrete obstacles, rough ground and
pits answers the same `height(xy)` query.
"""

from __future__ import annotations

import torch


class FlatGround:
    """The MJCF's ground plane at z = 0."""

    def height(self, xy: torch.Tensor) -> torch.Tensor:
        """Ground height (...,) under points xy (..., 2)."""
        return torch.zeros(xy.shape[:-1], dtype=xy.dtype, device=xy.device)
