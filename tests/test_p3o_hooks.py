"""The hooks beside P3O's core (learn/p3o_hooks.py): kappa's schedule, the envelope and anchor terms on
the actor loss, the critic warm-up. Each is shown applied by P3O.update (a test fails without it), and
off by default where the paper has none."""

import pytest
import torch

from mujica.config import ConfigError
from mujica.learn.p3o import P3O, P3OConfig
from mujica.learn.p3o_hooks import (AnchorConfig, CriticWarmupConfig, EnvelopeConfig, EnvelopeLoss,
                                    KappaScheduleConfig)


def make_agent(num_costs=1, seed=0, **cfg) -> P3O:
    torch.manual_seed(seed)
    cfg.setdefault("cost_limits", (0.1,) * num_costs)
    return P3O(3, 5, 2, num_costs, P3OConfig(**cfg), (16,), (16,), 1.0, 4, 3,
               generator=torch.Generator().manual_seed(seed))


def rollout(agent: P3O, seed: int = 0, inputs: dict | None = None) -> None:
    """3 steps of 4 robots, each paying cost 1 per step on every constraint: far over a 0.1 limit."""
    g = torch.Generator().manual_seed(seed)
    for _ in range(3):
        obs = torch.randn(4, 5, generator=g)
        agent.act(obs[:, :3], obs, inputs)
        agent.process_env_step(torch.randn(4, generator=g), torch.ones(4, agent.num_costs), torch.zeros(4),
                               torch.zeros(4))
    agent.compute_returns(torch.randn(4, 5, generator=g))


def test_the_defaults_are_todays_kappa_ramp_and_no_other_hook():
    agent = make_agent()
    assert agent.actor_terms == [] and not agent.critic_warmup.freezes_actor(0)
    assert P3OConfig().kappa_schedule == KappaScheduleConfig(start=0.1, ramp_iterations=200, hold_iterations=0, held=())
    assert agent.kappa == pytest.approx(0.1)


# --- kappa's schedule ------------------------------------------------------------------------------------
def schedule(**fields) -> dict:
    return {"num_mini_batches": 1, "num_learning_epochs": 1, "kappa": 1.0,
            "kappa_schedule": KappaScheduleConfig(**fields)}


def test_the_update_penalizes_with_the_schedules_kappa():
    """penalty = kappa * (L_C + mean cost - limit) with the schedule's kappa of that update (0, 0.5, 1)."""
    agent = make_agent(**schedule(start=0.0, ramp_iterations=2))
    penalties = []
    for i in range(3):
        rollout(agent, seed=i)
        out = agent.update()
        assert out["gate_active_0"] == 1.0
        penalties.append(out["penalty"])
        assert out["penalty"] == pytest.approx(out["kappa"] * (out["cost_surrogate_0"] + out["mean_cost_0"] - 0.1))
    assert out["kappa"] == 1.0 and penalties[0] == 0.0 and 0.0 < penalties[1] < penalties[2]


def test_kappa_ramps_from_its_start_to_its_final_value():
    agent = make_agent(**schedule(start=0.1, ramp_iterations=4))
    seen = []
    for i in range(6):
        rollout(agent, seed=i)
        seen.append(agent.update()["kappa"])
    assert seen == pytest.approx([0.1, 0.325, 0.55, 0.775, 1.0, 1.0])
    other = make_agent(**schedule(start=0.1, ramp_iterations=4))
    other.load_state_dict(agent.state_dict())  # the schedule's clock is the learner's update count
    assert other.kappa == 1.0 and other.updates == 6
    assert make_agent(**schedule(ramp_iterations=0)).kappa == 1.0  # no ramp: the full weight from the first update


def test_kappa_holds_at_its_start_before_the_ramp():
    agent = make_agent(**schedule(start=0.0, hold_iterations=3, ramp_iterations=2))
    seen = []
    for i in range(7):
        rollout(agent, seed=i)
        seen.append(agent.update()["kappa"])
    assert seen == pytest.approx([0.0, 0.0, 0.0, 0.0, 0.5, 1.0, 1.0])
    held = make_agent(**schedule(start=0.0, hold_iterations=3, ramp_iterations=0))
    for i in range(3):
        rollout(held, seed=i)
        assert held.update()["kappa"] == 0.0
    assert held.kappa == 1.0  # no ramp after the hold: the full weight at once


def test_only_the_held_constraints_wait():
    """held: the second constraint waits out the hold at `start`, the first ramps at once; each is
    logged and penalized with its own kappa."""
    agent = make_agent(num_costs=2, **schedule(start=0.0, hold_iterations=3, ramp_iterations=2, held=(False, True)))
    seen = []
    for i in range(6):
        rollout(agent, seed=i)
        info = agent.update()
        seen += [info["kappa_0"], info["kappa_1"]]
    assert seen == pytest.approx([0.0, 0.0, 0.5, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.5, 1.0, 1.0])
    assert info["penalty"] == pytest.approx(sum(info[f"kappa_{i}"] * (info[f"cost_surrogate_{i}"] + info[f"mean_cost_{i}"]
                                                                      - 0.1) for i in range(2)), rel=1e-5)
    alike = make_agent(num_costs=2, **schedule())
    rollout(alike)
    assert "kappa_0" not in alike.update()  # none held apart: one kappa, logged once
    with pytest.raises(ConfigError, match="p3o.kappa_schedule.held' has 1 flags for 2 costs"):
        make_agent(num_costs=2, **schedule(held=(True,)))


