"""Stage 2: the skill selector over the frozen stage-1 policy (mujica/learn/selector/)."""

import os

import pytest
import torch

from conftest import TINY_RUN
from mujica.cli import main
from mujica.config import ConfigError
from mujica.env import observations
from mujica.env.observations import SELECTOR_OBS
from mujica.skills import SKILLS
from mujica.learn.checkpoint import CheckpointError
from mujica.learn.policy import load_policy
from mujica.learn.selector import (SelectorConfig, SelectorEnv, SkillDistribution, check_pairing, load_selector,
                                   stage2_env)
from mujica.learn.selector.imitation import anchor_log_prob, frozen_actor, imitate, label_weights
from mujica.train import train


def tiny_selector_cfg(policy: str, log_root, **extra) -> SelectorConfig:
    cfg = SelectorConfig(policy=policy)
    for item in (*TINY_RUN, f"log_root={str(log_root)!r}", *(f"{k}={v!r}" for k, v in extra.items())):
        cfg = cfg.override(item)
    return cfg


@pytest.fixture(scope="module")
def stage1(tiny_runs):
    return os.path.join(tiny_runs["p3o"].log_dir, "policy.pt")


def test_skill_distribution_is_a_categorical_over_the_skills():
    dist = SkillDistribution(1)
    logits = torch.randn(64, len(SKILLS))
    dist.update(logits)
    reference = torch.distributions.Categorical(logits=logits)
    choice = dist.sample()
    assert choice.shape == (64, 1) and set(choice.flatten().long().tolist()) <= {0, 1, 2}
    assert torch.allclose(dist.log_prob(choice), reference.log_prob(choice[:, 0].long()))
    assert torch.allclose(dist.entropy, reference.entropy())
    assert torch.equal(dist.deterministic_output(logits)[:, 0].long(), logits.argmax(1))
    other = torch.randn(64, len(SKILLS))
    expected = torch.distributions.kl_divergence(reference, torch.distributions.Categorical(logits=other))
    assert torch.allclose(dist.kl_divergence((logits,), (other,)), expected, atol=1e-6)


def test_stage2_environment_rewards_tracking_only_commands_every_robot_and_ends_no_episode_on_a_fall():
    env = stage2_env()
    for skill in SKILLS:
        weights = env.skills[skill].rewards.nonzero()
        assert weights == {"track_lin_vel": env.skills.move.rewards.track_lin_vel,
                           "track_ang_vel": env.skills.move.rewards.track_ang_vel}, skill
    assert env.terminate_on_contact == ()
    assert env.skills.recover.commanded and env.skills.recover.episode_length_s == env.skills.move.episode_length_s


def test_commanded_recovery_robots_get_moving_commands(small_cfg):
    from mujica.env import MujicaEnv

    stage1_env = MujicaEnv(small_cfg.override("flat_skill='recover'"))
    assert torch.count_nonzero(stage1_env.commands) == 0
    env = MujicaEnv(small_cfg.override("flat_skill='recover'").override("skills.recover.commanded=True"))
    assert torch.count_nonzero(env.commands[:, :2].norm(dim=1)) >= 4  # 8 robots, a few below zero_below


def test_moving_robots_keep_their_commands_beside_commanded_recovery_robots(small_cfg):
    """Stage 2 commands recovery with moving's sampler: it must leave the moving robots' commands be
    (it once zeroed them, so stage 2's moving robots were all told to stand still)."""
    from mujica.env import MujicaEnv
    from mujica.skills import MOVE, RECOVER

    env = MujicaEnv(small_cfg.override("num_envs=16").override("skills.recover.commanded=True"))
    skill = torch.tensor([MOVE, RECOVER] * 8)
    env.assign_skills(skill)
    env.restart()
    env.step(torch.zeros(16, env.num_actions))  # commands follow the heading law every step
    for s in (MOVE, RECOVER):
        speeds = env.commands[skill == s, :2].norm(dim=1)
        assert torch.count_nonzero(speeds) >= 4, (SKILLS[s], speeds)  # 8 robots each, a few stand still


