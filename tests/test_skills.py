"""The three skills: per-skill rewards and costs, recovery episodes, climbing commands, domain
randomization and the success detectors."""

import math

import pytest
import torch

from mujica import robot
from mujica.config import ConfigError
from mujica.env import EnvConfig, MujicaEnv
from mujica.env import rewards as terms
from mujica.skills import CLIMB, SKILLS
from mujica.skills.climb import on_platform
from mujica.skills.recover import standing
from mujica.rotations import from_yaw


def mixed_grid(cfg: EnvConfig, num_envs: int = 9) -> EnvConfig:
    """One row per skill (moving on stairs, recovery on stairs, a pit), two levels: 3 robots each."""
    for key, value in (("ground", "'grid'"), ("num_envs", num_envs), ("terrain.num_levels", 2),
                       ("skills.move.rows", (1, 0, 0, 0, 0, 0)), ("skills.recover.rows", (1, 0, 0, 0, 0, 0)),
                       ("skills.climb.rows", 1)):
        cfg = cfg.override(f"{key}={value}")
    return cfg


@pytest.fixture
def mixed(small_cfg):
    return MujicaEnv(mixed_grid(small_cfg))


def test_each_robot_gets_its_rows_skill_indicator_and_episode_length(mixed):
    env = mixed
    row_skill = torch.tensor([SKILLS.index(s) for s, _ in env.terrain.rows])
    assert torch.equal(env.skill, row_skill[env.curriculum.rows])
    assert env.skill.bincount().tolist() == [3, 3, 3]
    zeta = env.get_observations()["policy"][:, -1]
    skills = env.cfg.skills
    expected = torch.tensor([skills.move.indicator, skills.climb.indicator, skills.recover.indicator])[env.skill]
    assert torch.equal(zeta, expected)
    assert torch.equal(env.max_episode_steps, torch.tensor([1000, 1000, 300])[env.skill])  # 20, 20, 6 s at 50 Hz


def test_indicators_must_differ():
    with pytest.raises(ConfigError, match="indicator"):
        EnvConfig().override("skills.climb.indicator=0.0")


def test_recovery_rewards_on_constructed_state(small_cfg):
    env = MujicaEnv(small_cfg)
    r = env.cfg.rewards
    env.projected_gravity = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]] + [[0.0, 0.0, -1.0]] * 5)
    up = terms.upright(env)
    assert up[0] == pytest.approx(1.0)
    assert up[1] == pytest.approx(math.exp(-math.pi / r.gravity_sigma_sq), rel=1e-4)  # upside down
    assert up[2] == pytest.approx(math.exp(-math.pi / 2 / r.gravity_sigma_sq), rel=1e-4)  # on its side
    env.joint_pos = env.default_joint_pos.repeat(8, 1)
    env.joint_pos[3, 1] += 1.0  # one thigh 1 rad off
    env.joint_pos[:, 12:] = 5.0  # wheel angles do not count
    pose = terms.stand_pose(env)
    assert pose[0] == pytest.approx(1.0) and float(pose[1]) == 0.0 and float(pose[2]) == 0.0  # gated by tilt
    assert pose[3] == pytest.approx(math.exp(-1.0 / r.pose_sigma_sq))
    env.base_lin_vel_b = torch.zeros(8, 3)
    env.base_lin_vel_b[4] = torch.tensor([0.3, 0.4, 2.0])
    assert terms.base_lin_vel_xy(env)[4] == pytest.approx(0.25) and float(terms.base_lin_vel_xy(env)[0]) == 0.0


