"""The ground with vertical edges: the physics' surface is the height queries' exactly, every riser and
wall is vertical, and each simulation's pool holds the ground within its robot's reach."""

import mujoco
import numpy as np
import pytest
import torch
from mujoco import batch as mjbatch

from mujica import robot
from mujica.sim import ResetState
from mujica.sim.cpu import BatchSimulator
from mujica.sim.scene import build_model, pool_reach, pool_table, robot_reach, scene_spec
from mujica.terrain import (FACET, FIELD, FLAT, ORDINARY_TERRAINS, SLAB, STEP_WIDTH, Feature, GroundBuilder, HeightMap, Layout,
                            TerrainConfig, TerrainGrid, TileParts, pit_depth, stairs_step_height)

# one row of every terrain type (and the pit), at the first, a middle and the last level
EVERY_TYPE = TerrainConfig(num_levels=3, border=2.0)
EVERY_ROW = [("move", t) for t in ORDINARY_TERRAINS] + [("climb", "pit")]
LEVELS = [1.0, 10.0, 20.0]
EDGE = 1e-4  # m: points this close to a cell edge are left out (a box face stands there)


@pytest.fixture(scope="module")
def every_type():
    return TerrainGrid(EVERY_TYPE, EVERY_ROW, levels=LEVELS)


def off_edges(xy: np.ndarray, scale: float) -> np.ndarray:
    frac = np.abs(xy / scale - np.round(xy / scale))
    return xy[(frac > EDGE / scale).all(1)]


def cast_down(model, xy: np.ndarray, top: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """Heights and geom ids hit by vertical rays from `top` at xy (n, 2), the robot far above."""
    b = mjbatch.Batch(model, 1, 1)
    b.reset()
    b.bind("qpos")[0, 2] = 100.0
    b.forward()
    dist, geom = b.ray(np.concatenate([xy, np.full((len(xy), 1), top)], 1), np.array([0.0, 0.0, -1.0]))
    assert (geom[0] >= 0).all()  # every ray hit the ground
    return top - dist[0], geom[0]


def test_every_terrain_is_built_from_its_kinds(every_type):
    """Stairs, discrete bumps and pits are flat cells (boxes), slope_down four slabs and a floor,
    slope_up a convex solid (its top flat), rough a height field with a flat spawn box."""
    g = every_type.ground
    centres = every_type.tile_origin(torch.arange(7).repeat_interleave(3), torch.arange(3).repeat(7))
    cells = ((centres.numpy() - g.origin_np) / g.scale).astype(int)
    offset = int(2.5 / g.scale)  # 2.5 m off the centre: beyond the spawn area
    kinds = g.kind[cells[:, 0] + offset, cells[:, 1]].reshape(7, 3)
    expected = {"stairs_up": FLAT, "stairs_down": FLAT, "slope_up": FACET, "slope_down": SLAB, "discrete": FLAT,
                "rough": FIELD, "pit": FLAT}
    for row, (_, kind) in enumerate(every_type.rows):
        assert (kinds[row] == expected[kind]).all(), kind
    assert np.isin(g.kind[cells[:, 0], cells[:, 1]], (FLAT, FACET)).all()  # every spawn area is flat (a pyramid top a facet)
    assert len(g.field_rects) == 3 and len(g.solids) == 3  # rough and slope_up at three levels
    assert np.abs(g.boxes.quat[~g.boxes.flat, 0]).min() < 1.0  # the slabs are turned


def test_rays_hit_exactly_where_the_queries_say(every_type):
    """The static scene's boxes, slabs and height fields against Ground.height, on every type."""
    g = every_type.ground
    model = build_model(g, pool=False)
    gen = np.random.default_rng(0)
    sx, sy = g.size
    xy = off_edges(np.stack([gen.uniform(0.5, sx - 0.5, 3000), gen.uniform(0.5, sy - 0.5, 3000)], 1), g.scale)
    physics, geom = cast_down(model, xy)
    queried = g.height(torch.tensor(xy, dtype=torch.float32)).double().numpy()
    assert np.abs(physics - queried).max() < 2e-5  # float32 queries at ~20 m
    kinds = set(model.geom_type[geom].tolist())
    assert kinds == {int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_HFIELD), int(mujoco.mjtGeom.mjGEOM_MESH)}
    assert np.ptp(queried) > 2.0  # deep pits, tall stairs: real relief was sampled


