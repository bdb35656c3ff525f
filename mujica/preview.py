"""`mujica terrain preview`: the grid as a height colour map with tile labels, and a profile of each
terrain type at a few levels."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # files only; no display needed
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from mujica import terrain as T  # noqa: E402


def terrain_preview(cfg: T.TerrainConfig, rows: list[tuple[str, str]], out: str,
                    levels: tuple[int, ...] = (1, 10, 20)) -> str:
    grid = T.TerrainGrid(cfg, rows)
    sx, sy = grid.ground.size
    at = lambda size: torch.arange(0.1, size, 0.2)  # noqa: E731 - plotted at 0.2 m: the picture, not every cell
    heights = grid.height_at(at(sx)[:, None], at(sy)[None, :]).numpy()
    fig = plt.figure(figsize=(16, 11))
    ax = fig.add_axes([0.05, 0.06, 0.5, 0.9])
    image = ax.imshow(heights.T, origin="lower", extent=(0, sx, 0, sy), cmap="terrain", aspect="equal")
    fig.colorbar(image, ax=ax, fraction=0.03, label="height (m)")
    ax.set_xticks([cfg.border + (c + 0.5) * cfg.tile_size for c in range(len(grid.levels))])
    ax.set_xticklabels([f"{int(l)}" for l in grid.levels], fontsize=7)
    ax.set_yticks([cfg.border + (r + 0.5) * cfg.tile_size for r in range(len(grid.rows))])
    ax.set_yticklabels([f"{s}: {t}" for s, t in grid.rows], fontsize=6)
    ax.set_xlabel("curriculum level")
    ax.set_title(f"terrain grid: {len(grid.rows)} rows x {len(grid.levels)} levels, {cfg.tile_size:g} m tiles")

    kinds = T.ORDINARY_TERRAINS + ("pit",)
    rng = np.random.default_rng(cfg.seed)
    n = int(round(cfg.tile_size / cfg.horizontal_scale))
    x = (np.arange(n) + 0.5) * cfg.horizontal_scale - cfg.tile_size / 2
    for i, kind in enumerate(kinds):
        pax = fig.add_axes([0.62, 0.06 + (len(kinds) - 1 - i) * 0.13, 0.35, 0.1])
        for level in levels:
            pax.plot(x, T.tile_heights(kind, level, cfg, rng)[:, n // 2], label=f"level {level}", lw=1)
        pax.set_ylabel(kind, fontsize=8)
        pax.tick_params(labelsize=7)
        if i == 0:
            pax.legend(fontsize=7, ncol=len(levels), loc="upper right")
            pax.set_title("profiles through the tile centre (m)")
    pax.set_xlabel("x from the tile centre (m)")
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
