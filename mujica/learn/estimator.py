"""The state estimator of MUJICA (paper Sec. IV-A, Eq. 5-7), trained the way HIM trains its own.

An online encoder reads the last H observations and predicts
f_t = [v_hat (3), c_hat (num_segments), u_hat (num_wheels), e_hat (L)]: base linear velocity in the
body frame, one collision probability per robot segment, the wheel-ground distances and a latent.
A reference encoder maps the successor observation o_{t+1} to a latent e_t; a SwAV loss (Caron et
al. 2020) ties e_hat to e_t, so e_hat learns what the next observation will reveal. The explicit
parts are regressed (MSE) or classified (BCE). `EstimatorConfig.heads` names the explicit parts that
exist: one left out (the paper's w/o Velocity, w/o Wheel Height, w/o Collision) is neither predicted
nor trained nor given to the actor, and f_t is that much shorter.

Its memory (`EstimatorConfig.memory`):
- "carried", Eq. 5: f_t = GRU(NN(o_{t-H:t}), f_{t-1}). A fully connected NN reads the flattened
  window and one GRU step carries the hidden state h from policy step to policy step; the caller keeps
  h per robot and zeroes it at each episode start. Trained by backpropagation through each robot's
  rollout (`sequence`).
- "window", the earlier stateless variant: an MLP per frame, then the GRU over the window from a zero
  state every step, so the memory is the window alone (H = 6 steps, 0.12 s).
`ObservationHistory` refills the window at each episode start, so nothing leaks across episodes.

`EstimatorConfig.model` = "dreamwaq" builds DreamWaQ's estimator instead (`ContextEstimator`, the
baseline of the paper's Fig. 6); `make_estimator` builds either, and `EstimatorLearner` trains either
through its `losses`.
"""

from __future__ import annotations

import copy
import dataclasses

import torch
import torch.nn.functional as F
from torch import nn

from mujica.config import Config, ConfigError, param
from mujica.learn import distributed

# The explicit estimates (paper Eq. 6), each a head the paper ablates (Sec. V-B "w/o Velocity", "w/o
# Wheel Height", "w/o Collision"): head name -> the part of f_t it writes. The latent always stays.
HEADS = {"velocity": "velocity", "collision": "collision_logits", "wheel_distance": "wheel_distance"}


