"""Export a trained policy (a policy file or a P3O / PPO checkpoint) to one ONNX file for the robot.

The graph maps an observation window (B, H, 58), newest frame last, to the mean actions (B, 16) and
the estimator's raw output (B, E): exactly what `mujica.learn.policy.Policy` computes, with the
estimator (frame MLP + GRU), the actor's observation normalizer and the actor MLP inside it. The
window itself is kept by the caller (`mujica.deploy.onnx_policy.OnnxPolicy`), so the file holds no
state. The policy's spec and budget travel in the model's metadata, under the key "mujica".

    python -m mujica.deploy.export --policy runs/.../policy.pt --out go2w.onnx
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
import tempfile
import warnings

import numpy as np
import torch
from torch import nn

from mujica.config import ConfigError, check_output_file

ONNX_FORMAT = "mujica-onnx"
ONNX_SCHEMA = 1
# opset 17: the newest that onnxruntime builds for ARM (Jetson Orin, JetPack 5/6) all run
DEFAULT_OPSET = 17
ESTIMATE_PARTS = ("velocity", "collision_logits", "wheel_distance", "latent")
PARITY_ATOL = 1e-5  # the export's own check, as the tests'


class _ExportedPolicy(nn.Module):
    """window (B, H, O) -> (actions (B, A), estimate (B, E)); what `Policy.__call__` does for the mean."""

    def __init__(self, policy):
        super().__init__()
        self.actor, self.normalizer, self.estimator = policy.actor, policy.normalizer, policy.estimator

    def forward(self, window: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        newest = window[:, -1]
        if self.estimator is None:
            # ONNX has no use for an empty output: PPO gets a (B, 1) zero placeholder
            return self.actor(self.normalizer(newest)), torch.zeros_like(newest[:, :1])
        out = self.estimator(window)
        actor_obs = torch.cat([self.estimator.to_features(out), newest], 1)  # Policy's order: f_t, then o_t
        return self.actor(self.normalizer(actor_obs)), out


def _version() -> str:
    import mujica

    if getattr(mujica, "__version__", None):
        return mujica.__version__
    from importlib.metadata import version

    return version("mujica")


def _metadata(policy, history: int, num_estimate: int) -> dict[str, str]:
    """The "mujica" JSON document and the plain keys a deploy loop reads most."""
    spec, est = policy.spec, policy.estimator
    if est is not None:
        sizes = (3, est.num_segments, est.num_wheels, est.cfg.latent_dim)
        estimate = {"size": num_estimate, "parts": [[n, s] for n, s in zip(ESTIMATE_PARTS, sizes)]}
    else:
        estimate = {"size": 1, "parts": None, "note": "no estimator: a zero placeholder (ONNX avoids empty outputs)"}
    doc = {
        "format": ONNX_FORMAT, "schema": ONNX_SCHEMA, "spec": spec, "budget": policy.budget,
        "mujica_version": _version(),
        "inputs": {"window": [history, spec["observation"]["size"]], "newest": "last"},
        "outputs": {"actions": [spec["action"]["size"]], "estimate": estimate},
    }
    action = spec["action"]
    plain = {"joint_order": action["joint_order"], "default_joint_pos": action["default_joint_pos"],
             "kp": action["kp"], "kd": action["kd"], "wheel_kd": action["wheel_kd"],
             "control_dt": spec["control_dt"], "skill_indicators": spec["skill_indicators"]}
    return {"mujica": json.dumps(doc), **{k: json.dumps(v) for k, v in plain.items()}}


def _check_parity(module: nn.Module, model_bytes: bytes, history: int, num_obs: int) -> None:
    """Run the exported graph on random windows and refuse a file that disagrees with torch."""
    import onnxruntime as ort

    window = torch.randn(4, history, num_obs, generator=torch.Generator().manual_seed(0)) * 0.5
    with torch.no_grad():
        expected = [t.numpy() for t in module(window)]
    session = ort.InferenceSession(model_bytes, providers=["CPUExecutionProvider"])
    got = session.run(None, {"window": window.numpy()})
    for name, a, b in zip(("actions", "estimate"), got, expected):
        err = float(np.abs(a - b).max())
        if not err <= PARITY_ATOL:  # `not <=` also catches NaN
            raise RuntimeError(f"the exported {name} differ from torch's by {err:.2e} (> {PARITY_ATOL})")


def export_onnx(policy_path: str, out: str, opset: int = DEFAULT_OPSET) -> dict:
    """Write `out` (.onnx) from `policy_path`; returns {"out", "opset", "history", "inputs", "outputs", "bytes"}."""
    import onnx

    from mujica.learn.policy import load_policy

    check_output_file(out, "--out", (".onnx",))  # before loading anything
    policy = load_policy(policy_path)
    num_obs = policy.spec["observation"]["size"]
    history = policy.spec["observation"]["history"] if policy.estimator is not None else 1
    num_estimate = policy.estimator.num_features if policy.estimator is not None else 1
    module = _ExportedPolicy(policy).eval()
    example = torch.zeros(1, history, num_obs)
    buffer = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        # the tracer's notes (shape checks frozen as constants, the GRU's batch note, the exporter's
        # deprecation) do not apply to this fixed graph: the parity check below is the judge
        warnings.simplefilter("ignore")
        # the TorchScript exporter: no onnxscript needed, and the GRU becomes one ONNX GRU node
        torch.onnx.export(module, (example,), buffer, input_names=["window"], output_names=["actions", "estimate"],
                          dynamic_axes={"window": {0: "batch"}, "actions": {0: "batch"}, "estimate": {0: "batch"}},
                          opset_version=opset, do_constant_folding=True, dynamo=False)
    model = onnx.load_from_string(buffer.getvalue())
    onnx.helper.set_model_props(model, _metadata(policy, history, num_estimate))
    model.producer_name, model.producer_version = "mujica", _version()
    onnx.checker.check_model(model)
    data = model.SerializeToString()
    _check_parity(module, data, history, num_obs)

    folder = os.path.dirname(os.path.abspath(out))
    os.makedirs(folder, exist_ok=True)  # check_output_file accepted a folder that can be made
    fd, tmp = tempfile.mkstemp(prefix=".export-", suffix=".onnx.tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)  # mkstemp makes it owner-only; a policy file is meant to be copied around
        os.replace(tmp, out)  # atomic: a reader never sees half a file
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return {"out": out, "opset": opset, "history": history, "inputs": {"window": ["batch", history, num_obs]},
            "outputs": {"actions": ["batch", policy.spec["action"]["size"]], "estimate": ["batch", num_estimate]},
            "bytes": len(data)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mujica.deploy.export", description=__doc__.splitlines()[0])
    parser.add_argument("--policy", required=True, help="a policy file (policy.pt) or a training checkpoint")
    parser.add_argument("--out", required=True, help="the .onnx file to write")
    parser.add_argument("--opset", type=int, default=DEFAULT_OPSET)
    args = parser.parse_args(argv)
    try:
        print(json.dumps(export_onnx(args.policy, args.out, args.opset)))
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
