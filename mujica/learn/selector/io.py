"""The selector's files: the selector file (`save_selector` / `load_selector`, which also reads a
stage-2 checkpoint), what it carries (`selector_spec`), the warm start's checkpoint
(`read_selector_start`) and the pairing with its stage-1 policy (`check_pairing`)."""

from __future__ import annotations

import os

from rsl_rl.modules import MLP, EmpiricalNormalization

from mujica.config import ConfigError
from mujica.env.observations import SELECTOR_OBS
from mujica.skills import SKILLS
from mujica.learn import checkpoint
from mujica.learn.checkpoint import SELECTOR_ALGO, SELECTOR_FORMAT, CheckpointError, atomic_save
from mujica.learn.policy import POLICY_FORMAT, Policy, load_policy, policy_fingerprint, resolve_policy
from mujica.learn.selector.config import SelectorConfig
from mujica.learn.selector.model import NUM_SKILLS, Selector

SELECTOR_SCHEMA = 1


def read_selector_start(path: str, cfg: SelectorConfig) -> tuple[dict, dict]:
    """(state, header) of the stage-2 checkpoint a fresh run with `cfg` starts from (init_from), read
    and checked before any environment is built: a selector's, over the same stage-1 policy, with
    the same networks and inputs. CheckpointError in one line otherwise."""
    if not os.path.isfile(path):
        raise CheckpointError(f"init_from '{path}': no such stage-2 checkpoint")
    state, header = checkpoint.load_checkpoint(path)
    if header["algo"] != SELECTOR_ALGO:
        raise CheckpointError(f"init_from '{path}' is a stage-1 ({header['algo']}) checkpoint, not a selector's")
    theirs = SelectorConfig.from_dict(header["config"])
    changed = [f for f in ("history", "actor_hidden_dims", "critic_hidden_dims")
               if getattr(theirs, f) != getattr(cfg, f)]
    if changed:
        raise CheckpointError(f"init_from '{path}' has other networks or inputs than this run: "
                              f"{', '.join(f'{f}={getattr(theirs, f)!r} -> {getattr(cfg, f)!r}' for f in changed)}")
    policy_path = resolve_policy(cfg.policy)
    if state["spec"]["policy"]["fingerprint"] != policy_fingerprint(load_policy(policy_path)):
        raise CheckpointError(f"init_from '{path}' was trained over another stage-1 policy "
                              f"('{state['spec']['policy']['path']}') than '{policy_path}'")
    return state, header


def selector_spec(cfg: SelectorConfig, policy_path: str, policy: Policy) -> dict:
    """What a selector file carries: its input and output, and the stage-1 policy it drives."""
    return {"skills": list(SKILLS), "skill_indicators": dict(policy.spec["skill_indicators"]),
            "history": cfg.history, "decision_steps": cfg.decision_steps, "input": f"the last {cfg.history} policy observations without zeta "
                                             f"({SELECTOR_OBS} values each), newest last, flattened",
            "actor_hidden_dims": list(cfg.actor_hidden_dims),
            "policy": {"path": policy_path, "fingerprint": policy_fingerprint(policy), "budget": policy.budget}}


# --- the selector file ------------------------------------------------------------------------------
def save_selector(path: str, selector: Selector) -> None:
    """The selector on its own: its network, normalizer, specification and budget."""
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ConfigError(f"cannot write the selector '{path}': no folder '{folder}'")
    atomic_save({"format": SELECTOR_FORMAT, "schema": SELECTOR_SCHEMA, "spec": selector.spec,
                 "budget": selector.budget, "mlp": selector.mlp.state_dict(),
                 "normalizer": selector.normalizer.state_dict()}, path)


def load_selector(path: str, num_envs: int = 1, device: str = "cpu", sampled: bool = False, seed: int = 0) -> Selector:
    """A `Selector` for `num_envs` robots from a selector file or a stage-2 training checkpoint."""
    state = checkpoint.read_file(path, "selector", map_location=device)
    if isinstance(state, dict) and state.get("format") == SELECTOR_FORMAT:
        if state["schema"] != SELECTOR_SCHEMA:
            raise CheckpointError(f"selector '{path}' is of schema {state['schema']}, this mujica reads "
                                  f"{SELECTOR_SCHEMA}: written by a newer mujica")
        spec, mlp_state, norm_state, budget = state["spec"], state["mlp"], state["normalizer"], state["budget"]
    elif isinstance(state, dict) and state.get("format") == POLICY_FORMAT:
        raise CheckpointError(f"'{path}' is a stage-1 policy file, not a skill selector: give it as --policy "
                              f"(a selector is a stage-2 run's selector.pt, from mujica train-selector)")
    else:
        header = checkpoint.checked_header(state, path)
        if header["algo"] != SELECTOR_ALGO:
            raise CheckpointError(f"'{path}' is a stage-1 ({header['algo']}) checkpoint, not a selector's: give it "
                                  f"as --policy (a selector is a stage-2 run's selector.pt)")
        spec, budget = state["spec"], header["budget"]
        actor = state["ppo"]["actor_state_dict"]
        mlp_state = {k.removeprefix("mlp."): v for k, v in actor.items() if k.startswith("mlp.")}
        norm_state = {k.removeprefix("obs_normalizer."): v for k, v in actor.items() if k.startswith("obs_normalizer.")}
    num_in = spec["history"] * SELECTOR_OBS
    mlp = MLP(num_in, NUM_SKILLS, tuple(spec["actor_hidden_dims"]), "elu")
    mlp.load_state_dict(mlp_state)
    normalizer = EmpiricalNormalization(num_in)
    normalizer.load_state_dict(norm_state)
    mlp.to(device).eval(), normalizer.to(device).eval()
    selector = Selector(mlp, normalizer, spec, num_envs, device, sampled=sampled, seed=seed)
    selector.budget = budget
    return selector


def check_pairing(selector: Selector, policy: Policy, policy_path: str) -> None:
    """Refuse a stage-1 policy other than the one the selector was trained over (by its networks:
    the policy file, the checkpoint it came from and its ONNX export all pass)."""
    trained = selector.spec["policy"]
    if policy_fingerprint(policy) != trained["fingerprint"]:
        raise ConfigError(f"the selector was trained over the stage-1 policy '{trained['path']}' "
                          f"(fingerprint {trained['fingerprint'][:12]}), not '{policy_path}'")