@dataclasses.dataclass
class EstimatorConfig(Config):
    """Estimator sizes and its update. The paper gives no sizes: these are HIM-like and chosen
    to keep the update cheap on 2 CPU cores."""

    model: str = param("mujica", choices=("mujica", "dreamwaq"),
                       doc="mujica: the paper's GRU estimator with the SwAV latent (`StateEstimator`); dreamwaq: "
                           "DreamWaQ's beta-VAE context estimator (`ContextEstimator`), the Fig. 6 baseline")
    history: int = param(6, ge=1, doc="paper: H = 6 past observations")
    heads: tuple[str, ...] = param(tuple(HEADS), doc="the explicit estimates predicted, trained and given to the "
                                   "actor (velocity, collision, wheel_distance); leaving one out is the paper's "
                                   "w/o ablation of it (the latent and the other heads stay)")
    memory: str = param("carried", choices=("carried", "window"),
                        doc="carried: the GRU state goes from step to step, as Eq. 5 carries f_{t-1}; window: "
                            "the earlier stateless variant, the GRU re-run over the window from zero",
                        absent="window")  # checkpoints, policy files and config.json saved before it: window-trained
    frame_dims: tuple[int, ...] = param((64,), ge=1, nonempty=True,
                                        doc="the MLP NN before the GRU (per frame in window mode); small, HIM-like")
    gru_hidden: int = param(64, ge=1, doc="GRU width: 64 keeps the rollout and update cheap on 2 cores "
                            "(docs/decisions.md)")
    latent_dim: int = param(16, ge=1, doc="size L of e_hat / e_t; HIM uses 16")
    reference_dims: tuple[int, ...] = param((64,), ge=1, nonempty=True, doc="reference encoder MLP; one layer is enough for one frame")
    num_prototypes: int = param(32, ge=1, doc="SwAV prototypes K; HIM uses 32")
    temperature: float = param(0.1, gt=0, doc="SwAV softmax temperature (Caron et al. 2020)")
    sinkhorn_epsilon: float = param(0.05, gt=0, doc="SwAV: entropic smoothing of the codes")
    sinkhorn_iterations: int = param(3, ge=1, doc="SwAV: 3 Sinkhorn-Knopp iterations suffice")
    learning_rate: float = param(1e-3, gt=0, doc="Adam; HIM's estimator learning rate")
    max_grad_norm: float = param(1.0, gt=0, doc="clip as PPO does, so one bad batch cannot blow it up")
    velocity_weight: float = param(1.0, ge=0, doc="weight of the velocity MSE")
    collision_weight: float = param(1.0, ge=0, doc="weight of the collision BCE")
    wheel_distance_weight: float = param(10.0, ge=0, doc="distances are 0-0.2 m: x10 brings their MSE to the "
                                         "velocity's scale")
    swav_weight: float = param(1.0, ge=0, doc="weight of the SwAV loss")
    decoder_dims: tuple[int, ...] = param((64, 128), ge=1, nonempty=True,
                                          doc="dreamwaq only: the decoder MLP (the dreamwaq-p3o preset's encoder, "
                                              "frame_dims, is (128, 64): mirrored)")
    reconstruction_weight: float = param(1.0, ge=0, doc="dreamwaq only: weight of the o_{t+1} reconstruction MSE")
    kl_weight: float = param(0.1, ge=0, doc="dreamwaq only: beta of the beta-VAE, in the per-sample sum convention "
                             "(DreamWaQ gives no value); 1 let the latent carry 0.6 nats where 3 hidden values set "
                             "o_{t+1}, 0.1 keeps 4.7 and a 3x better reconstruction (docs/decisions.md)")
    num_epochs: int = param(1, ge=1, doc="passes over a rollout; one keeps the update cheap")
    num_mini_batches: int = param(4, ge=1, doc="as PPO's minibatches of the same rollout (split by robot: "
                                  "each keeps its whole sequence)")

    def validate(self) -> None:
        unknown = [h for h in self.heads if h not in HEADS]
        if unknown or len(set(self.heads)) != len(self.heads):
            raise ConfigError(f"config field 'EstimatorConfig.heads' = {self.heads}: each of "
                              f"{', '.join(HEADS)} at most once")
        if self.model == "dreamwaq" and (self.heads != ("velocity",) or self.memory != "window"):
            raise ConfigError(f"config field 'EstimatorConfig.model' = 'dreamwaq' estimates the velocity alone from "
                              f"the window: needs heads ('velocity',) and memory 'window', got {self.heads} and "
                              f"{self.memory!r}")


def _mlp(dims: list[int]) -> nn.Sequential:
    """Linear layers with ELU between them (and after the last: callers add their own head)."""
    layers: list[nn.Module] = []
    for a, b in zip(dims[:-1], dims[1:]):
        layers += [nn.Linear(a, b), nn.ELU()]
    return nn.Sequential(*layers)


@torch.no_grad()
def sinkhorn(scores: torch.Tensor, epsilon: float = 0.05, iterations: int = 3) -> torch.Tensor:
    """SwAV codes for (B, K) scores: an equal share of the batch per prototype (approximately,
    after `iterations`), each row a distribution over prototypes (exactly: the last step)."""
    batch, k = scores.shape
    # subtracting the maximum changes nothing after normalizing but keeps exp() finite
    q = torch.exp((scores - scores.max()) / epsilon)
    q = q / q.sum()
    for _ in range(iterations):
        q = q / q.sum(dim=0, keepdim=True) / k  # each prototype gets 1/K of the mass
        q = q / q.sum(dim=1, keepdim=True) / batch  # each sample gets 1/B of the mass
    return q * batch


