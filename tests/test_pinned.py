"""Pinned behaviour: what today's code does, against values worked out independently of it.

Every expected value here is computed by hand (numpy, math, MuJoCo's own functions) from the state
a test constructs, never by calling the function under test. These tests exist so that a refactor
of mujica/env, mujica/learn or mujica/sim that changes any of this behaviour fails loudly.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import torch

from mujica.env import EnvConfig, MujicaEnv
from mujica.learn.p3o import P3O, P3OConfig
from mujica.motor import Motor, MotorConfig
from mujica.sim import ResetState

DT = 0.02  # policy period: 4 physics substeps of 5 ms
DEFAULT_LEGS = np.array([0.0, 0.8, -1.5] * 4)
SIGMA = 0.5  # tracking_sigma
# the weights of every term each skill uses today (non-zero ones only), mujica/env/config.py
WEIGHTS = {
    "move": {"track_lin_vel": 1.5, "track_ang_vel": 0.75, "lin_vel_z": -2.0, "ang_vel_xy": -0.05,
             "flat_orientation": -1.0, "joint_torques": -1e-4, "joint_acc": -2.5e-7, "action_rate": -0.01,
             "wheel_air_time": 1.0, "termination": -50.0},
    "climb": {"track_lin_vel": 1.5, "joint_torques": -1e-4, "joint_acc": -2.5e-7, "action_rate": -0.01,
              "termination": -50.0},
    "recover": {"upright": 1.0, "stand_pose": 1.0, "joint_torques": -1e-4, "joint_acc": -2.5e-7,
                "action_rate": -0.01, "base_lin_vel_xy": -0.5},
}


# --- hand math -----------------------------------------------------------------------------------
def quat_matrix(q) -> np.ndarray:
    """Rotation matrix (body -> world) of a unit quaternion (w, x, y, z), written out by hand."""
    w, x, y, z = (float(v) for v in q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def axis_quat(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def quat_mul(a, b) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))
    return out


def state(env, ids, pos, quat, lin_vel_w=None, ang_vel_b=None, joint_pos=None) -> ResetState:
    n = len(ids)
    f = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32)  # noqa: E731
    return ResetState(
        base_pos=f(pos), base_quat=f(quat),
        joint_pos=env.default_joint_pos.repeat(n, 1) if joint_pos is None else f(joint_pos),
        joint_vel=torch.zeros(n, 16),
        base_lin_vel=torch.zeros(n, 3) if lin_vel_w is None else f(lin_vel_w),
        base_ang_vel=torch.zeros(n, 3) if ang_vel_b is None else f(ang_vel_b),
    )


def upside_down(env, ids) -> None:
    """Put robots ids on their backs on flat ground, base box (half height 0.057 m) 7 mm into it."""
    n = len(ids)
    pos = [[0.0, 2.0 * k, 0.05] for k in range(n)]
    env.sim.reset(torch.as_tensor(ids), state(env, ids, pos, [[0.0, 1.0, 0.0, 0.0]] * n))


def as_np(t: torch.Tensor) -> np.ndarray:
    return t.detach().double().numpy().copy()


def slope_grid(cfg: EnvConfig) -> EnvConfig:
    """One moving row of slope_up tiles, 20 levels (level 20: a 50 % grade), 8 m tiles."""
    for key, value in (("ground", "'grid'"), ("terrain.num_levels", 20), ("skills.move.rows", (0, 0, 1, 0, 0, 0)),
                       ("skills.recover.rows", (0,) * 6), ("skills.climb.rows", 0)):
        cfg = cfg.override(f"{key}={value}")
    return cfg


def mixed_grid(cfg: EnvConfig) -> EnvConfig:
    """One row per skill (moving on stairs, recovery on stairs, a pit), two levels: 3 robots each."""
    for key, value in (("ground", "'grid'"), ("num_envs", 9), ("terrain.num_levels", 2),
                       ("skills.move.rows", (1, 0, 0, 0, 0, 0)), ("skills.recover.rows", (1, 0, 0, 0, 0, 0)),
                       ("skills.climb.rows", 1)):
        cfg = cfg.override(f"{key}={value}")
    return cfg


# --- a. body-frame velocities and projected gravity ----------------------------------------------
def test_body_frame_velocities_and_projected_gravity_of_a_rotated_base(small_cfg):
    env = MujicaEnv(small_cfg)
    quats = np.stack([
        axis_quat([1, 0, 0], math.pi / 2),  # rolled 90 deg onto its right side
        quat_mul(axis_quat([0, 0, 1], math.pi / 2), axis_quat([0, 1, 0], math.radians(30))),  # yaw 90, pitch 30
        axis_quat([0.3, -0.5, 0.8], 2.2),  # anything
    ])
    v_w = np.array([[0.5, -0.2, 0.1], [1.0, 0.3, -0.4], [0.2, 0.7, 0.0]])
    w_b = np.array([[0.3, -0.1, 0.2], [-0.6, 0.4, 1.1], [0.0, 0.9, -0.3]])
    ids = [0, 1, 2]
    pos = [[0.0, 0.0, 1.0], [3.0, 0.0, 1.0], [6.0, 0.0, 1.0]]
    env.sim.reset(torch.tensor(ids), state(env, ids, pos, quats, v_w, w_b))
    env._read_state()

    for i in ids:
        R = quat_matrix(quats[i])
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, quats[i])
        assert np.allclose(R, mat.reshape(3, 3))  # the hand matrix is MuJoCo's
        assert np.allclose(as_np(env.base_lin_vel_b[i]), R.T @ v_w[i], atol=1e-5)
        assert np.allclose(as_np(env.base_ang_vel_b[i]), w_b[i], atol=1e-6)  # the free joint's own frame
        assert np.allclose(as_np(env.projected_gravity[i]), R.T @ np.array([0.0, 0.0, -1.0]), atol=1e-6)

    # MuJoCo's own velocity of the base frame (XBODY: its origin and axes, not the inertial frame),
    # local coordinates, from the same qpos/qvel: [angular, linear]
    m = env.sim.model
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = env.sim._qpos[1].numpy(), env.sim._qvel[1].numpy()
    mujoco.mj_forward(m, d)
    vel = np.zeros(6)
    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_XBODY, m.body("base").id, vel, 1)
    assert np.allclose(as_np(env.base_ang_vel_b[1]), vel[:3], atol=1e-5)
    assert np.allclose(as_np(env.base_lin_vel_b[1]), vel[3:], atol=1e-5)

    # rolled 90 deg about x: body x = world x, body y = world z, body z = -world y
    assert np.allclose(as_np(env.projected_gravity[0]), [0.0, -1.0, 0.0], atol=1e-6)
    assert np.allclose(as_np(env.base_lin_vel_b[0]), [0.5, 0.1, 0.2], atol=1e-6)
    # the same values reach the observations: critic lin vel (x 2.0), policy gravity, ang vel (x 0.25)
    obs = env._observations()
    assert np.allclose(as_np(obs["critic"][0, 58:61]), [1.0, 0.2, 0.4], atol=1e-5)
    assert np.allclose(as_np(obs["policy"][0, 3:6]), [0.0, -1.0, 0.0], atol=1e-6)
    assert np.allclose(as_np(obs["policy"][0, 0:3]), 0.25 * w_b[0], atol=1e-6)


# --- b. the privileged height scan, yaw only, on a slope ----------------------------------------
def slope_up_height(x: np.ndarray, y: np.ndarray, centre, grade: float, tile=8.0, spawn=1.0) -> np.ndarray:
    """terrain.py's slope_up tile, by its formula: a flat top of half-size `spawn`, falling at `grade`."""
    ring = np.maximum(np.abs(x - centre[0]), np.abs(y - centre[1]))
    return (tile / 2 - spawn) * grade - np.maximum(ring - spawn, 0.0) * grade


