"""MujicaEnv: observation layout, rewards, costs, terminations, time-outs, determinism."""

import math

import pytest
import torch

from mujica import robot
from mujica.env import EnvConfig, MujicaEnv
from mujica.env import rewards as terms
from mujica.env.observations import NUM_CRITIC_OBS, NUM_POLICY_OBS
from mujica.sim import ResetState


def test_observation_layout(small_cfg):
    env = MujicaEnv(small_cfg.override("skills.move.indicator=0.5"))
    actions = 0.3 * torch.ones(env.num_envs, 16)
    obs, _, _, _ = env.step(actions)
    policy, critic = obs["policy"], obs["critic"]
    assert policy.shape == (8, NUM_POLICY_OBS) == (8, 58)
    assert critic.shape == (8, NUM_CRITIC_OBS) == (8, 58 + 3 + 18 + 4 + 187)
    o = small_cfg.obs
    assert torch.allclose(policy[:, 0:3], env.base_ang_vel_b * o.ang_vel_scale)
    assert torch.allclose(policy[:, 3:6], env.projected_gravity)
    assert torch.allclose(policy[:, 6:9], env.commands * torch.tensor(o.command_scale))
    joint_pos = policy[:, 9:25]
    legs = robot.NUM_LEG_JOINTS
    assert torch.allclose(joint_pos[:, :legs], env.joint_pos[:, :legs] - env.default_joint_pos[:legs])
    assert torch.all(joint_pos[:, legs:] == 0)  # wheel angles are masked
    assert torch.allclose(policy[:, 25:41], env.joint_vel * o.joint_vel_scale)
    assert torch.allclose(policy[:, 41:57], actions)  # last action
    assert torch.all(policy[:, 57] == 0.5)  # skill indicator
    assert torch.allclose(critic[:, :58], policy)  # noise off: the critic's copy is the same
    assert torch.allclose(critic[:, 58:61], env.base_lin_vel_b * o.lin_vel_scale)
    assert torch.equal(critic[:, 61:79], env.contact.float())
    assert torch.allclose(critic[:, 79:83], env.wheel_ground_distance * o.wheel_distance_scale)
    heights = critic[:, 83:]
    assert heights.shape[1] == 187
    expected = ((env.base_pos[:, 2:3] - 0.5).clamp(-1, 1) * o.height_scale).expand(-1, 187)
    assert torch.allclose(heights, expected, atol=1e-6)  # flat ground: every point at z = 0


def test_noise_reaches_policy_but_not_critic():
    env = MujicaEnv(EnvConfig(num_envs=8, num_threads=1))
    obs = env.get_observations()
    gravity_noise = obs["policy"][:, 3:6] - env.projected_gravity
    assert 0 < float(gravity_noise.abs().max()) <= env.cfg.obs.gravity_noise + 1e-6
    assert torch.allclose(obs["critic"][:, 3:6], env.projected_gravity)


def test_determinism_under_seed(small_cfg):
    runs = []
    for _ in range(2):
        env = MujicaEnv(small_cfg.override("seed=3"))
        gen = torch.Generator().manual_seed(1)
        for _ in range(10):
            obs, rew, _, _ = env.step(torch.randn(8, 16, generator=gen))
        runs.append((obs["critic"].clone(), rew.clone()))
    assert torch.equal(runs[0][0], runs[1][0]) and torch.equal(runs[0][1], runs[1][1])
    other = MujicaEnv(small_cfg.override("seed=4"))
    assert not torch.equal(other.get_observations()["critic"], runs[0][0])


def test_time_outs_reported(small_cfg):
    env = MujicaEnv(small_cfg.override("skills.move.episode_length_s=0.1"))  # 5 policy steps
    for i in range(5):
        _, _, dones, extras = env.step(torch.zeros(8, 16))
    assert torch.all(dones == 1) and torch.all(extras["time_outs"])
    assert torch.all(env.episode_length_buf == 0)  # reset for the next episode