def test_rewards_and_costs_reach_only_their_skills(mixed):
    env = mixed
    recover, move = env.is_skill["recover"], env.is_skill["move"]
    thigh_or_calf_touched = torch.zeros(env.num_envs, dtype=torch.bool)
    for _ in range(150):  # recovery robots fall for 2 s, then lie on the stairs
        _, _, _, extras = env.step(torch.zeros(env.num_envs, 16))
        thigh_or_calf_touched |= terms.collision(env) > 0
        assert torch.all(extras["costs"][recover, 1] == 0)  # collision cost: skills i and ii only
    assert bool(thigh_or_calf_touched[recover].any())  # ... although their legs did touch
    sums = env.episode_sums
    assert torch.all(sums["recover/upright"][~recover] == 0) and torch.all(sums["recover/upright"][recover] > 0)
    assert torch.all(sums["move/track_lin_vel"][~move] == 0) and torch.all(sums["move/track_lin_vel"][move] > 0)
    assert torch.all(sums["climb/track_lin_vel"][env.skill != CLIMB] == 0)
    assert "track_ang_vel" not in env.skill_rewards["climb"]  # climbing does not track wz
    # the step reward is exactly the sum of the skill's own terms, each weight x dt x its value,
    # with the weights read from the skill's reward config (not from the env's own table)
    env.passive[:] = False
    assert not bool(env.diverged.any())
    values = {name: fn(env) for name, fn in terms.REWARDS.items()}
    weights = {s: env.cfg.skills[s].rewards.to_dict() for s in SKILLS}
    before = {k: v.clone() for k, v in sums.items()}
    reward = env._rewards()
    for i in range(env.num_envs):
        s = SKILLS[int(env.skill[i])]
        own = sum(w * env.dt * float(values[n][i]) for n, w in weights[s].items())
        assert float(reward[i]) == pytest.approx(own, rel=1e-5, abs=1e-7)
        for n, w in weights[s].items():
            if w != 0.0:
                term = float(sums[f"{s}/{n}"][i] - before[f"{s}/{n}"][i])
                assert term == pytest.approx(w * env.dt * float(values[n][i]), rel=1e-5, abs=1e-8), (i, n)
        for other in SKILLS:
            if other != s:
                assert all(float(sums[f"{other}/{n}"][i] - before[f"{other}/{n}"][i]) == 0 for n in env.skill_rewards[other])


def test_rewards_and_costs_logged_per_skill(small_cfg):
    env = MujicaEnv(mixed_grid(small_cfg).override("skills.move.episode_length_s=0.1")
                    .override("skills.climb.episode_length_s=0.1"))
    for _ in range(5):
        _, _, dones, extras = env.step(torch.zeros(env.num_envs, 16))
    log = extras["log"]
    for s in ("move", "climb"):
        for name in env.skill_rewards[s]:
            assert f"/reward/{s}/{name}" in log
        assert f"/cost/{s}/dc_motor" in log and f"/cost/{s}/collision" in log and f"/success/{s}" in log
    assert not any(k.startswith("/reward/recover/") for k in log)  # no recovery episode has ended yet


def test_recovery_starts_airborne_in_varied_postures_and_never_terminates(small_cfg):
    env = MujicaEnv(small_cfg.override("flat_skill=recover").override("num_envs=16"))
    rec = env.cfg.skills.recover
    assert torch.all(env.base_height >= rec.drop_height[0]) and torch.all(env.base_height <= rec.drop_height[1] + 1e-4)
    tilt = terms.tilt(env.projected_gravity)
    assert float(tilt.max()) > 2.0 and float(tilt.min()) < 1.0  # some nearly upside down, some not
    lo, hi = torch.tensor(robot.LEG_JOINT_RANGES).unbind(1)
    legs = env.joint_pos[:, : robot.NUM_LEG_JOINTS]
    assert torch.all(legs >= lo - 1e-4) and torch.all(legs <= hi + 1e-4)
    assert float((legs - env.default_joint_pos[:12]).abs().mean()) > 0.3  # far from the standing pose
    trunk_touched = torch.zeros(16, dtype=torch.bool)
    for step in range(1, 301):
        _, _, dones, extras = env.step(torch.ones(16, 16))
        if step <= 100:  # free fall: motors off
            # motors off: the dcmotors' gains are zero (what is left is rounding, ~1e-31 N*m)
            assert float(env.applied_torque.abs().max()) < 1e-9 and torch.all(extras["costs"] == 0)
        trunk_touched |= env.trunk_contact
        if step < 300:
            assert not bool(dones.any())
    assert bool(trunk_touched.any())  # robots landed on their backs, and the episode went on
    assert torch.all(dones == 1) and torch.all(extras["time_outs"])  # 6 s: all time-outs
    assert torch.all(env.base_height >= rec.drop_height[0])  # and back in the air for the next


