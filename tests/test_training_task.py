"""The training task's rules that decide whether climbing and recovery can be learned and measured
(issue 14): what ends an episode, how commands last, when success clocks start, which episodes
count, how the curriculum judges tracking, how P3O accounts for its constraints."""

import math

import pytest
import torch

from mujica import robot
from mujica.env import EnvConfig, MujicaEnv
from mujica.env.curriculum import Curriculum, CurriculumConfig, commanded_displacement
from mujica.skills import CLIMB, SKILLS
from mujica.config import ConfigError
from mujica.learn.p3o import P3O, P3OConfig, p3o_loss

from test_skills import mixed_grid


# --- 1. climbing does not end on head contact ------------------------------------------------------
def test_head_contact_does_not_end_a_climbing_episode_base_contact_does(small_cfg):
    """The paper ends episodes on base collisions only: the head, which meets a ledge first, may
    touch. A robot held nose-down with only its head on the ground goes on; its base there ends it."""
    from mujica.sim import ResetState

    assert EnvConfig().terminate_on_contact == ("base",)
    env = MujicaEnv(small_cfg.override("num_envs=2"))
    env.assign_skills(torch.full((2,), CLIMB))
    env.restart()
    nose_down = torch.tensor([[math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0]]).repeat(2, 1)
    # head sphere 0.293 m ahead of the base centre, radius 6 cm; the base box 0.188 m long
    height = torch.tensor([0.35, 0.17])  # head just touching / base end in the ground
    env.sim.reset(torch.arange(2), ResetState(
        base_pos=torch.stack([torch.zeros(2), torch.zeros(2), height], 1), base_quat=nose_down,
        joint_pos=env.default_joint_pos.repeat(2, 1), joint_vel=torch.zeros(2, 16),
        base_lin_vel=torch.zeros(2, 3), base_ang_vel=torch.zeros(2, 3)))
    env._read_state()
    head, base = robot.SEGMENTS.index("head"), robot.SEGMENTS.index("base")
    assert bool(env.contact[0, head]) and not bool(env.contact[0, base])
    assert bool(env.contact[1, base])
    assert env.trunk_contact.tolist() == [False, True]  # what ends an episode
    _, _, dones, _ = env.step(torch.zeros(2, 16))
    assert not bool(dones[0]) and bool(env.contact[0, head])  # still on its head, going on