def test_risers_and_walls_are_vertical():
    """1 cm before a riser or a wall the lower surface, 1 cm after it the upper: in the queries, in
    rays, and for a sphere dropped 2 cm either side."""
    rise, wall = stairs_step_height(10), 0.35
    layout = Layout([[Feature("flat", 1.5), Feature("stairs_up", 3 * STEP_WIDTH, 10), Feature("flat", 1.0),
                      Feature("step", height=wall), Feature("flat", 2.0)]])
    riser = layout.border + 1.5  # the first riser, m along x
    cliff = riser + 3 * STEP_WIDTH + 1.0
    y = layout.point(0, 0.0)[1].item()
    xs = np.array([riser - 0.01, riser + 0.01, cliff - 0.01, cliff + 0.01])
    queried = layout.height(torch.tensor([[x, y] for x in xs], dtype=torch.float32)).numpy()
    top = 3 * rise
    assert queried == pytest.approx([0.0, rise, top, top + wall], abs=1e-6)
    model = build_model(layout.ground, pool=False)
    rays, _ = cast_down(model, np.stack([xs, np.full(4, y)], 1))
    assert rays == pytest.approx(queried, abs=1e-6)
    # a 1 cm sphere dropped 2 cm before and after each edge comes to rest on its own side
    spec = scene_spec(layout.ground, pool=False)
    for k, x in enumerate([riser - 0.02, riser + 0.02, cliff - 0.02, cliff + 0.02]):
        body = spec.worldbody.add_body(name=f"ball{k}", pos=[x, y + 0.5, 0.9])  # off the lane's centre: a box seam
        body.add_freejoint()
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.01], contype=2, conaffinity=1, mass=0.01)
    m = spec.compile()
    d = mujoco.MjData(m)
    d.qpos[2] = 100.0  # the robot out of the way
    mujoco.mj_step(m, d, 600)
    rest = np.array([d.body(f"ball{k}").xpos[2] - 0.01 for k in range(4)])
    assert rest == pytest.approx([0.0, rise, top, top + wall], abs=2e-3)


def test_a_slope_is_one_slab_and_exact():
    layout = Layout([[Feature("flat", 1.0), Feature("slope_up", 4.0, 10), Feature("flat", 1.0),
                      Feature("slope_down", 4.0, 10), Feature("flat", 1.0)]])
    slabs = ~layout.ground.boxes.flat
    assert slabs.sum() == 2
    xs = off_edges(np.linspace(2.1, 12.9, 500)[:, None].repeat(2, 1), 0.1)[:, 0]
    y = layout.point(0, 0.0)[1].item()
    xy = np.stack([xs, np.full(len(xs), y)], 1)
    rays, _ = cast_down(build_model(layout.ground, pool=False), xy)
    expected = Layout.profile(layout.lanes[0], xs - layout.border)
    assert rays == pytest.approx(expected, abs=1e-6)
    assert layout.height(torch.tensor(xy, dtype=torch.float32)).numpy() == pytest.approx(expected, abs=1e-5)


def test_height_field_cells_are_cut_as_mujoco_cuts_them():
    """A lone raised corner: along the quad's rising diagonal the surface is one plane, not bilinear."""
    b = GroundBuilder((1, 1), 1.0)
    corners = np.array([[0.0, 0.0], [0.0, 1.0]])
    b.add(0, 0, TileParts(np.full((1, 1), FIELD, np.int8), np.zeros((1, 1)), corners=corners))
    g = b.build()
    pts = np.array([[0.75, 0.25], [0.25, 0.75], [0.5, 0.5], [0.1, 0.05]])
    rays, _ = cast_down(build_model(g, pool=False), pts)
    assert g.height(torch.tensor(pts, dtype=torch.float32)).numpy() == pytest.approx(rays, abs=1e-6)
    assert rays == pytest.approx([0.25, 0.25, 0.5, 0.05], abs=1e-6)


def test_the_former_ground_is_kept_as_ramps():
    ramps = TerrainGrid(TerrainConfig(**{**EVERY_TYPE.to_dict(), "edges": "ramp"}), EVERY_ROW, levels=LEVELS)
    assert isinstance(ramps.ground, HeightMap)
    model = build_model(ramps.ground)
    assert model.nhfield > 0 and pool_table(ramps.ground) is None
    # a riser is a ramp there: half way across the riser's cell pair, half the rise
    lane = Layout([[Feature("flat", 1.0), Feature("stairs_up", STEP_WIDTH, 10), Feature("flat", 1.0)]], edges="ramp")
    riser = lane.border + 1.0
    y = lane.point(0, 0.0)[1].item()
    assert float(lane.height(torch.tensor([riser, y]))) == pytest.approx(stairs_step_height(10) / 2, abs=1e-6)
    with pytest.raises(ValueError, match="cell edge"):
        Layout([[Feature("flat", 1.05), Feature("step", height=0.2), Feature("flat", 1.0)]])