def swav_loss(online: torch.Tensor, target: torch.Tensor, prototypes: torch.Tensor,
              temperature: float = 0.1, epsilon: float = 0.05, iterations: int = 3) -> torch.Tensor:
    """Swapped prediction: each view predicts the other's Sinkhorn code. Gradients reach both
    views and the prototypes (all are trained)."""
    protos = F.normalize(prototypes, dim=1)  # normalized each call: scores stay cosines
    p_online = F.normalize(online, dim=1) @ protos.T
    p_target = F.normalize(target, dim=1) @ protos.T
    q_online = sinkhorn(p_online, epsilon, iterations)
    q_target = sinkhorn(p_target, epsilon, iterations)
    cross = (q_target * F.log_softmax(p_online / temperature, dim=1)).sum(1) + \
            (q_online * F.log_softmax(p_target / temperature, dim=1)).sum(1)
    return -cross.mean() / 2


class _Estimator(nn.Module):
    """What both estimators share: an output made of named parts (`parts`, per subclass) and the
    window's shape check."""

    num_obs: int
    parts: tuple[tuple[str, int], ...]

    @property
    def num_outputs(self) -> int:
        """Size of `forward`'s output (the ONNX export's "estimate")."""
        return sum(size for _, size in self.parts)

    def split(self, out: torch.Tensor) -> dict[str, torch.Tensor]:
        """The output's parts by name."""
        names, sizes = zip(*self.parts)
        return dict(zip(names, out.split(sizes, dim=-1)))

    def _check_window(self, history: torch.Tensor) -> None:
        if history.dim() != 3 or history.shape[-1] != self.num_obs:
            raise ValueError(f"history must be (B, H, {self.num_obs}), got {tuple(history.shape)}")