# --- 2. moving's curriculum judges like with like -----------------------------------------------------
def _ideal_tracker_paths(n: int, steps: int, dt: float, generator: torch.Generator):
    """(displacement, path length, ideal displacement) of robots tracking random (vx, vy, wz)
    commands exactly, resampled halfway as training does."""
    yaw = torch.zeros(n)
    xy, ideal = torch.zeros(n, 2), torch.zeros(n, 2)
    path = torch.zeros(n)
    for t in range(steps):
        if t % (steps // 2) == 0:
            cmd = 2.0 * torch.rand(n, 3, generator=generator) - 1.0
        ideal += commanded_displacement(yaw, cmd, dt)
        c, s = torch.cos(yaw), torch.sin(yaw)  # the robot's own motion: its heading turns at wz
        xy += torch.stack([c * cmd[:, 0] - s * cmd[:, 1], s * cmd[:, 0] + c * cmd[:, 1]], 1) * dt
        path += cmd[:, :2].norm(dim=1) * dt
        yaw = yaw + cmd[:, 2] * dt
    return xy.norm(dim=1), path, ideal.norm(dim=1)


def test_an_ideal_tracker_is_never_demoted_and_a_standing_robot_is():
    n, g = 2000, torch.Generator().manual_seed(0)
    distance, path, ideal = _ideal_tracker_paths(n, 1000, 0.02, g)
    cur = Curriculum(CurriculumConfig(), ["move"], ["flat"], n, 10, g, [False], [True])
    start = torch.full((n,), 5)
    cur.levels[:] = start
    survived = torch.ones(n)
    cur.update(torch.arange(n), distance, ideal, survived, tile_size=8.0, at_goal=torch.zeros(n, dtype=torch.bool))
    assert bool((cur.levels >= start).all())  # not one perfect tracker goes down
    lagged_by_path = (distance < 0.5 * path).float().mean()
    assert lagged_by_path > 0.2  # the path-length rule demoted a large share of them
    cur.levels[:] = start
    cur.update(torch.arange(n), torch.zeros(n), ideal, survived, 8.0, torch.zeros(n, dtype=torch.bool))
    moving = ideal >= CurriculumConfig().min_target
    assert bool((cur.levels[moving] == 4).all())  # standing still when told to move: down
    assert bool((cur.levels[~moving] == 5).all())  # a target under min_target moves no robot


def _heading_law_episodes(n: int, generator: torch.Generator, episode_s: float = 20.0, dt: float = 0.02):
    """(displacement, ideal displacement) of ideal trackers of training's moving commands (the heading
    law, mujica/skills/move.py), a draw at the start and every resample_time_s, as the env draws them."""
    from mujica.env.config import CommandConfig
    from mujica.skills.move import heading_commands, heading_draw

    c = CommandConfig()
    yaw = torch.pi * (2.0 * torch.rand(n, generator=generator) - 1.0)
    xy, ideal, direction = torch.zeros(n, 2), torch.zeros(n, 2), torch.zeros(n)
    steps, every = round(episode_s / dt), round(c.resample_time_s / dt)
    for t in range(steps):
        if t % every == 0:
            draw = heading_draw(c, n, generator, torch.full((n,), t == 0), direction)
            direction = draw["direction"]
        cmd = heading_commands(c, draw["travel"], draw["heading"], draw["spin"], yaw)
        ideal += commanded_displacement(yaw, cmd, dt)  # the env's sum (mujica/env/env.py)
        cos, sin = torch.cos(yaw), torch.sin(yaw)  # the tracker's own motion: its body-frame command, exactly
        xy += torch.stack([cos * cmd[:, 0] - sin * cmd[:, 1], sin * cmd[:, 0] + cos * cmd[:, 1]], 1) * dt
        yaw = yaw + cmd[:, 2] * dt
    return xy.norm(dim=1), ideal.norm(dim=1)


def test_under_trainings_commands_an_ideal_tracker_is_promoted_and_a_standing_robot_demoted():
    """On every row a curriculum moves by distance: moving's five terrains under the heading law, the
    pits under climbing's law (a world-fixed speed of 0.5-1 m/s for its 20 s episode)."""
    from mujica.terrain import ORDINARY_TERRAINS

    n, g = 4000, torch.Generator().manual_seed(0)
    distance, ideal = _heading_law_episodes(n, g)
    assert torch.allclose(distance, ideal, atol=1e-3)  # the env's sum is the tracker's own displacement
    climb = (0.5 + 0.5 * torch.rand(n, generator=g)) * 20.0
    rows = [("move", t) for t in ORDINARY_TERRAINS] + [("climb", "pit")]
    for skill, terrain in rows:
        d = climb if skill == "climb" else distance
        shares = {}
        for name, covered in (("ideal", d), ("standing", torch.zeros(n))):
            cur = Curriculum(CurriculumConfig(), [skill], [terrain], n, 20, g, [False], [skill == "move"])
            cur.levels[:] = 5
            cur.update(torch.arange(n), covered, d, torch.ones(n), 8.0, torch.zeros(n, dtype=torch.bool))
            shares[name] = ((cur.levels > 5).float().mean().item(), (cur.levels < 5).float().mean().item())
        assert shares["ideal"][0] >= 0.95 and shares["ideal"][1] <= 0.05, (skill, terrain, shares)
        assert shares["standing"][1] >= 0.9, (skill, terrain, shares)


def test_the_heading_law_asks_for_every_direction_and_stand_still():
    """Forward, sideways and backwards in the body frame, steering and spinning, and exact zeros."""
    from mujica.env.config import CommandConfig
    from mujica.skills.move import heading_commands, heading_draw

    c, n, g = CommandConfig(), 20000, torch.Generator().manual_seed(1)
    draw = heading_draw(c, n, g, torch.ones(n, dtype=torch.bool), torch.zeros(n))
    yaw = draw["heading"].nan_to_num(0.0)  # a robot that has turned to its target heading
    cmd = heading_commands(c, draw["travel"], draw["heading"], draw["spin"], yaw)
    moving = cmd[:, :2].norm(dim=1) > 0
    angle = torch.atan2(cmd[moving, 1], cmd[moving, 0]).abs()
    for lo, hi in ((0.0, 0.5), (1.2, 1.9), (2.6, 3.15)):  # ahead, to the side, behind
        assert ((angle >= lo) & (angle < hi)).float().mean() > 0.1
    zero = (cmd.abs().sum(1) == 0).float().mean()
    assert 0.08 < zero < 0.12  # stand_fraction's exact zeros
    steer = ~torch.isnan(draw["heading"])
    assert abs(steer.float().mean() - c.heading_fraction * (1 - c.stand_fraction)) < 0.02
    assert torch.allclose(cmd[steer, 2], torch.zeros(int(steer.sum())), atol=1e-5)  # on its heading: no turn
    assert cmd[~steer & moving, 2].abs().max() > 0.9  # the spinning draws turn at up to 1 rad/s


def test_the_env_sums_the_ideal_trackers_displacement(small_cfg):
    env = MujicaEnv(small_cfg)
    env.commands[:] = torch.tensor([0.5, 0.0, 0.0])
    start_xy = env.commanded_xy.clone()
    yaw0 = torch.atan2(2 * (env.base_quat[:, 0] * env.base_quat[:, 3]), 1 - 2 * env.base_quat[:, 3] ** 2)
    env.command_script = lambda e: None  # hold this command
    for _ in range(10):
        env.step(torch.zeros(8, 16))
    moved = env.commanded_xy - start_xy
    assert torch.allclose(moved.norm(dim=1), torch.full((8,), 0.1), atol=1e-4)  # 10 x 0.02 s at 0.5 m/s
    heading = torch.atan2(moved[:, 1], moved[:, 0])
    assert torch.allclose(torch.cos(heading - yaw0), torch.ones(8), atol=0.05)  # along the robot's heading


# --- 3. a climbing command lasts its episode --------------------------------------------------------
def test_climbing_keeps_its_direction_past_the_moving_resample_time(small_cfg):
    env = MujicaEnv(mixed_grid(small_cfg.override("commands.resample_time_s=0.1")))
    climb, move = env.is_skill["climb"], env.is_skill["move"]
    world, moving = env.skill_states["climb"].velocity_w[climb].clone(), env.commands[move].clone()
    for _ in range(10):  # 0.2 s: two moving resamples
        env.step(torch.zeros(env.num_envs, 16))
    fresh = env.episode_length_buf[climb] == 10  # no climbing episode restarted meanwhile
    assert fresh.all()
    assert torch.equal(env.skill_states["climb"].velocity_w[climb], world)
    assert not torch.equal(env.commands[move], moving)  # while moving's commands were redrawn


# --- 4. the climbing clock starts near the wall -----------------------------------------------------
def test_climbing_clock_starts_where_the_evaluation_starts_its_robots(small_cfg):
    env = MujicaEnv(mixed_grid(small_cfg))
    ids = env.is_skill["climb"].nonzero().flatten()
    cfg = env.cfg.skills.climb
    speed = env.skill_states["climb"].velocity_w[ids].norm(dim=1)
    direction = env.skill_states["climb"].velocity_w[ids] / speed[:, None]
    delay = env.success.delay_s[ids]
    # walk from each robot along its command: where the ground rises is its wall
    for i, robot_id in enumerate(ids):
        d = torch.arange(1, 400) * 0.02
        points = env.base_pos[robot_id, :2] + d[:, None] * direction[i]
        rise = env.terrain.height(points) - env.start_ground[robot_id]
        wall = float(d[(rise > 0.5 * env.skill_states["climb"].pit_depth[robot_id]).nonzero()[0]])
        expected = max(0.0, wall - cfg.clock_start_distance) / float(speed[i])
        assert float(delay[i]) == pytest.approx(expected, abs=0.05 / float(speed[i]) + 1e-4)
    assert bool((env.success.delay_s[~env.is_skill["climb"]] == 0).all())
    # a hold begun after the delay + 3 s window fails, one begun inside it succeeds
    t = env.success
    robot_id = int(ids[delay.argmax()])
    late = float(t.delay_s[robot_id]) + cfg.success_within_s
    for begin, ok in ((late - 0.2, True), (late + 0.2, False)):
        t.reset(torch.tensor([robot_id]))
        t.delay_s[robot_id] = float(delay.max())
        steps = round((begin + cfg.success_hold_s) / env.dt) + 2
        for step in range(1, steps):
            at_goal = torch.zeros(env.num_envs, dtype=torch.bool)
            at_goal[robot_id] = step * env.dt >= begin
            t.update_from(at_goal, torch.full((env.num_envs,), step), torch.zeros(env.num_envs))
        assert bool(t.reached[robot_id]) is ok


# --- 7. every recovery episode starts with its fall ------------------------------------------------
def test_spread_starts_keep_recovery_falls_and_count_only_full_episodes(small_cfg):
    env = MujicaEnv(mixed_grid(small_cfg, num_envs=18))
    env.spread_episode_starts()
    rec = env.is_skill["recover"]
    assert bool((env.episode_length_buf[rec] == 0).all())  # in the air, motors off, from the start
    assert bool((env.episode_step_limit[rec] > env.passive_steps[rec]).all())
    assert bool((env.episode_step_limit[rec] <= env.passive_steps[rec] + env.max_episode_steps[rec]).all())
    assert len(set(env.episode_step_limit[rec].tolist())) > 1  # ... but ending at spread times
    assert not bool(env.full_episode.any())
    seen_passive = torch.zeros(env.num_envs, dtype=torch.bool)
    for _ in range(int((env.passive_steps + env.max_episode_steps).max()) + 2):  # the longest first episode
        _, _, dones, extras = env.step(torch.zeros(env.num_envs, 16))
        seen_passive |= env.passive
        ended = extras["episodes"]
        if len(ended["env_ids"]):
            assert torch.equal(ended["full"], torch.zeros_like(ended["full"])) or bool(ended["full"].any())
    assert bool(seen_passive[rec].all())
    assert bool(env.full_episode[rec].all())  # their second episodes are full ones


def test_the_first_recovery_episodes_end_at_every_point_of_an_episode_cycle(small_cfg):
    env = MujicaEnv(mixed_grid(small_cfg, num_envs=18))
    rec = env.is_skill["recover"]
    cycle = int(env.max_episode_steps[rec][0])
    motors_on = []
    for _ in range(40):  # fresh draws: 40 x the recovery robots
        env.spread_episode_starts()
        motors_on.append(env.episode_step_limit[rec] - env.passive_steps[rec])
    motors_on = torch.cat(motors_on).float()
    # the later episodes' phases are these ends modulo the cycle: uniform over all of it, not two thirds
    assert motors_on.min() >= 1 and motors_on.max() <= cycle
    assert float(motors_on.max()) > 0.9 * cycle and float(motors_on.min()) < 0.1 * cycle
    assert abs(float(motors_on.mean()) / cycle - 0.5) < 0.08


# --- 9. success counts full episodes only -----------------------------------------------------------
def test_a_spread_first_moving_episode_is_not_counted_as_a_success(small_cfg):
    env = MujicaEnv(small_cfg.override("skills.move.success_settle_s=0.0").override("skills.move.success_tolerance=10.0"))
    env.spread_episode_starts()
    env.episode_length_buf[:] = env.max_episode_steps - 3  # three steps from the end
    env.command_script = lambda e: e.commands.zero_()  # with a 10 m/s tolerance: a sure success
    logs = []
    for _ in range(3):
        _, _, dones, extras = env.step(torch.zeros(8, 16))
        logs.append(extras["log"])
    assert bool(dones.all())
    assert bool(extras["success"].all())  # the rule itself says yes...
    assert not bool(extras["episodes"]["full"].any())
    assert "/success/move" not in logs[-1]  # ... but a 3-step episode is not counted


# --- 5, 6. P3O: Eq. 10's units, J_C where the cost applies (the kappa ramp: test_p3o_hooks.py) -------------
def _agent(**fields) -> P3O:
    cfg = P3OConfig(num_mini_batches=1, num_learning_epochs=1, **fields)
    return P3O(3, 5, 2, 2, cfg, (8,), (8,), 1.0, num_envs=4, num_steps=3,
               generator=torch.Generator().manual_seed(0), cost_critic_hidden_dims=(8,))


def _rollout(agent: P3O, applies: torch.Tensor, scale: float = 1.0) -> None:
    g = torch.Generator().manual_seed(1)
    for _ in range(3):
        obs = torch.randn(4, 5, generator=g)
        agent.act(obs[:, :3], obs)
        costs = scale * torch.rand(4, 2, generator=g) * applies
        agent.process_env_step(torch.randn(4, generator=g), costs, torch.zeros(4), torch.zeros(4),
                               cost_applies=applies)
    agent.compute_returns(torch.randn(4, 5, generator=g))


def test_constraint_rate_is_averaged_where_the_cost_applies():
    applies = torch.tensor([[1.0, 1.0], [1.0, 0.0], [1.0, 0.0], [1.0, 1.0]])  # cost 2 on half the robots
    agent = _agent()
    _rollout(agent, applies)
    raw = agent.storage.raw_costs.clone()
    out = agent.update()
    expected = raw[..., 1].sum() / (applies[:, 1].sum() * 3)
    assert out["mean_cost_1"] == pytest.approx(float(expected), rel=1e-5)
    assert out["mean_cost_0"] == pytest.approx(float(raw[..., 0].mean()), rel=1e-5)


def test_cost_surrogate_is_averaged_over_the_robot_steps_the_cost_applies_to():
    """L_Ci over J_Ci's robot-steps: a cost on a quarter of the batch pushes with its whole weight,
    and the robot-steps it does not cover carry no cost advantage (no noise on them)."""
    applies = torch.tensor([[1.0, 1.0], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0]])  # cost 2 on robot 0 only
    agent, whole = _agent(), _agent(cost_surrogate_over="batch")
    for a in (agent, whole):
        _rollout(a, applies)
    adv, old = agent.storage.cost_advantages[..., 1], whole.storage.cost_advantages[..., 1]
    assert torch.equal(adv[:, 1:], torch.zeros(3, 3))  # robots 1-3: nothing
    assert float(adv[:, 0].mean()) == pytest.approx(0.0, abs=1e-6)  # centred over robot 0's steps
    assert float(adv[:, 0].abs().sum()) > 0
    assert float(old[:, 1:].abs().sum()) > 0  # over the batch, robots 1-3 got a share of the centring
    # the surrogate with ratios r: mean over robot 0's 3 steps, not over all 12
    ratio = torch.linspace(0.9, 1.1, 12)
    lp = ratio.log()
    cadv = agent.storage.cost_advantages.flatten(0, 1)
    mask = agent.storage.cost_applies.flatten(0, 1)
    _, info = p3o_loss(lp, torch.zeros(12), torch.zeros(12), cadv, torch.zeros(2), 1.0, 0.99, (0.1, 0.1), 0.2, mask)
    mine = mask[:, 1].bool()
    expected = torch.max(cadv[mine, 1] * ratio[mine], cadv[mine, 1] * ratio[mine].clamp(0.8, 1.2)).mean()
    assert float(info["cost_surrogate"][1]) == pytest.approx(float(expected), rel=1e-5)
    _, none = p3o_loss(lp, torch.zeros(12), torch.zeros(12), cadv, torch.zeros(2), 1.0, 0.99, (0.1, 0.1), 0.2,
                       torch.zeros(12, 2))
    assert none["cost_surrogate"].tolist() == [0.0, 0.0]  # a minibatch without the cost's robot-steps


