"""The P3O runner's rollout: observation windows at episode boundaries, the estimator's o_{t+1}, its
hidden states and episode starts, the deployable policy."""

import torch

from mujica import robot
from mujica.env import MujicaEnv
from mujica.learn.runner import P3ORunner
from mujica.presets import preset


def make_runner(small_cfg, **env):
    cfg = preset("cpu").override("num_steps_per_env=6").override("device='cpu'")
    env_cfg = small_cfg.override("skills.move.episode_length_s=0.08")  # 4 steps: episodes end inside a rollout
    cfg = cfg.override(f"env={env_cfg.to_dict()!r}")
    return P3ORunner(MujicaEnv(cfg.env), cfg, log_dir=None)


def test_windows_hold_only_the_current_episode_and_o_next_is_the_terminal_one(small_cfg):
    runner = make_runner(small_cfg)
    runner.env.episode_length_buf[:] = 0  # deterministic episode ends: after steps 4 (index 3)
    runner._collect()
    d = runner.est_data
    # step 4 (index 4) is the first of a new episode: all 6 frames are its first observation
    window = d["history"][4]
    assert torch.equal(window, window[:, -1:].expand_as(window))
    # step 3 (index 3) is the last of the old episode: its window holds 4 distinct frames, padded
    # with the episode's first observation, and none from the new episode
    old = d["history"][3]
    assert torch.equal(old[:, 0], old[:, 2]) and not torch.equal(old[:, 2], old[:, 3])
    assert not torch.equal(old[:, -1], window[:, -1])
    # the estimator's o_{t+1} at the episode end is the terminal observation, not the respawn
    assert not torch.allclose(d["next_obs"][3], d["history"][4][:, -1])
    assert torch.allclose(d["next_obs"][2], d["history"][3][:, -1])  # inside an episode: the next frame
    assert torch.all(d["valid"])


def test_the_rollout_stores_the_hidden_states_the_update_replays(small_cfg):
    runner = make_runner(small_cfg)
    runner.env.episode_length_buf[:] = 0  # every episode starts at step 0 and again at step 4
    runner._collect()
    d, est = runner.est_data, runner.estimator.estimator
    assert d["starts"][0].all() and d["starts"][4].all() and not d["starts"][[1, 2, 3, 5]].any()
    assert not d["hidden"][d["starts"]].any()  # an episode starts with no memory
    with torch.no_grad():
        for t in range(5):  # h_{t-1} of each step is the step before's h_t: the recurrence the update replays
            h = torch.where(d["starts"][t + 1, :, None], 0.0, est(d["history"][t], d["hidden"][t])[1])
            torch.testing.assert_close(h, d["hidden"][t + 1], rtol=0, atol=1e-6)
        out = est.sequence(d["history"], d["hidden"][0], d["starts"])
    torch.testing.assert_close(est.split(out[-1]), runner.policy.last_estimate, rtol=0, atol=1e-6)
    stats = runner._update_estimator()
    assert all(v == v for v in stats.values())


def test_inference_policy_matches_the_training_actor(small_cfg):
    runner = make_runner(small_cfg)
    runner.learn(1)
    policy = runner.get_inference_policy()
    obs = runner.env.get_observations()
    actions = policy(obs)
    assert actions.shape == (8, 16) and torch.isfinite(actions).all()
    est = runner.estimator.estimator
    features = est.to_features(est(policy.history.data)[0])  # a fresh policy's first step: zero hidden state
    expected = runner.alg.policy_inference(torch.cat([features, obs["policy"]], 1))
    assert torch.allclose(actions, expected)
    assert set(policy.last_estimate) == {"velocity", "collision_logits", "wheel_distance", "latent"}


def test_sampled_inference_policy_draws_around_the_mean_with_the_actor_std(small_cfg):
    runner = make_runner(small_cfg)
    runner.learn(1)
    obs = runner.env.get_observations()
    mean = runner.get_inference_policy()(obs)
    draws = torch.stack([runner.get_inference_policy(sampled=True, seed=s)(obs) for s in range(200)])
    std = runner.alg.model.std.detach()
    assert torch.allclose(draws.mean(0), mean, atol=4 * float(std.max()) / 200 ** 0.5)
    assert torch.allclose(draws.std(0).mean(0), std, rtol=0.2)
    again = runner.get_inference_policy(sampled=True, seed=0)(obs)
    assert torch.equal(again, draws[0])  # seeded: an evaluation repeats exactly


def test_the_envelope_loss_reads_each_steps_motors_and_motors_on_robots(small_cfg):
    """p3o.envelope.coef: the rollout stores MujicaEnv.action_envelope of every step, whose
    affine torque at the sampled action is the one the motors were asked for at the first substep."""
    cfg = preset("cpu").override("num_steps_per_env=4").override("device='cpu'").override("p3o.envelope.coef=1.0")
    runner = P3ORunner(MujicaEnv(small_cfg), cfg.override(f"env={small_cfg.to_dict()!r}"), log_dir=None)
    env = runner.env
    env.assign_skills(torch.tensor([0, 2] * 4))  # move, recover, ...
    env.reset_envs(torch.arange(8))
    env.episode_length_buf[:] = 0  # recovery robots in their passive fall, the others' motors on
    assert (env.passive_steps > 0).any() and (env.passive_steps == 0).any()
    q, qd, gain = env.joint_pos.clone(), env.joint_vel.clone(), env.sim.motor_gain.clone()
    runner._collect()
    s = runner.alg.storage
    slope, offset, _, _ = s.inputs["envelope"][0].unbind(1)
    asked = env.motor.desired_torque(env.motor.targets(s.actions[0]), q, qd, gain)
    torch.testing.assert_close((slope * s.actions[0] + offset) * torch.tensor(robot.PEAK_TORQUE), asked,
                               rtol=0, atol=1e-3)
    assert torch.equal(s.inputs["envelope_active"][0].bool(), env.passive_steps == 0)
    logs = runner.alg.update()
    assert logs["envelope_excess"] >= 0.0