def test_height_scan_is_rotated_by_yaw_only_on_a_slope(small_cfg):
    env = MujicaEnv(slope_grid(small_cfg))
    centre = (4.0 + 19.5 * 8.0, 4.0 + 0.5 * 8.0)  # border 4 m, level 20 is column 19, row 0
    grade = 0.5
    # three robots on faces of the level-20 pyramid where the ground is one plane under the whole
    # scan (clear of the flat top, the diagonals and the tile's edge): there bilinear = exact. On a
    # plane falling along world x (robots 0, 1) the heights pin each point's world x, along world y
    # (robot 2) its world y: together the points themselves.
    yaws = [math.pi / 2, math.radians(30), -math.pi / 2]
    tilts = [axis_quat([0, 1, 0], math.radians(20)), axis_quat([1, 0, 0], math.radians(-15)), np.array([1.0, 0, 0, 0])]
    xy = np.array([[centre[0] + 2.5, centre[1]], [centre[0] + 2.5, centre[1]], [centre[0], centre[1] + 2.5]])
    ground = slope_up_height(xy[:, 0], xy[:, 1], centre, grade)
    z = ground + np.array([0.42, 1.5, 0.42])  # robot 1 high enough that part of its scan clips at +1
    quats = np.stack([quat_mul(axis_quat([0, 0, 1], a), t) for a, t in zip(yaws, tilts)])
    ids = [0, 1, 2]
    env.sim.reset(torch.tensor(ids), state(env, ids, np.column_stack([xy, z]), quats))
    env._read_state()

    px, py = np.meshgrid(np.linspace(-0.8, 0.8, 17), np.linspace(-0.5, 0.5, 11), indexing="ij")
    px, py = px.ravel(), py.ravel()  # 187 offsets, x-major
    heights = as_np(env._observations()["critic"][:, -187:])
    for i in ids:
        c, s = math.cos(yaws[i]), math.sin(yaws[i])
        x, y = xy[i, 0] + c * px - s * py, xy[i, 1] + s * px + c * py
        expected = 5.0 * np.clip(z[i] - 0.5 - slope_up_height(x, y, centre, grade), -1.0, 1.0)
        assert np.abs(heights[i] - expected).max() < 2e-4, i
    assert 0.2 < float((heights[1] == 5.0).mean()) < 0.8  # the clip is exercised
    # yaw 90: body x points along world +y (across the slope), body y along world -x (up it): every
    # scan line of fixed body y reads the same, and over body y's 1 m the ground rises by 0.5 m
    grid = heights[0].reshape(17, 11)
    assert np.allclose(grid, grid[:1], atol=2e-4) and grid[0, 0] - grid[0, -1] == pytest.approx(5.0 * grade, abs=1e-3)