def test_cost_advantages_keep_their_units_and_the_gate_follows_the_excess():
    """Eq. 10: L_C + (1-gamma)(J_C - delta), both in the cost's own units: scaling every cost by 10
    scales the centred cost advantages by 10 (the std-scaled ones would not move)."""
    applies = torch.ones(4, 2)
    a, b = _agent(), _agent()
    s1, s2 = _agent(cost_advantage="scaled"), _agent(cost_advantage="scaled")
    for agent in (a, b, s1, s2):  # cost values 0: the advantages are the discounted costs themselves
        for p in agent.cost_critics.parameters():
            p.data.zero_()
    _rollout(a, applies), _rollout(b, applies, scale=10.0)
    assert torch.allclose(b.storage.cost_advantages, 10 * a.storage.cost_advantages, rtol=1e-3, atol=1e-4)
    assert torch.allclose(a.storage.cost_advantages.flatten(0, 1).mean(0), torch.zeros(2), atol=1e-6)
    _rollout(s1, applies), _rollout(s2, applies, scale=10.0)
    assert torch.allclose(s2.storage.cost_advantages, s1.storage.cost_advantages, atol=1e-4)


def test_cost_critics_are_not_clipped_to_the_reward_critics_step():
    agent = _agent(clip_param=0.2)
    values, old = torch.tensor([[0.0]]), torch.tensor([[0.0]])
    returns = torch.tensor([[30.0]])
    clipped = agent._value_loss(values + 1.0, old, returns, True)
    free = agent._value_loss(values + 1.0, old, returns, False)
    assert float(free) == pytest.approx(29.0 ** 2)
    assert float(clipped) == pytest.approx(29.8 ** 2)  # the clipped loss would hold it within 0.2


