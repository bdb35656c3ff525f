"""Each simulation's ground near its robot: the floor plane's height and the boxes of its pool.

The ground's pool table (mujica/terrain/ground.py `PoolTable`) lists, for every `stride` square a
base can be in, the boxes reaching within `reach` of it and the lowest surface there. A robot's
pool is its square's entry: when its base crosses into another square, the boxes that come in lie
outside the region of the square it left, at least `reach` from where its base was, so geometry
always arrives before any part of the robot can. The backends write the placement into their
per-simulation fields (mujica/sim/cpu.py, warp.py); this module only chooses, on their device.
"""

from __future__ import annotations

import torch

from mujica.terrain import Boxes, PoolTable

PARKED_DEPTH = 50.0  # m below the floor plane: an unused slot, inside the plane's solid
PARKED_SPACING = 3.0  # m between unused slots along x: MuJoCo's broadphase pairs bodies whose bounds overlap


class TerrainPool:
    def __init__(self, table: PoolTable, boxes: Boxes, num_envs: int, device: torch.device | str,
                 dtype: torch.dtype = torch.float64, parked_half: float = 1e-3):
        self.table = table
        self.device = torch.device(device)
        on = dict(device=self.device)
        self.floor = torch.tensor(table.floor, dtype=dtype, **on)
        self.ids = torch.from_numpy(table.ids).to(self.device)  # int32: a long copy of the grid's is 50 MB
        self.origin = torch.tensor(table.origin, dtype=dtype, **on)
        self.shape = torch.tensor(table.floor.shape, dtype=torch.long, **on)
        # box i + 1 of the tables is box i of the ground; row 0 a parked slot
        parked = lambda value, n: torch.full((1, n), value, dtype=dtype, **on)  # noqa: E731
        self.centre = torch.cat([parked(0.0, 3), torch.tensor(boxes.centre, dtype=dtype, **on)])
        self.quat = torch.cat([torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=dtype, **on),
                               torch.tensor(boxes.quat, dtype=dtype, **on)])
        self.half = torch.cat([parked(parked_half, 3), torch.tensor(boxes.half, dtype=dtype, **on)])
        self.window = torch.full((num_envs, 2), -1, dtype=torch.long, **on)  # -1: not placed yet
        self.spread = torch.zeros(table.slots, 3, dtype=dtype, **on)
        self.spread[:, 0] = PARKED_SPACING * torch.arange(1, table.slots + 1, dtype=dtype, **on)

    @property
    def slots(self) -> int:
        return self.table.slots

    def windows(self, base_xy: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """(n, 2) the square of each base of `rows` (None: all; clamped to the table; a non-finite
        base keeps its square)."""
        old = self.window if rows is None else self.window[rows]
        w = torch.floor((base_xy.to(self.origin.dtype) - self.origin) / self.table.stride)
        w = torch.minimum(torch.clamp(torch.nan_to_num(w, nan=-1.0, posinf=-1.0, neginf=-1.0), min=0),
                          (self.shape - 1).to(w.dtype)).long()
        finite = torch.isfinite(base_xy).all(1, keepdim=True)
        return torch.where(finite | (old < 0), w, old)

    def due(self, base_xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(rows, their squares): the simulations whose square changed since their last placement."""
        w = self.windows(base_xy)
        rows = (w != self.window).any(1).nonzero().flatten()
        return rows, w[rows]

    def placement(self, rows: torch.Tensor, windows: torch.Tensor) -> dict:
        """Poses and sizes for simulations `rows` in squares `windows` (n, 2); records the squares.
        floor (n, 3) the floor plane's position; pos (n, slots, 3), quat (n, slots, 4), half
        (n, slots, 3) of every slot (unused ones parked, tiny, spread out below the floor) and used
        (n, slots) which hold a box."""
        self.window[rows] = windows
        a, b = windows.unbind(1)
        ids = self.ids[a, b].long() + 1  # (n, slots), 0 where no box
        floor = self.floor[a, b]
        centre = self.origin + (windows.to(self.origin.dtype) + 0.5) * self.table.stride
        pos = self.centre[ids]
        below = torch.cat([centre, (floor - PARKED_DEPTH)[:, None]], 1)[:, None, :] + self.spread
        pos = torch.where((ids == 0)[..., None], below, pos)
        return {"floor": torch.cat([centre, floor[:, None]], 1), "pos": pos, "quat": self.quat[ids], "half": self.half[ids],
                "used": ids > 0}

    def state_dict(self) -> dict:
        return {"window": self.window.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.window = state["window"].to(self.device).clone()