# --- c. a diverged robot -------------------------------------------------------------------------
def test_a_diverged_robot_gets_nothing_and_zeroed_terminal_observations(small_cfg):
    env = MujicaEnv(small_cfg)
    for _ in range(3):
        env.step(torch.zeros(8, 16))
    env.sim._qvel[3, 7] = float("nan")  # a leg joint of robot 3
    m = env.sim.model
    env.sim._qvel[5, m.jnt_dofadr[m.joint("FR_wheel_joint").id]] = 5e4  # far past the 1e3 rad/s bound
    with np.errstate(all="ignore"):
        _, reward, dones, extras = env.step(torch.zeros(8, 16))
    diverged = [False, False, False, True, False, True, False, False]
    assert extras["diverged"].tolist() == diverged
    assert dones.tolist() == [int(d) for d in diverged] and env.terminated.tolist() == diverged
    assert not bool(extras["time_outs"].any())
    assert reward[3].item() == 0.0 and reward[5].item() == 0.0  # not even the termination penalty
    assert bool((reward[[0, 1, 2, 4, 6, 7]] != 0).all())
    assert torch.all(extras["costs"][[3, 5]] == 0)
    assert extras["terminal_ids"].tolist() == [3, 5]
    assert torch.all(extras["terminal_obs"]["policy"] == 0) and torch.all(extras["terminal_obs"]["critic"] == 0)
    assert extras["log"]["/sim/diverged_envs"] == 2.0 and extras["log"]["/sim/diverged_total"] == 2.0
    # both respawned with finite, sane states and fresh episodes
    assert torch.isfinite(env.sim._qvel).all() and float(env.sim._qvel.abs().max()) < 10.0
    assert env.episode_length_buf[[3, 5]].tolist() == [0, 0] and env.episode_length_buf[0].item() == 4


