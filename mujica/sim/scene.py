"""The physics scene: the Go2-W MJCF, on its ground plane or on a terrain (mujica/terrain).

The MJCF alone loads in any MuJoCo tool; a scene adds the ground in place of its plane, with the
plane's collision bits and friction:
- pool (the batched simulators, training and evaluation): each simulation holds only the geometry
  near its own robot. A floor plane and `slots` boxes, each on a mocap body, are placed every
  policy step from the ground's pool table (mujica/sim/pool.py); the height fields are static.
  Why mocap bodies: their pose is simulation state on both backends (mujoco.batch's per-simulation
  mocap_pos / mocap_quat, MuJoCo Warp's per-world Data), and the bounding volumes follow the pose;
  the boxes' sizes are per-simulation model fields on both (geom_size, geom_aabb, geom_rbound, and
  mujoco.batch's bvh_aabb). Every static geom costs every simulation every step, so the ~14,000
  boxes of the grid stay out of the model.
- static (one robot: the deploy emulator, sim-to-sim, videos): every box as a world geom, coloured
  by its height so that edges show.
Either way the height fields (rough ground) and the convex solids (slope_up's pyramids, meshes) are
static world geoms.
- the former ground (`HeightMap`, edges "ramp"): height-field chunks over the whole map.
Both sit exactly where the ground's height queries put the surface (tests/test_ground.py casts rays).
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np

from mujica import robot
from mujica.sim.base import MAX_BASE_SPEED
from mujica.terrain import Ground, HeightMap, PoolTable

HFIELD_BASE_DEPTH = 1.0  # m of solid below the lowest point: keeps deep pits closed underneath
HFIELD_CHUNK = 160  # quads per side of one hfield geom of the former ground (16 m at 0.1 m): see _add_ramp_map
POOL_STRIDE = 0.5  # m: a pool is chosen anew when the base crosses into another square of this side
PLACE_SUBSTEPS = 4  # physics substeps between two placements at most (a policy step)
FLOOR = "terrain_floor"
POOL = "terrain_pool_"
PARKED_HALF = 1e-3  # m: an unused slot is this small, below the floor plane


@functools.cache
def robot_reach() -> float:
    """m: no collision geom of the robot ever gets farther than this from the base's origin (each
    body's offsets along its chain, its geom's offset and bounding sphere: any posture)."""
    m = mujoco.MjModel.from_xml_path(robot.model_path())
    base = m.body("base").id
    bound = np.zeros(m.nbody)
    for b in range(1, m.nbody):
        parent = m.body_parentid[b]
        bound[b] = 0.0 if b == base else bound[parent] + np.linalg.norm(m.body_pos[b])
    geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] != 0 and (m.geom_contype[g] or m.geom_conaffinity[g])]
    return float(max(bound[m.geom_bodyid[g]] + np.linalg.norm(m.geom_pos[g]) + m.geom_rbound[g] for g in geoms))


def pool_reach() -> float:
    """m around the base's square that a pool must cover: the robot's reach, and how far the fastest
    base that is not a divergence (sim.base.MAX_BASE_SPEED) travels between two placements."""
    timestep = mujoco.MjModel.from_xml_path(robot.model_path()).opt.timestep
    return robot_reach() + MAX_BASE_SPEED * timestep * PLACE_SUBSTEPS


def pool_table(terrain) -> PoolTable | None:
    """The pool table a pool scene of `terrain` was built for (None: no pool)."""
    if isinstance(terrain, Ground):
        return terrain.pool_table(pool_reach(), POOL_STRIDE)
    return None


def build_model(terrain: Ground | HeightMap | None = None, pool: bool = True) -> mujoco.MjModel:
    """The robot on its plane, or on `terrain`: a Ground as a pool scene (or static with pool=False),
    the former height field as hfield chunks."""
    return scene_spec(terrain, pool).compile()


def scene_spec(terrain: Ground | HeightMap | None = None, pool: bool = True) -> mujoco.MjSpec:
    """build_model's scene before it is compiled (tests add sensors to it)."""
    spec = mujoco.MjSpec.from_file(robot.model_path())
    if terrain is None:
        return spec
    ground = spec.geom("ground")
    contact = dict(contype=ground.contype, conaffinity=ground.conaffinity, friction=np.array(ground.friction))
    material = ground.material  # the plane's checker: videos show the ground's shape
    spec.delete(ground)
    if isinstance(terrain, HeightMap):
        _add_ramp_map(spec, terrain, {**contact, "material": material})
        return spec
    low, high = terrain.surface_range()
    for k, (origin, samples) in enumerate(terrain.fields()):
        _add_hfield(spec, f"terrain_field_{k}", samples, terrain.scale, origin, {**contact, "material": material})
    meshes: dict[bytes, str] = {}  # one mesh per distinct solid (the grid's 60 pyramids are 20 shapes)
    for k, vertices in enumerate(terrain.solids):
        centre = vertices.mean(0)
        local = np.ascontiguousarray(vertices - centre)
        key = np.round(local, 9).tobytes()
        if key not in meshes:
            meshes[key] = f"terrain_solid_{len(meshes)}"
            spec.add_mesh(name=meshes[key], uservert=local.ravel())
        name = meshes[key]
        spec.worldbody.add_geom(name=f"terrain_solid_{k}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=name, pos=centre,
                                rgba=height_colour(float(vertices[:, 2].max()), low, high), **contact)
    if pool:
        table = pool_table(terrain)
        floor = spec.worldbody.add_body(name=FLOOR, mocap=True, pos=[0.0, 0.0, float(table.floor.min())])
        floor.add_geom(name=FLOOR, type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05], material=material, **contact)
        for k in range(table.slots):
            body = spec.worldbody.add_body(name=f"{POOL}{k}", mocap=True, pos=[0.0, 0.0, -1e3])
            body.add_geom(name=f"{POOL}{k}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[PARKED_HALF] * 3,
                          rgba=[0.55, 0.6, 0.65, 1.0], **contact)
    else:
        spec.worldbody.add_geom(name=FLOOR, type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05], material=material,
                                pos=[0.0, 0.0, low - 0.01], **contact)  # beyond the map, below all of it
        boxes = terrain.boxes
        for k in range(len(boxes)):
            spec.worldbody.add_geom(name=f"terrain_box_{k}", type=mujoco.mjtGeom.mjGEOM_BOX, pos=boxes.centre[k],
                                    quat=boxes.quat[k], size=boxes.half[k],
                                    rgba=height_colour(boxes.top[k], low, high), **contact)
    return spec


