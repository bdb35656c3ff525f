"""Export a trained policy (a policy file or a P3O / PPO checkpoint) to one ONNX file for the robot.

The graph maps an observation window (B, H, 58), newest frame last, to the mean actions (B, 16) and
the estimator's raw output (B, E, its parts named in the metadata): exactly what
`mujica.learn.policy.Policy` computes, with the estimator (MLP + GRU), the actor's observation
normalizer and the actor MLP inside it; a policy trained without the skill indicator zeroes it in the
graph. A carried-memory estimator also takes the GRU state h_{t-1} (B, G) as the input "hidden" and
returns h_t as the output "next_hidden" (the metadata's inputs then name "hidden" and its width). The
window and h are kept by the caller (`mujica.deploy.onnx_policy.OnnxPolicy`), so the file holds no
state.
The policy's spec, budget and fingerprint (sha256 of its networks) travel in the model's metadata,
under the key "mujica".

The stage-2 skill selector is exported to a file of its own (`export_selector_onnx`, which says why):
its window of observations without zeta (B, H, 57), newest last, to its logits (B, 3) and the chosen
skill (B,), the fingerprint of the policy it was trained over in its metadata.

    python -m mujica.deploy.export --policy runs/.../policy.pt --out go2w.onnx
    python -m mujica.deploy.export --selector runs/.../selector.pt --out go2w-selector.onnx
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
        self.hidden_size = (policy.estimator.hidden_size or None) if carried else None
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
    from mujica.learn.policy import policy_fingerprint

    spec, est = policy.spec, policy.estimator
    if est is not None:  # only the parts the estimator has (an ablated head is not there)
        estimate = {"size": num_estimate, "parts": [[n, s] for n, s in est.parts]}
    else:
        estimate = {"size": 1, "parts": None, "note": "no estimator: a zero placeholder (ONNX avoids empty outputs)"}
    doc = {
        "format": ONNX_FORMAT, "schema": ONNX_SCHEMA, "spec": spec, "budget": policy.budget,
        "mujica_version": _version(), "fingerprint": policy_fingerprint(policy),  # a selector export names it so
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


def _to_onnx(module: nn.Module, example: tuple[torch.Tensor, ...], inputs: list[str], outputs: list[str],
             opset: int, metadata: dict[str, str]) -> bytes:
    """The module traced to a checked ONNX model with a dynamic batch axis and `metadata` as its props."""
    import onnx

    buffer = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        # the tracer's notes (shape checks frozen as constants, the GRU's batch note, the exporter's
        # deprecation) do not apply to these fixed graphs: the parity checks are the judge
        warnings.simplefilter("ignore")
        # the TorchScript exporter: no onnxscript needed, and the GRU becomes one ONNX GRU node
        torch.onnx.export(module, example, buffer, input_names=inputs, output_names=outputs,
                          dynamic_axes={name: {0: "batch"} for name in inputs + outputs},
                          opset_version=opset, do_constant_folding=True, dynamo=False)
    model = onnx.load_from_string(buffer.getvalue())
    onnx.helper.set_model_props(model, metadata)
    model.producer_name, model.producer_version = "mujica", _version()
    onnx.checker.check_model(model)
    return model.SerializeToString()


def _write(out: str, data: bytes) -> None:
    """Write `data` to `out` atomically: a reader never sees half a file."""
    folder = os.path.dirname(os.path.abspath(out))
    os.makedirs(folder, exist_ok=True)  # check_output_file accepted a folder that can be made
    fd, tmp = tempfile.mkstemp(prefix=".export-", suffix=".onnx.tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)  # mkstemp makes it owner-only; a policy file is meant to be copied around
        os.replace(tmp, out)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def export_onnx(policy_path: str, out: str, opset: int = DEFAULT_OPSET) -> dict:
    """Write `out` (.onnx) from `policy_path`; returns {"out", "opset", "history", "inputs", "outputs", "bytes"}."""
    from mujica.learn.policy import load_policy

    check_output_file(out, "--out", (".onnx",))  # before loading anything
    policy = load_policy(policy_path)
    num_obs = policy.spec["observation"]["size"]
    history = policy.spec["observation"]["history"] if policy.estimator is not None else 1
    num_estimate = policy.estimator.num_outputs if policy.estimator is not None else 1
    module = _ExportedPolicy(policy).eval()
    hidden_size = module.hidden_size
    carried = hidden_size is not None
    example = (torch.zeros(1, history, num_obs),) + ((torch.zeros(1, hidden_size),) if carried else ())
    inputs = ["window"] + (["hidden"] if carried else [])
    outputs = ["actions", "estimate"] + (["next_hidden"] if carried else [])
    data = _to_onnx(module, example, inputs, outputs, opset, _metadata(policy, history, num_estimate, hidden_size))
    _check_parity(module, data, history, num_obs)

    _write(out, data)
    summary = {"out": out, "opset": opset, "history": history, "inputs": {"window": ["batch", history, num_obs]},
               "outputs": {"actions": ["batch", policy.spec["action"]["size"]], "estimate": ["batch", num_estimate]},
               "bytes": len(data)}
    if carried:
        summary["inputs"]["hidden"] = summary["outputs"]["next_hidden"] = ["batch", hidden_size]
    return summary


# --- the stage-2 selector -----------------------------------------------------------------------------
class _ExportedSelector(nn.Module):
    """window (B, H, 57) -> (logits (B, 3), chosen skill (B,) int64): what `Selector.__call__` does
    for its likeliest skill."""

    def __init__(self, selector):
        super().__init__()
        self.mlp, self.normalizer = selector.mlp, selector.normalizer

    def forward(self, window: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        logits = self.mlp(self.normalizer(window.flatten(1)))
        return logits, logits.argmax(-1)


def _selector_metadata(selector) -> dict[str, str]:
    """The "mujica" JSON document of a selector export: what it reads, what it chooses among, and the
    stage-1 policy it drives (by the fingerprint its policy export records too)."""
    from mujica.deploy.onnx_selector import SELECTOR_ONNX_FORMAT, SELECTOR_ONNX_SCHEMA
    from mujica.env.observations import NUM_POLICY_OBS, SELECTOR_OBS

    spec = selector.spec
    doc = {"format": SELECTOR_ONNX_FORMAT, "schema": SELECTOR_ONNX_SCHEMA, "spec": spec, "budget": selector.budget,
           "mujica_version": _version(), "skills": list(spec["skills"]),
           "skill_indicators": spec["skill_indicators"], "history": spec["history"],
           "observation": {"size": NUM_POLICY_OBS, "reads": f"its first {SELECTOR_OBS} values: all but zeta"},
           "inputs": {"window": [spec["history"], SELECTOR_OBS], "newest": "last"},
           "outputs": {"logits": [len(spec["skills"])], "skill": "index into skills (int64)"},
           "policy": spec["policy"]}
    return {"mujica": json.dumps(doc)}


def _check_selector_parity(module: _ExportedSelector, model_bytes: bytes, history: int) -> None:
    """Run the exported graph on random windows spread as the training's inputs were (the
    normalizer's statistics) and refuse a file whose logits or choices disagree with torch's."""
    import onnxruntime as ort

    from mujica.env.observations import SELECTOR_OBS

    g = torch.Generator().manual_seed(0)
    session = ort.InferenceSession(model_bytes, providers=["CPUExecutionProvider"])
    mean = module.normalizer.mean.reshape(history, SELECTOR_OBS)
    std = module.normalizer.std.reshape(history, SELECTOR_OBS)
    window = mean + std * torch.randn(64, history, SELECTOR_OBS, generator=g)
    with torch.no_grad():
        expected, chosen = module(window)
    logits, skill = session.run(None, {"window": window.numpy()})
    err = float(np.abs(logits - expected.numpy()).max())
    if not err <= PARITY_ATOL:  # `not <=` also catches NaN
        raise RuntimeError(f"the exported selector's logits differ from torch's by {err:.2e} (> {PARITY_ATOL})")
    top2 = expected.topk(2, -1).values
    decided = (top2[:, 0] - top2[:, 1] > PARITY_ATOL).numpy()  # a tie within the tolerance may go either way
    if skill.dtype != np.int64 or (skill[decided] != chosen.numpy()[decided]).any():
        raise RuntimeError("the exported selector chooses other skills than torch's")


def export_selector_onnx(selector_path: str, out: str, opset: int = DEFAULT_OPSET) -> dict:
    """Write `out` (.onnx), the stage-2 selector of `selector_path` (a selector.pt or a stage-2
    checkpoint); returns {"out", "opset", "history", "inputs", "outputs", "policy_fingerprint", "bytes"}.

    Two files, not one graph with the policy: the policy's export stays the graph it is (its parity
    check, the shipped files and a deploy without a selector unchanged), a selector retrained over the
    same frozen policy is exported alone, and the deploy loop chains the two in one line. The pairing
    one graph would give for free is checked instead at load: both files record the fingerprint of
    the policy's networks (`OnnxSelector.check_pairing`)."""
    from mujica.env.observations import SELECTOR_OBS
    from mujica.learn.selector import load_selector

    check_output_file(out, "--out", (".onnx",))  # before loading anything
    selector = load_selector(selector_path)
    history, num_skills = selector.spec["history"], len(selector.spec["skills"])
    module = _ExportedSelector(selector).eval()
    data = _to_onnx(module, (torch.zeros(1, history, SELECTOR_OBS),), ["window"], ["logits", "skill"], opset,
                    _selector_metadata(selector))
    _check_selector_parity(module, data, history)
    _write(out, data)
    return {"out": out, "opset": opset, "history": history, "inputs": {"window": ["batch", history, SELECTOR_OBS]},
            "outputs": {"logits": ["batch", num_skills], "skill": ["batch"]},
            "policy_fingerprint": selector.spec["policy"]["fingerprint"], "bytes": len(data)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mujica.deploy.export", description=__doc__.splitlines()[0])
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--policy", help="a policy file (policy.pt) or a training checkpoint")
    what.add_argument("--selector", help="a stage-2 selector file (selector.pt) or a stage-2 checkpoint")
    parser.add_argument("--out", required=True, help="the .onnx file to write")
    parser.add_argument("--opset", type=int, default=DEFAULT_OPSET)
    args = parser.parse_args(argv)
    try:
        if args.selector:
            print(json.dumps(export_selector_onnx(args.selector, args.out, args.opset)))
        else:
            print(json.dumps(export_onnx(args.policy, args.out, args.opset)))
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