def _selector_env(stage1, small_cfg, n=8):
    from mujica.env import MujicaEnv
    from mujica.learn.policy import policy_env_config

    spec = load_policy(stage1).spec
    env = MujicaEnv(policy_env_config(spec, stage2_env(small_cfg.override(f"num_envs={n}"))))
    return SelectorEnv(env, load_policy(stage1, num_envs=n), history=6)


def test_the_frozen_policy_acts_with_the_chosen_skills_indicator(stage1, small_cfg):
    senv = _selector_env(stage1, small_cfg)
    zetas = [senv.policy.spec["skill_indicators"][s] for s in SKILLS]
    choice = torch.tensor([0, 1, 2, 0, 1, 2, 2, 1]).float()[:, None]
    obs, _, _, _ = senv.step(choice)
    seen = senv.policy.history.data[:, -1, observations.INDICATOR_INDEX]  # what the policy read this step
    expected = torch.tensor([zetas[int(k)] for k in choice])
    assert torch.allclose(seen, expected)
    assert torch.allclose(senv.env.zeta[:, 0], expected)  # and the critic's copy
    assert obs["selector"].shape == (8, 6 * SELECTOR_OBS) and obs["critic"].shape[1] == observations.NUM_CRITIC_OBS


def test_switches_and_choices_are_counted(stage1, small_cfg):
    senv = _selector_env(stage1, small_cfg)
    senv.env.passive[:] = False
    for k in (0, 1, 1, 2):
        senv.env.passive[:] = False
        senv._count(torch.full((8,), k))
    assert torch.equal(senv.switches, torch.full((8,), 2.0))  # 0 -> 1 and 1 -> 2
    stats = senv.pop_stats()
    assert stats["task"].sum() == 32 and stats["steps"] == 4
    assert torch.equal(stats["task"][0], torch.tensor([8.0, 16.0, 8.0]))  # flat ground: every robot's task is moving


def test_the_selector_never_reads_zeta(stage1, tmp_path):
    runner = train(tiny_selector_cfg(stage1, tmp_path))
    selector = load_selector(os.path.join(runner.log_dir, "selector.pt"), num_envs=4)
    torch.nn.init.normal_(selector.mlp[0].weight)  # a network that reads every input it is given
    obs = torch.randn(4, observations.NUM_POLICY_OBS)
    selector(obs)
    probs = selector.last_probs.clone()
    changed = obs.clone()
    changed[:, observations.INDICATOR_INDEX] += 5.0
    selector.reset()
    selector(changed)
    assert torch.equal(selector.last_probs, probs)
    changed[:, 0] += 5.0
    selector.reset()
    selector(changed)
    assert not torch.equal(selector.last_probs, probs)


def test_train_selector_writes_a_selector_that_loads_from_file_and_checkpoint(stage1, tmp_path):
    runner = train(tiny_selector_cfg(stage1, tmp_path))
    assert runner.iteration == 2
    from_file = load_selector(os.path.join(runner.log_dir, "selector.pt"), num_envs=3)
    from_ckpt = load_selector(runner.last_checkpoint, num_envs=3)
    obs = torch.randn(3, observations.NUM_POLICY_OBS)
    assert torch.equal(from_file(obs), from_ckpt(obs))
    assert from_file.spec["skills"] == list(SKILLS) and from_file.budget["iterations"] == 2
    assert from_file.last_probs.shape == (3, 3)
    logs = runner.last_log
    assert "/selector/choice_by_task/move/move" in logs and "/selector/loss/surrogate" in logs