def test_old_configs_with_box_terrains_still_load():
    cfg = TerrainConfig.from_dict({"box_terrains": ["stairs_up"], "num_levels": 3})
    assert cfg.num_levels == 3 and cfg.edges == "ramp"  # a config from before edges existed trained on ramps
    assert TerrainConfig().edges == "vertical"


def pool_sim(grid: TerrainGrid, xy: torch.Tensor) -> BatchSimulator:
    """A pool scene of the grid with one robot far above each point (its pool placed there)."""
    n = len(xy)
    sim = BatchSimulator(build_model(grid.ground), n, num_threads=1, ground=grid.ground)
    base = torch.cat([xy, torch.full((n, 1), 60.0)], 1)
    sim.reset(torch.arange(n), ResetState(base, torch.tensor([[1.0, 0, 0, 0]]).expand(n, 4),
                                          torch.tensor([robot.DEFAULT_JOINT_POS]).expand(n, 16),
                                          torch.zeros(n, 16), torch.zeros(n, 3), torch.zeros(n, 3)))
    return sim


def test_each_pool_holds_the_ground_within_reach(every_type):
    """Rays anywhere within the pool's reach of each base land where the queries say: nothing the
    robot could touch is missing from its own simulation, and nothing is there that is not ground."""
    g = every_type.ground
    gen = np.random.default_rng(1)
    n, per = 48, 300
    sx, sy = g.size
    xy = torch.tensor(np.stack([gen.uniform(1.0, sx - 1.0, n), gen.uniform(1.0, sy - 1.0, n)], 1), dtype=torch.float32)
    sim = pool_sim(every_type, xy)
    reach = pool_reach()
    assert reach > robot_reach() > 0.5
    offsets = gen.uniform(-reach, reach, (n, per, 2))
    points = xy.numpy()[:, None, :] + offsets
    points = np.clip(points, 0.01, np.array([sx, sy]) - 0.01)
    frac = np.abs(points / g.scale - np.round(points / g.scale))
    dist, geom = sim.batch.ray(np.concatenate([points, np.full((n, per, 1), 50.0)], 2), np.array([0.0, 0.0, -1.0]))
    hit = 50.0 - dist
    queried = g.height(torch.tensor(points, dtype=torch.float32)).double().numpy()
    ok = (frac > EDGE / g.scale).all(-1)
    assert (geom >= 0).all()
    assert np.abs(hit - queried)[ok].max() < 2e-5
    assert (sim.model.geom_type[geom] == mujoco.mjtGeom.mjGEOM_PLANE).mean() > 0.2  # the floor plane carries much


def test_a_reset_onto_another_tile_brings_its_ground_first(every_type):
    """After a reset far away (another tile, another height) the ground under the robot is there at
    once, before the first step: its wheels rest on it, not in it."""
    pit_row = len(every_type.rows) - 1
    xy = every_type.tile_origin(torch.tensor([0, pit_row]), torch.tensor([2, 2]))
    sim = pool_sim(every_type, xy)
    xy = xy.flip(0)  # swapped: each robot lands where the other's pool was
    heights = every_type.height(xy)
    state = ResetState(torch.cat([xy, (heights + 0.42)[:, None]], 1), torch.tensor([[1.0, 0, 0, 0]]).expand(2, 4),
                       torch.tensor([robot.DEFAULT_JOINT_POS]).expand(2, 16), torch.zeros(2, 16),
                       torch.zeros(2, 3), torch.zeros(2, 3))
    sim.reset(torch.arange(2), state)
    wheels = sim.segment_pos[:, -4:]
    gap = wheels[..., 2] - every_type.height(wheels[..., :2]) - robot.WHEEL_RADIUS
    assert float(heights[1]) > 1.0 and float(heights[0]) < -pit_depth(20) + 0.01  # the tallest stairs, the deepest pit
    assert (gap.abs() < 0.02).all()
    assert not sim.contact[:, :-4].any()  # no body part inside ground that arrived late


