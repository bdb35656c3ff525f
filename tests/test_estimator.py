"""The state estimator: Sinkhorn codes, the SwAV loss, the networks, their memory (carried or
window), the learner and the history, old configs read as window ones."""

import dataclasses
import io

import pytest
import torch
import torch.nn.functional as F

from mujica.config import ConfigError
from mujica.learn.checkpoint import CheckpointError, check_compatible
from mujica.learn.config import TrainConfig
from mujica.learn.estimator import (EstimatorConfig, EstimatorLearner, ObservationHistory, StateEstimator,
                                    sinkhorn, swav_loss)

SMALL = EstimatorConfig(frame_dims=(32,), gru_hidden=32, reference_dims=(32,), latent_dim=8, num_prototypes=8)


def test_config_bounds():
    with pytest.raises(ConfigError, match="history"):
        EstimatorConfig(history=0)
    assert EstimatorConfig().history == 6  # the paper's H
    with pytest.raises(ConfigError, match="memory"):
        EstimatorConfig(memory="forever")


def test_configs_saved_before_the_memory_field_read_as_window():
    assert EstimatorConfig().memory == "carried"  # the default: paper Eq. 5
    old = EstimatorConfig().to_dict()
    del old["memory"]
    assert EstimatorConfig.from_dict(old).memory == "window"
    assert EstimatorConfig.from_dict(EstimatorConfig().to_dict()).memory == "carried"  # a new file keeps its own
    train = TrainConfig().to_dict()
    del train["estimator"]["memory"]
    assert TrainConfig.from_dict(train).estimator.memory == "window"  # nested, as in a checkpoint's header
    assert TrainConfig().override("estimator.gru_hidden=32").estimator.memory == "carried"
    # an old checkpoint resumes as the window run it was, and only as that
    window = TrainConfig().override("estimator.memory='window'")
    check_compatible(train, window.to_dict(), "old.pt")
    with pytest.raises(CheckpointError, match="estimator.memory='window' -> 'carried'"):
        check_compatible(train, TrainConfig().to_dict(), "old.pt")


def test_sinkhorn_marginals():
    g = torch.Generator().manual_seed(0)
    scores = (torch.rand(256, 32, generator=g) * 2 - 1).requires_grad_()
    q = sinkhorn(scores, 0.05, 3)
    assert not q.requires_grad and (q >= 0).all()
    torch.testing.assert_close(q.sum(1), torch.ones(256))
    # prototype marginals near B/K after 3 iterations, and converging with more
    assert torch.allclose(q.sum(0), torch.full((32,), 8.0), rtol=0.25)
    assert torch.allclose(sinkhorn(scores, 0.05, 50).sum(0), torch.full((32,), 8.0), rtol=1e-3)
    # far more balanced than a plain softmax of the same scores
    plain = torch.softmax(scores.detach() / 0.05, dim=1).sum(0)
    assert (plain - 8).abs().max() > 3 * (q.sum(0) - 8).abs().max()


def _clustered_views(g, centres, n=256):
    """Two noisy views of the same points drawn around 4 cluster centres."""
    x = centres[torch.randint(0, 4, (n,), generator=g)]
    return x + 0.3 * torch.randn(n, 8, generator=g), x + 0.3 * torch.randn(n, 8, generator=g)


def test_swav_loss_learns_clusters():
    torch.manual_seed(0)  # initialisation of the toy encoder
    g = torch.Generator().manual_seed(1)
    centres = torch.randn(4, 8, generator=g) * 3
    encoder = torch.nn.Linear(8, 4)
    prototypes = torch.nn.Parameter(torch.randn(4, 4))  # one per cluster
    opt = torch.optim.Adam([*encoder.parameters(), prototypes], lr=1e-2)
    losses = []
    for _ in range(200):
        a, b = _clustered_views(g, centres)
        loss = swav_loss(encoder(a), encoder(b), prototypes)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
    assert last < 0.2 * first, (first, last)


