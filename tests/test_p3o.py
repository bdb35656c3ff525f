"""P3O's core (Eq. 8-10): the loss and GAE on hand-computed numbers, time-out bootstrapping, a toy
constrained bandit, and checkpoint round trips. The hooks beside it: test_p3o_hooks.py."""

import math

import pytest
import torch

from mujica.config import ConfigError
from mujica.learn.p3o import P3O, P3OConfig, gae, p3o_loss
from mujica.learn.p3o_hooks import KappaScheduleConfig

EPS = 0.2


def ppo_loss(log_probs, old_log_probs, adv, clip=EPS):
    ratio = torch.exp(log_probs - old_log_probs)
    return torch.max(-adv * ratio, -adv * ratio.clamp(1 - clip, 1 + clip)).mean()


def loss(log_probs, adv, cost_adv, mean_costs, kappa=1.0, limits=(0.1,), gamma=0.99):
    old = torch.zeros_like(log_probs)
    return p3o_loss(log_probs, old, adv, cost_adv, torch.tensor(mean_costs), kappa, gamma, limits, EPS)


# --- p3o_loss ----------------------------------------------------------------------------------

def test_gate_is_closed_under_the_limit_with_a_small_surrogate():
    # ratio 1 and centred cost advantages: L_C = 0, so only mean cost - limit decides
    lp, adv, cadv = torch.zeros(2), torch.tensor([1.0, -1.0]), torch.tensor([[1.0], [-1.0]])
    total, info = loss(lp, adv, cadv, [0.05], kappa=3.0)
    assert info["cost_surrogate"].item() == 0.0
    assert info["excess"].item() == pytest.approx(-0.05)
    assert not info["gate_active"].item()
    assert info["penalty"].item() == 0.0
    assert total.item() == pytest.approx(ppo_loss(lp, torch.zeros(2), adv).item())


def test_gate_opens_over_the_limit_with_the_exact_value():
    lp, adv, cadv = torch.zeros(2), torch.tensor([1.0, -1.0]), torch.tensor([[1.0], [-1.0]])
    total, info = loss(lp, adv, cadv, [0.3], kappa=3.0)
    # (1 - gamma)(J - delta) = (1 - gamma)(0.3 / (1 - gamma) - 0.1 / (1 - gamma)) = 0.2
    assert info["excess"].item() == pytest.approx(0.2)
    assert info["gate_active"].item()
    assert info["penalty"].item() == pytest.approx(3.0 * 0.2)
    assert total.item() == pytest.approx(0.0 + 0.6)


def test_gate_opens_under_the_limit_when_the_cost_surrogate_is_large():
    # ratio 1.1 (inside the clip), cost advantages all +1: L_C = 1.1 outweighs excess -0.05
    lp = torch.full((2,), math.log(1.1))
    total, info = loss(lp, torch.zeros(2), torch.ones(2, 1), [0.05], kappa=2.0)
    assert info["cost_surrogate"].item() == pytest.approx(1.1)
    assert info["gate_active"].item()
    assert info["penalty"].item() == pytest.approx(2.0 * (1.1 - 0.05))


def test_excess_term_is_mean_cost_minus_rate_limit_per_cost():
    lp, adv = torch.zeros(4), torch.tensor([1.0, -1.0, 2.0, -2.0])
    cadv = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [2.0, 0.0], [-2.0, 0.0]])
    for gamma in (0.9, 0.99, 0.995):  # gamma cancels: J and delta carry the same 1 / (1 - gamma)
        _, info = loss(lp, adv, cadv, [0.25, 0.02], kappa=1.0, limits=(0.1, 0.05), gamma=gamma)
        assert info["excess"].tolist() == pytest.approx([0.15, -0.03])
        assert info["gate_active"].tolist() == [True, False]
        assert info["penalty"].item() == pytest.approx(0.15)


def test_ratio_clipping_takes_the_pessimistic_side_for_reward_and_cost():
    lp = torch.tensor([math.log(1.5), math.log(0.5)])  # both ratios outside [0.8, 1.2]
    adv = torch.tensor([1.0, -1.0])
    # reward: max(-A r, -A clip(r)) = max([-1.5, 0.5], [-1.2, 0.8]) -> [-1.2, 0.8]
    _, info = loss(lp, adv, torch.tensor([[1.0], [-1.0]]), [0.0])
    assert info["surrogate"].item() == pytest.approx((-1.2 + 0.8) / 2)
    # cost, same signs: max(A r, A clip(r)) = max([1.5, -0.5], [1.2, -0.8]) -> unclipped [1.5, -0.5]
    assert info["cost_surrogate"].item() == pytest.approx((1.5 - 0.5) / 2)
    # cost, flipped signs: max([-1.5, 0.5], [-1.2, 0.8]) -> clipped [-1.2, 0.8]
    _, info = loss(lp, adv, torch.tensor([[-1.0], [1.0]]), [0.0])
    assert info["cost_surrogate"].item() == pytest.approx((-1.2 + 0.8) / 2)