class StateEstimator(_Estimator):
    """Online encoder (MLP + GRU + linear head), reference encoder and SwAV prototypes."""

    def __init__(self, num_obs: int, cfg: EstimatorConfig | None = None, num_segments: int = 18, num_wheels: int = 4):
        super().__init__()
        self.cfg = cfg = cfg or EstimatorConfig()
        self.num_obs, self.num_segments, self.num_wheels = num_obs, num_segments, num_wheels
        num_in = num_obs * cfg.history if cfg.memory == "carried" else num_obs  # NN reads the whole window
        frame_dims, reference_dims = [num_in, *cfg.frame_dims], [num_obs, *cfg.reference_dims]
        self.frame = _mlp(frame_dims)
        self.gru = nn.GRU(frame_dims[-1], cfg.gru_hidden, batch_first=True)  # one ONNX GRU node in both modes
        self.head = nn.Linear(cfg.gru_hidden, self.num_outputs)
        self.reference = nn.Sequential(_mlp(reference_dims), nn.Linear(reference_dims[-1], cfg.latent_dim))
        self.prototypes = nn.Parameter(torch.randn(cfg.num_prototypes, cfg.latent_dim))

    @property
    def parts(self) -> tuple[tuple[str, int], ...]:
        """(name, size) of each part of the output, in order: the configured heads, then the latent."""
        sizes = {"velocity": 3, "collision_logits": self.num_segments, "wheel_distance": self.num_wheels}
        heads = tuple((part, sizes[part]) for head, part in HEADS.items() if head in self.cfg.heads)
        return heads + (("latent", self.cfg.latent_dim),)

    @property
    def num_features(self) -> int:
        """Size of what the actor reads (`to_features`): all of the output."""
        return self.num_outputs

    @property
    def hidden_size(self) -> int:
        """Width of the state h carried between calls (the caller keeps it per robot)."""
        return self.cfg.gru_hidden

    def forward(self, history: torch.Tensor, hidden: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, H, num_obs), newest frame last, and h_{t-1} (B, gru_hidden) (None: zeros, an episode's
        start) -> (B, num_outputs), the collision part logits, and h_t. In window mode h_{t-1} is not
        read: the GRU starts from zero over the window."""
        self._check_window(history)
        if self.cfg.memory == "window":
            _, h = self.gru(self.frame(history))
        else:
            _, h = self.gru(self.frame(history.flatten(1))[:, None], None if hidden is None else hidden[None])
        return self.head(h[-1]), h[-1]

    def sequence(self, history: torch.Tensor, hidden: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
        """A rollout's outputs (T, B, num_outputs) from its windows (T, B, H, num_obs), h before its
        first step (B, gru_hidden) and the episode starts (T, B), where h restarts from zero. Carried:
        step by step as the policy ran, so gradients flow through h across the T steps."""
        if self.cfg.memory == "window":  # no state between steps: one batched call
            return self(history.flatten(0, 1))[0].unflatten(0, starts.shape)
        outs = []
        for window, start in zip(history, starts):
            out, hidden = self(window, torch.where(start[:, None], 0.0, hidden))
            outs.append(out)
        return torch.stack(outs)

    def to_features(self, out: torch.Tensor) -> torch.Tensor:
        """What the actor consumes, from an output of `forward`: [v_hat, collision probabilities, u_hat,
        unit latent], each head only if configured. Not detached: the caller decides whether the policy
        loss may reach the estimator."""
        as_feature = {"velocity": lambda x: x, "collision_logits": torch.sigmoid, "wheel_distance": lambda x: x,
                      "latent": lambda x: F.normalize(x, dim=-1)}
        return torch.cat([as_feature[name](part) for name, part in self.split(out).items()], dim=-1)

    @property
    def loss_names(self) -> tuple[str, ...]:
        """The losses `losses` returns, in order: each configured head's, then the SwAV loss."""
        return tuple(k for k, head in (("velocity_loss", "velocity"), ("collision_loss", "collision"),
                                       ("wheel_distance_loss", "wheel_distance"), ("swav_loss", None))
                     if head is None or head in self.cfg.heads)

    def losses(self, out: torch.Tensor, next_obs: torch.Tensor, velocity: torch.Tensor, collision: torch.Tensor,
               wheel_distance: torch.Tensor, generator: torch.Generator) -> dict[str, tuple[torch.Tensor, float]]:
        """{name: (loss, weight)} of a batch of outputs against the true state and o_{t+1}; absent heads
        have none. (`generator` is for estimators that sample; this one does not.)"""
        cfg, pred = self.cfg, self.split(out)
        weighted = {}
        if "velocity" in cfg.heads:
            weighted["velocity_loss"] = (F.mse_loss(pred["velocity"], velocity), cfg.velocity_weight)
        if "collision" in cfg.heads:
            weighted["collision_loss"] = (F.binary_cross_entropy_with_logits(pred["collision_logits"], collision),
                                          cfg.collision_weight)
        if "wheel_distance" in cfg.heads:
            weighted["wheel_distance_loss"] = (F.mse_loss(pred["wheel_distance"], wheel_distance),
                                               cfg.wheel_distance_weight)
        weighted["swav_loss"] = (swav_loss(pred["latent"], self.reference(next_obs), self.prototypes, cfg.temperature,
                                           cfg.sinkhorn_epsilon, cfg.sinkhorn_iterations), cfg.swav_weight)
        return weighted