def test_the_runner_drops_a_diverged_robots_estimator_sample_and_reward(small_cfg):
    from mujica.learn.runner import P3ORunner

    from mujica.learn.config import TrainConfig

    cfg = TrainConfig(env=small_cfg, num_steps_per_env=4, device="cpu")
    env = MujicaEnv(cfg.env)
    runner = P3ORunner(env, cfg, log_dir=None)
    env.episode_length_buf[:] = 0  # no time-out inside the rollout
    step, count = env.step, [0]

    def step_with_a_blow_up(actions):
        if count[0] == 2:
            env.sim._qvel[6, 8] = float("nan")
        count[0] += 1
        return step(actions)

    env.step = step_with_a_blow_up
    with np.errstate(all="ignore"):
        runner._collect()
    valid = runner.est_data["valid"]
    expected = torch.ones(4, 8, dtype=torch.bool)
    expected[2, 6] = False
    assert torch.equal(valid, expected)
    s = runner.alg.storage
    assert s.rewards[2, 6].item() == 0.0 and torch.all(s.raw_costs[2, 6] == 0) and s.dones[2, 6].item() == 1.0
    assert s.dones.sum().item() == 1.0
    assert torch.all(runner.est_data["next_obs"][2, 6] == 0)  # o_{t+1}: its zeroed terminal observation


# --- d. each reward term on a constructed state ----------------------------------------------------
def hand_terms(st: dict) -> dict[str, np.ndarray]:
    """Every reward term, by its formula (paper and mujica/env/rewards.py docstrings), in float64."""
    cmd, v, w, g = st["commands"], st["base_lin_vel_b"], st["base_ang_vel_b"], st["projected_gravity"]
    tilt = np.arccos(np.clip(-g[:, 2], -1.0, 1.0))
    legs_err = ((st["joint_pos"][:, :12] - DEFAULT_LEGS) ** 2).sum(1)
    first = st["wheel_first_contact"].astype(np.float64)
    moving = np.linalg.norm(cmd[:, :2], axis=1) > 0.1
    return {
        "track_lin_vel": np.exp(-((cmd[:, :2] - v[:, :2]) ** 2).sum(1) / SIGMA**2),
        "track_ang_vel": np.exp(-((cmd[:, 2] - w[:, 2]) ** 2) / SIGMA**2),
        "lin_vel_z": v[:, 2] ** 2,
        "ang_vel_xy": (w[:, :2] ** 2).sum(1),
        "flat_orientation": (g[:, :2] ** 2).sum(1),
        "joint_torques": (st["applied_torque"] ** 2).sum(1),
        "joint_acc": (((st["joint_vel"][:, :12] - st["last_joint_vel"][:, :12]) / DT) ** 2).sum(1),
        "action_rate": ((st["actions"] - st["last_actions"]) ** 2).sum(1),
        "wheel_air_time": ((st["last_wheel_air_time"] - 0.5) * first).sum(1) * moving,
        "termination": st["terminated"].astype(np.float64),
        "upright": np.exp(-tilt / 1.0),
        "stand_pose": np.exp(-legs_err / 1.0) * (tilt < 0.35),
        "base_lin_vel_xy": (v[:, :2] ** 2).sum(1),
    }


STATE_KEYS = ("commands", "base_lin_vel_b", "base_ang_vel_b", "projected_gravity", "applied_torque", "joint_vel",
              "last_joint_vel", "actions", "last_actions", "joint_pos", "last_wheel_air_time",
              "wheel_first_contact", "terminated")