def test_base_contact_terminates_and_resets(small_cfg):
    env = MujicaEnv(small_cfg)
    upside_down = ResetState(
        base_pos=torch.tensor([[0.0, 0.0, 0.05]]), base_quat=torch.tensor([[0.0, 1.0, 0.0, 0.0]]),
        joint_pos=torch.tensor([robot.DEFAULT_JOINT_POS]), joint_vel=torch.zeros(1, 16),
        base_lin_vel=torch.zeros(1, 3), base_ang_vel=torch.zeros(1, 3))
    env.sim.reset(torch.tensor([2]), upside_down)
    _, rew, dones, extras = env.step(torch.zeros(8, 16))
    assert dones.tolist() == [0, 0, 1, 0, 0, 0, 0, 0]
    assert not bool(extras["time_outs"][2])
    assert float(extras["log"]["/episode/move/fall_rate"]) == 1.0
    assert float(env.base_pos[2, 2]) > 0.3  # already respawned standing
    assert rew[2] < rew[0]  # the termination penalty


def test_diverged_env_reset_and_counted(small_cfg):
    env = MujicaEnv(small_cfg)
    env.sim._qvel[5, 10] = float("nan")
    obs, _, dones, extras = env.step(torch.zeros(8, 16))
    assert dones.tolist() == [0, 0, 0, 0, 0, 1, 0, 0]
    assert extras["log"]["/sim/diverged_envs"] == 1.0 and env.sim.diverged_total == 1
    assert torch.isfinite(obs["critic"]).all()
    env.step(torch.zeros(8, 16))  # and training goes on


def test_tracking_rewards_on_constructed_state(small_cfg):
    env = MujicaEnv(small_cfg)
    env.commands[:] = torch.tensor([0.5, -0.2, 0.3])
    env.base_lin_vel_b = torch.tensor([[0.5, -0.2, 0.0]]).repeat(8, 1)
    env.base_ang_vel_b = torch.tensor([[0.0, 0.0, 0.3]]).repeat(8, 1)
    assert torch.allclose(terms.track_lin_vel(env), torch.ones(8))
    assert torch.allclose(terms.track_ang_vel(env), torch.ones(8))
    env.base_lin_vel_b[:, 0] = 0.0  # 0.5 m/s short
    sigma = small_cfg.rewards.tracking_sigma
    assert torch.allclose(terms.track_lin_vel(env), torch.full((8,), math.exp(-0.25 / sigma**2)))


def test_costs_on_constructed_state(small_cfg):
    env = MujicaEnv(small_cfg)
    env.at_torque_limit = torch.zeros(8, 16, dtype=torch.bool)
    env.at_torque_limit[1, [0, 5, 12]] = True
    assert terms.dc_motor(env).tolist() == [0, 3, 0, 0, 0, 0, 0, 0]
    env.contact = torch.zeros(8, 18, dtype=torch.bool)
    env.contact[3, robot.SEGMENT_GROUPS["thigh"][0]] = True
    env.contact[3, robot.SEGMENT_GROUPS["calf"][2]] = True
    env.contact[3, robot.SEGMENT_GROUPS["wheel"]] = True  # wheels on the ground cost nothing
    env.contact[4, 0] = True  # nor does the base (it terminates instead)
    assert terms.collision(env).tolist() == [0, 0, 0, 2, 0, 0, 0, 0]
    _, _, _, extras = env.step(torch.zeros(8, 16))
    assert extras["costs"].shape == (8, 2)


def test_commands_resampled_within_ranges(small_cfg):
    cfg = small_cfg.override("commands.resample_time_s=0.1")
    env = MujicaEnv(cfg)
    seen = []
    for _ in range(20):
        env.step(torch.zeros(8, 16))
        seen.append(env.commands.clone())
    seen = torch.stack(seen)
    assert len(torch.unique(seen[:, 0, 2])) > 2  # changes within the episode
    assert seen[..., 0].abs().max() <= 1.0 and seen[..., 2].abs().max() <= 1.0


