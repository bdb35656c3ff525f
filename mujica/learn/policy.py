"""The deployable stage-1 policy, on its own: estimator + actor + the actor's observation normalizer,
the observation window, the skill indicator input.

`Policy` is what training rolls out with, and what evaluation, the skill selector, export and a
shipped policy use. `save_policy` writes a policy-only file (networks, normalizer, the observation
and action specification, the training budget, a schema version); `load_policy` reads that file or
a training checkpoint of either algorithm, building no environment, runner or simulator.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os

import torch
from rsl_rl.modules import MLP, EmpiricalNormalization

from mujica import robot
from mujica.config import ConfigError
from mujica.env import observations
from mujica.env.config import EnvConfig, ObsConfig, RandomizationConfig
from mujica.learn.checkpoint import (SELECTOR_ALGO, SELECTOR_FORMAT, WARM_START_FIELDS, CheckpointError, atomic_save,
                                     checked_header, load_warm_start, read_file)
from mujica.learn.estimator import ContextEstimator, EstimatorConfig, ObservationHistory, StateEstimator, make_estimator
from mujica.motor import MotorConfig

POLICY_FORMAT = "mujica-policy"
POLICY_SCHEMA = 2
# what each schema changed, for the message that refuses a file this reader cannot read
POLICY_CHANGES: dict[int, str] = {
    2: "the estimator's memory (spec estimator.memory): a schema-1 reader would run a carried-memory "
       "estimator as a window one",
}
SIM_DT = 0.005  # s, the MJCF's timestep
READS_SCHEMAS = (1, 2)  # schema 1 has no memory field: its estimators are window ones (EstimatorConfig.from_dict)


class Policy:
    """Observations (N, 58) -> mean actions (N, 16), or with `sampled` actions drawn around the mean
    with `noise_std` (the actor's trained per-action noise): the policy whose expected costs P3O
    constrains.

    With an estimator, the last `history` observations of each robot feed it (newest last) with its
    state `hidden` (N, estimator.hidden_size: the GRU's; none for DreamWaQ's), carried from call to
    call, and its features f_t go to the actor beside o_t; `reset(ids)` marks robots whose episodes
    restart, so their window refills with their next observation and their state restarts from zero.
    `last_estimate` holds the estimator's parts after each call (`estimator.parts`: ours velocity,
    collision logits, wheel distances, latent; DreamWaQ's velocity, latent mean and log variance)."""

    def __init__(self, actor: torch.nn.Module, normalizer: torch.nn.Module,
                 estimator: StateEstimator | ContextEstimator | None = None, num_envs: int = 1,
                 num_obs: int = observations.NUM_POLICY_OBS, history: int = 1, device: str | torch.device = "cpu",
                 noise_std: torch.Tensor | None = None, sampled: bool = False, seed: int = 0, spec: dict | None = None):
        if sampled and noise_std is None:
            raise ValueError("a sampled policy needs its noise_std")
        self.actor, self.normalizer, self.estimator = actor, normalizer, estimator
        self.device = torch.device(device)
        self.num_obs, self.spec = num_obs, spec or {}
        self.history = ObservationHistory(num_envs, history if estimator is not None else 1, num_obs, self.device)
        self._fresh = torch.ones(num_envs, dtype=torch.bool, device=self.device)
        self.hidden = torch.zeros(num_envs, estimator.hidden_size if estimator is not None else 0, device=self.device)
        self.noise_std = noise_std
        self.std = noise_std if sampled else None
        self.generator = torch.Generator(device=self.device).manual_seed(seed) if sampled else None
        self.budget: dict = {}
        self.last_estimate: dict[str, torch.Tensor] | None = None

    @property
    def num_envs(self) -> int:
        return len(self._fresh)

    def reset(self, env_ids: torch.Tensor | None = None) -> None:
        """Robots (all when None) whose next observation starts a new episode."""
        if env_ids is None:
            self._fresh[:] = True
        else:
            self._fresh[env_ids] = True

    @torch.no_grad()
    def features(self, policy_obs: torch.Tensor) -> torch.Tensor:
        """Push o_t, then the estimator's f_t (N, F) from the window and h_{t-1}; h_t is kept. What it
        read stays for its training data: `window` (N, H, O), `hidden_in` (h_{t-1}) and `started`
        (the robots whose episode starts with o_t)."""
        self.history.push(policy_obs)
        self.started = self._fresh.clone()
        fresh = self.started.nonzero().flatten()
        if len(fresh):
            self.history.reset(fresh, policy_obs[fresh])
            self._fresh[:] = False
        self.hidden = torch.where(self.started[:, None], 0.0, self.hidden)  # as `StateEstimator.sequence`
        self.window, self.hidden_in = self.history.data, self.hidden
        out, self.hidden = self.estimator(self.window, self.hidden)
        self.last_estimate = self.estimator.split(out)
        return self.estimator.to_features(out)

    @torch.no_grad()
    def __call__(self, obs, skill_indicator: torch.Tensor | float | None = None) -> torch.Tensor:
        """`obs`: the policy observation (N, 58), or a mapping holding it under "policy";
        `skill_indicator`: overrides zeta (the observation's last value), per robot or for all; a policy
        trained without the indicator (`observes_indicator`) reads 0 there instead."""
        policy_obs = obs["policy"] if not isinstance(obs, torch.Tensor) else obs
        policy_obs = policy_obs.to(self.device)
        if policy_obs.shape[1:] != (self.num_obs,) or len(policy_obs) != self.num_envs:
            raise ValueError(f"observations must be ({self.num_envs}, {self.num_obs}), got {tuple(policy_obs.shape)}")
        if not observes_indicator(self.spec):  # trained with zeta held at 0: whatever a caller gives, it reads 0
            policy_obs = policy_obs.clone()
            policy_obs[:, observations.INDICATOR_INDEX] = 0.0
        elif skill_indicator is not None:
            policy_obs = policy_obs.clone()
            policy_obs[:, observations.INDICATOR_INDEX] = torch.as_tensor(skill_indicator, device=self.device).flatten()
        actor_obs = policy_obs if self.estimator is None else torch.cat([self.features(policy_obs), policy_obs], 1)
        mean = self.actor(self.normalizer(actor_obs))
        if self.std is None:
            return mean
        return mean + self.std * torch.randn(mean.shape, generator=self.generator, device=mean.device)


# --- the specification a policy file carries ------------------------------------------------------
def observes_indicator(spec: dict) -> bool:
    """Whether the policy reads zeta (ObsConfig.skill_indicator); files from before the flag all do."""
    return spec.get("observation", {}).get("scales", {}).get("skill_indicator", True)


def policy_spec(env: EnvConfig, *, algo: str, actor_hidden_dims, estimator: EstimatorConfig | None) -> dict:
    """Everything a deploy loop needs to feed the policy and use its actions, from the run's config."""
    m, s = env.motor, env.skills
    return {
        "algo": algo,
        "observation": {"terms": [list(t) for t in observations.POLICY_TERMS], "size": observations.NUM_POLICY_OBS,
                        "scales": env.obs.to_dict(), "history": estimator.history if estimator else 1},
        "action": {"size": robot.NUM_JOINTS, "joint_order": list(robot.JOINTS),
                   "default_joint_pos": list(robot.DEFAULT_JOINT_POS), "clip": env.clip_actions,
                   "leg_action_scale": m.leg_action_scale, "wheel_action_scale": m.wheel_action_scale,
                   "kp": m.kp, "kd": m.kd, "wheel_kd": m.wheel_kd,
                   "legs": "position target = default + scale * action", "wheels": "velocity target = scale * action"},
        "motor": {**m.to_dict(), "peak_torque": list(robot.PEAK_TORQUE), "no_load_speed": list(robot.NO_LOAD_SPEED)},
        "control_dt": env.decimation * 0.005,
        "commands": env.commands.to_dict(),  # the range it was trained on: what a deploy script may ask
        "randomization": env.randomization.to_dict(),  # what the evaluation reproduces
        "skill_indicators": {name: cfg.indicator for name, cfg in s.items()},
        "actor_hidden_dims": list(actor_hidden_dims),
        "estimator": estimator.to_dict() if estimator else None,
    }


def policy_env_config(spec: dict, env: EnvConfig) -> EnvConfig:
    """`env` with what the policy was trained for, from its specification: its observation scales,
    motors, action clip, control period, domain randomization and skill indicators."""
    motor_fields = {f.name for f in dataclasses.fields(MotorConfig)}
    env = dataclasses.replace(
        env, decimation=round(spec["control_dt"] / SIM_DT), clip_actions=spec["action"]["clip"],
        obs=ObsConfig.from_dict(spec["observation"]["scales"]),
        motor=MotorConfig.from_dict({k: v for k, v in spec["motor"].items() if k in motor_fields}),
        randomization=RandomizationConfig.from_dict(spec.get("randomization", {})))
    for skill, value in spec["skill_indicators"].items():
        env = env.override(f"skills.{skill}.indicator={value}")
    return env


def policy_fingerprint(policy: Policy) -> str:
    """sha256 of the policy's networks (actor, normalizer, estimator): the same for a checkpoint and
    the policy file made from it; what a stage-2 selector records of the policy it drives."""
    digest = hashlib.sha256()
    modules = (policy.actor, policy.normalizer, *([policy.estimator] if policy.estimator is not None else []))
    for module in modules:
        for name, tensor in module.state_dict().items():
            digest.update(name.encode())
            digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def save_policy(path: str, policy: Policy, budget: dict) -> None:
    """Write the policy-only file: networks, normalizer, noise std, specification, budget."""
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ConfigError(f"cannot write the policy '{path}': no folder '{folder}'")
    atomic_save({
        "format": POLICY_FORMAT, "schema": POLICY_SCHEMA, "spec": policy.spec, "budget": budget,
        "actor": policy.actor.state_dict(), "normalizer": policy.normalizer.state_dict(),
        "estimator": policy.estimator.state_dict() if policy.estimator is not None else None,
        "noise_std": policy.noise_std if policy.noise_std is not None else torch.ones(0),
    }, path)


# --- loading ----------------------------------------------------------------------------------------
def _build(spec: dict, actor_state: dict, normalizer_state: dict, estimator_state: dict | None, std: torch.Tensor,
           num_envs: int, device: str, sampled: bool, seed: int) -> Policy:
    if sampled and std.numel() == 0:
        raise CheckpointError("this policy was saved without its noise std: it cannot be sampled")
    est_cfg = EstimatorConfig.from_dict(spec["estimator"]) if spec["estimator"] else None
    num_obs = spec["observation"]["size"]
    estimator = None
    num_in = num_obs
    if est_cfg is not None:
        estimator = make_estimator(num_obs, est_cfg, num_segments=len(robot.SEGMENTS), num_wheels=4)
        estimator.load_state_dict(estimator_state)
        estimator.to(device).eval()
        num_in += estimator.num_features
    actor = MLP(num_in, spec["action"]["size"], tuple(spec["actor_hidden_dims"]), "elu")
    actor.load_state_dict(actor_state)
    normalizer = EmpiricalNormalization(num_in)
    normalizer.load_state_dict(normalizer_state)
    actor.to(device).eval(), normalizer.to(device).eval()
    return Policy(actor, normalizer, estimator, num_envs, num_obs, spec["observation"]["history"], device,
                  noise_std=std.to(device) if std.numel() else None, sampled=sampled, seed=seed, spec=spec)


POLICY_FIELDS = ("env", "actor_hidden_dims", "estimator")  # a checkpoint's TrainConfig fields its policy reads


def _from_checkpoint(state: dict, header: dict) -> tuple[dict, dict, dict, dict | None, torch.Tensor]:
    """(spec, actor, normalizer, estimator, std) of a training checkpoint of either algorithm."""
    from mujica.learn.config import TrainConfig

    # what a policy is made of, and no more: a checkpoint from before the learner's settings were
    # renamed (the P3O hooks) still gives its policy
    cfg = TrainConfig.from_dict({k: v for k, v in header["config"].items() if k in POLICY_FIELDS})
    if header["algo"] == "p3o":
        model = state["p3o"]["model"]
        spec = policy_spec(cfg.env, algo="p3o", actor_hidden_dims=cfg.actor_hidden_dims, estimator=cfg.estimator)
        actor = {k.removeprefix("actor."): v for k, v in model.items() if k.startswith("actor.")}
        normalizer = {k.removeprefix("actor_obs_normalizer."): v for k, v in model.items()
                      if k.startswith("actor_obs_normalizer.")}
        return spec, actor, normalizer, state["estimator"]["estimator"], model["log_std"].exp()
    # rsl_rl's MLPModel: obs_normalizer, mlp, distribution (a Gaussian whose mean is the MLP's output)
    model = state["actor_state_dict"]
    spec = policy_spec(cfg.env, algo="ppo", actor_hidden_dims=cfg.actor_hidden_dims, estimator=None)
    actor = {k.removeprefix("mlp."): v for k, v in model.items() if k.startswith("mlp.")}
    normalizer = {k.removeprefix("obs_normalizer."): v for k, v in model.items() if k.startswith("obs_normalizer.")}
    std = model["distribution.std_param"] if "distribution.std_param" in model else model["distribution.log_std_param"].exp()
    return spec, actor, normalizer, None, std


POLICIES_ENV = "MUJICA_POLICIES"  # folders of shipped policies, os.pathsep-separated, looked in before ./policies


def shipped_dirs() -> list[str]:
    """Where shipped policies are looked for: $MUJICA_POLICIES's folders, then ./policies (an installed
    package carries no policies: a checkout or a download of them does)."""
    listed = [d for d in os.environ.get(POLICIES_ENV, "").split(os.pathsep) if d]
    return [*listed, "policies"]


def resolve_policy(name_or_path: str, suffix: str = ".pt") -> str:
    """A file path as given, or a shipped policy by name (`flat_move_p3o` -> policies/flat_move_p3o.pt,
    in $MUJICA_POLICIES's folders or ./policies); unknown names fail naming where it looked."""
    if os.path.exists(name_or_path) or os.sep in name_or_path or name_or_path.endswith((".pt", ".onnx")):
        return name_or_path
    dirs = shipped_dirs()
    for folder in dirs:
        candidate = os.path.join(folder, name_or_path + suffix)
        if os.path.isfile(candidate):
            return os.path.normpath(candidate)
    names = sorted({f.removesuffix(suffix) for d in dirs if os.path.isdir(d) for f in os.listdir(d) if f.endswith(suffix)})
    looked = ", ".join(os.path.abspath(d) for d in dirs)
    raise CheckpointError(f"no policy file or shipped policy '{name_or_path}' (looked in {looked}; set "
                          f"{POLICIES_ENV} to a folder of shipped policies; shipped there: {', '.join(names) or 'none'})")


def read_warm_start(path: str, current: dict) -> tuple[dict, dict]:
    """(state, header) a fresh run with TrainConfig `current` (as a dict) starts from: a P3O checkpoint's
    (checkpoint.load_warm_start), or a policy file's actor, std, normalizer and estimator in a
    checkpoint's layout with no critics (header `critics`: False). CheckpointError in one line when
    the policy's networks or what its inputs and actions mean differ from `current`'s."""
    from mujica.learn.config import TrainConfig

    state = read_file(path, "checkpoint or policy")
    if isinstance(state, dict) and state.get("format") == SELECTOR_FORMAT:
        raise CheckpointError(f"init_from '{path}' is a stage-2 skill selector, not a policy")
    if not (isinstance(state, dict) and state.get("format") == POLICY_FORMAT):
        return load_warm_start(path, current, state)
    cfg = TrainConfig.from_dict(current)
    if cfg.algo != "p3o" or state["spec"]["algo"] != "p3o":
        raise CheckpointError(f"init_from '{path}' is a {state['spec']['algo']} policy: warm starts are P3O's")
    ours = policy_spec(cfg.env, algo="p3o", actor_hidden_dims=cfg.actor_hidden_dims, estimator=cfg.estimator)
    theirs = state["spec"]
    # what the networks' inputs and outputs mean: the randomization and the estimator's learning settings may change
    fields = ("observation", "action", "motor", "control_dt", "skill_indicators", "actor_hidden_dims")
    changed = [f for f in fields if theirs[f] != ours[f]]
    estimator = EstimatorConfig.from_dict(theirs["estimator"]).to_dict()  # a schema-1 file's memory: "window"
    changed += [f for f in WARM_START_FIELDS if f.startswith("estimator.")
                and estimator[f.removeprefix("estimator.")] != ours["estimator"][f.removeprefix("estimator.")]]
    if changed:
        raise CheckpointError(f"init_from '{path}' is a policy for other networks or inputs than this run: "
                              f"{', '.join(changed[:4])} differ")
    model = {**{f"actor.{k}": v for k, v in state["actor"].items()},
             **{f"actor_obs_normalizer.{k}": v for k, v in state["normalizer"].items()},
             "log_std": state["noise_std"].log()}
    header = {"iteration": state["budget"]["iterations"], "budget": state["budget"], "critics": False}
    return {"p3o": {"model": model}, "estimator": {"estimator": state["estimator"]}}, header


def load_policy(path: str, num_envs: int = 1, device: str = "cpu", sampled: bool = False, seed: int = 0) -> Policy:
    """A `Policy` for `num_envs` robots from a policy file or a training checkpoint (P3O or PPO).
    sampled: actions drawn around the mean with the trained noise std, seeded by `seed`."""
    state = read_file(path, "policy", map_location=device)
    if isinstance(state, dict) and state.get("format") == SELECTOR_FORMAT:
        raise CheckpointError(f"'{path}' is a stage-2 skill selector, not a policy: give it as --selector")
    if isinstance(state, dict) and state.get("format") == POLICY_FORMAT:
        if state["schema"] not in READS_SCHEMAS:
            why = POLICY_CHANGES.get(state["schema"], "written by a newer mujica: update this one")
            raise CheckpointError(f"policy '{path}' is of schema {state['schema']}, this mujica reads "
                                  f"{', '.join(map(str, READS_SCHEMAS))}: {why}")
        parts = (state["spec"], state["actor"], state["normalizer"], state["estimator"], state["noise_std"])
        budget = state["budget"]
    else:
        header = checked_header(state, path)
        if header["algo"] == SELECTOR_ALGO:  # its config is a SelectorConfig: say what it is, not what it lacks
            drives = (state.get("spec") or {}).get("policy", {}).get("path")
            raise CheckpointError(f"'{path}' is a stage-2 (skill selector) checkpoint, not a policy: give it as "
                                  f"--selector" + (f", with the policy it drives, '{drives}', as --policy" if drives else ""))
        parts = _from_checkpoint(state, header)
        budget = header["budget"]
    policy = _build(*parts, num_envs=num_envs, device=device, sampled=sampled, seed=seed)
    policy.budget = budget
    return policy
