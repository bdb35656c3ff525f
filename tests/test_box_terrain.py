"""Terrain geometry by type (issue 12, TerrainConfig.box_terrains): stairs, pits, bumps and the border
as boxes, slopes and rough ground as height fields; MuJoCo's surface is the height map's
(`HeightMap.height`)."""

import importlib.util

import mujoco
import numpy as np
import pytest
import torch
from mujoco import batch as mjbatch

from mujica import robot
from mujica.env import EnvConfig, MujicaEnv
from mujica.sim.scene import BOX_MAX_CELLS, build_model, terrain_boxes
from mujica.terrain import BOXABLE_TERRAINS, ORDINARY_TERRAINS, HeightMap, TerrainConfig, TerrainGrid

# one row of every terrain type, at the first, a middle and the last level
EVERY_TYPE = TerrainConfig(move_rows=(1,) * 6, recover_rows=(0,) * 6, climb_rows=1, num_levels=3,
                           box_terrains=BOXABLE_TERRAINS)
LEVELS = [1.0, 10.0, 20.0]
EDGE = 1e-4  # m: rays this close to a cell edge are left out (a box's side; float32 queries at 100 m: 1e-5 m)


@pytest.fixture(scope="module")
def every_type():
    grid = TerrainGrid(EVERY_TYPE, levels=LEVELS)
    return grid, build_model(grid.map)


def one_tile(kind: str, level: float) -> TerrainGrid:
    rows = tuple(int(k == kind) for k in ORDINARY_TERRAINS)
    cfg = TerrainConfig(move_rows=rows, recover_rows=(0,) * 6, climb_rows=int(kind == "pit"), num_levels=1, border=0.0,
                        box_terrains=BOXABLE_TERRAINS)
    return TerrainGrid(cfg, levels=[level])