def test_climbing_command_points_to_a_fixed_world_direction(mixed):
    env = mixed
    ids = env.is_skill["climb"].nonzero().flatten()
    lo, hi = env.cfg.skills.climb.speed
    speed = env.commands[ids, :2].norm(dim=1)
    assert torch.all(speed >= lo - 1e-5) and torch.all(speed <= hi + 1e-5)
    assert torch.all(env.commands[ids, 2] == 0)
    assert torch.all(env.commands[env.is_skill["recover"]] == 0)
    world_before = env.skill_states["climb"].velocity_w[ids].clone()
    turned = torch.tensor([0.7, -1.2, 2.5])
    env.sim.reset(ids, _standing_state(env, ids, turned))
    env._read_state()
    env._follow_commands()
    c, s = torch.cos(turned), torch.sin(turned)
    vx, vy = env.commands[ids, 0], env.commands[ids, 1]
    world = torch.stack([c * vx - s * vy, s * vx + c * vy], 1)  # the command back in the world frame
    assert torch.allclose(world, world_before, atol=1e-5)


def _standing_state(env, ids, yaw):
    from mujica.sim import ResetState

    n = len(ids)
    pos = env.base_pos[ids].clone()
    return ResetState(base_pos=pos, base_quat=from_yaw(yaw), joint_pos=env.default_joint_pos.repeat(n, 1),
                      joint_vel=torch.zeros(n, 16), base_lin_vel=torch.zeros(n, 3), base_ang_vel=torch.zeros(n, 3))


# --- domain randomization ------------------------------------------------------------------
def randomized(small_cfg, **kw):
    cfg = small_cfg.override("num_envs=64")
    for item in ("friction", "base_mass", "motor_gain", "external_force", "push"):
        cfg = cfg.override(f"randomization.{item}={kw.get(item, True)}")
    return MujicaEnv(cfg)


def test_randomized_parameters_within_ranges_and_in_the_simulator(small_cfg):
    env = randomized(small_cfg)
    dr, sim = env.randomizer, env.sim
    assert torch.all((dr.friction >= 0.5) & (dr.friction <= 0.9)) and float(dr.friction.std()) > 0.05
    assert torch.allclose(sim._friction[:, :, 0].float(), dr.friction[:, None].expand(-1, sim.model.ngeom))
    assert torch.all((dr.base_mass_bias >= -1) & (dr.base_mass_bias <= 3)) and float(dr.base_mass_bias.std()) > 0.5
    masses = sim._body_mass[:, sim._base_body].float()
    assert torch.allclose(masses, sim._nominal_base_mass + dr.base_mass_bias, atol=1e-5)
    assert torch.all((sim.motor_gain >= 0.8) & (sim.motor_gain <= 1.2)) and float(sim.motor_gain.std()) > 0.05
    assert torch.all(dr.force.abs() <= 10) and float(dr.force.abs().max()) > 5
    old = dr.friction.clone()
    env.reset_envs(torch.tensor([0, 1]))  # a new episode draws new values
    assert float(dr.friction[0]) != float(old[0]) and torch.equal(dr.friction[2:], old[2:])


def test_switched_off_randomization_keeps_the_nominal_model(small_cfg):
    env = randomized(small_cfg, friction=False, base_mass=False, motor_gain=False, external_force=False, push=False)
    assert torch.all(env.sim.motor_gain == 1) and torch.all(env.randomizer.force == 0)
    assert torch.allclose(env.sim._friction.float(), env.sim._nominal_friction.float().expand_as(env.sim._friction))


