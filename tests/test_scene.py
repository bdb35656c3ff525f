"""Terrain in the physics: a vertical riser stops a wheel that a ramp of the same rise does not, on
the pool scene the batched simulators run; and the former ground still lands where its map says."""

import mujoco
import numpy as np
import pytest
import torch

from mujica import robot
from mujica.motor import Motor, MotorConfig
from mujica.sim import ResetState
from mujica.sim.cpu import BatchSimulator
from mujica.sim.scene import build_model
from mujica.terrain import Feature, Layout, TerrainConfig, TerrainGrid


def ray_heights(model, xy):
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    out = []
    for x, y in xy:
        dist = mujoco.mj_ray(model, data, np.array([x, y, 5.0]), np.array([0, 0, -1.0]), None, 1, -1,
                             np.zeros(1, np.int32))
        out.append(5.0 - dist)
    return np.array(out)


def test_the_former_grounds_rays_land_where_its_map_says():
    rows = [("move", t) for t in ("stairs_up", "stairs_down", "slope_up", "discrete", "rough")] + [("climb", "pit")]
    grid = TerrainGrid(TerrainConfig(num_levels=3, edges="ramp"), rows)
    model = build_model(grid.ground)
    gen = np.random.default_rng(0)
    sx, sy = grid.ground.size
    xy = np.stack([gen.uniform(1.0, sx - 1.0, 300), gen.uniform(1.0, sy - 1.0, 300)], 1)
    queried = grid.height(torch.tensor(xy, dtype=torch.float32)).numpy()
    physics = ray_heights(model, xy)
    err = np.abs(physics - queried)
    # bilinear vs MuJoCo's triangles differ only inside cells that hold an edge
    assert np.median(err) < 1e-4 and np.mean(err < 0.01) > 0.97
    assert np.ptp(queried) > 0.5  # the sample saw real relief (pits, stairs)


def rise(ramp_length: float) -> Layout:
    """Flat ground, then a 0.2 m rise: a vertical riser (a box face), or a slope of the given length."""
    up = Feature("step", height=0.2) if ramp_length == 0 else Feature("slope_up", ramp_length, level=0.4 / ramp_length * 20)
    return Layout([[Feature("flat", 3.0), up, Feature("flat", 3.0)]])


def drive_into(layout: Layout) -> float:
    """Drive the stiff-legged robot at 10 rad/s wheel speed towards the rise for 4 s, in the pool
    scene; return how far its base got past the rise's start (it starts 0.7 m short of it)."""
    start = layout.border + 3.0
    sim = BatchSimulator(build_model(layout.ground), 1, num_threads=1, ground=layout.ground)
    y = float(layout.point(0, 0.0)[1])
    sim.reset(torch.arange(1), ResetState(
        torch.tensor([[start - 0.7, y, 0.42]]), torch.tensor([[1.0, 0.0, 0.0, 0.0]]),
        torch.tensor([robot.DEFAULT_JOINT_POS]), torch.zeros(1, 16), torch.zeros(1, 3), torch.zeros(1, 3)))
    motor = Motor(MotorConfig(kp=80.0, kd=2.0), 1)
    motor.write(sim, sim.motor_gain, torch.ones(1, dtype=torch.bool), sim.joint_pos)
    action = torch.zeros(1, 16)
    action[0, list(robot.WHEEL_IDS)] = 1.0
    target = motor.targets(action)
    reach = -np.inf
    for _ in range(200):
        sim.step(target, 4)
        reach = max(reach, float(sim.base_pos[0, 0]) - start)
    return reach


def test_a_wheel_cannot_roll_up_a_vertical_20cm_riser():
    assert drive_into(rise(0.0)) < -0.1  # stopped at the riser, its front wheels against it
    assert rise(1.0).height(torch.tensor([rise(1.0).border + 3.5, 4.0])).item() == pytest.approx(0.1, abs=1e-5)
    assert drive_into(rise(1.0)) > 1.5  # the same rise as a 1 m ramp is driven up