def height_colour(z: float, low: float, high: float) -> list[float]:
    """rgba of a surface at height z: blue-grey low to sand high, so neighbouring steps differ."""
    stops = np.array([[0.35, 0.45, 0.6], [0.55, 0.65, 0.5], [0.85, 0.75, 0.55]])
    t = 0.5 if high - low < 1e-6 else float(np.clip((z - low) / (high - low), 0.0, 1.0))
    k = min(int(t * 2), 1)
    rgb = stops[k] + (stops[k + 1] - stops[k]) * (t * 2 - k)
    shade = 0.85 + 0.15 * (round(z / 0.01) % 2)  # a step of one riser in the ramp still shows
    return [*(rgb * shade), 1.0]


def pool_ids(model: mujoco.MjModel) -> dict | None:
    """Where a pool scene's floor and slots are: body, mocap and geom ids (None: no pool)."""
    try:
        floor = model.body(FLOOR).id
    except KeyError:
        return None
    slots = []
    while True:
        try:
            slots.append(model.body(f"{POOL}{len(slots)}").id)
        except KeyError:
            break
    bodies = np.array(slots, dtype=np.int64)
    return {
        "floor_mocap": int(model.body_mocapid[floor]),
        "body": bodies,
        "mocap": model.body_mocapid[bodies].astype(np.int64),
        "geom": np.array([model.body_geomadr[b] for b in bodies], dtype=np.int64),
        "bvh": model.body_bvhadr[bodies].astype(np.int64),
    }


def _add_ramp_map(spec, terrain: HeightMap, contact: dict) -> None:
    """The former ground: hfield geoms of at most HFIELD_CHUNK quads a side over the whole map.
    Why chunks: MuJoCo Warp blew up far from one large hfield's centre and not on small ones
    (docs/decisions.md); neighbouring chunks share their edge samples, so the surface is one."""
    heights = terrain.heights.cpu().numpy()
    nx, ny = heights.shape
    origin = terrain.origin.cpu().numpy().astype(np.float64)
    edges = lambda q1: [*range(0, q1, HFIELD_CHUNK), q1]  # noqa: E731
    chunks = [(a0, a1, b0, b1) for a0, a1 in zip(edges(nx - 1)[:-1], edges(nx - 1)[1:])
              for b0, b1 in zip(edges(ny - 1)[:-1], edges(ny - 1)[1:])]
    for k, (i0, i1, j0, j1) in enumerate(chunks):
        name = "ground" if len(chunks) == 1 else f"ground_{k}"
        _add_hfield(spec, name, heights[i0 : i1 + 1, j0 : j1 + 1], terrain.scale,
                    origin + np.array([i0, j0]) * terrain.scale, contact)


def _add_hfield(spec, name: str, heights: np.ndarray, scale: float, origin: np.ndarray, contact: dict) -> None:
    """One hfield geom whose sample (0, 0) sits at world `origin` (x, y) and height heights[0, 0]."""
    low, high = float(heights.min()), float(heights.max())
    nx, ny = heights.shape
    half_x, half_y = (nx - 1) * scale / 2, (ny - 1) * scale / 2
    # MuJoCo stores rows along y, columns along x, and normalizes the data to [0, 1] * size[2]
    spec.add_hfield(
        name=name, size=[half_x, half_y, max(high - low, 1e-3), HFIELD_BASE_DEPTH],
        nrow=ny, ncol=nx, userdata=np.ascontiguousarray(heights.T).ravel(),
    )
    geom = spec.worldbody.add_geom(
        name=name, type=mujoco.mjtGeom.mjGEOM_HFIELD, pos=[origin[0] + half_x, origin[1] + half_y, low], **contact,
    )
    geom.hfieldname = name