def test_swav_loss_is_swapped_and_symmetric():
    g = torch.Generator().manual_seed(2)
    a, b, protos = torch.randn(64, 8, generator=g), torch.randn(64, 8, generator=g), torch.randn(16, 8, generator=g)
    torch.testing.assert_close(swav_loss(a, b, protos), swav_loss(b, a, protos))
    # the swapped value, by hand; a non-swapped loss (each view predicting its own code) differs
    pa, pb = (F.normalize(x, dim=1) @ F.normalize(protos, dim=1).T for x in (a, b))
    term = lambda q, p: (sinkhorn(q) * F.log_softmax(p / 0.1, dim=1)).sum(1).mean()  # noqa: E731
    torch.testing.assert_close(swav_loss(a, b, protos), -(term(pb, pa) + term(pa, pb)) / 2)
    assert not torch.isclose(swav_loss(a, b, protos), -(term(pa, pa) + term(pb, pb)) / 2)
    # gradients reach both views and the prototypes
    a.requires_grad_(), b.requires_grad_(), protos.requires_grad_()
    swav_loss(a, b, protos).backward()
    assert all(t.grad is not None and t.grad.abs().sum() > 0 for t in (a, b, protos))


@pytest.mark.parametrize("memory", ["carried", "window"])
def test_estimator_shapes_and_features(memory):
    est = StateEstimator(58, dataclasses.replace(SMALL, memory=memory))
    hist = torch.randn(5, 6, 58)
    out, hidden = est(hist)
    assert out.shape == (5, 3 + 18 + 4 + 8) and est.num_features == out.shape[1] and hidden.shape == (5, 32)
    parts = est.split(out)
    sizes = {k: v.shape[1] for k, v in parts.items()}
    assert sizes == dict(velocity=3, collision_logits=18, wheel_distance=4, latent=8)
    assert est.reference(hist[:, -1]).shape == (5, 8) and est.prototypes.shape == (8, 8)
    feats = est.to_features(out)
    assert feats.shape == out.shape
    probs, latent = feats[:, 3:21], feats[:, 25:]
    assert ((probs >= 0) & (probs <= 1)).all()
    torch.testing.assert_close(latent.norm(dim=1), torch.ones(5))
    torch.testing.assert_close(feats[:, :3], out[:, :3])
    with pytest.raises(ValueError):
        est(torch.randn(5, 6, 57))


def _streams(g, num_obs=12, steps=10):
    """Two robots' observations (steps, 2, O): different in the first 4 steps, the same after, so
    their last 6-frame windows are equal."""
    obs = torch.randn(steps, 2, num_obs, generator=g)
    obs[4:, 1] = obs[4:, 0]
    return obs


def _run(est, obs):
    """The estimator's outputs (steps, N, F) over a stream, window and hidden state kept as `Policy` keeps them."""
    hist = ObservationHistory(obs.shape[1], 6, obs.shape[2])
    hist.reset(torch.arange(obs.shape[1]), obs[0])
    out, hidden = est(hist.data)
    outs = [out]
    for o in obs[1:]:
        hist.push(o)
        out, hidden = est(hist.data, hidden)
        outs.append(out)
    assert torch.equal(hist.data[0], hist.data[1])  # the last windows are the same
    return torch.stack(outs)


@torch.no_grad()
def test_the_carried_memory_reaches_beyond_the_window_and_the_window_one_does_not():
    torch.manual_seed(0)
    obs = _streams(torch.Generator().manual_seed(1))
    carried = _run(StateEstimator(12, SMALL), obs)
    assert (carried[-1, 0] - carried[-1, 1]).abs().max() > 1e-4  # remembers steps that left the window
    window = _run(StateEstimator(12, dataclasses.replace(SMALL, memory="window")), obs)
    assert torch.equal(window[-1, 0], window[-1, 1])
    assert not torch.equal(window[3, 0], window[3, 1])  # while they differ inside the window, both see it