def test_resume_continues_the_selector_run_exactly(stage1, tmp_path):
    straight = train(tiny_selector_cfg(stage1, tmp_path / "a", iterations=4, save_interval=2))
    first = train(tiny_selector_cfg(stage1, tmp_path / "b", iterations=2, save_interval=2))
    resumed = train(resume=first.log_dir, iterations=4)
    assert resumed.log_dir == first.log_dir and resumed.iteration == 4
    for a, b in zip(straight.alg.actor.state_dict().values(), resumed.alg.actor.state_dict().values()):
        assert torch.equal(a, b)
    for a, b in zip(straight.alg.critic.state_dict().values(), resumed.alg.critic.state_dict().values()):
        assert torch.equal(a, b)


def test_the_selector_is_paired_with_its_own_stage1_policy(stage1, tiny_runs, tmp_path):
    runner = train(tiny_selector_cfg(stage1, tmp_path))
    selector = load_selector(os.path.join(runner.log_dir, "selector.pt"))
    checkpoint = tiny_runs["p3o"].last_checkpoint  # the policy file was made from it: the same networks
    check_pairing(selector, load_policy(checkpoint), checkpoint)
    other = tiny_runs["ppo"].last_checkpoint
    with pytest.raises(ConfigError, match="trained over the stage-1 policy"):
        check_pairing(selector, load_policy(other), other)


def test_cli_refuses_bad_stage2_input_in_one_line(stage1, tmp_path, capsys):
    with pytest.raises(SystemExit, match="needs --policy"):
        main(["train-selector", "--iterations", "1"])
    with pytest.raises(SystemExit, match="no policy file"):
        main(["train-selector", "--policy", str(tmp_path / "missing.pt"), "--iterations", "1"])
    with pytest.raises(SystemExit, match="unknown stage-2 preset"):
        main(["train-selector", "--policy", stage1, "--preset", "cpu"])
    runner = train(tiny_selector_cfg(stage1, tmp_path))
    with pytest.raises(SystemExit, match="--policy cannot be used with --resume"):
        main(["train-selector", "--resume", runner.log_dir, "--policy", stage1])


def test_a_stage1_checkpoint_is_no_selector(tiny_runs):
    with pytest.raises(CheckpointError, match="not a selector"):
        load_selector(tiny_runs["p3o"].last_checkpoint)


def test_a_choice_is_held_decision_steps_from_the_episode_start(stage1, tmp_path):
    runner = train(tiny_selector_cfg(stage1, tmp_path, decision_steps=3))
    assert runner.budget()["env_steps"] == 2 * 8 * 3 * 16  # iterations x choices x steps each x robots
    selector = load_selector(os.path.join(runner.log_dir, "selector.pt"), num_envs=2)
    assert selector.decision_steps == 3
    torch.nn.init.normal_(selector.mlp[0].weight, std=10.0)  # a choice that changes with its input
    choices = []
    for t in range(7):
        if t == 4:
            selector.reset(torch.tensor([1]))  # robot 1's episode restarts: it chooses afresh
        choices.append(selector(torch.randn(2, observations.NUM_POLICY_OBS)))
    choices = torch.stack(choices)
    assert torch.equal(choices[1], choices[0]) and torch.equal(choices[2], choices[0])
    assert choices[4, 0] == choices[3, 0] and choices[5, 0] == choices[3, 0]  # robot 0 chose at step 3, holds to 5
    assert choices[5, 1] == choices[4, 1] and choices[6, 1] == choices[4, 1]  # robot 1 from its restart at 4


def test_a_held_choice_sums_its_steps_rewards(stage1, small_cfg):
    senv = _selector_env(stage1, small_cfg)
    senv.decision_steps = 3
    steps_before = senv.env.episode_length_buf.clone()
    obs, reward, done, extras = senv.step(torch.zeros(8, 1))
    assert len(extras["logs"]) == 3 and torch.equal(senv.env.episode_length_buf, (steps_before + 3) * (1 - done))
    assert torch.allclose(senv.env.zeta[:, 0], torch.full((8,), senv.policy.spec["skill_indicators"]["move"]))
    assert senv.stats["steps"] == 3 and reward.shape == (8,)
    senv.env.episode_step_limit[:4] = senv.env.episode_length_buf[:4] + 2  # four episodes end inside the next hold
    obs, reward, done, extras = senv.step(torch.ones(8, 1))
    assert done[:4].all() and torch.equal(senv.env.episode_length_buf[:4], torch.ones(4, dtype=torch.long))
    assert torch.allclose(senv.env.zeta[:, 0], torch.full((8,), senv.policy.spec["skill_indicators"]["climb"]))