def test_forces_change_every_2_to_3_s_and_pushes_every_8_to_12_s(small_cfg):
    env = randomized(small_cfg)
    dr, dt = env.randomizer, env.dt
    forces, pushes = [dr.force.clone()], []
    qvel = env.sim._qvel
    for step in range(1, 1301):  # 26 s of randomizer steps (its timing does not depend on the physics)
        before, count = qvel[:, 0:3].clone(), dr.pushes_total
        dr.step()
        forces.append(dr.force.clone())
        if dr.pushes_total > count:
            delta = qvel[:, 0:3] - before
            for i in delta.abs().sum(1).nonzero().flatten().tolist():
                pushes.append((i, step * dt, delta[i]))
    forces = torch.stack(forces)
    assert torch.all(forces.abs() <= 10)
    assert torch.allclose(env.sim._base_force.float(), dr.force)  # what the simulator applies
    for i in range(env.num_envs):
        changes = (forces[1:, i] != forces[:-1, i]).any(1).nonzero().flatten().float() * dt
        gaps = changes[1:] - changes[:-1]
        assert len(changes) >= 8 and torch.all(gaps >= 2.0 - 1.5 * dt) and torch.all(gaps <= 3.0 + 1.5 * dt)
    for i in range(env.num_envs):
        times = torch.tensor([t for j, t, _ in pushes if j == i])
        assert 2 <= len(times) <= 3 and 8.0 - dt <= float(times[0]) <= 12.0 + dt
        assert torch.all((times[1:] - times[:-1] >= 8.0 - 1.5 * dt) & (times[1:] - times[:-1] <= 12.0 + 1.5 * dt))
    for _, _, delta in pushes:  # along x or y only, at most 1 m/s
        assert int((delta.abs() > 0).sum()) == 1 and float(delta[2]) == 0 and float(delta.abs().max()) <= 1.0 + 1e-6


def test_training_runs_with_full_randomization(small_cfg):
    env = randomized(small_cfg)
    for _ in range(50):
        obs, rew, _, _ = env.step(0.3 * torch.randn(64, 16))
    assert torch.isfinite(obs["critic"]).all() and torch.isfinite(rew).all()


# --- success detectors --------------------------------------------------------------------
def _stand(env, ids):
    env.projected_gravity[ids] = torch.tensor([0.0, 0.0, -1.0])
    env.joint_pos[ids] = env.default_joint_pos
    env.base_ang_vel_b[ids] = 0.0


def _fallen(env, ids):
    env.projected_gravity[ids] = torch.tensor([0.0, 0.0, 1.0])


def _run_recovery(env, stand_from_s, stand_until_s=99.0):
    """Drive the tracker through one recovery episode: lying until stand_from_s, standing until stand_until_s."""
    tracker = env.success
    tracker.reset(torch.arange(env.num_envs))
    env.projected_gravity = env.projected_gravity.clone()
    env.joint_pos, env.base_ang_vel_b = env.joint_pos.clone(), env.base_ang_vel_b.clone()
    for step in range(1, 301):
        env.episode_length_buf[:] = step
        t = step * env.dt
        ids = torch.arange(env.num_envs)
        (_stand if stand_from_s <= t - env.dt and t <= stand_until_s else _fallen)(env, ids)
        tracker.update(env)
    return bool(tracker.success(torch.tensor([0]), torch.tensor([True]))[0])


def test_recovery_success_needs_a_stable_stand_within_4_s_of_the_fall(small_cfg):
    env = MujicaEnv(small_cfg.override("flat_skill=recover"))
    assert standing(env).dtype == torch.bool
    assert _run_recovery(env, stand_from_s=4.0)  # 2 s after the fall, and held
    assert _run_recovery(env, stand_from_s=5.4)  # stood 3.4 s after the fall, held 0.5 s by 5.9 s
    assert not _run_recovery(env, stand_from_s=5.7)  # too late
    assert not _run_recovery(env, stand_from_s=4.0, stand_until_s=4.3)  # stood, fell again before 0.5 s
    assert not _run_recovery(env, stand_from_s=99.0)  # never


