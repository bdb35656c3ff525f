"""Export a trained policy (a policy file or a P3O / PPO checkpoint) to one ONNX file for the robot.

The graph maps an observation window (B, H, 58), newest frame last, to the mean actions (B, 16) and
the estimator's raw output (B, E, its parts named in the metadata): exactly what
`mujica.learn.policy.Policy` computes, with the estimator (MLP + GRU), the actor's observation
normalizer and the actor MLP inside it; a policy trained without the skill indicator zeroes it in the
graph. A carried-memory estimator also takes the GRU state h_{t-1} (B, G) as the input "hidden" and
returns h_t as the output "next_hidden" (the metadata's inputs then name "hidden" and its width). The
window and h are kept by the caller (`mujica.deploy.onnx_policy.OnnxPolicy`), so the file holds no
state.
The policy's spec and budget travel in the model's metadata, under the key "mujica".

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
ONNX_SCHEMA = 2  # 2: the carried memory's hidden input and output (a schema-1 reader would not feed them)
# opset 17: the newest that onnxruntime builds for ARM (Jetson Orin, JetPack 5/6) all run
DEFAULT_OPSET = 17
PARITY_ATOL = 1e-5  # the export's own check, as the tests'
PARITY_STEPS = 8  # consecutive steps: a carried state's error would grow over them


class _ExportedPolicy(nn.Module):
    """window (B, H, O) [, hidden (B, G)] -> (actions (B, A), estimate (B, E) [, next hidden (B, G)]):
    what `Policy.__call__` does for the mean; the hidden state only when the estimator carries one."""

    def __init__(self, policy):
        from mujica.env.observations import INDICATOR_INDEX
        from mujica.learn.policy import observes_indicator

        super().__init__()
        self.actor, self.normalizer, self.estimator = policy.actor, policy.normalizer, policy.estimator
        carried = policy.estimator is not None and policy.estimator.cfg.memory == "carried"
        self.hidden_size = policy.estimator.cfg.gru_hidden if carried else None
        # trained with zeta held at 0: the graph zeroes it, so no deploy loop can feed it one
        self.mask = None
        if not observes_indicator(policy.spec):
            self.mask = torch.ones(policy.num_obs)
            self.mask[INDICATOR_INDEX] = 0.0

    def forward(self, window: torch.Tensor, hidden: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
        if self.mask is not None:
            window = window * self.mask
        newest = window[:, -1]
        if self.estimator is None:
            # ONNX has no use for an empty output: PPO gets a (B, 1) zero placeholder
            return self.actor(self.normalizer(newest)), torch.zeros_like(newest[:, :1])
        out, next_hidden = self.estimator(window, hidden)
        actor_obs = torch.cat([self.estimator.to_features(out), newest], 1)  # Policy's order: f_t, then o_t
        actions = self.actor(self.normalizer(actor_obs))
        return (actions, out) if self.hidden_size is None else (actions, out, next_hidden)


def _version() -> str:
    import mujica

    if getattr(mujica, "__version__", None):
        return mujica.__version__
    from importlib.metadata import version

    return version("mujica")


def _metadata(policy, history: int, num_estimate: int, hidden_size: int | None) -> dict[str, str]:
    """The "mujica" JSON document and the plain keys a deploy loop reads most."""
    spec, est = policy.spec, policy.estimator
    if est is not None:  # only the parts the estimator has (an ablated head is not there)
        estimate = {"size": num_estimate, "parts": [[n, s] for n, s in est.parts]}
    else:
        estimate = {"size": 1, "parts": None, "note": "no estimator: a zero placeholder (ONNX avoids empty outputs)"}
    doc = {
        "format": ONNX_FORMAT, "schema": ONNX_SCHEMA, "spec": spec, "budget": policy.budget,
        "mujica_version": _version(),
        "inputs": {"window": [history, spec["observation"]["size"]], "newest": "last"},
        "outputs": {"actions": [spec["action"]["size"]], "estimate": estimate},
    }
    if hidden_size is not None:  # carried memory: h_{t-1} in, h_t out, zeros at an episode's start
        doc["inputs"]["hidden"], doc["outputs"]["next_hidden"] = hidden_size, [hidden_size]
    action = spec["action"]
    plain = {"joint_order": action["joint_order"], "default_joint_pos": action["default_joint_pos"],
             "kp": action["kp"], "kd": action["kd"], "wheel_kd": action["wheel_kd"],
             "control_dt": spec["control_dt"], "skill_indicators": spec["skill_indicators"]}
    return {"mujica": json.dumps(doc), **{k: json.dumps(v) for k, v in plain.items()}}


def _check_parity(module: _ExportedPolicy, model_bytes: bytes, history: int, num_obs: int) -> None:
    """Run the exported graph on a sequence of random windows, each side carrying its own hidden
    state, and refuse a file that disagrees with torch at any step."""
    import onnxruntime as ort

    g = torch.Generator().manual_seed(0)
    session = ort.InferenceSession(model_bytes, providers=["CPUExecutionProvider"])
    carried = module.hidden_size is not None
    ours = theirs = torch.zeros(4, module.hidden_size) if carried else None
    for step in range(PARITY_STEPS):
        window = torch.randn(4, history, num_obs, generator=g) * 0.5
        with torch.no_grad():
            expected = module(window, ours)
        got = session.run(None, {"window": window.numpy(), **({"hidden": theirs.numpy()} if carried else {})})
        for name, a, b in zip(("actions", "estimate", "next_hidden"), got, expected):
            err = float(np.abs(a - b.numpy()).max())
            if not err <= PARITY_ATOL:  # `not <=` also catches NaN
                raise RuntimeError(f"the exported {name} differ from torch's by {err:.2e} (> {PARITY_ATOL}) "
                                   f"at step {step + 1}")
        if carried:
            ours, theirs = expected[2], torch.from_numpy(got[2])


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
    hidden_size = module.hidden_size
    carried = hidden_size is not None
    example = (torch.zeros(1, history, num_obs),) + ((torch.zeros(1, hidden_size),) if carried else ())
    inputs = ["window"] + (["hidden"] if carried else [])
    outputs = ["actions", "estimate"] + (["next_hidden"] if carried else [])
    buffer = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        # the tracer's notes (shape checks frozen as constants, the GRU's batch note, the exporter's
        # deprecation) do not apply to this fixed graph: the parity check below is the judge
        warnings.simplefilter("ignore")
        # the TorchScript exporter: no onnxscript needed, and the GRU becomes one ONNX GRU node
        torch.onnx.export(module, example, buffer, input_names=inputs, output_names=outputs,
                          dynamic_axes={name: {0: "batch"} for name in inputs + outputs},
                          opset_version=opset, do_constant_folding=True, dynamo=False)
    model = onnx.load_from_string(buffer.getvalue())
    onnx.helper.set_model_props(model, _metadata(policy, history, num_estimate, hidden_size))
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
    summary = {"out": out, "opset": opset, "history": history, "inputs": {"window": ["batch", history, num_obs]},
               "outputs": {"actions": ["batch", policy.spec["action"]["size"]], "estimate": ["batch", num_estimate]},
               "bytes": len(data)}
    if carried:
        summary["inputs"]["hidden"] = summary["outputs"]["next_hidden"] = ["batch", hidden_size]
    return summary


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