class ContextEstimator(_Estimator):
    """DreamWaQ's context-aided estimator network, CENet (Nahrendra, Yu and Myung, "DreamWaQ: Learning
    Robust Quadrupedal Locomotion With Implicit Terrain Imagination via Deep Reinforcement Learning",
    ICRA 2023, Sec. III-C), written from the paper's description.

    One encoder reads the flattened window o_{t-H:t} and outputs the body velocity v_hat_t (explicit)
    and the posterior q(z_t | o_{t-H:t}) = N(mu_t, diag sigma_t^2) of a latent context z_t (implicit);
    a decoder reconstructs o_{t+1} from [v_hat_t, z_t], z_t drawn by the reparameterization trick. The
    loss is DreamWaQ's L_CE = L_est + L_VAE, with
        L_est = MSE(v_hat_t, v_t),
        L_VAE = MSE(o_hat_{t+1}, o_{t+1}) + beta * D_KL(q(z_t | o_{t-H:t}) || N(0, I)).
    The actor reads [v_hat_t, mu_t] (the posterior mean, not a draw: the same input in training and
    on the robot). No state is carried between calls (`hidden_size` 0): the window is the memory.
    """

    def __init__(self, num_obs: int, cfg: EstimatorConfig, num_segments: int = 18, num_wheels: int = 4):
        super().__init__()
        self.cfg = cfg
        self.num_obs, self.num_segments, self.num_wheels = num_obs, num_segments, num_wheels
        encoder_dims = [num_obs * cfg.history, *cfg.frame_dims]
        self.encoder = _mlp(encoder_dims)
        self.head = nn.Linear(encoder_dims[-1], self.num_outputs)
        decoder_dims = [3 + cfg.latent_dim, *cfg.decoder_dims]
        self.decoder = nn.Sequential(_mlp(decoder_dims), nn.Linear(decoder_dims[-1], num_obs))

    @property
    def parts(self) -> tuple[tuple[str, int], ...]:
        """(name, size) of each part of the output: velocity, the posterior's mean and log variance."""
        return (("velocity", 3), ("latent", self.cfg.latent_dim), ("latent_log_var", self.cfg.latent_dim))

    @property
    def num_features(self) -> int:
        return 3 + self.cfg.latent_dim  # v_hat and mu: the log variance only trains the VAE

    @property
    def hidden_size(self) -> int:
        return 0

    def forward(self, history: torch.Tensor, hidden: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, H, num_obs), newest frame last -> (B, num_outputs) and an empty state (B, 0); `hidden`
        is not read."""
        self._check_window(history)
        return self.head(self.encoder(history.flatten(1))), history.new_zeros(len(history), 0)

    def sequence(self, history: torch.Tensor, hidden: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
        """A rollout's outputs (T, B, num_outputs) from its windows (T, B, H, num_obs): one batched call."""
        return self(history.flatten(0, 1))[0].unflatten(0, starts.shape)

    def to_features(self, out: torch.Tensor) -> torch.Tensor:
        """[v_hat, mu] from an output of `forward` (not detached: the caller decides)."""
        return out[..., :self.num_features]

    @property
    def loss_names(self) -> tuple[str, ...]:
        return ("velocity_loss", "reconstruction_loss", "kl_loss")

    def losses(self, out: torch.Tensor, next_obs: torch.Tensor, velocity: torch.Tensor, collision: torch.Tensor,
               wheel_distance: torch.Tensor, generator: torch.Generator) -> dict[str, tuple[torch.Tensor, float]]:
        """L_est, the reconstruction and the KL term (nats per sample) with their weights; z is drawn
        with `generator` (CPU), so an update is reproducible. Collisions and wheel distances are not
        DreamWaQ's targets."""
        cfg, pred = self.cfg, self.split(out)
        mean, log_var = pred["latent"], pred["latent_log_var"].clamp(-10.0, 10.0)  # exp() stays finite
        noise = torch.randn(mean.shape, generator=generator).to(mean.device)
        z = mean + torch.exp(0.5 * log_var) * noise
        reconstruction = self.decoder(torch.cat([pred["velocity"], z], dim=-1))
        kl = -0.5 * (1.0 + log_var - mean.square() - log_var.exp()).sum(-1).mean()
        # the reconstruction is a mean over the num_obs values: beta / num_obs is beta on their sum
        return {"velocity_loss": (F.mse_loss(pred["velocity"], velocity), cfg.velocity_weight),
                "reconstruction_loss": (F.mse_loss(reconstruction, next_obs), cfg.reconstruction_weight),
                "kl_loss": (kl, cfg.kl_weight / self.num_obs)}