def test_each_reward_term_is_weight_times_dt_times_its_value(small_cfg):
    env = MujicaEnv(mixed_grid(small_cfg))
    n = env.num_envs
    assert env.dt == pytest.approx(DT)
    assert {s: dict(w) for s, w in env.skill_rewards.items()} == WEIGHTS
    g = torch.Generator().manual_seed(3)
    r = lambda *shape: torch.rand(*shape, generator=g) * 2 - 1  # noqa: E731
    env.commands = r(n, 3)
    env.commands[0, :2] = torch.tensor([0.05, 0.05])  # a moving robot asked to stand: no air-time reward
    env.base_lin_vel_b, env.base_ang_vel_b = r(n, 3), r(n, 3)
    # gravity: upright, 0.2 rad and 0.6 rad of tilt, upside down, random
    gravity = r(n, 3)
    for i, tilt in ((3, 0.0), (4, 0.2), (7, 0.6), (6, math.pi)):
        gravity[i] = torch.tensor([math.sin(tilt), 0.0, -math.cos(tilt)])
    env.projected_gravity = gravity / gravity.norm(dim=1, keepdim=True)
    env.applied_torque = 20 * r(n, 16)
    env.joint_vel, env.last_joint_vel = 5 * r(n, 16), 5 * r(n, 16)
    env.actions, env.last_actions = r(n, 16), r(n, 16)
    env.joint_pos = env.default_joint_pos + 0.3 * r(n, 16)
    env.last_wheel_air_time = torch.rand(n, 4, generator=g)
    env.wheel_first_contact = torch.rand(n, 4, generator=g) > 0.4
    env.wheel_first_contact[0] = True
    env.terminated = torch.tensor([True, True, True, False, False, False, True, False, False])
    env.passive = torch.zeros(n, dtype=torch.bool)
    env.diverged = torch.zeros(n, dtype=torch.bool)
    assert env.skill.tolist() == [0, 2, 1, 0, 2, 1, 0, 2, 1]  # rows: moving, recovery, climbing
    st = {k: getattr(env, k).numpy().astype(np.float64) for k in STATE_KEYS}
    values = hand_terms(st)
    assert values["wheel_air_time"][0] == 0.0 and values["stand_pose"][7] == 0.0 and values["stand_pose"][4] > 0.1

    before = {k: v.clone() for k, v in env.episode_sums.items()}
    reward = as_np(env._rewards())
    skill_names = ("move", "climb", "recover")
    for i in range(n):
        s = skill_names[int(env.skill[i])]
        expected = 0.0
        for name, weight in WEIGHTS[s].items():
            term = weight * DT * values[name][i]
            got = float(env.episode_sums[f"{s}/{name}"][i] - before[f"{s}/{name}"][i])
            assert got == pytest.approx(term, rel=1e-4, abs=1e-9), (i, name)
            expected += term
        assert reward[i] == pytest.approx(expected, rel=1e-4, abs=1e-8), i
        for other in skill_names:  # no term of another skill reaches this robot
            if other != s:
                assert all(float(env.episode_sums[f"{other}/{k}"][i] - before[f"{other}/{k}"][i]) == 0
                           for k in WEIGHTS[other])
    # spot values: a fall costs 1 per step (-50 x 0.02) for moving; upright on its back exp(-pi)
    assert values["termination"][0] * WEIGHTS["move"]["termination"] * DT == -1.0
    assert values["upright"][6] == pytest.approx(math.exp(-math.pi))

    # a passive (free-falling) recovery robot and a diverged robot get nothing at all
    env.passive[1], env.diverged[3] = True, True
    before = {k: v.clone() for k, v in env.episode_sums.items()}
    reward = env._rewards()
    assert reward[1].item() == 0.0 and reward[3].item() == 0.0 and bool((reward[[0, 2, 4, 5, 6, 7, 8]] != 0).all())
    assert all(torch.equal(env.episode_sums[k][[1, 3]], before[k][[1, 3]]) for k in before)