def test_climb_success_on_platform_within_3_s_and_stable(small_cfg):
    env = MujicaEnv(mixed_grid(small_cfg))
    climb = int(env.is_skill["climb"].nonzero()[0])
    row, level = env.curriculum.rows[climb], env.curriculum.levels[climb]
    centre = env.terrain.tile_origin(row[None], level[None])[0]
    in_pit = torch.tensor([centre[0], centre[1]])
    on_rim = torch.tensor([centre[0] + 2.0, centre[1]])  # 1 m past the pit's 2 m side
    env.base_pos = env.base_pos.clone()
    env.projected_gravity[:] = torch.tensor([0.0, 0.0, -1.0])
    env.trunk_contact = torch.zeros(env.num_envs, dtype=torch.bool)

    def run(out_at_s, fall_at_s=99.0):
        env.success.reset(torch.arange(env.num_envs))
        for step in range(1, 301):
            env.episode_length_buf[:] = step
            t = step * env.dt
            env.base_pos[climb, :2] = on_rim if out_at_s <= t - env.dt else in_pit
            env.trunk_contact[climb] = t > fall_at_s
            env.success.update(env)
        return bool(env.success.success(torch.tensor([climb]), torch.tensor([True]))[0])

    env.base_pos[climb, :2] = on_rim
    assert bool(on_platform(env)[climb])
    env.base_pos[climb, :2] = in_pit
    assert not bool(on_platform(env)[climb])
    assert not bool(on_platform(env)[env.is_skill["move"]].any())  # no pit, no platform
    assert run(out_at_s=2.0)
    assert not run(out_at_s=3.5)  # too slow
    assert not run(out_at_s=2.0, fall_at_s=2.5)  # out, but the trunk hit something before 1 s of stability


def test_move_success_holds_the_command_for_the_whole_episode(small_cfg):
    env = MujicaEnv(small_cfg)
    tracker = env.success
    env.commands[:] = torch.tensor([1.0, 0.0, 0.0])
    env.base_lin_vel_b = torch.zeros(8, 3)
    env.base_lin_vel_b[:, 0] = torch.tensor([1.0, 0.9, 0.8, 0.5, 1.0, 1.0, 1.0, 1.0])
    env.terminated = torch.zeros(8, dtype=torch.bool)
    for step in range(1, 1001):
        env.episode_length_buf[:] = step
        tracker.update(env)
    env.terminated[4] = True  # fell at the end
    full = lambda: ~env.terminated & (env.episode_length_buf >= env.max_episode_steps)  # noqa: E731
    ok = tracker.success(torch.arange(8), full())
    assert ok.tolist() == [True, True, True, False, False, True, True, True]
    env.episode_length_buf[5] = 500  # ended early (not by time-out)
    assert not bool(tracker.success(torch.tensor([5]), full()[5:6])[0])


def test_success_reported_in_extras_at_episode_end(small_cfg):
    env = MujicaEnv(small_cfg.override("skills.move.episode_length_s=0.1").override("init.base_vel_noise=0.0")
                    .override("skills.move.success_settle_s=0.0")
                    .override("commands.law='yaw_rate'"))  # commands as set here, not followed every step
    env.commands[:4] = torch.tensor([1.0, 0.0, 0.0])  # standing still under 1 m/s: failure
    env.commands[4:] = 0.0  # standing still when asked to: success
    for _ in range(5):
        _, _, dones, extras = env.step(torch.zeros(8, 16))
    assert torch.all(dones == 1) and extras["success"].dtype == torch.bool
    assert extras["success"].tolist() == [False] * 4 + [True] * 4
    assert extras["log"]["/success/move"] == 0.5


def test_a_checkpoint_from_when_skill_state_lived_on_the_env_loads(mixed):
    """env.climb_velocity_w, env.pit_depth, env.move_* are now the skills' own state: old keys still load."""
    env = mixed
    state = env.state_dict()
    climb = env.skill_states["climb"]
    former = {f"env.{old}": state["tensors"].pop(f"skill:climb.{new}") for old, new in climb.FORMER.items()}
    state["tensors"].update({k: v + 1.0 for k, v in former.items()})
    env.load_state_dict(state)
    assert torch.equal(climb.velocity_w, former["env.climb_velocity_w"] + 1.0)
    assert torch.equal(climb.pit_depth, former["env.pit_depth"] + 1.0)