# --- the envelope loss -----------------------------------------------------------------------------------
def envelope_inputs(offset: float, active: torch.Tensor) -> dict:
    """4 robots whose torques are action + offset against an envelope of +-1 (slope, offset, lo, hi)."""
    envelope = torch.zeros(4, 4, 2)
    envelope[:, 0], envelope[:, 1], envelope[:, 2], envelope[:, 3] = 1.0, offset, -1.0, 1.0
    return {"envelope": envelope, "envelope_active": active}


def test_envelope_excess_is_the_margin_shrunk_overshoot_over_motors_on_robot_steps():
    term = EnvelopeLoss(EnvelopeConfig(coef=1.0, margin=0.1), hold_iterations=0)
    mean = torch.tensor([[0.5, 0.0], [-2.0, 0.0], [0.0, 0.0]])
    envelope = torch.zeros(3, 4, 2)
    envelope[:, 0], envelope[:, 2], envelope[:, 3] = 1.0, -1.0, 1.0
    # 0.5 - 0.9 = 0 ; -2 + 0.9 -> 1.1 ; the third robot's motors are off
    excess = term.value(mean, {"envelope": envelope, "envelope_active": torch.tensor([1.0, 1.0, 0.0])})
    assert excess.item() == pytest.approx((0.0 + 1.1) / 2)
    with pytest.raises(ValueError, match="envelope, envelope_active"):
        make_agent(envelope=EnvelopeConfig(coef=1.0)).act(torch.zeros(4, 3), torch.zeros(4, 5))


def test_envelope_loss_pulls_the_mean_action_inside_the_envelope_only_where_motors_are_on():
    def mean_excess(agent):
        rollout(agent, seed=99, inputs=envelope_inputs(1.5, torch.ones(4)))
        s = agent.storage
        mean = agent.model.distribution(s.actor_obs.flatten(0, 1)).mean
        batch = {n: v.flatten(0, 1) for n, v in s.inputs.items()}
        s.clear()
        return agent.actor_terms[0].value(mean, batch).item()

    def excess_before_and_after(active, **fields):
        agent = make_agent(envelope=EnvelopeConfig(coef=1.0), learning_rate=1e-2, schedule="fixed", entropy_coef=0.0,
                           **fields)
        before = mean_excess(agent)
        for i in range(15):
            rollout(agent, seed=i, inputs=envelope_inputs(1.5, active))
            info = agent.update()
        assert info["envelope_excess"] >= 0.0
        return before, mean_excess(agent)

    before, after = excess_before_and_after(torch.ones(4))
    assert before > 0.8 and after < 0.1 * before  # torques 1.5 against 0.9: 1.2 summed over 2 joints at the start
    before, after = excess_before_and_after(torch.zeros(4))  # no robot with its motors on: nothing to pull
    assert after > 0.8
    before, after = excess_before_and_after(torch.ones(4), kappa_schedule=KappaScheduleConfig(hold_iterations=20))
    assert after > 0.8  # off while kappa is held
    plain = make_agent()
    rollout(plain)
    assert plain.storage.inputs == {} and "envelope_excess" not in plain.update()


# --- the anchor ------------------------------------------------------------------------------------------
def test_the_anchor_holds_the_mean_action_near_the_starting_actor_and_survives_a_round_trip():
    def run(coef):
        agent = make_agent(envelope=EnvelopeConfig(coef=1.0), anchor=AnchorConfig(coef=coef), learning_rate=1e-2,
                           schedule="fixed", entropy_coef=0.0)
        obs = torch.randn(8, 3, generator=torch.Generator().manual_seed(5))
        start = agent.policy_inference(obs)
        for i in range(15):
            rollout(agent, seed=i, inputs=envelope_inputs(1.5, torch.ones(4)))
            info = agent.update()
        return agent, (agent.policy_inference(obs) - start).square().sum(-1).mean().item(), info

    _, free, free_info = run(0.0)
    agent, held, info = run(10.0)
    assert "anchor_distance" not in free_info and info["anchor_distance"] >= 0.0
    assert free > 0.3 and held < 0.5 * free  # the envelope loss alone moves the mean ~1 action unit
    state, rng = agent.state_dict(), agent.generator.get_state()
    twin = make_agent(envelope=EnvelopeConfig(coef=1.0), anchor=AnchorConfig(coef=10.0), learning_rate=1e-2,
                      schedule="fixed", entropy_coef=0.0)
    twin.load_state_dict(state)  # the frozen actor comes back, not the twin's own start
    twin.generator.set_state(rng)
    for a in (agent, twin):
        rollout(a, seed=50, inputs=envelope_inputs(1.5, torch.ones(4)))
    assert agent.update() == twin.update()


# --- the critic warm-up ----------------------------------------------------------------------------------
def test_the_critic_warmup_freezes_the_actor_and_its_std_then_lets_it_learn():
    """Two warm-up updates: the critics learn, the actor and its std stay exactly (its loss and the actor
    terms, here the envelope loss, left out); the third update moves them."""
    agent = make_agent(critic_warmup=CriticWarmupConfig(iterations=2), envelope=EnvelopeConfig(coef=1.0))
    actor = lambda: [p.clone() for p in (*agent.actor.parameters(), agent.model.log_std)]  # noqa: E731
    critics = lambda: [p.clone() for p in (*agent.critic.parameters(), *agent.cost_critics.parameters())]  # noqa: E731
    moved = []
    for i in range(3):
        a, c = actor(), critics()
        rollout(agent, seed=i, inputs=envelope_inputs(1.5, torch.ones(4)))
        info = agent.update()
        assert info["envelope_excess"] > 0.0  # logged while frozen too
        assert not all(torch.equal(x, y) for x, y in zip(c, critics()))
        moved.append(not all(torch.equal(x, y) for x, y in zip(a, actor())))
    assert moved == [False, False, True]