def test_kappa_zero_is_exactly_ppo():
    g = torch.Generator().manual_seed(0)
    lp, old = 0.3 * torch.randn(64, generator=g), 0.3 * torch.randn(64, generator=g)
    adv, cadv = torch.randn(64, generator=g), torch.randn(64, 2, generator=g)
    mean_costs = torch.tensor([0.9, 0.7])  # far over the limits: the gates are open
    total, info = p3o_loss(lp, old, adv, cadv, mean_costs, 0.0, 0.99, (0.1, 0.1), EPS)
    assert info["gate_active"].all()
    assert torch.equal(total, ppo_loss(lp, old, adv))
    on, _ = p3o_loss(lp, old, adv, cadv, mean_costs, 1.0, 0.99, (0.1, 0.1), EPS)
    assert on.item() > total.item() + 0.5  # and kappa > 0 does change it


# --- gae and bootstrapping ---------------------------------------------------------------------

def test_gae_three_steps_with_a_done_in_the_middle():
    r = torch.tensor([[1.0], [2.0], [3.0]])
    v = torch.tensor([[0.5], [1.0], [1.5]])
    d = torch.tensor([[0.0], [1.0], [0.0]])
    returns, adv = gae(r, v, d, torch.tensor([2.0]), gamma=0.9, lam=0.8)
    # t=2: 3 + 0.9*2 - 1.5 = 3.3; t=1 ends its episode: 2 - 1 = 1; t=0: (1 + 0.9*1 - 0.5) + 0.9*0.8*1 = 2.12
    assert adv[:, 0].tolist() == pytest.approx([2.12, 1.0, 3.3])
    assert returns[:, 0].tolist() == pytest.approx([2.62, 2.0, 4.8])


def make_agent(num_costs=1, num_envs=4, num_steps=3, seed=0, **cfg):
    torch.manual_seed(seed)
    cfg.setdefault("cost_limits", (0.1,) * num_costs)
    return P3O(3, 5, 2, num_costs, P3OConfig(**cfg), (16,), (16,), 1.0, num_envs, num_steps,
               generator=torch.Generator().manual_seed(seed))


def test_cost_gae_matches_reward_gae_for_the_same_numbers():
    agent = make_agent(normalize_advantage=False)
    agent.cost_critics[0].load_state_dict(agent.critic.state_dict())  # same values
    g = torch.Generator().manual_seed(1)
    for t in range(3):
        obs = torch.randn(4, 5, generator=g)
        agent.act(obs[:, :3], obs)
        r = torch.randn(4, generator=g)
        agent.process_env_step(r, r[:, None], torch.tensor([0.0, float(t == 1), 0.0, 1.0]), torch.zeros(4))
    agent.compute_returns(torch.randn(4, 5, generator=g))
    s = agent.storage
    assert torch.allclose(s.cost_returns[..., 0], s.returns)
    # the cost advantages are the same GAE, centred (Eq. 10 keeps their units)
    assert torch.allclose(s.cost_advantages[..., 0], s.advantages - s.advantages.mean(), atol=1e-6)
    assert torch.allclose(s.cost_returns[..., 0], s.returns)
    assert s.advantages.abs().sum() > 0


