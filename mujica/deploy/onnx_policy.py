"""Run an exported policy (`mujica.deploy.export`) with onnxruntime, on the robot's computer.

`OnnxPolicy` keeps one robot's observation window the way `mujica.learn.policy.Policy` does
(newest last; an episode's first observation fills the whole window), and for a carried-memory
estimator its GRU state (zeros at an episode's start), and returns the mean actions.
This module imports neither torch nor any mujica module that does: the robot may not have torch,
so every layout fact (the indicator's index, the estimate's parts) comes from the file's metadata.
"""

from __future__ import annotations

import json
import os

import numpy as np
import onnxruntime as ort

from mujica.config import ConfigError
from mujica.deploy.metadata import check_policy_metadata

ONNX_FORMAT = "mujica-onnx"
ONNX_SCHEMA = 2
READS_SCHEMAS = (1, 2)  # schema 1 exports have no hidden state (window memory): they run as they did


class OnnxPolicyError(ConfigError):
    """The file is missing, not an ONNX model, not a mujica export, of another schema, or its metadata
    states other physical facts than the robot's (mujica/deploy/metadata.py)."""


def _indicator_index(spec: dict) -> int:
    """Where zeta sits in the observation: the sizes of the terms before it."""
    index = 0
    for name, size in spec["observation"]["terms"]:
        if name == "skill_indicator":
            return index
        index += size
    raise OnnxPolicyError("the policy's observation has no skill_indicator term")


def open_export(path: str, what: str, fmt: str, schemas: tuple[int, ...], error: type[ConfigError],
                threads: int = 1) -> tuple[ort.InferenceSession, dict]:
    """An onnxruntime session of a mujica export of `what` ("policy", "selector") and its "mujica"
    metadata; `error` with one line for a missing file, a file that is no ONNX model, no mujica export
    of format `fmt`, or of a schema not in `schemas`."""
    if not os.path.isfile(path):
        raise error(f"no ONNX {what} file '{path}'")
    options = ort.SessionOptions()
    options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
    try:
        session = ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])
    except Exception as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise error(f"'{path}' is not an ONNX model ({first})") from None
    props = session.get_modelmeta().custom_metadata_map
    try:
        meta = json.loads(props["mujica"])
        ours = meta.get("format") == fmt
    except (KeyError, ValueError, AttributeError):
        ours = False
    if not ours:
        raise error(f"'{path}' is not a mujica {what} export (no 'mujica' metadata of format '{fmt}')")
    if meta.get("schema") not in schemas:
        raise error(f"'{path}' is a mujica {what} export of schema {meta.get('schema')}, this mujica reads "
                    f"{', '.join(map(str, schemas))}: export the {what} again with this version")
    return session, meta


class OnnxPolicy:
    """One robot's policy: observation (58,) -> mean actions (16,), with its observation window and,
    where the export has a "hidden" input, the estimator's GRU state `hidden` (1, G).

    `last_estimate` holds the estimator's parts as the metadata names them (ours velocity,
    collision_logits, wheel_distance, latent; DreamWaQ's velocity, latent, latent_log_var) after each
    call, or None for a policy without an estimator (PPO)."""

    def __init__(self, path: str, threads: int = 1):
        self.path = path
        self.session, meta = open_export(path, "policy", ONNX_FORMAT, READS_SCHEMAS, OnnxPolicyError, threads)
        # the numbers the loop and the safety layer will use, checked against the robot's before anything moves
        check_policy_metadata(meta, self.session.get_modelmeta().custom_metadata_map, path, OnnxPolicyError)
        self.metadata = meta
        self.spec: dict = meta["spec"]
        self.budget: dict = meta["budget"]
        # sha256 of the networks, what a selector export names its policy by; None: exported before it was recorded
        self.fingerprint: str | None = meta.get("fingerprint")
        self.history, self.num_obs = meta["inputs"]["window"]
        self.num_actions = meta["outputs"]["actions"][0]
        parts = meta["outputs"]["estimate"]["parts"]
        self._parts = [(name, int(size)) for name, size in parts] if parts else None
        self.indicator_index = _indicator_index(self.spec)
        self.hidden_size: int | None = meta["inputs"].get("hidden")  # None: the window is all the memory
        self.window = np.zeros((self.history, self.num_obs), dtype=np.float32)
        self.hidden = np.zeros((1, self.hidden_size or 0), dtype=np.float32)
        self._fresh = True
        self.last_estimate: dict[str, np.ndarray] | None = None

    def reset(self) -> None:
        """The next observation starts a new episode: it fills the whole window, the GRU state restarts
        from zero."""
        self._fresh = True

    def split(self, estimate: np.ndarray) -> dict[str, np.ndarray] | None:
        """The estimator's raw output (..., E) as its named parts; None without an estimator."""
        if self._parts is None:
            return None
        bounds = np.cumsum([size for _, size in self._parts])[:-1]
        return dict(zip((name for name, _ in self._parts), np.split(estimate, bounds, axis=-1)))

    def run_window(self, window: np.ndarray, hidden: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
        """Windows (B, H, 58), newest last, and for a carried memory h_{t-1} (B, G) (None: zeros, an
        episode's start) -> (actions (B, 16), estimate (B, E), h_t (B, G) or None); no state is touched."""
        window = np.ascontiguousarray(window, dtype=np.float32)
        if window.ndim != 3 or window.shape[1:] != (self.history, self.num_obs):
            raise ValueError(f"windows must be (B, {self.history}, {self.num_obs}), got {window.shape}")
        if self.hidden_size is None:
            return (*self.session.run(None, {"window": window}), None)
        if hidden is None:
            hidden = np.zeros((len(window), self.hidden_size), dtype=np.float32)
        return tuple(self.session.run(None, {"window": window, "hidden": np.ascontiguousarray(hidden, np.float32)}))

    def __call__(self, obs: np.ndarray, skill_indicator: float | None = None) -> np.ndarray:
        """Push `obs` (58,) (its zeta replaced by `skill_indicator` when given), return the actions (16,)."""
        obs = np.array(obs, dtype=np.float32).reshape(-1)  # a copy: the caller's array stays as it was
        if obs.shape != (self.num_obs,):
            raise ValueError(f"an observation must be ({self.num_obs},), got {obs.shape}")
        if skill_indicator is not None:
            obs[self.indicator_index] = skill_indicator
        if self._fresh:
            self.window[:] = obs
            self.hidden[:] = 0.0
            self._fresh = False
        else:
            self.window[:-1] = self.window[1:]  # numpy copies overlapping slices safely
            self.window[-1] = obs
        actions, estimate, hidden = self.run_window(self.window[None], self.hidden)
        if hidden is not None:
            self.hidden = hidden
        self.last_estimate = self.split(estimate[0])
        return actions[0]