def test_no_placement_ever_changes_what_a_robot_touches():
    """10,000 robot-steps of random actions on the full grid, policy steps of 4 substeps as in
    training, pools placed between them: starts dropped tumbling anywhere or standing on spawn areas,
    a quarter shoved at 4 m/s. Around every placement MuJoCo's collision pass runs on the state as it
    is, before and after: every segment's deepest contact must stay the same (a box that appeared
    inside or under a robot, or vanished from under it, would change it). Self-collision is off in
    this scene, so every contact is with the ground. (How deep contacts get is no test of the pool:
    a robot that lands at 4 m/s compresses MuJoCo's soft contacts by centimetres on a plane too.)"""
    from mujica.motor import Motor, MotorConfig, configure_actuators

    from mujica.skills import default_skills, grid_rows

    grid = TerrainGrid(TerrainConfig(), grid_rows(default_skills()))
    spec = scene_spec(grid.ground)
    for geom in spec.geoms:
        if geom.contype == 6:  # the robot's collision geoms: keep the ground's bit only
            geom.contype, geom.conaffinity = 2, 1
    for name in robot.SEGMENTS:
        spec.add_sensor(name=f"depth_{name}", type=mujoco.mjtSensor.mjSENS_CONTACT, objtype=mujoco.mjtObj.mjOBJ_BODY,
                        objname=name, intprm=[9, 1, 1])  # data found|dist (bits 0, 3), reduce mindist, one
    model = spec.compile()
    configure_actuators(model, MotorConfig())
    n, steps = 32, 320
    sim = BatchSimulator(model, n, num_threads=2, ground=grid.ground)
    adr = np.array([model.sensor_adr[model.sensor(f"depth_{s}").id] for s in robot.SEGMENTS])
    sensors = sim.batch.bind("sensordata")
    motor = Motor(MotorConfig(), n)
    gen = torch.Generator().manual_seed(0)
    sx, sy = grid.ground.size

    def restart(ids: torch.Tensor) -> None:
        """Dropped anywhere, clear of the ground within the robot's reach; or standing on a spawn area."""
        k = len(ids)
        dropped = torch.rand(k, generator=gen) < 0.5
        anywhere = torch.rand(k, 2, generator=gen) * torch.tensor([sx - 6.0, sy - 6.0]) + 3.0
        tile = grid.tile_origin(torch.randint(len(grid.rows), (k,), generator=gen),
                                torch.randint(len(grid.levels), (k,), generator=gen))
        xy = torch.where(dropped[:, None], anywhere, tile + 0.3 * (torch.rand(k, 2, generator=gen) - 0.5))
        quat = torch.where(dropped[:, None], torch.randn(k, 4, generator=gen), torch.tensor([1.0, 0, 0, 0]))
        quat = quat / quat.norm(dim=1, keepdim=True)
        around = xy[:, None, :] + 2 * robot_reach() * (torch.rand(k, 64, 2, generator=gen) - 0.5)
        z = torch.where(dropped, grid.height(around).amax(1) + robot_reach() + 0.5 * torch.rand(k, generator=gen),
                        grid.height(xy) + 0.42)
        joints = torch.tensor([robot.DEFAULT_JOINT_POS]).repeat(k, 1)
        lo, hi = torch.tensor(robot.LEG_JOINT_RANGES).unbind(1)
        joints[:, :12] = torch.where(dropped[:, None], lo + (hi - lo) * torch.rand(k, 12, generator=gen), joints[:, :12])
        shove = torch.zeros(k, 3)
        shove[:, 0] = torch.where(torch.rand(k, generator=gen) < 0.25, 4.0, 0.0)
        sim.reset(ids, ResetState(torch.cat([xy, z[:, None]], 1), quat, joints, torch.zeros(k, 16), shove,
                                  torch.zeros(k, 3)))

    def deepest() -> np.ndarray:
        sim.batch.forward()  # the collision pass at the state as it is
        return np.where(sensors[:, adr] > 0, sensors[:, adr + 1], 1.0)

    restart(torch.arange(n))
    placements, touching, worst = 0, 0, 0.0
    for step in range(steps):
        if step % 80 == 79:
            restart(torch.arange(n)[torch.rand(n, generator=gen) < 0.5])
        target = motor.targets(0.8 * torch.randn(n, 16, generator=gen))
        motor.write(sim, sim.motor_gain, torch.ones(n, dtype=torch.bool), sim.joint_pos)
        before = deepest()
        due = len(sim._pool.due(sim.base_pos[:, :2])[0])
        sim._place()  # what sim.step does first
        after = deepest()
        placements += due
        touching += int((after < 1.0).sum())
        worst = max(worst, float(np.abs(after - before).max()))
        sim.step(target, 4)
    assert placements > 200 and touching > 5_000  # robots crossed squares, and stood on the ground doing it
    assert worst < 1e-3, f"a placement changed a robot's contact by {worst:.4f} m"