def test_commands_capped_at_max_speed(small_cfg):
    env = MujicaEnv(small_cfg.override("num_envs=256").override("commands.max_lin_speed=0.8"))
    speed = env.commands[:, :2].norm(dim=1)
    assert float(speed.max()) <= 0.8 + 1e-6
    assert float(speed.max()) > 0.7  # capped, not shrunk everywhere
    assert bool((speed == 0).any())  # small commands become stand-still


def test_wheel_air_time_rewards_touch_down(small_cfg):
    env = MujicaEnv(small_cfg.override("skills.move.rewards.wheel_air_time=1.0"))
    env.commands[:] = torch.tensor([0.5, 0.0, 0.0])
    env.wheel_air_time[:] = 0.0
    env.wheel_air_time[0, 1] = 0.7  # FL wheel has been up 0.7 s
    env.contact = torch.zeros(8, 18, dtype=torch.bool)
    env.contact[:, -4:] = True  # and now all wheels touch down
    env._track_air_time()
    reward = terms.wheel_air_time(env)
    assert float(reward[0]) == pytest.approx(0.7 + env.dt - 0.5)
    assert torch.all(reward[1:] == 0)
    assert torch.all(env.wheel_air_time == 0)
    env.commands[0] = 0.0  # standing still: no reward for stepping
    env.wheel_air_time[0, 1] = 0.7
    env._track_air_time()
    assert float(terms.wheel_air_time(env)[0]) == 0.0


def small_grid(cfg: EnvConfig, **terrain) -> EnvConfig:
    cfg = cfg.override("ground='grid'").override("skills.move.rows=(1, 1, 0, 0, 1, 0)")
    cfg = cfg.override("skills.recover.rows=(0, 0, 0, 0, 0, 0)").override("skills.climb.rows=1")
    cfg = cfg.override("terrain.num_levels=4")
    for k, v in terrain.items():
        cfg = cfg.override(f"terrain.{k}={v!r}")
    return cfg


def test_robot_spawned_in_a_pit_is_inside_it(small_cfg):
    from mujica.terrain import PIT_SIZE, pit_depth

    env = MujicaEnv(small_grid(small_cfg))
    pit_row = [i for i, (s, _) in enumerate(env.terrain.rows) if s == "climb"][0]
    in_pit = (env.curriculum.rows == pit_row).nonzero().flatten()
    assert len(in_pit) == 2
    centre = env.terrain.tile_origin(env.curriculum.rows[in_pit], env.curriculum.levels[in_pit])
    offset = (env.base_pos[in_pit, :2] - centre).abs()
    assert torch.all(offset[:, 0] < PIT_SIZE[0] / 2) and torch.all(offset[:, 1] < PIT_SIZE[1] / 2)
    for i, env_id in enumerate(in_pit.tolist()):
        level = float(env.curriculum.levels[env_id]) + 1
        ground = float(env.terrain.height(env.base_pos[env_id : env_id + 1, :2]))
        assert ground == pytest.approx(-pit_depth(level), abs=1e-5)
        assert float(env.base_height[env_id]) == pytest.approx(small_cfg.init.base_height, abs=1e-4)
    for _ in range(25):
        env.step(torch.zeros(8, 16))
    # half a second later the robots stand on the pit floor, terrain-relative height as on flat ground
    assert torch.all(env.base_height[in_pit] > 0.25) and torch.all(env.base_pos[in_pit, 2] < 0.3)


