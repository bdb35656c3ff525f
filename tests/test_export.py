"""ONNX export of trained policies: parity with the torch `Policy` on sequences of observations of the
environment (both algorithms; the carried estimator state step to step), `OnnxPolicy`'s own window and
hidden state, the shipped schema-1 window export, the metadata round trip, refusals, and a runtime
module that never imports torch."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import onnx
import pytest
import torch

from conftest import record_episodes
from mujica.config import ConfigError
from mujica.deploy.export import export_onnx, main
from mujica.deploy.onnx_policy import OnnxPolicy, OnnxPolicyError
from mujica.learn.policy import load_policy

ATOL = 1e-5
STEPS = 25
SHIPPED = os.path.join(os.path.dirname(__file__), "..", "policies", "flat_move_p3o")


@pytest.fixture(scope="module")
def exported(tiny_runs, tmp_path_factory):
    """{algo: (policy file, onnx file, export summary)}: P3O from its policy file, PPO from its checkpoint."""
    folder = tmp_path_factory.mktemp("onnx")
    out = {}
    for algo, runner in tiny_runs.items():
        source = os.path.join(runner.log_dir, "policy.pt") if algo == "p3o" else runner.last_checkpoint
        path = str(folder / f"{algo}.onnx")
        out[algo] = (source, path, export_onnx(source, path))
    return out


@pytest.fixture(scope="module")
def recording():
    return record_episodes(STEPS)


@pytest.mark.parametrize("algo", ["p3o", "ppo"])
def test_onnx_matches_the_torch_policy_on_recorded_windows(exported, recording, algo):
    source, path, summary = exported[algo]
    policy, runtime = load_policy(source, num_envs=8), OnnxPolicy(path)
    assert runtime.history == summary["history"] == (6 if algo == "p3o" else 1)
    worst = 0.0
    for obs, fresh in recording:
        policy.reset(fresh)
        expected = policy(obs).numpy()
        if algo == "p3o":  # the torch policy's window and h_{t-1}: the graph must give its h_t
            actions, estimate, hidden = runtime.run_window(policy.window.numpy(), policy.hidden_in.numpy())
            np.testing.assert_allclose(hidden, policy.hidden.numpy(), atol=ATOL)
            parts = runtime.split(estimate)
            for name, value in policy.last_estimate.items():
                np.testing.assert_allclose(parts[name], value.numpy(), atol=ATOL)
        else:  # PPO keeps no window, nor a hidden state
            actions, estimate, hidden = runtime.run_window(obs[:, None].numpy())
            assert estimate.shape == (8, 1) and not estimate.any() and hidden is None
        worst = max(worst, float(np.abs(actions - expected).max()))
    assert worst <= ATOL, worst


@pytest.mark.parametrize("algo", ["p3o", "ppo"])
def test_onnx_policy_keeps_the_window_as_the_torch_policy_does(exported, recording, algo):
    source, path, _ = exported[algo]
    policy, runtime = load_policy(source, num_envs=1), OnnxPolicy(path)
    for step, (obs, _) in enumerate(recording[:10]):
        if step == 6:  # a new episode mid-way: both windows refill
            policy.reset(), runtime.reset()
        zeta = 1.0 if step >= 3 else None  # the indicator override, from step 3 on
        expected = policy(obs[:1], skill_indicator=zeta)[0].numpy()
        got = runtime(obs[0].numpy(), skill_indicator=zeta)
        assert got.shape == (16,)
        np.testing.assert_allclose(got, expected, atol=ATOL)
        if algo == "p3o":
            np.testing.assert_allclose(runtime.window, policy.window[0].numpy(), atol=0)
            np.testing.assert_allclose(runtime.hidden, policy.hidden.numpy(), atol=ATOL)  # carried, reset at 6
            for name, value in policy.last_estimate.items():
                np.testing.assert_allclose(runtime.last_estimate[name], value[0].numpy(), atol=ATOL)
        else:
            assert runtime.last_estimate is None


def test_metadata_round_trips_the_spec_and_the_budget(exported):
    source, path, summary = exported["p3o"]
    policy = load_policy(source)
    runtime = OnnxPolicy(path)
    as_json = json.loads(json.dumps(policy.spec))  # tuples travel as lists
    assert runtime.spec == as_json and runtime.budget == json.loads(json.dumps(policy.budget))
    props = {p.key: p.value for p in onnx.load(path).metadata_props}
    assert json.loads(props["joint_order"]) == policy.spec["action"]["joint_order"]
    assert json.loads(props["control_dt"]) == pytest.approx(0.02)
    assert json.loads(props["skill_indicators"]) == {"move": 0.0, "climb": 1.0, "recover": -1.0}
    meta = json.loads(props["mujica"])
    assert meta["inputs"] == {"window": [6, 58], "newest": "last", "hidden": 64} and meta["mujica_version"]
    assert meta["outputs"]["next_hidden"] == [64] and meta["spec"]["estimator"]["memory"] == "carried"
    assert summary["inputs"]["hidden"] == summary["outputs"]["next_hidden"] == ["batch", 64]
    assert [n for n, _ in meta["outputs"]["estimate"]["parts"]] == ["velocity", "collision_logits",
                                                                     "wheel_distance", "latent"]
    assert summary["bytes"] == os.path.getsize(path) and summary["opset"] == 17
    assert OnnxPolicy(exported["ppo"][1]).metadata["outputs"]["estimate"]["parts"] is None
    # the GRU is one ONNX node, not a loop
    assert "GRU" in {node.op_type for node in onnx.load(path).graph.node}


def test_the_shipped_window_export_still_runs_as_its_policy_file_does(recording):
    """policies/flat_move_p3o.onnx (schema 1) and the .pt it was exported from (policy schema 1), both
    written before the carried memory: the window estimator on both sides, the same actions."""
    runtime, policy = OnnxPolicy(SHIPPED + ".onnx"), load_policy(SHIPPED + ".pt", num_envs=1)
    assert runtime.metadata["schema"] == 1 and runtime.hidden_size is None
    assert [i.name for i in runtime.session.get_inputs()] == ["window"]
    for step, (obs, _) in enumerate(recording):
        if step == 12:
            policy.reset(), runtime.reset()
        np.testing.assert_allclose(runtime(obs[0].numpy()), policy(obs[:1])[0].numpy(), atol=ATOL)


def test_a_window_memory_export_is_the_graph_it_was(recording, tmp_path):
    """The shipped policy file exported again: no hidden state, the shipped export's outputs."""
    summary = export_onnx(SHIPPED + ".pt", str(tmp_path / "again.onnx"))
    again, shipped = OnnxPolicy(str(tmp_path / "again.onnx")), OnnxPolicy(SHIPPED + ".onnx")
    assert again.hidden_size is None and "hidden" not in summary["inputs"] and again.metadata["schema"] == 2
    assert [i.name for i in again.session.get_inputs()] == ["window"]
    assert again.metadata["inputs"] == shipped.metadata["inputs"]
    assert again.metadata["outputs"] == shipped.metadata["outputs"]
    for obs, _ in recording:
        np.testing.assert_allclose(again(obs[0].numpy()), shipped(obs[0].numpy()), atol=ATOL)


