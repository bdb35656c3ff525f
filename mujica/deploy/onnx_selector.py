"""Run an exported stage-2 skill selector (`mujica export --selector`) with onnxruntime, beside the
exported stage-1 policy (`OnnxPolicy`), on the robot's computer.

`OnnxSelector` keeps one robot's window of the last H policy observations without zeta exactly as the
torch `Selector` does (`mujica.learn.selector.SkillObservations`): newest last, an episode's first
observation filling the whole window. `__call__(obs)` gives the chosen skill's index into `skills`,
`indicator(skill)` the zeta the policy is to observe with it.
A selector drives only the stage-1 policy it was trained over: both exports record the sha256 of that
policy's networks, and `check_pairing` compares them, so the pairing is checked without torch.
Like onnx_policy.py this module imports neither torch nor any mujica module that does.
"""

from __future__ import annotations

import numpy as np

from mujica.deploy.onnx_policy import OnnxPolicyError, open_export

SELECTOR_ONNX_FORMAT = "mujica-selector-onnx"
SELECTOR_ONNX_SCHEMA = 1


class OnnxSelectorError(OnnxPolicyError):
    """The selector file is missing, not a mujica selector export, or paired with another policy."""


class OnnxSelector:
    """One robot's skill selector: policy observation (58,) -> the chosen skill's index (the likeliest
    under the exported logits, chosen every `decision_steps` steps from the episode start and held in
    between); `last_logits` (3,) after each call."""

    def __init__(self, path: str, threads: int = 1):
        self.path = path
        self.session, meta = open_export(path, "selector", SELECTOR_ONNX_FORMAT, (SELECTOR_ONNX_SCHEMA,),
                                         OnnxSelectorError, threads)
        self.metadata = meta
        self.skills: tuple[str, ...] = tuple(meta["skills"])
        self.indicators = np.array([meta["skill_indicators"][s] for s in self.skills], dtype=np.float32)
        self.history, self.num_inputs = meta["inputs"]["window"]
        self.num_obs = meta["observation"]["size"]
        self.policy: dict = meta["policy"]  # the stage-1 policy it was trained over: path, fingerprint, budget
        self.window = np.zeros((self.history, self.num_inputs), dtype=np.float32)
        self.decision_steps = int(meta.get("spec", {}).get("decision_steps", 1))  # as the torch Selector holds it
        self._age, self._choice = 0, 0  # steps since the episode began, the choice held
        self._fresh = True
        self.last_logits: np.ndarray | None = None

    def check_pairing(self, policy) -> None:
        """Refuse an `OnnxPolicy` exported from another stage-1 policy than the one this selector was
        trained over (or from one exported before exports recorded their fingerprint)."""
        trained = self.policy["fingerprint"]
        if policy.fingerprint is None:
            raise OnnxSelectorError(f"the policy export '{policy.path}' records no fingerprint (exported by an older "
                                    f"mujica): export it again to run it with the selector '{self.path}'")
        if policy.fingerprint != trained:
            raise OnnxSelectorError(f"the selector '{self.path}' was trained over the stage-1 policy "
                                    f"'{self.policy['path']}' (fingerprint {trained[:12]}), not '{policy.path}' "
                                    f"(fingerprint {policy.fingerprint[:12]})")

    def reset(self) -> None:
        """The next observation starts a new episode: it fills the whole window, and a choice is made on it."""
        self._fresh = True
        self._age = 0

    def run_window(self, window: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Windows (B, H, 57), newest last -> (logits (B, 3), chosen skill (B,) int64); no state is touched."""
        window = np.ascontiguousarray(window, dtype=np.float32)
        if window.ndim != 3 or window.shape[1:] != (self.history, self.num_inputs):
            raise ValueError(f"windows must be (B, {self.history}, {self.num_inputs}), got {window.shape}")
        logits, skill = self.session.run(None, {"window": window})
        return logits, skill

    def __call__(self, obs: np.ndarray) -> int:
        """Push the policy observation `obs` (58,) without its zeta, return the chosen skill's index."""
        obs = np.asarray(obs, dtype=np.float32).reshape(-1)
        if obs.shape != (self.num_obs,):
            raise ValueError(f"an observation must be ({self.num_obs},), got {obs.shape}")
        frame = obs[:self.num_inputs]  # all but zeta, its last value: the selector never reads its own output
        if self._fresh:
            self.window[:] = frame
            self._fresh = False
        else:
            self.window[:-1] = self.window[1:]
            self.window[-1] = frame
        logits, skill = self.run_window(self.window[None])
        self.last_logits = logits[0]
        if self._age % self.decision_steps == 0:  # a choice is held decision_steps steps from the episode start
            self._choice = int(skill[0])
        self._age += 1
        return self._choice

    def indicator(self, skill: int) -> float:
        """The zeta of skill index `skill`."""
        return float(self.indicators[skill])
