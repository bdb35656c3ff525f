"""The state estimator: Sinkhorn codes, the SwAV loss, the networks, the learner and the history."""

import dataclasses
import io

import pytest
import torch
import torch.nn.functional as F

from mujica.config import ConfigError
from mujica.learn.estimator import (EstimatorConfig, EstimatorLearner, ObservationHistory, StateEstimator,
                                    sinkhorn, swav_loss)

SMALL = EstimatorConfig(frame_dims=(32,), gru_hidden=32, reference_dims=(32,), latent_dim=8, num_prototypes=8)


def test_config_bounds():
    with pytest.raises(ConfigError, match="history"):
        EstimatorConfig(history=0)
    assert EstimatorConfig().history == 6  # the paper's H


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


def test_estimator_shapes_and_features():
    est = StateEstimator(58, SMALL)
    hist = torch.randn(5, 6, 58)
    out = est(hist)
    assert out.shape == (5, 3 + 18 + 4 + 8) and est.num_features == out.shape[1]
    parts = est.split(out)
    sizes = {k: v.shape[1] for k, v in parts.items()}
    assert sizes == dict(velocity=3, collision_logits=18, wheel_distance=4, latent=8)
    assert est.reference(hist[:, -1]).shape == (5, 8) and est.prototypes.shape == (8, 8)
    feats = est.features(hist)
    assert feats.shape == out.shape
    probs, latent = feats[:, 3:21], feats[:, 25:]
    assert ((probs >= 0) & (probs <= 1)).all()
    torch.testing.assert_close(latent.norm(dim=1), torch.ones(5))
    torch.testing.assert_close(feats[:, :3], out[:, :3])
    with pytest.raises(ValueError):
        est(torch.randn(5, 6, 57))


class _Toy:
    """Velocity linear in the last frame, collisions thresholded projections of it."""

    def __init__(self, num_obs=12, seed=0):
        self.g = torch.Generator().manual_seed(seed)
        self.num_obs = num_obs
        self.vel_w = torch.randn(num_obs, 3, generator=self.g) * 0.5
        self.col_w = torch.randn(num_obs, 18, generator=self.g)
        self.wheel_w = torch.randn(num_obs, 4, generator=self.g) * 0.05

    def batch(self, n=256):
        hist = torch.randn(n, 6, self.num_obs, generator=self.g)
        last = hist[:, -1]
        # a threshold above 0 makes the classes unbalanced: a base rate to beat
        col = (last @ self.col_w > 0.5 * self.col_w.norm(dim=0)).float()
        return (hist, torch.randn(n, self.num_obs, generator=self.g), last @ self.vel_w, col,
                last @ self.wheel_w, torch.ones(n, dtype=torch.bool))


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
    hist, nxt, vel, col, wheel, valid = toy.batch(64)
    valid[::3] = False
    for t in (nxt, vel, col, wheel):
        t[~valid] = float("nan")
    learner = EstimatorLearner(toy.num_obs, SMALL)
    stats = learner.update(hist, nxt, vel, col, wheel, valid)
    assert all(torch.isfinite(torch.tensor(v)) for v in stats.values()), stats
    assert all(torch.isfinite(p).all() for p in learner.estimator.parameters())
    nothing = learner.update(hist, nxt, vel, col, wheel, torch.zeros(64, dtype=torch.bool))
    assert all(v != v for v in nothing.values())  # NaN: nothing to learn from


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
    torch.testing.assert_close(c.estimator(batches[0][0]), a.estimator(batches[0][0]), rtol=0, atol=0)
    for b in batches[3:]:
        sa, sc = a.update(*b), c.update(*b)
        assert sa == sc
    for pa, pc in zip(a.estimator.parameters(), c.estimator.parameters()):
        assert torch.equal(pa, pc)