def test_bad_outputs_are_refused_before_loading(tmp_path):
    missing = str(tmp_path / "no-such-policy.pt")  # never read: the output is checked first
    with pytest.raises(ConfigError, match="must end in .onnx"):
        export_onnx(missing, str(tmp_path / "policy.pt"))
    (tmp_path / "a-file").write_text("")
    with pytest.raises(ConfigError, match="is a file, not a folder"):
        export_onnx(missing, str(tmp_path / "a-file" / "policy.onnx"))
    (tmp_path / "taken.onnx").mkdir()
    with pytest.raises(ConfigError, match="is a folder, not a file"):
        export_onnx(missing, str(tmp_path / "taken.onnx"))
    assert sorted(os.listdir(tmp_path)) == ["a-file", "taken.onnx"]
    assert main(["--policy", missing, "--out", str(tmp_path / "policy.pt")]) == 2  # the CLI: one line, no trace


def test_a_file_that_is_not_a_policy_is_not_exported(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a policy")
    with pytest.raises(ConfigError, match="cannot be read"):
        export_onnx(str(junk), str(tmp_path / "out.onnx"))
    assert not (tmp_path / "out.onnx").exists()


def test_files_that_are_not_our_exports_are_refused(tmp_path):
    with pytest.raises(OnnxPolicyError, match="no ONNX policy file"):
        OnnxPolicy(str(tmp_path / "missing.onnx"))
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(OnnxPolicyError, match="is not an ONNX model"):
        OnnxPolicy(str(junk))
    # a valid ONNX model that is not ours
    x = onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1])
    y = onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1])
    graph = onnx.helper.make_graph([onnx.helper.make_node("Identity", ["x"], ["y"])], "g", [x], [y])
    foreign = tmp_path / "foreign.onnx"
    onnx.save(onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", 17)]), str(foreign))
    with pytest.raises(OnnxPolicyError, match="not a mujica policy export"):
        OnnxPolicy(str(foreign))


def test_another_schema_is_refused(exported, tmp_path):
    model = onnx.load(exported["ppo"][1])
    props = {p.key: p.value for p in model.metadata_props}
    meta = json.loads(props["mujica"])
    meta["schema"] = 99
    props["mujica"] = json.dumps(meta)
    onnx.helper.set_model_props(model, props)
    path = str(tmp_path / "future.onnx")
    onnx.save(model, path)
    with pytest.raises(OnnxPolicyError, match="schema 99"):
        OnnxPolicy(path)


def test_the_runtime_never_imports_torch(exported):
    code = (
        "import sys, numpy as np\n"
        "from mujica.deploy.onnx_policy import OnnxPolicy\n"
        f"policy = OnnxPolicy({exported['p3o'][1]!r})\n"
        "actions = policy(np.zeros(58, dtype=np.float32), skill_indicator=1.0)\n"
        "assert actions.shape == (16,) and np.isfinite(actions).all()\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