@pytest.mark.parametrize("groups", ["batch", "skill"])
def test_advantages_are_normalized_over_the_batch_or_within_each_skill(groups):
    """Robots 0-1 (skill 0) earn rewards 100x robots 2-3's (skill 1): over the batch the small skill's
    advantages shrink to ~0; per skill each group's are centred and of unit spread."""
    agent = make_agent(advantage_groups=groups)
    g = torch.Generator().manual_seed(2)
    for _ in range(3):
        obs = torch.randn(4, 5, generator=g)
        agent.act(obs[:, :3], obs)
        r = torch.randn(4, generator=g) * torch.tensor([100.0, 100.0, 1.0, 1.0])
        agent.process_env_step(r, r[:, None], torch.zeros(4), torch.zeros(4))
    skills = torch.tensor([0, 0, 1, 1])
    agent.compute_returns(torch.randn(4, 5, generator=g), groups=skills)
    small = agent.storage.advantages[:, 2:]
    if groups == "skill":
        for mine in (slice(0, 2), slice(2, 4)):
            a = agent.storage.advantages[:, mine].flatten()
            assert abs(float(a.mean())) < 1e-5 and float(a.std()) == pytest.approx(1.0, rel=1e-4)
    else:
        assert float(small.std()) < 0.1
        assert float(agent.storage.advantages.flatten().std()) == pytest.approx(1.0, rel=1e-4)


def test_per_skill_advantages_without_groups_are_the_batchs():
    """No groups (one-skill callers): one group, exactly the batch normalization."""
    results = []
    for groups in ("skill", "batch"):
        agent = make_agent(advantage_groups=groups)
        g = torch.Generator().manual_seed(3)
        for _ in range(3):
            obs = torch.randn(4, 5, generator=g)
            agent.act(obs[:, :3], obs)
            agent.process_env_step(torch.randn(4, generator=g), torch.ones(4, 1), torch.zeros(4), torch.zeros(4))
        agent.compute_returns(torch.randn(4, 5, generator=g))
        results.append(agent.storage.advantages.clone())
    assert torch.equal(results[0], results[1])


def test_time_outs_bootstrap_reward_and_costs_with_gamma_times_value():
    agent = make_agent(num_costs=2)
    obs = torch.randn(4, 5)
    agent.act(obs[:, :3], obs)
    s = agent.storage
    v, cv = s.values[0].clone(), s.cost_values[0].clone()
    rewards, costs = torch.tensor([1.0, 2.0, 3.0, 4.0]), torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [0.0, 0.0]])
    time_outs = torch.tensor([1.0, 0.0, 1.0, 0.0])
    agent.process_env_step(rewards, costs, time_outs, time_outs)
    assert torch.allclose(s.rewards[0], rewards + 0.99 * v * time_outs)
    assert torch.allclose(s.costs[0], costs + 0.99 * cv * time_outs[:, None])
    assert torch.equal(s.raw_costs[0], costs)  # the cost-rate estimate uses what was paid
    assert (s.rewards[0] != rewards).tolist() == [True, False, True, False]


def test_time_outs_bootstrap_from_the_terminal_observation_when_given():
    agent = make_agent(num_costs=2)
    obs = torch.randn(4, 5)
    agent.act(obs[:, :3], obs)
    s = agent.storage
    own_v, own_cv = s.values[0].clone(), s.cost_values[0].clone()
    terminal = torch.randn(2, 5) * 3.0  # the last observations of envs 0 and 2, whose episodes ended
    with torch.no_grad():
        v, cv = agent.model.values(agent.critic_obs_normalizer(terminal))
    time_outs = torch.tensor([1.0, 0.0, 0.0, 0.0])  # env 0 timed out, env 2 fell
    dones = torch.tensor([1.0, 0.0, 1.0, 0.0])
    agent.process_env_step(torch.zeros(4), torch.zeros(4, 2), dones, time_outs, terminal, torch.tensor([0, 2]))
    assert torch.allclose(s.rewards[0], torch.tensor([0.99 * float(v[0]), 0.0, 0.0, 0.0]))
    assert torch.allclose(s.costs[0, 0], 0.99 * cv[0]) and torch.all(s.costs[0, 1:] == 0)
    assert not torch.allclose(v[0], own_v[0]) and not torch.allclose(cv[0], own_cv[0])


def test_config_checks_the_limits():
    with pytest.raises(ConfigError, match="cost_limits"):
        P3OConfig(cost_limits=(0.1, -0.1))
    with pytest.raises(ConfigError, match="cost_limits"):
        make_agent(num_costs=2, cost_limits=(0.1,))


# --- toy constrained bandit --------------------------------------------------------------------