def test_no_reward_at_all_during_the_passive_fall(small_cfg):
    env = MujicaEnv(small_cfg.override("flat_skill=recover"))
    for step in range(1, 101):  # 2 s of free fall: 100 policy steps
        _, reward, _, extras = env.step(torch.ones(8, 16))
        assert torch.all(reward == 0), step
        assert torch.all(extras["costs"] == 0), step
    assert all(torch.all(v == 0) for v in env.episode_sums.values())
    _, reward, _, _ = env.step(torch.ones(8, 16))  # step 101: the motors are on
    assert bool((reward != 0).all())
    assert bool((env.episode_sums["recover/upright"] > 0).all())


# --- e. a fall on an episode's last step ------------------------------------------------------------
def test_a_fall_on_the_last_step_is_a_termination_not_a_time_out(small_cfg):
    env = MujicaEnv(small_cfg)
    for _ in range(3):
        env.step(torch.zeros(8, 16))
    upside_down(env, [0, 1])
    env.episode_length_buf[:] = env.max_episode_steps - 1  # every episode's last step (1000 of 1000)
    _, _, dones, extras = env.step(torch.zeros(8, 16))
    fell = [True, True] + [False] * 6
    assert dones.tolist() == [1] * 8
    assert env.terminated.tolist() == fell
    assert extras["time_outs"].tolist() == [not f for f in fell]
    assert extras["success"][:2].tolist() == [False, False]
    log = extras["log"]
    assert log["/episode/move/fall_rate"] == 0.25 and log["/episode/move/time_out_rate"] == 0.75
    # the fall cost -1 (-50 x 0.02) on the last step only, per second of a 1000-step episode, over 8
    assert log["/reward/move/termination"] == pytest.approx(2 * (-1.0 / (1000 * DT)) / 8, rel=1e-6)


# --- f. the episode log ---------------------------------------------------------------------------
def test_episode_log_values_per_second_per_step_and_rates(small_cfg):
    env = MujicaEnv(small_cfg.override("skills.move.episode_length_s=0.1"))  # 5 steps
    assert env.max_episode_steps.tolist() == [5] * 8
    snaps = []
    reset_envs = env.reset_envs

    def snapshot_then_reset(ids):  # called once per step, after rewards and before respawning
        snaps.append({k: getattr(env, k).numpy().astype(np.float64).copy() for k in STATE_KEYS}
                     | {"contact": env.contact.numpy().copy()})
        return reset_envs(ids)

    env.reset_envs = snapshot_then_reset
    g = torch.Generator().manual_seed(0)
    rewards, costs = np.zeros(8), np.zeros((8, 2))
    for step in range(1, 6):
        if step == 5:
            upside_down(env, [0, 1])  # two robots fall on the last step
        _, reward, dones, extras = env.step(3.0 * torch.randn(8, 16, generator=g))
        rewards += as_np(reward)
        costs += as_np(extras["costs"])
        if step < 5:
            assert not bool(dones.any())  # nothing ended: nothing logged per skill
            assert not any(k.startswith(("/reward/", "/cost/", "/episode/")) for k in extras["log"])
    log = extras["log"]
    assert env.cost_names == ("dc_motor", "collision")
    assert costs[:, 0].sum() > 0  # random actions hit the envelope
    # per step: the episode's summed cost / 5 steps, mean over the 8 episodes
    assert log["/cost/move/dc_motor"] == pytest.approx(costs[:, 0].mean() / 5, rel=1e-6)
    assert log["/cost/move/collision"] == pytest.approx(costs[:, 1].mean() / 5, rel=1e-6, abs=1e-9)
    assert log["/episode/move/fall_rate"] == 0.25 and log["/episode/move/time_out_rate"] == 0.75
    # per second: the terms of the rewards we were paid add up to the mean return / (5 x 0.02 s)
    total = sum(log[f"/reward/move/{name}"] for name in WEIGHTS["move"])
    assert total == pytest.approx(rewards.mean() / (5 * DT), rel=1e-5)

    # each term, from the states the rewards were computed on
    air, sums = np.zeros((8, 4)), {name: np.zeros(8) for name in WEIGHTS["move"]}
    for snap in snaps:
        touching = snap["contact"][:, -4:]
        first, last_air = touching & (air > 0), air + DT
        air = np.where(touching, 0.0, last_air)
        assert np.allclose(snap["last_wheel_air_time"], last_air, atol=1e-6)
        assert np.array_equal(snap["wheel_first_contact"], first)
        values = hand_terms(snap)
        for name, weight in WEIGHTS["move"].items():
            sums[name] += weight * DT * values[name]
    assert snaps[-1]["terminated"][:2].all() and not snaps[-1]["terminated"][2:].any()
    for name in WEIGHTS["move"]:
        assert log[f"/reward/move/{name}"] == pytest.approx(sums[name].mean() / (5 * DT), rel=1e-4, abs=1e-7), name
    assert log["/reward/move/termination"] == pytest.approx(2 * -1.0 / (5 * DT) / 8)