def test_grid_env_scans_terrain_and_logs_curriculum(small_cfg):
    env = MujicaEnv(small_grid(small_cfg).override("skills.move.episode_length_s=0.1")
                    .override("skills.climb.episode_length_s=0.1"))
    for _ in range(5):
        obs, _, dones, extras = env.step(torch.zeros(8, 16))
    assert torch.all(dones == 1)
    heights = obs["critic"][:, 83:]
    assert float(heights.std(dim=1).max()) > 0.05  # stairs and pits show in the scan
    assert "/curriculum/move_stairs_up/mean_level" in extras["log"]
    assert "/curriculum/climb_pit/at_top" in extras["log"]


def test_state_dict_continues_exactly(small_cfg):
    """An env restored from a checkpoint steps exactly as the original, randomization and recovery included."""
    cfg = small_cfg.override("flat_skill=recover").override("obs.noise=True")
    cfg = cfg.override("skills.recover.free_fall_s=0.4").override("skills.recover.episode_length_s=1.0")
    for item in ("friction", "base_mass", "motor_gain", "external_force", "push"):
        cfg = cfg.override(f"randomization.{item}=True")
    gen = torch.Generator().manual_seed(0)
    actions = [torch.randn(8, 16, generator=gen) for _ in range(60)]
    env = MujicaEnv(cfg)
    for a in actions[:30]:
        env.step(a)
    state = env.state_dict()
    original = [env.step(a) for a in actions[30:]]
    restored_env = MujicaEnv(cfg.override("seed=9"))  # different start: everything must come from the state
    restored_env.load_state_dict(state)
    restored = [restored_env.step(a) for a in actions[30:]]
    for (o1, r1, d1, _), (o2, r2, d2, _) in zip(original, restored):
        assert torch.equal(o1["critic"], o2["critic"]) and torch.equal(o1["policy"], o2["policy"])
        assert torch.equal(r1, r2) and torch.equal(d1, d2)
    assert bool(torch.cat([d for _, _, d, _ in original]).any())  # episodes ended (and restarted) in between


def test_terminal_observations_are_the_ending_episodes_last(small_cfg):
    env = MujicaEnv(small_cfg.override("skills.move.episode_length_s=0.1"))
    for _ in range(4):
        env.step(torch.zeros(8, 16))
    base_before = env.base_pos.clone()
    obs, _, dones, extras = env.step(torch.zeros(8, 16))
    assert torch.all(dones == 1) and torch.equal(extras["terminal_ids"], torch.arange(8))
    terminal = extras["terminal_obs"]["critic"]
    # the height scan (flat ground: base height - 0.5, x5) sees the robot where it ended, the new
    # observation where it respawned at the initial height
    scale = small_cfg.obs.height_scale
    assert torch.allclose(terminal[:, 83], (base_before[:, 2] - 0.5) * scale, atol=0.06)  # 6 mm of settling
    assert torch.allclose(obs["critic"][:, 83], torch.full((8,), (small_cfg.init.base_height - 0.5) * scale), atol=1e-4)
    assert float((terminal[:, 83] - obs["critic"][:, 83]).abs().min()) > 0.05


def test_skill_assignment_and_the_indicator_can_change_at_any_step(small_cfg):
    from mujica.skills import RECOVER, SKILLS

    env = MujicaEnv(small_cfg)  # flat ground: every robot moves
    assert torch.all(env.zeta == 0.0) and not bool(env.starts_in_air.any())
    skills = torch.tensor([0, RECOVER] * 4)
    env.assign_skills(skills)
    env.reset_envs(torch.arange(8))
    recover = skills == RECOVER
    assert torch.all(env.zeta[recover] == -1.0) and torch.all(env.zeta[~recover] == 0.0)
    assert torch.all(env.base_pos[recover, 2] > 0.7) and torch.all(env.base_pos[~recover, 2] < 0.5)  # dropped
    assert torch.all(env.commands[recover] == 0) and torch.all(env.max_episode_steps[recover] == 300)
    assert torch.all(env._cost_mask[recover, env.cost_names.index("collision")] == 0)
    obs, *_ = env.step(torch.zeros(8, 16))
    assert torch.all(env.passive[recover]) and not bool(env.passive[~recover].any())
    # the selector's choice: the observed indicator changes, the task does not
    env.set_skill_indicator(torch.tensor([0, 1]), 1.0)
    obs, *_ = env.step(torch.zeros(8, 16))
    assert obs["policy"][:2, -1].tolist() == [1.0, 1.0] and obs["policy"][2:, -1].tolist() == [0.0, -1.0] * 3
    assert SKILLS[int(env.skill[1])] == "recover" and bool(env.passive[1])