def run_bandit(kappa, updates=50, num_envs=64, num_steps=4, seed=0):
    """1-step episodes: reward -(a - 0.5)^2, cost 1 when a > 0. The unconstrained optimum pays
    the cost almost always; a tight limit must push the actions below 0."""
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    cfg = P3OConfig(kappa=kappa, kappa_schedule=KappaScheduleConfig(ramp_iterations=0), cost_limits=(0.05,),
                    num_learning_epochs=2, num_mini_batches=2)
    agent = P3O(2, 2, 1, 1, cfg, (16, 16), (16, 16), 1.0, num_envs, num_steps, generator=g)
    rewards, costs = [], []
    for _ in range(updates):
        r_sum = c_sum = 0.0
        for _ in range(num_steps):
            obs = torch.randn(num_envs, 2, generator=g)
            a = agent.act(obs, obs)[:, 0]
            r, c = -(a - 0.5) ** 2, (a > 0).float()
            agent.process_env_step(r, c[:, None], torch.ones(num_envs), torch.zeros(num_envs))
            r_sum, c_sum = r_sum + r.mean().item(), c_sum + c.mean().item()
        agent.compute_returns(obs)
        info = agent.update()
        rewards.append(r_sum / num_steps)
        costs.append(c_sum / num_steps)
    avg = lambda xs: sum(xs) / len(xs)  # noqa: E731
    return avg(rewards[:5]), avg(rewards[-5:]), avg(costs[-5:]), info


def test_bandit_learns_reward_and_a_large_kappa_meets_the_limit():
    r0, r1, free_cost, info = run_bandit(kappa=0.0)
    assert r1 > r0 + 0.5 and r1 > -0.2
    # far over the 0.05 limit, the gate is open in every minibatch, yet kappa 0 adds no penalty
    assert free_cost > 0.8 and info["gate_active_0"] == 1.0 and info["penalty"] == 0.0
    _, _, held_cost, info = run_bandit(kappa=5.0)
    assert held_cost < 0.25 and held_cost < free_cost - 0.5
    assert info["kappa"] == 5.0 and (info["penalty"] > 0.0) == (info["gate_active_0"] > 0.0)
    assert info["gate_active_0"] * 4 == round(info["gate_active_0"] * 4)  # a fraction of 2 epochs x 2 minibatches
    # the same kappas and limit on a constructed batch: ratios 1.1, 0.9, 1.3 (clipped to 1.2), 0.7 (0.8)
    lp = torch.tensor([1.1, 0.9, 1.3, 0.7]).log()
    adv, cadv = torch.tensor([1.0, -1.0, 0.5, 2.0]), torch.tensor([[0.2], [-0.2], [0.1], [-0.1]])
    # L_R = mean max(-A r, -A clip(r)) = mean(-1.1, 0.9, -0.6, -1.4) = -0.55
    # L_C = mean max(A_C r, A_C clip(r)) = mean(0.22, -0.18, 0.13, -0.07) = 0.025
    for mean_cost, gate, penalty in ((0.3, True, 5 * (0.025 + 0.25)),  # over the limit: open
                                     (0.04, True, 5 * (0.025 - 0.01)),  # under it, opened by L_C alone
                                     (0.01, False, 0.0)):  # L_C + excess = 0.025 - 0.04 < 0: closed
        total, parts = loss(lp, adv, cadv, [mean_cost], kappa=5.0, limits=(0.05,))
        assert parts["surrogate"].item() == pytest.approx(-0.55)
        assert parts["cost_surrogate"].item() == pytest.approx(0.025)
        assert parts["gate_active"].item() == gate
        assert parts["penalty"].item() == pytest.approx(penalty, abs=1e-7)
        assert total.item() == pytest.approx(-0.55 + penalty, abs=1e-6)
        total, parts = loss(lp, adv, cadv, [mean_cost], kappa=0.0, limits=(0.05,))
        assert parts["gate_active"].item() == gate and parts["penalty"].item() == 0.0
        assert torch.equal(total, ppo_loss(lp, torch.zeros(4), adv)) and total.item() == pytest.approx(-0.55)
    expected = {"surrogate_loss", "value_loss", "cost_value_loss", "cost_surrogate_0", "penalty", "gate_active_0",
                "entropy", "kl", "learning_rate", "mean_cost_0", "kappa"}
    assert set(info) == expected


# --- checkpoints -------------------------------------------------------------------------------

def rollout_and_update(agent, seed):
    rollout(agent, seed)
    return agent.update()


def rollout(agent, seed):
    g = torch.Generator().manual_seed(seed)
    for _ in range(3):
        obs = torch.randn(4, 5, generator=g)
        agent.act(obs[:, :3], obs)
        agent.process_env_step(torch.randn(4, generator=g), torch.rand(4, 2, generator=g),
                               torch.rand(4, generator=g) < 0.3, torch.rand(4, generator=g) < 0.2)
    agent.compute_returns(torch.randn(4, 5, generator=g))