# --- g. P3O's learning-rate rule, value clipping, gradient clipping -------------------------------
def make_agent(num_costs=2, **cfg) -> P3O:
    torch.manual_seed(0)
    cfg.setdefault("cost_limits", (0.1,) * num_costs)
    return P3O(3, 5, 2, num_costs, P3OConfig(**cfg), (16,), (16,), 1.0, 4, 3,
               generator=torch.Generator().manual_seed(0))


@pytest.mark.parametrize("lr, kl, after", [
    (1e-3, 0.03, 1e-3 / 1.5),  # kl > 2 x 0.01: down
    (1e-3, 0.0201, 1e-3 / 1.5),
    (1.2e-5, 0.5, 1e-5),  # ... floored at 1e-5
    (1e-3, 0.004, 1.5e-3),  # 0 < kl < 0.01 / 2: up
    (8e-3, 1e-4, 1e-2),  # ... capped at 1e-2
    (1e-3, 0.02, 1e-3),  # boundaries and the band in between: unchanged
    (1e-3, 0.005, 1e-3),
    (1e-3, 0.01, 1e-3),
    (1e-3, 0.0, 1e-3),  # kl == 0: unchanged (not raised)
])
def test_adaptive_learning_rate_rule(lr, kl, after):
    agent = make_agent(desired_kl=0.01)
    agent.learning_rate = lr
    agent._adapt_learning_rate(torch.tensor(kl))
    assert agent.learning_rate == pytest.approx(after, rel=1e-9)
    assert all(group["lr"] == pytest.approx(after, rel=1e-9) for group in agent.optimizer.param_groups)


def test_value_loss_takes_the_larger_of_the_unclipped_and_clipped_errors():
    agent = make_agent(clip_param=0.2)
    old = torch.tensor([0.0, 0.0, 0.0, 1.0])
    values = torch.tensor([1.0, 0.1, -0.5, 0.5])
    returns = torch.tensor([1.0, 1.0, -0.3, 0.0])
    # unclipped (v - R)^2: 0, 0.81, 0.04, 0.25; clipped v: 0.2, 0.1, -0.2, 0.8 -> (.. - R)^2: 0.64, 0.81, 0.01, 0.64
    expected = (0.64 + 0.81 + 0.04 + 0.64) / 4
    assert agent._value_loss(values, old, returns, True).item() == pytest.approx(expected, rel=1e-6)
    # per column (B, K): the mean over the batch only
    two = agent._value_loss(torch.stack([values, values], 1), torch.stack([old, old], 1),
                            torch.stack([returns, torch.zeros(4)], 1), True)
    # second column: unclipped 1, 0.01, 0.25, 0.25; clipped 0.04, 0.01, 0.04, 0.64
    assert two.tolist() == pytest.approx([expected, (1.0 + 0.01 + 0.25 + 0.64) / 4], rel=1e-6)
    assert agent._value_loss(values, old, returns, False).item() == pytest.approx((0 + 0.81 + 0.04 + 0.25) / 4, rel=1e-6)