def test_a_diverged_robot_keeps_its_curriculum_level(small_cfg):
    """A failed simulation respawns at the origin: that 'distance covered' must not promote it."""
    from tests.test_skills import mixed_grid

    env = MujicaEnv(mixed_grid(small_cfg).override("curriculum.promote_distance=0.01"))
    move = env.is_skill["move"].nonzero().flatten()
    env.curriculum.levels[:] = 0
    env.episode_length_buf[move] = env.max_episode_steps[move] - 1  # the episodes end with this step
    env.sim._qvel[int(move[0]), 6:] = 5e4  # the first moving robot diverges, the others time out
    _, _, dones, extras = env.step(torch.zeros(env.num_envs, 16))
    assert bool(extras["diverged"][move[0]]) and torch.all(dones[move] == 1)
    assert int(env.curriculum.levels[move[0]]) == 0


def test_scan_points_are_the_offsets_turned_by_the_yaw_alone():
    """Hand math: each scan offset rotated by the base's heading (not its roll or pitch), then moved to the base."""
    import numpy as np

    from mujica.env.observations import SCAN_POINTS, scan_points

    rng = np.random.default_rng(3)
    yaw, roll, pitch = rng.uniform(-math.pi, math.pi, 5), rng.uniform(-0.5, 0.5, 5), rng.uniform(-0.5, 0.5, 5)
    quats = []
    for y, r, p in zip(yaw, roll, pitch):  # z-y-x intrinsic: yaw, then pitch, then roll
        cy, sy, cp, sp = math.cos(y / 2), math.sin(y / 2), math.cos(p / 2), math.sin(p / 2)
        cr, sr = math.cos(r / 2), math.sin(r / 2)
        quats.append([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                      cr * cp * sy - sr * sp * cy])
    base = rng.uniform(-20, 20, (5, 3))
    got = torch.stack(scan_points(torch.tensor(base, dtype=torch.float32), torch.tensor(quats, dtype=torch.float32)),
                      -1).numpy()
    offsets = SCAN_POINTS.numpy().astype(np.float64)
    for k in range(5):
        c, s = math.cos(yaw[k]), math.sin(yaw[k])
        expected = base[k, :2] + offsets @ np.array([[c, s], [-s, c]])
        np.testing.assert_allclose(got[k], expected, atol=2e-5)


def test_torque_excess_is_where_the_limit_is_reached_and_none_while_passive(small_cfg):
    cfg = small_cfg.override("flat_skill=recover").override("skills.recover.free_fall_s=0.1")
    env = MujicaEnv(cfg)
    big = torch.full((env.num_envs, 16), 4.0)  # 1 rad from the default pose on every leg joint
    big[:, robot.NUM_LEG_JOINTS:] = 0.0
    seen = False
    for _ in range(12):
        passive = (env.episode_length_buf < env.passive_steps).clone()
        env.step(big)
        excess = env.motor.excess(env.desired_torque, *env.sim.actuator_state) * (~env.passive)[:, None]
        assert torch.equal(terms.REWARDS["torque_excess"](env), excess.sum(1))
        assert torch.equal(excess[passive], torch.zeros_like(excess[passive]))
        over = excess > 0
        assert not bool((over & ~env.at_torque_limit).any())  # an overshoot is always counted at the limit
        seen |= bool(over.any())
    assert seen
    assert float(terms.REWARDS["torque_excess"](env).min()) >= 0.0
