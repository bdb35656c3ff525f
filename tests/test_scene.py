"""Terrain in the physics: the height field lands where the height map says, and its edges are sharp."""

import mujoco
import numpy as np
import pytest
import torch

from mujica import robot
from mujica.motor import Motor, MotorConfig
from mujica.sim import ResetState
from mujica.sim.cpu import BatchSimulator
from mujica.sim.scene import build_model
from mujica.terrain import HeightMap, TerrainConfig, TerrainGrid

SCALE = TerrainConfig().horizontal_scale  # the riser is as sharp as the default grid makes it


def step_map(ramp_length: float) -> HeightMap:
    """Flat ground with a 0.2 m rise at x = 5 m: a vertical riser, or a ramp of the given length."""
    x = (np.arange(int(10 / SCALE)) + 0.5) * SCALE
    rise = (x >= 5.0).astype(np.float32) if ramp_length == 0 else np.clip((x - 5.0) / ramp_length, 0, 1)
    return HeightMap(np.repeat(0.2 * rise[:, None], int(5 / SCALE), axis=1), SCALE, origin=(SCALE / 2, SCALE / 2))


def ray_heights(model, xy):
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    out = []
    for x, y in xy:
        dist = mujoco.mj_ray(model, data, np.array([x, y, 5.0]), np.array([0, 0, -1.0]), None, 1, -1,
                             np.zeros(1, np.int32))
        out.append(5.0 - dist)
    return np.array(out)


def test_rays_land_where_the_height_map_says():
    grid = TerrainGrid(TerrainConfig(move_rows=(1, 1, 1, 0, 1, 1), recover_rows=(0,) * 6, climb_rows=1, num_levels=3))
    model = build_model(grid.map)
    gen = np.random.default_rng(0)
    sx, sy = grid.map.size
    xy = np.stack([gen.uniform(1.0, sx - 1.0, 300), gen.uniform(1.0, sy - 1.0, 300)], 1)
    queried = grid.height(torch.tensor(xy, dtype=torch.float32)).numpy()
    physics = ray_heights(model, xy)
    err = np.abs(physics - queried)
    # bilinear vs MuJoCo's triangles differ only inside cells that hold an edge
    assert np.median(err) < 1e-4 and np.mean(err < 0.01) > 0.97
    assert np.ptp(queried) > 0.5  # the sample saw real relief (pits, stairs)


def drive_into(height_map: HeightMap) -> float:
    """Drive the stiff-legged robot at 10 rad/s wheel speed towards x = 5 m for 4 s; return how far
    its base got in x (it starts at 4.3 m, front wheels 0.1 m short of the edge)."""
    sim = BatchSimulator(build_model(height_map), 1, num_threads=1)
    sim.reset(torch.arange(1), ResetState(
        torch.tensor([[4.3, 2.5, 0.42]]), torch.tensor([[1.0, 0.0, 0.0, 0.0]]),
        torch.tensor([robot.DEFAULT_JOINT_POS]), torch.zeros(1, 16), torch.zeros(1, 3), torch.zeros(1, 3)))
    motor = Motor(MotorConfig(kp=80.0, kd=2.0), 1)
    motor.write(sim, sim.motor_gain, torch.ones(1, dtype=torch.bool), sim.joint_pos)
    action = torch.zeros(1, 16)
    action[0, list(robot.WHEEL_IDS)] = 1.0
    target = motor.targets(action)
    reach = 0.0
    for _ in range(800):
        sim.step(target, 1)
        reach = max(reach, float(sim.base_pos[0, 0]))
    return reach


def test_wheel_cannot_roll_up_a_sharp_20cm_riser():
    assert drive_into(step_map(0.0)) < 4.9  # stopped at the riser: the base never gets near it
    assert drive_into(step_map(1.0)) > 6.0  # the same rise as a 1 m ramp is driven up