def test_gradients_are_clipped_per_network_to_max_grad_norm():
    agent = make_agent(max_grad_norm=1e-3, num_mini_batches=1, num_learning_epochs=2)
    m = agent.model
    groups = {"actor": list(m.actor.parameters()) + [m.log_std], "critic": list(m.critic.parameters()),
              "cost_0": list(m.cost_critics[0].parameters()), "cost_1": list(m.cost_critics[1].parameters())}
    assert sum(len(v) for v in groups.values()) == len(list(m.parameters()))  # every parameter in one group
    norms = []

    def record(optimizer, args, kwargs):
        norms.append({k: float(torch.stack([p.grad.norm() for p in ps]).norm()) for k, ps in groups.items()})

    agent.optimizer.register_step_pre_hook(record)
    g = torch.Generator().manual_seed(1)
    for _ in range(3):
        obs = 3.0 * torch.randn(4, 5, generator=g)
        agent.act(obs[:, :3], obs)
        agent.process_env_step(10 * torch.randn(4, generator=g), 5 * torch.rand(4, 2, generator=g),
                               torch.zeros(4), torch.zeros(4))
    agent.compute_returns(torch.randn(4, 5, generator=g))
    agent.update()
    assert len(norms) == 2  # one optimizer step per minibatch
    for step in norms:  # each network's gradient, far above 1e-3 before, scaled to exactly 1e-3
        for name, norm in step.items():
            assert norm == pytest.approx(1e-3, rel=1e-4), (name, norm)
    # not one global norm: together they are sqrt(4) x 1e-3
    total = math.sqrt(sum(v**2 for v in norms[0].values()))
    assert total == pytest.approx(2e-3, rel=1e-4)


# --- h. the calf's angle-dependent torque limit --------------------------------------------------
def calf_limit(angle: float) -> float:
    """Calf peak torque at a calf angle: 34.93 cos(angle + 1.5945) N*m (Fig. 3 fit), between 10 %
    and 100 % of the URDF's 35.55 N*m."""
    return min(max(34.93 * math.cos(angle + 1.5945), 0.1 * 35.55), 35.55)


def test_calf_torque_limit_depends_on_the_calf_angle():
    motor = Motor(MotorConfig(), 2)
    q = torch.tensor([[0.0, 0.8, -1.5] * 4 + [0.0] * 4] * 2)
    angles = {2: -2.5, 5: -1.0, 8: 0.5, 11: -1.5}  # FR, FL, RR, RL calves
    for j, a in angles.items():
        q[:, j] = a
    qd = torch.zeros(2, 16)
    qd[:, 11] = 15.0  # RL calf turning at 15 rad/s, past its knee (half of 20.07 rad/s)
    target = q.clone()
    target[0] += 30.0  # 1200 N*m asked of every joint in robot 0 ...
    target[1] -= 30.0  # ... and -1200 N*m in robot 1
    target[:, 12:] = q[:, 12:]  # wheels: velocity targets, left at zero
    out = motor(target, q, qd, torch.ones(2, 16))
    assert float(out.desired[0, 2]) == pytest.approx(1200.0)
    applied = out.applied.double().numpy()
    assert calf_limit(-2.5) == pytest.approx(21.56, abs=0.01) and calf_limit(-1.0) == pytest.approx(28.94, abs=0.01)
    for j in (2, 5, 8):
        assert applied[0, j] == pytest.approx(calf_limit(angles[j]), rel=1e-5), j
        assert applied[1, j] == pytest.approx(-calf_limit(angles[j]), rel=1e-5), j
    assert applied[0, 8] == pytest.approx(3.555, rel=1e-5)  # the 10 % floor, past the joint range
    # moving: the line from stall = peak(angle) / (1 - 0.5) to zero at no-load, driving; full when braking
    moving = calf_limit(-1.5)
    assert applied[0, 11] == pytest.approx(2 * moving * (1 - 15.0 / 20.07), rel=1e-5)
    assert applied[1, 11] == pytest.approx(-moving, rel=1e-5)
    assert applied[0, 1] == pytest.approx(23.7) and applied[0, 0] == pytest.approx(23.7)  # thigh, hip: no angle term
    assert bool(out.at_limit[:, :12].all())