def test_a_switch_of_skill_costs_the_switch_penalty_and_holding_costs_nothing(stage1, small_cfg):
    plain, taxed = _selector_env(stage1, small_cfg), _selector_env(stage1, small_cfg)
    taxed.switch_penalty = 0.25
    skills = torch.tensor([0, 0, 1, 1, 2, 2, 0, 1], dtype=torch.float)[:, None]
    for first, second in ((torch.zeros(8, 1), skills), (skills, skills)):
        _, _, done, _ = plain.step(first)
        taxed.step(first)
        assert not done.any()  # a robot whose episode ended chooses afresh: no switch
        _, r_plain, _, _ = plain.step(second)
        _, r_taxed, _, _ = taxed.step(second)
        # the same seeds and actions: the environments step alike, only the penalty differs
        changed = second[:, 0] != first[:, 0]
        assert torch.allclose(r_plain - r_taxed, 0.25 * changed.float(), atol=1e-6)
    assert float(taxed.stats["penalty"]) == pytest.approx(0.25 * 5)  # five robots switched once


def test_a_selector_file_is_no_policy(tiny_selector):
    with pytest.raises(CheckpointError, match="is a stage-2 skill selector, not a policy"):
        load_policy(tiny_selector[0])


def test_the_imitation_rule_recovers_from_a_fall_until_standing_else_the_rows_task(stage1, small_cfg):
    senv = _selector_env(stage1, small_cfg)
    env = senv.env
    env.assign_skills(torch.tensor([0, 1, 2, 0, 1, 2, 0, 0]))  # move, climb, recover, ...
    senv.getting_up[:] = False
    assert senv.rule_choice().tolist() == [0, 1, 0, 0, 1, 0, 0, 0]  # a recovery robot that is up moves
    stand = env.default_joint_pos.expand(8, -1).clone()
    env.joint_pos, env.base_ang_vel_b = stand, torch.zeros(8, 3)
    env.projected_gravity = torch.tensor([[0.0, 0.0, -1.0]]).repeat(8, 1)
    env.projected_gravity[[0, 1]] = torch.tensor([1.0, 0.0, 0.0])  # on their sides: fallen
    env.contact[:] = False
    senv._track_falls(torch.tensor([], dtype=torch.long))
    assert senv.rule_choice().tolist() == [2, 2, 0, 0, 1, 0, 0, 0]
    env.projected_gravity[0] = torch.tensor([0.0, 0.0, -1.0])  # upright, but legs still folded: not standing yet
    env.joint_pos[0, :12] += 0.5
    env.projected_gravity[1] = torch.tensor([0.0, 0.0, -1.0])  # up and in the standing pose...
    for _ in range(senv.recovered_steps - 1):
        senv._track_falls(torch.tensor([], dtype=torch.long))
    assert senv.rule_choice().tolist() == [2, 2, 0, 0, 1, 0, 0, 0]  # ...not yet for recovery's success hold
    senv._track_falls(torch.tensor([], dtype=torch.long))
    assert senv.rule_choice().tolist() == [2, 1, 0, 0, 1, 0, 0, 0]
    senv._track_falls(torch.tensor([0, 2]))  # new episodes: robot 2 is dropped (recovery row), robot 0 is not
    assert senv.getting_up[2] and not senv.getting_up[0]


