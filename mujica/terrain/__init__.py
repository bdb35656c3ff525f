"""Terrain: the ground's one description (ground.py), the training grid and its level formulas
(grid.py), the evaluation's explicit layouts (layout.py) and the former height-field ground, kept as
a comparison switch (heightmap.py). Everything here is numpy and torch: mujica/sim/scene.py turns
the description into MuJoCo geoms."""

from mujica.terrain.ground import (  # noqa: F401
    BOX_DEPTH, FACET, FIELD, FLAT, HIDDEN, SLAB, SLAB_THICKNESS, SOLID_SKIRT, Boxes, FlatGround, Ground, GroundBuilder, PoolTable,
    TileParts, cover,
)
from mujica.terrain.grid import (  # noqa: F401
    EDGES, NUM_BUMPS, NUM_TRAIN_LEVELS, ORDINARY_TERRAINS, PIT_SIZE, STAIRS_FIRST_RISE, STAIRS_LAST_RISE, STEP_WIDTH,
    TerrainConfig, TerrainGrid, bump_height, eval_levels, pit_depth, ramp_map, rough_amplitude, slope_grade,
    stairs_step_height, tile, tile_heights,
)
from mujica.terrain.heightmap import HeightMap  # noqa: F401
from mujica.terrain.layout import FEATURE_KINDS, Feature, Layout  # noqa: F401
