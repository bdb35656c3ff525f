"""Terrain geometry against the paper's level formulas, and batched height queries."""

import numpy as np
import pytest
import torch

from mujica import terrain as T
from mujica.config import ConfigError


@pytest.fixture
def cfg():
    return T.TerrainConfig()


def rng():
    return np.random.default_rng(0)


def centre_line(heights):
    """Heights along x through the tile centre."""
    return heights[:, heights.shape[1] // 2]


@pytest.mark.parametrize("level", [1, 10, 20])
@pytest.mark.parametrize("kind", ["stairs_up", "stairs_down"])
def test_stairs(cfg, kind, level):
    h = T.tile_heights(kind, level, cfg, rng())
    profile = centre_line(h)
    rises = np.diff(profile)
    rises = rises[np.abs(rises) > 1e-6]
    assert np.allclose(np.abs(rises), T.stairs_step_height(level), atol=1e-5)  # every riser the same
    # every tread 0.3 m (6 cells) wide, away from the spawn platform
    edges = np.flatnonzero(np.abs(np.diff(profile)) > 1e-6)
    treads = np.diff(edges) * cfg.horizontal_scale
    assert np.allclose(treads[treads < 1.0], T.STEP_WIDTH, atol=1e-6)
    centre = h[h.shape[0] // 2, h.shape[1] // 2]
    assert (centre > 0) if kind == "stairs_up" else (centre < 0)
    assert h[0, 0] == pytest.approx(0.0, abs=1e-6)  # tiles meet at z = 0


@pytest.mark.parametrize("level", [1, 20])
def test_slopes(cfg, level):
    for kind, sign in (("slope_up", 1), ("slope_down", -1)):
        profile = centre_line(T.tile_heights(kind, level, cfg, rng()))
        outside = int((cfg.tile_size - cfg.spawn_size) / 2 / cfg.horizontal_scale)  # cells before the spawn area
        grade = np.abs(np.diff(profile[:outside])) / cfg.horizontal_scale
        assert np.allclose(grade, T.slope_grade(level), atol=1e-4)
        assert sign * profile[len(profile) // 2] > 0
    assert T.slope_grade(20) == pytest.approx(0.5)  # 50 %


def test_discrete_bumps(cfg):
    for level in (1, 20):
        h = T.tile_heights("discrete", level, cfg, rng())
        values = np.unique(h)
        assert len(values) == 2 and values[0] == 0.0 and values[1] == pytest.approx(T.bump_height(level))
        assert (h > 0).mean() > 0.2  # 30 bumps of 1-2 m cover a good part of a 64 m^2 tile
    assert T.bump_height(20) == pytest.approx(0.22)


def test_rough_scales_with_level(cfg):
    low = T.tile_heights("rough", 1, cfg, rng())
    high = T.tile_heights("rough", 20, cfg, rng())
    assert low.max() <= 0.04 + 1e-6 and high.max() <= 0.12 + 1e-6
    assert high.max() > 0.11 and low.std() < high.std()


@pytest.mark.parametrize("level", [1, 10, 20])
def test_pit(cfg, level):
    h = T.tile_heights("pit", level, cfg, rng())
    deep = h < -1e-6
    assert np.allclose(h[deep], -T.pit_depth(level))
    xs, ys = np.nonzero(deep)
    assert (xs.max() - xs.min() + 1) * cfg.horizontal_scale == pytest.approx(2.0)
    assert (ys.max() - ys.min() + 1) * cfg.horizontal_scale == pytest.approx(4.0)
    assert deep[h.shape[0] // 2, h.shape[1] // 2]  # a robot spawned at the centre is inside
    assert T.pit_depth(20) == pytest.approx(1.05)


def test_spawn_area_flat(cfg):
    n = int(cfg.tile_size / cfg.horizontal_scale)
    half = int(cfg.spawn_size / 2 / cfg.horizontal_scale)
    for kind in T.ORDINARY_TERRAINS:
        h = T.tile_heights(kind, 15, cfg, rng())
        spawn = h[n // 2 - half + 1 : n // 2 + half - 1, n // 2 - half + 1 : n // 2 + half - 1]
        assert np.ptp(spawn) == pytest.approx(0.0, abs=1e-6), kind


def test_row_layout_and_validation():
    from mujica.skills import default_skills, grid_rows
    from mujica.skills.move import MoveConfig

    layout = grid_rows(default_skills())
    assert len(layout) == 33
    assert sum(skill == "climb" for skill, _ in layout) == 9
    assert all(t == "pit" for s, t in layout if s == "climb")
    assert [s for s, _ in layout] == ["move"] * 16 + ["recover"] * 8 + ["climb"] * 9  # the grid's blocks
    with pytest.raises(ConfigError, match="MoveConfig.rows"):
        MoveConfig(rows=(1, 2))
    with pytest.raises(ConfigError, match="no rows"):
        T.TerrainGrid(T.TerrainConfig(num_levels=1), [])


def test_eval_levels_double_the_gaps():
    assert T.eval_levels() == [2, 4, 6, 8, 10, 12, 14, 16, 18, 20]


def test_height_queries_batched():
    heights = np.arange(12, dtype=np.float32).reshape(3, 4)
    hm = T.HeightMap(heights, horizontal_scale=0.5, origin=(1.0, 2.0))
    xy = torch.tensor([[[1.0, 2.0], [1.5, 2.0], [1.25, 2.25]], [[2.0, 3.5], [-5.0, 2.0], [9.0, 9.0]]])
    got = hm.height(xy)
    assert got.shape == (2, 3)
    assert got[0].tolist() == pytest.approx([0.0, 4.0, 2.5])  # cell centres, then bilinear
    assert got[1].tolist() == pytest.approx([11.0, 0.0, 11.0])  # off the map: the edge


def small_grid_cfg():
    return T.TerrainConfig(num_levels=3)


SMALL_ROWS = [("move", "stairs_up"), ("move", "rough"), ("climb", "pit")]


def test_grid_places_tiles_where_tile_origin_says():
    grid = T.TerrainGrid(small_grid_cfg(), SMALL_ROWS)
    assert [k for _, k in grid.rows] == ["stairs_up", "rough", "pit"]
    centres = grid.tile_origin(torch.tensor([0, 0, 2, 2]), torch.tensor([0, 2, 0, 2]))
    h = grid.height(centres)
    assert float(h[0]) == pytest.approx(T.tile_heights("stairs_up", 1, grid.cfg, rng()).max())  # platform top
    assert float(h[1]) > float(h[0])  # level 3 stairs stand taller
    assert float(h[2]) == pytest.approx(-T.pit_depth(1)) and float(h[3]) == pytest.approx(-T.pit_depth(3))
    corner = torch.tensor([[0.5, 0.5]])
    assert float(grid.height(corner)) == 0.0  # the border is flat


def test_full_grid_is_the_papers_33_by_20(cfg):
    from mujica.skills import default_skills, grid_rows

    grid = T.TerrainGrid(cfg, grid_rows(default_skills()))
    assert len(grid.rows) == 33 and len(grid.levels) == 20
    assert grid.ground.size == pytest.approx((20 * 8 + 8, 33 * 8 + 8))


def test_preview_writes_png(tmp_path):
    from mujica import cli

    out = tmp_path / "terrain.png"
    cli.main(["terrain", "preview", "--out", str(out), "--set", "terrain.num_levels=3", "--set", "skills.climb.rows=1",
              "--set", "skills.move.rows=(1, 0, 0, 0, 0, 1)", "--set", "skills.recover.rows=(0, 0, 0, 0, 0, 0)"])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000


def test_evaluation_grid_uses_the_doubled_levels():
    grid = T.TerrainGrid(small_grid_cfg(), SMALL_ROWS, levels=T.eval_levels(3))
    assert grid.levels == [2, 4, 6]
    pit_row = len(grid.rows) - 1
    centres = grid.tile_origin(torch.tensor([pit_row] * 3), torch.arange(3))
    assert grid.height(centres).tolist() == pytest.approx([-T.pit_depth(l) for l in (2, 4, 6)])


def test_the_training_stairs_can_start_lower_while_the_evaluations_stay():
    """`stairs_first_rise` moves the grid's level-0 riser (a wheel can roll up 0.02 m, not 0.05) and
    keeps the top level's; the evaluation's stairs do not read it."""
    from mujica.terrain import STAIRS_LAST_RISE, Feature, NUM_TRAIN_LEVELS, TerrainConfig, tile_heights

    def riser(level: float, cfg: TerrainConfig) -> float:
        h = tile_heights("stairs_up", level, cfg, np.random.default_rng(0))
        steps = np.unique(np.round(h, 6))
        return float(np.diff(steps).max())

    low = TerrainConfig(stairs_first_rise=0.02)
    assert riser(0, TerrainConfig()) == pytest.approx(0.05, abs=1e-6)
    assert riser(0, low) == pytest.approx(0.02, abs=1e-6)
    assert riser(10, low) == pytest.approx(0.02 + (STAIRS_LAST_RISE - 0.02) / 2, abs=1e-6)
    assert riser(NUM_TRAIN_LEVELS, low) == pytest.approx(riser(NUM_TRAIN_LEVELS, TerrainConfig()), abs=1e-6)
    assert Feature("stairs_up", 0.9, level=0).rise == pytest.approx(3 * 0.05)  # 3 treads of the evaluation's 0.05
    with pytest.raises(ConfigError, match="stairs_first_rise"):
        TerrainConfig(stairs_first_rise=0.3)