def test_imitation_fits_the_selector_to_the_rules_labels(stage1, tmp_path):
    from mujica.learn.selector import SelectorRunner

    cfg = tiny_selector_cfg(stage1, tmp_path, imitation_iterations=1)
    runner = SelectorRunner(cfg, None)
    labels = torch.zeros(cfg.num_steps_per_env, runner.env.num_envs, dtype=torch.long)
    runner._collect(labels)
    assert labels.max() <= 2 and (labels == 0).any()  # moving rows' robots get moving
    obs = runner.alg.storage.observations.flatten(0, 1).clone()

    def cross_entropy():
        with torch.no_grad():
            logits = runner.alg.actor.mlp(runner.alg.actor.get_latent(obs))
            return float(torch.nn.functional.cross_entropy(logits, labels.flatten()))

    before = cross_entropy()
    losses = imitate(runner.alg, labels, runner.cfg.imitation_balanced)
    assert cross_entropy() < before - 0.05
    assert 0.0 <= losses["imitation_accuracy"] <= 1.0 and runner.alg.storage.step == 0
    for model in (runner.alg.actor, runner.alg.critic):  # the normalizers learn the rollout, as in PPO's update
        assert int(model.obs_normalizer.count) == len(obs)


def test_a_run_that_imitates_first_resumes_exactly_across_the_switch_to_ppo(stage1, tmp_path):
    extra = dict(imitation_iterations=3, save_interval=2)
    straight = train(tiny_selector_cfg(stage1, tmp_path / "a", iterations=4, **extra))
    assert "/selector/loss/surrogate" in straight.last_log  # iteration 4 is PPO's
    first = train(tiny_selector_cfg(stage1, tmp_path / "b", iterations=2, **extra))
    assert "/selector/loss/imitation_cross_entropy" in first.last_log
    resumed = train(resume=first.log_dir, iterations=4)
    for a, b in zip(straight.alg.actor.state_dict().values(), resumed.alg.actor.state_dict().values()):
        assert torch.equal(a, b)
    assert torch.equal(straight.env.getting_up, resumed.env.getting_up)


def test_ppo_held_near_the_rule_logs_its_agreement_and_resumes_exactly(stage1, tmp_path):
    extra = dict(imitation_iterations=1, imitation_coef=0.5, save_interval=1)
    straight = train(tiny_selector_cfg(stage1, tmp_path / "a", iterations=3, **extra))
    logs = straight.last_log
    assert "/selector/loss/surrogate" in logs and 0.0 <= logs["/selector/loss/imitation_accuracy"] <= 1.0
    first = train(tiny_selector_cfg(stage1, tmp_path / "b", iterations=2, **extra))
    resumed = train(resume=first.log_dir, iterations=3)
    for a, b in zip(straight.alg.actor.state_dict().values(), resumed.alg.actor.state_dict().values()):
        assert torch.equal(a, b)


def test_imitation_weights_a_rare_skills_labels_up():
    weights = label_weights(torch.tensor([0] * 8 + [2] * 2), balanced=True)
    assert weights[2] == pytest.approx(4 * weights[0])  # 2 recover labels against 8 move labels
    assert label_weights(torch.tensor([0, 2]), balanced=False) is None