def make_estimator(num_obs: int, cfg: EstimatorConfig, num_segments: int = 18,
                   num_wheels: int = 4) -> StateEstimator | ContextEstimator:
    """The estimator `cfg.model` names."""
    cls = ContextEstimator if cfg.model == "dreamwaq" else StateEstimator
    return cls(num_obs, cfg, num_segments, num_wheels)


class EstimatorLearner:
    """Owns the estimator `cfg.model` names (`make_estimator`) and its Adam optimizer (separate from the
    policy's)."""

    def __init__(self, num_obs: int, cfg: EstimatorConfig | None = None, *, num_segments: int = 18,
                 num_wheels: int = 4, generator: torch.Generator | None = None, device: str = "cpu"):
        self.cfg = cfg = cfg or EstimatorConfig()
        self.device = torch.device(device)
        self.estimator = make_estimator(num_obs, cfg, num_segments, num_wheels).to(self.device)
        self.optimizer = torch.optim.Adam(self.estimator.parameters(), lr=cfg.learning_rate)
        # minibatch order comes from this CPU generator only (not the global RNG): reproducible
        self.generator = generator if generator is not None else torch.Generator().manual_seed(0)
        self.world = distributed.World()  # a data-parallel run sets its own (mujica/learn/distributed.py)

    def update(self, history: torch.Tensor, hidden: torch.Tensor, starts: torch.Tensor, next_obs: torch.Tensor,
               velocity: torch.Tensor, collision: torch.Tensor, wheel_distance: torch.Tensor,
               valid: torch.Tensor) -> dict[str, float]:
        """Train on a rollout, every tensor (T, N, ...) by step and robot: the windows, h_{t-1} each
        step read (the GRU restarts from step 0's and recomputes the rest, with gradients: truncated
        backpropagation through the rollout), the episode starts, o_{t+1} and the true state.
        Minibatches split the robots, so each keeps its whole sequence. Samples not `valid` (o_{t+1}
        from another episode, a diverged simulation) stay in the recurrence but not in the losses,
        whatever their targets. Returns means over the valid samples (the errors are on the
        predictions made before each step); with none it trains nothing and returns NaNs."""
        cfg = self.cfg
        history, hidden, starts, valid = (t.to(self.device) for t in (history, hidden[0], starts, valid))
        targets = [t.to(self.device) for t in (next_obs, velocity, collision.float(), wheel_distance)]
        n = int(valid.sum())
        keys = self.stat_keys
        references = [k for head, k in (("velocity", "zero_velocity_error"), ("collision", "collision_base_rate"))
                      if head in cfg.heads]
        if n == 0 and not self.world.distributed:  # (a rank of several still joins every step, with nothing)
            return {k: float("nan") for k in (*keys, *references)}
        sums = dict.fromkeys(keys, 0.0)
        for _ in range(cfg.num_epochs):
            perm = torch.randperm(valid.shape[1], generator=self.generator).to(self.device)
            for mb in perm.chunk(cfg.num_mini_batches):
                v = valid[:, mb]
                count = int(v.sum())
                if count == 0:  # nothing to learn from: every loss would be a mean over nothing
                    if self.world.distributed:
                        self._join_step()
                    continue
                outputs = self.estimator.sequence(history[:, mb], hidden[mb], starts[:, mb])
                stats = self._step(outputs[v], *(t[:, mb][v] for t in targets))
                for k in keys:
                    sums[k] += stats[k] * count  # weighted: minibatches hold different numbers of valid samples
        out = {k: v / (n * cfg.num_epochs) for k, v in sums.items()}
        # references that need no model: how good doing nothing would be (for the heads there are)
        if "zero_velocity_error" in references:
            out["zero_velocity_error"] = targets[1][valid].norm(dim=-1).mean().item()
        if "collision_base_rate" in references:
            rate = targets[2][valid].mean(0)
            out["collision_base_rate"] = torch.maximum(rate, 1 - rate).mean().item()
        return out

    @property
    def stat_keys(self) -> tuple[str, ...]:
        """What `update` returns besides the references: the estimator's losses, the total, and the
        errors of the heads there are (velocity, collision)."""
        parts = dict(self.estimator.parts)
        errors = tuple(k for k, part in (("velocity_error", "velocity"), ("collision_accuracy", "collision_logits"))
                       if part in parts)
        return (*self.estimator.loss_names, "total_loss", *errors)

    def _join_step(self) -> None:
        """A data-parallel rank's minibatch with no valid sample: it adds zero gradients to the others'
        mean, so every rank takes the same optimizer step."""
        self.optimizer.zero_grad()
        for p in self.estimator.parameters():
            p.grad = torch.zeros_like(p)
        distributed.average_gradients(self.estimator.parameters(), self.world)
        nn.utils.clip_grad_norm_(self.estimator.parameters(), self.cfg.max_grad_norm)
        self.optimizer.step()

    def _step(self, out, next_obs, velocity, collision, wheel_distance) -> dict[str, float]:
        est = self.estimator
        pred = est.split(out)
        weighted = est.losses(out, next_obs, velocity, collision, wheel_distance, self.generator)
        total = None
        for loss, weight in weighted.values():
            total = weight * loss if total is None else total + weight * loss
        self.optimizer.zero_grad()
        total.backward()
        distributed.average_gradients(est.parameters(), self.world)
        nn.utils.clip_grad_norm_(est.parameters(), self.cfg.max_grad_norm)
        self.optimizer.step()
        with torch.no_grad():
            stats = {k: loss.item() for k, (loss, _) in weighted.items()}
            stats["total_loss"] = total.item()
            if "velocity" in pred:
                stats["velocity_error"] = (pred["velocity"] - velocity).norm(dim=-1).mean().item()
            if "collision_logits" in pred:  # logit > 0 is probability > 0.5
                hits = (pred["collision_logits"] > 0).float() == collision
                stats["collision_accuracy"] = hits.float().mean().item()
        return stats

    def state_dict(self) -> dict:
        """Networks, optimizer and generator state: enough to continue exactly."""
        return {"estimator": self.estimator.state_dict(), "optimizer": self.optimizer.state_dict(),
                "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.estimator.load_state_dict(state["estimator"])
        # deep copy: torch's optimizer load may keep the given tensors, shared with their source
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))
        self.generator.set_state(state["generator"].clone())


class ObservationHistory:
    """The last H observations of N environments, (N, H, O), newest last.

    Per step: `push(obs)` with the observations after the step, then `reset(ids, obs[ids])`
    for the environments that started a new episode, so their window holds only that episode.
    """

    def __init__(self, num_envs: int, history: int, num_obs: int, device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32):
        self._buf = torch.zeros(num_envs, history, num_obs, device=device, dtype=dtype)

    @property
    def data(self) -> torch.Tensor:
        """A copy: later pushes do not change it, and changing it does not change the buffer."""
        return self._buf.clone()

    def reset(self, env_ids: torch.Tensor, obs: torch.Tensor) -> None:
        """Fill all H frames of `env_ids` (indices or a boolean mask) with `obs` (one row each)."""
        if env_ids.dtype == torch.bool:
            env_ids = env_ids.nonzero().squeeze(-1)
        self._buf[env_ids] = obs.to(self._buf)[:, None, :]  # broadcast over the H frames

    def push(self, obs: torch.Tensor) -> None:
        """Drop the oldest frame of every environment and append `obs` (N, O) as the newest."""
        self._buf = torch.cat([self._buf[:, 1:], obs.to(self._buf)[:, None, :]], dim=1)