def cast_down(model, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Heights and geom types hit by vertical rays from 5 m down at xy (n, 2), robot out of the way."""
    b = mjbatch.Batch(model, 1, 1)
    b.reset()
    b.bind("qpos")[0, 2] = 100.0  # above the rays' start
    b.forward()
    pnt = np.concatenate([xy, np.full((len(xy), 1), 5.0)], 1)
    dist, geom = b.ray(pnt, np.array([0.0, 0.0, -1.0]))
    assert (geom[0] >= 0).all()  # every ray hit the ground
    return 5.0 - dist[0], model.geom_type[geom[0]]


def test_a_stair_ring_is_a_few_boxes():
    """Per tile: a pyramid one nested box per step, a stepped pit four per ring (a ring has a hole),
    a pit five, the 30 bumps about as many; slopes and rough ground none."""
    expected = {"stairs_up": 11, "stairs_down": 41, "pit": 5, "discrete": 45}
    for kind in ORDINARY_TERRAINS + ("pit",):
        for level in LEVELS:
            grid = one_tile(kind, level)
            if kind not in BOXABLE_TERRAINS:
                assert grid.map.boxed is None
                continue
            count = len(terrain_boxes(grid.map.heights.numpy(), grid.map.boxed.numpy()))
            assert count <= expected[kind], (kind, level, count)


@pytest.mark.parametrize("boxes", [BOXABLE_TERRAINS, ("stairs_down",)])
def test_boxes_rebuild_the_boxed_cells_exactly(boxes):
    cfg = TerrainConfig(move_rows=(1,) * 6, recover_rows=(0,) * 6, climb_rows=1, num_levels=2, box_terrains=boxes)
    grid = TerrainGrid(cfg)
    heights, boxed = grid.map.heights.numpy().astype(np.float64), grid.map.boxed.numpy()
    top = np.full(heights.shape, -np.inf)
    same = np.zeros(heights.shape, dtype=int)  # boxes whose top is the cell's own height
    for i0, i1, j0, j1, h in terrain_boxes(grid.map.heights.numpy(), boxed):
        assert 0 < i1 - i0 <= BOX_MAX_CELLS and 0 < j1 - j0 <= BOX_MAX_CELLS
        cells = np.s_[i0:i1, j0:j1]
        assert boxed[cells].all() and (heights[cells] >= h).all()  # hidden under higher cells at most
        top[cells] = np.maximum(top[cells], h)
        same[cells] += heights[cells] == h
    assert np.array_equal(top[boxed], heights[boxed]) and np.isinf(top[~boxed]).all()
    assert (same[boxed] == 1).all()  # no two boxes share a top face: no doubled contacts


def test_tiles_are_boxes_or_height_fields_by_type(every_type):
    """A ray into a tile's interior hits a box on stairs, bumps, pits and the border, a height field
    on slopes and rough ground."""
    grid, model = every_type
    gen = np.random.default_rng(1)
    for row, (_, kind) in enumerate(grid.rows):
        centre = grid.tile_origin(torch.tensor([row] * 3), torch.arange(3)).numpy()
        xy = (centre[:, None, :] + gen.uniform(-3.8, 3.8, (3, 50, 2))).reshape(-1, 2)
        _, types = cast_down(model, xy)
        want = mujoco.mjtGeom.mjGEOM_BOX if kind in BOXABLE_TERRAINS else mujoco.mjtGeom.mjGEOM_HFIELD
        assert (types == want).all(), kind
    _, types = cast_down(model, np.array([[1.0, 1.0], [grid.map.size[0] - 1.0, 50.0]]))  # the border
    assert (types == mujoco.mjtGeom.mjGEOM_BOX).all()
    plane = build_model(None).geom("ground")  # every terrain geom collides as the MJCF's ground plane does
    terrain = model.geom_bodyid == 0
    assert (model.geom_contype[terrain] == plane.contype).all()
    assert (model.geom_conaffinity[terrain] == plane.conaffinity).all()
    assert (model.geom_friction[terrain] == plane.friction).all()


def test_rays_hit_the_height_map_on_every_terrain(every_type):
    """Vertical rays against `HeightMap.height` on every type at levels 1, 10 and 20. Boxes: exact.
    Height fields: MuJoCo splits each quad between four samples into two triangles, the map is
    bilinear in it; the two differ by at most a quarter of the quad's twist
    |h00 - h10 - h01 + h11| (zero on a plane), which is the tolerance, point by point."""
    grid, model = every_type
    gen = np.random.default_rng(0)
    sx, sy = grid.map.size
    xy = np.stack([gen.uniform(0.2, sx - 0.2, 12000), gen.uniform(0.2, sy - 0.2, 12000)], 1)
    scale = grid.cfg.horizontal_scale
    frac = xy / scale - np.floor(xy / scale)  # position within the cell
    xy = xy[(np.abs(frac - 0.5) < 0.5 - EDGE / scale).all(1)]
    hit, _ = cast_down(model, xy)
    queried = grid.height(torch.tensor(xy, dtype=torch.float32)).double().numpy()
    err = np.abs(hit - queried)

    heights, boxed = grid.map.heights.numpy().astype(np.float64), grid.map.boxed.numpy()
    q = np.floor(xy / scale - 0.5).astype(int)  # the quad of cell centres around each point
    corners = [(q[:, 0] + a, q[:, 1] + b) for a in (0, 1) for b in (0, 1)]
    in_boxes = np.all([boxed[c] for c in corners], 0)
    h00, h01, h10, h11 = (heights[c] for c in corners)
    twist = np.abs(h00 - h10 - h01 + h11)
    assert in_boxes.sum() > 5000 and (~in_boxes).sum() > 3000
    assert err[in_boxes].max() < 1e-5  # float32 map heights, float64 boxes
    assert (err[~in_boxes] <= twist[~in_boxes] / 4 + 1e-5).all()
    assert np.median(err[~in_boxes]) < 1e-4
    assert np.ptp(queried) > 2.0  # the sample saw real relief: level-20 stairs and pits


def test_boxed_riser_stops_a_wheel():
    """The riser of tests/test_scene.py built from boxes (a vertical face where the height field has
    a 0.1 m ramp between samples) stops the wheel too."""
    from test_scene import SCALE, drive_into, step_map

    hfield = step_map(0.0)
    boxes = HeightMap(hfield.heights.numpy(), SCALE, origin=(SCALE / 2, SCALE / 2),
                      boxed=np.ones(hfield.heights.shape, dtype=bool))
    assert build_model(boxes).nhfield == 0
    assert drive_into(boxes) < 4.9


def test_contact_sensors_fire_on_boxes():
    """Robots standing on box stairs: the wheels' contact sensors (per segment, on any geom) fire."""
    terrain = TerrainConfig(move_rows=(1, 1, 0, 0, 0, 0), recover_rows=(0,) * 6, climb_rows=0, num_levels=2,
                            box_terrains=BOXABLE_TERRAINS)
    env = MujicaEnv(EnvConfig(num_envs=4, num_threads=1, ground="grid", terrain=terrain).override("obs.noise=False"))
    for _ in range(25):
        env.step(torch.zeros(4, 16))
    wheels = list(robot.SEGMENT_GROUPS["wheel"])
    assert env.sim.model.nhfield == 0 and bool(env.contact[:, wheels].all())
    assert bool((env.sim.contact_force[:, wheels] > 10.0).all())  # N: they carry the robot


# --- MuJoCo Warp against the CPU backend on box stairs (Warp's CPU device) ----------------------------
def _backends(model, n):
    from mujica.sim.cpu import BatchSimulator
    from mujica.sim.warp import WarpSimulator

    return BatchSimulator(model, n, num_threads=1), WarpSimulator(model, n, device="cpu")


@pytest.mark.skipif(importlib.util.find_spec("mujoco_warp") is None, reason="needs the gpu extra (mujoco_warp)")
def test_warp_drop_on_box_stairs_agrees():
    """Robots dropped 5 cm onto level-10 box stairs, motors holding the default pose, wheels braked:
    on the platform (it stands), across the platform's side riser, and facing up the stairs with its
    wheels on two treads (both tip over and down the steps), 200 substeps on both
    backends. Cylinder-box contacts come from different colliders (MuJoCo's and MuJoCo Warp's
    GJK/EPA), so the paths part slowly: measured worst 3.4 mm, 0.008 in the quaternion, 4 of 54
    contact flags for one step. A robot landing with a tyre's edge on a tread's edge parts faster
    (3-9 cm within 0.5 s: the contact sets differ), so none lands so here."""
    from mujica.motor import Motor, MotorConfig, configure_actuators
    from mujica.sim import ResetState

    cfg = TerrainConfig(tile_size=4.0, num_levels=1, move_rows=(1, 0, 0, 0, 0, 0), recover_rows=(0,) * 6,
                        climb_rows=0, border=1.0, box_terrains=("stairs_up",))
    grid = TerrainGrid(cfg, levels=[10.0])
    model = build_model(grid.map)
    configure_actuators(model, MotorConfig())  # as MujicaEnv does
    assert model.nhfield == 0
    xy = grid.tile_origin(torch.tensor([0]), torch.tensor([0]))[0] + torch.tensor([[0.0, 0.0], [0.0, 1.0], [-1.3, 0.0]])
    n = len(xy)
    foot = torch.stack(torch.meshgrid(torch.linspace(-0.3, 0.3, 5), torch.linspace(-0.2, 0.2, 5), indexing="ij"), -1)
    z = grid.height(xy[:, None, :] + foot.reshape(-1, 2)).amax(1) + 0.42 + 0.05
    state = ResetState(base_pos=torch.cat([xy, z[:, None]], 1), base_quat=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                       joint_pos=torch.tensor([robot.DEFAULT_JOINT_POS]).repeat(n, 1), joint_vel=torch.zeros(n, 16),
                       base_lin_vel=torch.zeros(n, 3), base_ang_vel=torch.zeros(n, 3))
    cpu, gpu = _backends(model, n)
    ctrl = Motor(MotorConfig(), n).targets(torch.zeros(n, 16))  # the default pose, wheels braked
    worst = {"base_pos": 0.0, "base_quat": 0.0, "contact_mismatch": 0.0}
    for sim in (cpu, gpu):
        sim.reset(torch.arange(n), state)
    wheels = list(robot.SEGMENT_GROUPS["wheel"])
    landed = torch.zeros(2, n, dtype=torch.bool)
    for _ in range(200):
        for k, sim in enumerate((cpu, gpu)):
            sim.step(ctrl)
            landed[k] |= sim.contact[:, wheels].all(1)
        worst["base_pos"] = max(worst["base_pos"], float((cpu.base_pos - gpu.base_pos).abs().max()))
        worst["base_quat"] = max(worst["base_quat"], float((cpu.base_quat - gpu.base_quat).abs().max()))
        worst["contact_mismatch"] = max(worst["contact_mismatch"], float((cpu.contact != gpu.contact).float().mean()))
    print("box stairs, worst over 200 substeps:", worst)
    assert bool(landed.all())  # every robot stood on all four wheels at some point, on both
    assert bool(cpu.contact[0, wheels].all()) and bool(gpu.contact[0, wheels].all())  # and the first still does
    assert not bool(gpu.take_failed().any()) and not bool(cpu.take_failed().any())
    assert worst["base_pos"] < 0.01 and worst["base_quat"] < 0.03 and worst["contact_mismatch"] < 0.15