def test_a_warm_start_takes_the_checkpoints_networks_and_is_checked_before_any_work(stage1, tiny_runs, tmp_path):
    from mujica.train import prepare

    source = train(tiny_selector_cfg(stage1, tmp_path / "a", imitation_iterations=1, iterations=1))
    runner, _, _ = prepare(tiny_selector_cfg(stage1, tmp_path / "b", init_from=source.last_checkpoint))
    for a, b in zip(source.alg.actor.state_dict().values(), runner.alg.actor.state_dict().values()):
        assert torch.equal(a, b)
    for a, b in zip(source.alg.critic.state_dict().values(), runner.alg.critic.state_dict().values()):
        assert torch.equal(a, b)
    assert runner.iteration == 0 and runner.budget()["init_from"]["checkpoint"] == source.last_checkpoint
    with pytest.raises(CheckpointError, match="not a selector's"):
        prepare(tiny_selector_cfg(stage1, tmp_path / "c", init_from=tiny_runs["p3o"].last_checkpoint))
    with pytest.raises(CheckpointError, match="history=6 -> 3"):
        prepare(tiny_selector_cfg(stage1, tmp_path / "c", init_from=source.last_checkpoint, history=3))
    other = os.path.join(tiny_runs["ppo"].log_dir, "policy.pt")
    with pytest.raises(CheckpointError, match="another stage-1 policy"):
        prepare(tiny_selector_cfg(other, tmp_path / "c", init_from=source.last_checkpoint))
    assert not (tmp_path / "c").exists()  # nothing written by a refused start
    with pytest.raises(ConfigError, match="starts from random weights"):
        tiny_selector_cfg(stage1, tmp_path, anchor_coef=0.1)


def test_anchored_ppo_pays_the_log_ratio_to_the_frozen_starting_selector(stage1, tmp_path):
    from mujica.train import prepare

    source = train(tiny_selector_cfg(stage1, tmp_path / "a", imitation_iterations=1, iterations=1))
    beta = 0.5
    anchored, _, _ = prepare(tiny_selector_cfg(stage1, tmp_path / "b", init_from=source.last_checkpoint,
                                               anchor_coef=beta))
    plain, _, _ = prepare(tiny_selector_cfg(stage1, tmp_path / "c", init_from=source.last_checkpoint))
    anchored.anchor = frozen_actor(anchored.alg.actor)
    logs = {}
    for runner in (anchored, plain):  # the same moved actor in both, away from the anchor
        with torch.no_grad():
            runner.alg.actor.mlp[-1].bias += torch.tensor([1.0, -0.5, 0.0])
        torch.manual_seed(3)
        logs[runner is anchored] = runner._collect()
    storage_a, storage_p = anchored.alg.storage, plain.alg.storage
    assert torch.equal(storage_a.actions, storage_p.actions)
    obs = storage_a.observations.flatten(0, 1)
    log_anchor = anchor_log_prob(anchored.anchor, obs, storage_a.actions.flatten(0, 1))
    log_anchor = log_anchor.view_as(storage_a.rewards[..., 0])
    log_ratio = storage_a.actions_log_prob[..., 0] - log_anchor
    assert log_ratio.abs().max() > 0.1
    assert torch.allclose(storage_a.rewards[..., 0], storage_p.rewards[..., 0] - beta * log_ratio, atol=1e-5)
    assert logs[True]["/selector/anchor_kl"] == pytest.approx(float(log_ratio.mean()), abs=1e-5)
    assert "/selector/anchor_kl" not in logs[False]


def test_anchored_ppo_freezes_its_anchor_at_the_first_update_and_resumes_exactly(stage1, tmp_path):
    extra = dict(imitation_iterations=1, anchor_coef=0.2, save_interval=1)
    straight = train(tiny_selector_cfg(stage1, tmp_path / "a", iterations=3, **extra))
    first = train(tiny_selector_cfg(stage1, tmp_path / "b", iterations=1, **extra))
    assert first.anchor is None  # imitation only so far
    imitated = load_selector(first.last_checkpoint).mlp.state_dict()
    for name, value in imitated.items():  # the anchor is the actor as imitation left it
        assert torch.equal(straight.anchor.mlp.state_dict()[name], value)
    assert "/selector/anchor_kl" in straight.last_log
    resumed = train(resume=first.log_dir, iterations=2)
    resumed = train(resume=resumed.log_dir, iterations=3)
    for a, b in zip(straight.alg.actor.state_dict().values(), resumed.alg.actor.state_dict().values()):
        assert torch.equal(a, b)
    for a, b in zip(straight.anchor.state_dict().values(), resumed.anchor.state_dict().values()):
        assert torch.equal(a, b)