def test_a_sequence_is_the_steps_run_one_by_one_and_its_gradients_cross_the_steps():
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(2)
    est = StateEstimator(12, SMALL)
    history = torch.randn(8, 3, 6, 12, generator=g).requires_grad_()
    h0 = torch.randn(3, 32, generator=g)
    starts = torch.zeros(8, 3, dtype=torch.bool)
    starts[5, 1] = True  # robot 1's episode restarts at step 5
    out = est.sequence(history, h0, starts)
    h, expected = h0, []
    for t in range(8):
        step, h = est(history[t], torch.where(starts[t, :, None], 0.0, h))
        expected.append(step)
    torch.testing.assert_close(out, torch.stack(expected), rtol=0, atol=1e-6)
    grad, = torch.autograd.grad(out[-1].sum(), history)
    assert grad[0, 0].abs().sum() > 0  # step 7 learns from step 0 through h
    assert grad[:5, 1].abs().sum() == 0 and grad[5:, 1].abs().sum() > 0  # but not across an episode start
    # a window estimator's sequence is its steps, each on its own
    est = StateEstimator(12, dataclasses.replace(SMALL, memory="window"))
    grad, = torch.autograd.grad(est.sequence(history, h0, starts)[-1].sum(), history)
    assert grad[:-1].abs().sum() == 0


class _Toy:
    """Velocity linear in the last frame, collisions thresholded projections of it: rollouts of
    `steps` x `n` independent windows (one episode each)."""

    def __init__(self, num_obs=12, seed=0):
        self.g = torch.Generator().manual_seed(seed)
        self.num_obs = num_obs
        self.vel_w = torch.randn(num_obs, 3, generator=self.g) * 0.5
        self.col_w = torch.randn(num_obs, 18, generator=self.g)
        self.wheel_w = torch.randn(num_obs, 4, generator=self.g) * 0.05

    def batch(self, n=64, steps=4):
        hist = torch.randn(steps, n, 6, self.num_obs, generator=self.g)
        last = hist[:, :, -1]
        # a threshold above 0 makes the classes unbalanced: a base rate to beat
        col = (last @ self.col_w > 0.5 * self.col_w.norm(dim=0)).float()
        starts = torch.zeros(steps, n, dtype=torch.bool)
        starts[0] = True
        return (hist, torch.zeros(steps, n, SMALL.gru_hidden), starts,
                torch.randn(steps, n, self.num_obs, generator=self.g), last @ self.vel_w, col, last @ self.wheel_w,
                torch.ones(steps, n, dtype=torch.bool))


def test_learner_learns_velocity_and_collisions():
    torch.manual_seed(0)
    toy = _Toy()
    cfg = dataclasses.replace(SMALL, num_mini_batches=1, learning_rate=3e-3)  # fewer, faster steps for the toy
    learner = EstimatorLearner(toy.num_obs, cfg, generator=torch.Generator().manual_seed(0))
    stats = [learner.update(*toy.batch()) for _ in range(200)]
    mean = lambda key: sum(s[key] for s in stats[-10:]) / 10  # noqa: E731
    assert mean("velocity_error") < 0.3 * mean("zero_velocity_error")
    assert mean("collision_accuracy") > mean("collision_base_rate") + 0.05
    assert stats[-1]["total_loss"] < stats[0]["total_loss"]
    assert set(stats[0]) == {"velocity_loss", "collision_loss", "wheel_distance_loss", "swav_loss", "total_loss",
                             "velocity_error", "zero_velocity_error", "collision_accuracy", "collision_base_rate"}


def test_learner_ignores_invalid_samples():
    torch.manual_seed(0)
    toy = _Toy()
    hist, hidden, starts, nxt, vel, col, wheel, valid = toy.batch(16)
    valid[:, ::3] = False  # some robots have no valid sample at all: their minibatch may hold none
    valid[1::2, 1] = False
    for t in (nxt, vel, col, wheel):
        t[~valid] = float("nan")
    learner = EstimatorLearner(toy.num_obs, SMALL)
    stats = learner.update(hist, hidden, starts, nxt, vel, col, wheel, valid)
    assert all(torch.isfinite(torch.tensor(v)) for v in stats.values()), stats
    assert all(torch.isfinite(p).all() for p in learner.estimator.parameters())
    nothing = learner.update(hist, hidden, starts, nxt, vel, col, wheel, torch.zeros_like(valid))
    assert all(v != v for v in nothing.values())  # NaN: nothing to learn from