# --- recovery's goal is reachable: the standing pose's own sag, the curriculum under exploration noise ---------
def test_a_robot_standing_on_the_default_targets_meets_the_standing_test(small_cfg):
    """PD at Kp 40 sags under the robot's weight: the default pose's targets leave the legs 0.57 rad
    (norm) off the pose. The success test must call that standing, or recovery can never succeed."""
    from mujica.skills.recover import standing

    env = MujicaEnv(small_cfg.override("num_envs=32").override("commands.lin_vel_x=(0.0, 0.0)")
                    .override("commands.lin_vel_y=(0.0, 0.0)").override("commands.ang_vel_z=(0.0, 0.0)"))
    env.restart()
    share = []
    for step in range(100):
        env.step(torch.zeros(32, 16))
        if step >= 50:  # settled
            share.append(standing(env).float().mean())
    assert float(torch.stack(share).mean()) >= 0.9


def test_the_recovery_curriculum_does_not_ask_for_steadiness(small_cfg):
    from mujica.skills.recover import in_standing_pose, standing

    env = MujicaEnv(mixed_grid(small_cfg))
    env.projected_gravity = torch.tensor([[0.0, 0.0, -1.0]]).repeat(env.num_envs, 1)
    env.joint_pos = env.default_joint_pos.repeat(env.num_envs, 1)
    env.base_ang_vel_b = torch.tensor([[2.0, 0.0, 0.0]]).repeat(env.num_envs, 1)  # rocking, as noise makes it
    assert not bool(standing(env).any())
    assert bool(in_standing_pose(env).all())
    env.success.at_goal = torch.zeros(env.num_envs, dtype=torch.bool)
    goal = env._curriculum_goal()
    assert torch.equal(goal, env.is_skill["recover"])  # recovery robots by their pose; others by their own rule