def test_state_dict_round_trip_gives_identical_updates():
    a = make_agent(num_costs=2, seed=0, num_mini_batches=2)
    rollout_and_update(a, seed=1)  # so the optimizer, normalizers and learning rate have state
    state, rng = a.state_dict(), a.generator.get_state()
    out_a = rollout_and_update(a, seed=2)

    b = make_agent(num_costs=2, seed=7, num_mini_batches=2)
    b.load_state_dict(state)
    b.generator.set_state(rng)
    out_b = rollout_and_update(b, seed=2)
    assert out_a == out_b
    for pa, pb in zip(a.model.state_dict().values(), b.model.state_dict().values()):
        assert torch.equal(pa, pb)
    obs = torch.randn(6, 3)
    assert torch.equal(a.policy_inference(obs), b.policy_inference(obs))
    # the saved state is a copy: a's later update did not change it
    c = make_agent(num_costs=2, seed=7, num_mini_batches=2)
    c.load_state_dict(state)
    assert not torch.equal(c.policy_inference(obs), a.policy_inference(obs))


def test_an_update_steps_on_eq_8_to_10_with_each_weight():
    """No hook but a constant kappa: the loss an update steps on is L_R + kappa * sum_i max{0, L_Ci +
    (1-gamma)(J_Ci - delta_i)} + c_V L_V (clipped) + c_C sum_i L_VCi (unclipped) - c_H H, the weights
    distinct so that a term left out or weighted wrongly shows."""
    agent = make_agent(num_costs=2, num_mini_batches=1, num_learning_epochs=1, kappa=3.0, value_loss_coef=0.5,
                       cost_value_loss_coef=2.0, entropy_coef=0.1, kappa_schedule=KappaScheduleConfig(ramp_iterations=0))
    stepped = []
    agent._step = lambda loss, parts: stepped.append(loss.detach())  # the loss, no step: the networks stay
    rollout(agent, seed=1)
    with torch.no_grad():  # every critic 1 off what the rollout recorded: the value clipping (0.2) matters
        for critic in (agent.critic, *agent.cost_critics):
            list(critic.parameters())[-1].add_(1.0)
    agent.update()
    s, model = agent.storage, agent.model  # the update leaves the rollout's tensors in place
    b = {n: getattr(s, n).flatten(0, 1) for n in P3O.BATCH}
    dist = model.distribution(b["actor_obs"])
    policy, parts = p3o_loss(dist.log_prob(b["actions"]).sum(-1), b["log_probs"], b["advantages"], b["cost_advantages"],
                             s.raw_costs.flatten(0, 1).mean(0), 3.0, 0.99, (0.1, 0.1), EPS)
    assert parts["penalty"] > 0  # the constraints' part is in play
    values, cost_values = model.values(b["critic_obs"])
    clipped = b["values"] + (values - b["values"]).clamp(-EPS, EPS)
    value_loss = torch.max((values - b["returns"]) ** 2, (clipped - b["returns"]) ** 2).mean()
    cost_value_loss = ((cost_values - b["cost_returns"]) ** 2).mean(0).sum()
    expected = policy + 0.5 * value_loss + 2.0 * cost_value_loss - 0.1 * dist.entropy().sum(-1).mean()
    assert len(stepped) == 1 and stepped[0].item() == pytest.approx(expected.item(), rel=1e-5)


def test_the_shipped_policies_hold_no_training_config_and_load_and_act():
    """P3OConfig's fields may be renamed: a shipped policy file holds the policy's spec and weights, never
    the training config (that is on its card, NAME.json, which nothing reads back), so each still loads
    and acts."""
    import glob
    import os

    from mujica.learn.policy import POLICY_FORMAT, load_policy

    files = sorted(glob.glob(os.path.join(os.path.dirname(__file__), "..", "policies", "*.pt")))
    stage1 = 0
    for path in files:
        state = torch.load(path, weights_only=False)
        assert "config" not in state and "kappa" not in str(state["spec"]), path  # no P3O setting in it
        if state["format"] == POLICY_FORMAT:  # a stage-1 policy (the others are skill selectors)
            policy = load_policy(path, num_envs=2)
            actions = policy(torch.zeros(2, policy.num_obs))
            assert actions.shape == (2, policy.spec["action"]["size"]) and bool(torch.isfinite(actions).all()), path
            stage1 += 1
    assert stage1 >= 7