def _pulse_rollout(g, n=128, steps=12, num_obs=8):
    """Episodes whose first observation holds the velocity c (3) and whose later ones are noise; the
    target is c at every step. Only steps 6.. count (`valid`): their windows no longer hold c, so
    only a memory longer than the window can know it."""
    c = torch.randn(n, 3, generator=g)
    hist, windows = ObservationHistory(n, 6, num_obs), []
    for t in range(steps):
        obs = 0.1 * torch.randn(n, num_obs, generator=g)
        if t == 0:
            obs[:, :3] = c
            hist.reset(torch.arange(n), obs)
        else:
            hist.push(obs)
        windows.append(hist.data)
    starts, valid = torch.zeros(steps, n, dtype=torch.bool), torch.zeros(steps, n, dtype=torch.bool)
    starts[0], valid[6:] = True, True
    return (torch.stack(windows), torch.zeros(steps, n, SMALL.gru_hidden), starts,
            torch.randn(steps, n, num_obs, generator=g), c.expand(steps, n, 3), torch.zeros(steps, n, 18),
            torch.zeros(steps, n, 4), valid)


@pytest.mark.parametrize("memory", ["carried", "window"])
def test_the_update_teaches_the_carried_memory_what_left_the_window(memory):
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(1)
    cfg = dataclasses.replace(SMALL, memory=memory, learning_rate=3e-3, num_mini_batches=1)
    learner = EstimatorLearner(8, cfg, generator=torch.Generator().manual_seed(0))
    stats = [learner.update(*_pulse_rollout(g)) for _ in range(120)]
    error, zero = (sum(s[k] for s in stats[-10:]) / 10 for k in ("velocity_error", "zero_velocity_error"))
    if memory == "carried":
        assert error < 0.2 * zero, (error, zero)
    else:  # the window cannot: it stays at doing nothing
        assert error > 0.9 * zero, (error, zero)


def test_history_reset_and_push():
    h = ObservationHistory(3, 4, 2)
    first = torch.arange(6.0).view(3, 2)
    h.reset(torch.arange(3), first)
    assert (h.data == first[:, None, :]).all()  # every frame is the new episode's first obs
    h.push(first + 10)
    h.push(first + 20)
    torch.testing.assert_close(h.data[:, -1], first + 20)
    torch.testing.assert_close(h.data[:, -2], first + 10)
    torch.testing.assert_close(h.data[:, 0], first)
    before = h.data
    h.reset(torch.tensor([False, True, False]), torch.tensor([[7.0, 8.0]]))
    assert (h.data[1] == torch.tensor([7.0, 8.0])).all()
    torch.testing.assert_close(h.data[[0, 2]], before[[0, 2]])  # the other envs untouched
    h.push(torch.zeros(3, 2))
    assert before[:, -1].eq(first + 20).all()  # an earlier .data is a copy
    before.zero_()
    assert h.data[1, 0].eq(torch.tensor([7.0, 8.0])).all()


def test_state_dict_round_trip_and_resume():
    torch.manual_seed(0)
    toy = _Toy()
    batches = [toy.batch(64) for _ in range(6)]
    a = EstimatorLearner(toy.num_obs, SMALL, generator=torch.Generator().manual_seed(3))
    for b in batches[:3]:
        a.update(*b)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    torch.manual_seed(123)  # a different initialisation, overwritten by the load
    c = EstimatorLearner(toy.num_obs, SMALL, generator=torch.Generator().manual_seed(99))
    c.load_state_dict(torch.load(buf))
    torch.testing.assert_close(c.estimator(batches[0][0][0]), a.estimator(batches[0][0][0]), rtol=0, atol=0)
    for b in batches[3:]:
        sa, sc = a.update(*b), c.update(*b)
        assert sa == sc
    for pa, pc in zip(a.estimator.parameters(), c.estimator.parameters()):
        assert torch.equal(pa, pc)
