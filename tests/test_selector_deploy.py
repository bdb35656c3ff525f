"""The stage-2 selector on the robot's side: its ONNX export chooses as the torch `Selector` does over
recorded episodes (windows restarting), both exports carry the stage-1 policy's fingerprint, the
runtime needs no torch, a selector refuses another policy in one line, and in sim-to-sim the deploy
loop feeds the policy the zeta of the selector's choice unless the operator names a skill."""

from __future__ import annotations

import importlib
import itertools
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
from mujica.deploy.emulator import LocalLink
from mujica.deploy.export import export_onnx, export_selector_onnx
from mujica.deploy.loop import DeployLoop, Script
from mujica.deploy.onnx_policy import OnnxPolicy
from mujica.deploy.onnx_selector import OnnxSelector, OnnxSelectorError
from mujica.deploy.sim2sim import sim2sim
from mujica.env.observations import SELECTOR_OBS
from mujica.learn.policy import load_policy, policy_fingerprint
from mujica.learn.selector import load_selector, save_selector

ATOL = 1e-5
STEPS = 20
CLIMB = 1  # index of climb in the selector's skills


@pytest.fixture(scope="module")
def paired(tiny_selector, tmp_path_factory):
    """The tiny stage-2 run's selector and its stage-1 policy, both exported."""
    selector_pt, policy_pt = tiny_selector
    folder = tmp_path_factory.mktemp("paired")
    policy_onnx, selector_onnx = str(folder / "policy.onnx"), str(folder / "selector.onnx")
    export_onnx(policy_pt, policy_onnx)
    summary = export_selector_onnx(selector_pt, selector_onnx)
    return {"selector_pt": selector_pt, "policy_pt": policy_pt, "policy_onnx": policy_onnx,
            "selector_onnx": selector_onnx, "summary": summary, "old_policy_onnx": _without_fingerprint(policy_onnx)}


def _without_fingerprint(path: str) -> str:
    """A copy of a policy export as mujica wrote them before exports recorded their fingerprint."""
    model = onnx.load(path)
    for prop in model.metadata_props:
        if prop.key == "mujica":
            doc = json.loads(prop.value)
            del doc["fingerprint"]
            prop.value = json.dumps(doc)
    old = path.replace(".onnx", "_old.onnx")
    onnx.save(model, old)
    return old


@pytest.fixture(scope="module")
def climbing(paired, tmp_path_factory):
    """The tiny selector made to choose climb whatever it reads (its last layer: no weights, a bias),
    exported: a choice that differs from move's zeta, which a segment without a skill used to get."""
    selector = load_selector(paired["selector_pt"])
    last = selector.mlp[-1]
    with torch.no_grad():
        last.weight.zero_(), last.bias.copy_(torch.tensor([0.0, 5.0, 0.0]))
    folder = tmp_path_factory.mktemp("climbing")
    save_selector(str(folder / "selector.pt"), selector)
    export_selector_onnx(str(folder / "selector.pt"), str(folder / "selector.onnx"))
    return str(folder / "selector.onnx")


@pytest.fixture(scope="module")
def recording():
    return record_episodes(STEPS)


def test_the_selector_export_chooses_as_the_torch_selector_over_recorded_episodes(paired, recording):
    torch_selector = load_selector(paired["selector_pt"], num_envs=8)
    runtimes = [OnnxSelector(paired["selector_onnx"]) for _ in range(8)]  # one per robot, as on the robots
    for obs, fresh in recording:
        torch_selector.reset(fresh)
        for i in fresh.tolist():
            runtimes[i].reset()
        expected = torch_selector(obs)
        # the graph on the torch selector's own windows: its logits
        window = torch_selector.inputs.window
        with torch.no_grad():
            expected_logits = torch_selector.mlp(torch_selector.normalizer(window.flatten(1))).numpy()
        logits, skill = runtimes[0].run_window(window.numpy())
        np.testing.assert_allclose(logits, expected_logits, atol=ATOL)
        assert skill.dtype == np.int64 and skill.tolist() == expected.tolist()
        # each robot's runtime keeps its own window: the same windows, the same choices
        chosen = [runtime(o.numpy()) for runtime, o in zip(runtimes, obs)]
        assert chosen == expected.tolist()
        for i, runtime in enumerate(runtimes):
            np.testing.assert_array_equal(runtime.window, torch_selector.inputs.window[i].numpy())
            np.testing.assert_allclose(runtime.last_logits, logits[i], atol=ATOL)


def test_both_exports_record_the_stage1_policy_s_fingerprint(paired):
    fingerprint = policy_fingerprint(load_policy(paired["policy_pt"]))
    assert OnnxPolicy(paired["policy_onnx"]).fingerprint == fingerprint
    assert OnnxPolicy(paired["old_policy_onnx"]).fingerprint is None  # older exports still load
    props = {p.key: p.value for p in onnx.load(paired["selector_onnx"]).metadata_props}
    meta = json.loads(props["mujica"])
    selector = load_selector(paired["selector_pt"])
    assert meta["format"] == "mujica-selector-onnx" and meta["schema"] == 1
    assert meta["skills"] == ["move", "climb", "recover"]
    assert meta["skill_indicators"] == {"move": 0.0, "climb": 1.0, "recover": -1.0}
    assert meta["history"] == 6 and meta["inputs"]["window"] == [6, SELECTOR_OBS] and meta["inputs"]["newest"] == "last"
    assert meta["policy"]["fingerprint"] == fingerprint == paired["summary"]["policy_fingerprint"]
    assert meta["budget"] == json.loads(json.dumps(selector.budget)) and meta["budget"]
    assert paired["summary"]["outputs"] == {"logits": ["batch", 3], "skill": ["batch"]}
    assert paired["summary"]["bytes"] == os.path.getsize(paired["selector_onnx"])


def test_the_selector_runtime_never_imports_torch(paired):
    code = (
        "import sys, numpy as np\n"
        "from mujica.deploy.onnx_policy import OnnxPolicy\n"
        "from mujica.deploy.onnx_selector import OnnxSelector\n"
        f"policy, selector = OnnxPolicy({paired['policy_onnx']!r}), OnnxSelector({paired['selector_onnx']!r})\n"
        "selector.check_pairing(policy)\n"
        "skill = selector(np.zeros(58, dtype=np.float32))\n"
        "actions = policy(np.zeros(58, dtype=np.float32), skill_indicator=selector.indicator(skill))\n"
        "assert skill in (0, 1, 2) and np.isfinite(actions).all()\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def test_a_selector_refuses_another_policy_in_one_line(paired, tiny_runs, tmp_path, capsys):
    selector = OnnxSelector(paired["selector_onnx"])
    other = str(tmp_path / "ppo.onnx")
    export_onnx(tiny_runs["ppo"].last_checkpoint, other)
    with pytest.raises(OnnxSelectorError, match="was trained over the stage-1 policy .* not '.*ppo.onnx'"):
        selector.check_pairing(OnnxPolicy(other))
    with pytest.raises(OnnxSelectorError, match="records no fingerprint .* export it again"):
        selector.check_pairing(OnnxPolicy(paired["old_policy_onnx"]))
    with pytest.raises(OnnxSelectorError, match="was trained over"):  # the loop checks it too
        DeployLoop(OnnxPolicy(other), LocalLink(), Script.parse("0:0,0,0"), selector=selector)
    from mujica.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(["sim2sim", "--onnx", other, "--selector-onnx", paired["selector_onnx"], "--seconds", "1"])
    message = str(exit_.value.code)
    assert message.startswith("mujica: config error: the selector") and "\n" not in message
    with pytest.raises(OnnxSelectorError, match="not a mujica selector export"):  # a policy is no selector
        OnnxSelector(paired["policy_onnx"])


def test_the_selector_export_refuses_bad_outputs_before_loading(tmp_path, capsys):
    from mujica.cli import main

    with pytest.raises(ConfigError, match="must end in .onnx"):
        export_selector_onnx(str(tmp_path / "no-such-selector.pt"), str(tmp_path / "selector.pt"))
    with pytest.raises(SystemExit):  # a policy or a selector, not both
        main(["export", "--policy", "a.pt", "--selector", "b.pt", "--out", str(tmp_path / "x.onnx")])
    assert "not allowed with argument" in capsys.readouterr().err
    assert os.listdir(tmp_path) == []


def test_mujica_export_writes_the_selector(paired, tmp_path, capsys):
    from mujica.cli import main

    main(["export", "--selector", paired["selector_pt"], "--out", str(tmp_path / "s.onnx")])
    summary = json.loads(capsys.readouterr().out)
    assert summary["out"] == str(tmp_path / "s.onnx") and summary["inputs"]["window"] == ["batch", 6, SELECTOR_OBS]
    assert OnnxSelector(summary["out"]).policy["fingerprint"] == paired["summary"]["policy_fingerprint"]


def _recorders(monkeypatch) -> tuple[list[float], list[int]]:
    """sim2sim's policy and selector, recording the zeta each policy step's observation held and the
    selector's choice of that step."""
    seen, chosen = [], []

    class SeenPolicy(OnnxPolicy):
        def __call__(self, obs, skill_indicator=None):
            seen.append(float(obs[self.indicator_index]))
            return super().__call__(obs, skill_indicator)

    class ChoosingSelector(OnnxSelector):
        def __call__(self, obs):
            chosen.append(super().__call__(obs))
            return chosen[-1]

    module = importlib.import_module("mujica.deploy.sim2sim")
    monkeypatch.setattr(module, "OnnxPolicy", SeenPolicy)
    monkeypatch.setattr(module, "OnnxSelector", ChoosingSelector)
    return seen, chosen


def test_in_sim2sim_the_policy_observes_the_zeta_of_the_selector_s_choice(paired, monkeypatch):
    seen, chosen = _recorders(monkeypatch)
    result = sim2sim(paired["policy_onnx"], script="0:0.3,0,0", seconds=2.0, lying=False, stand_s=0.2,
                     selector_onnx=paired["selector_onnx"])
    assert result["final_mode"] == "POLICY" and result["selector_onnx"] == paired["selector_onnx"]
    indicators = OnnxSelector(paired["selector_onnx"]).indicators
    assert len(seen) == len(chosen) >= 80  # every policy step asked the selector
    assert seen == [float(indicators[c]) for c in chosen]
    skills = ("move", "climb", "recover")
    assert result["skills"] == {skills[k]: round(chosen.count(k) / len(chosen), 4) for k in sorted(set(chosen))}
    changes = sum(a != b for a, b in zip(chosen, chosen[1:]))
    assert len(result["skill_switches"]) == changes
    assert all(line.endswith("(selector)") for line in result["skill_switches"])


def test_the_operator_s_explicit_skill_wins_over_the_selector(paired, climbing, monkeypatch):
    seen, chosen = _recorders(monkeypatch)
    # move by the operator, then the selector's (climb), then recover by the operator
    result = sim2sim(paired["policy_onnx"], script="0:0,0,0:move;0.6:0,0,0;1.2:0,0,0:recover", seconds=2.0,
                     lying=False, stand_s=0.2, selector_onnx=climbing)
    assert result["final_mode"] == "POLICY"
    assert set(chosen) == {CLIMB} and len(chosen) == len(seen)  # it chose every step, overridden or not
    assert [zeta for zeta, _ in itertools.groupby(seen)] == [0.0, 1.0, -1.0]
    assert [line.split(" ", 1)[1] for line in result["skill_switches"]] == [
        "move -> climb (selector)", "climb -> recover (operator)"]
    assert set(result["skills"]) == {"move", "climb", "recover"}
    assert sum(result["skills"].values()) == pytest.approx(1.0, abs=1e-3)
    # without a selector a segment naming no skill runs move, as before
    seen.clear()
    result = sim2sim(paired["policy_onnx"], script="0:0,0,0", seconds=0.6, lying=False, stand_s=0.2)
    assert result["skills"] == {"move": 1.0} and result["skill_switches"] == [] and set(seen) == {0.0}


def test_the_exported_selector_holds_its_choice_as_the_torch_one(tiny_selector, tmp_path, recording):
    """A selector that chooses every 3 steps: the runtime's held choices equal torch's on the recording."""
    selector_pt, _ = tiny_selector
    state = torch.load(selector_pt, weights_only=False)
    state["spec"]["decision_steps"] = 3
    torch.nn.init.normal_(state["mlp"]["0.weight"], std=1.0)  # choices that change with the input
    held = str(tmp_path / "held.pt")
    torch.save(state, held)
    out = str(tmp_path / "held.onnx")
    export_selector_onnx(held, out)
    torch_selector = load_selector(held, num_envs=8)
    runtimes = [OnnxSelector(out) for _ in range(8)]
    chosen = []
    for obs, starts in recording:
        torch_selector.reset(starts)
        for i in starts.tolist():
            runtimes[i].reset()
        expected = torch_selector(obs)
        assert [runtime(o.numpy()) for runtime, o in zip(runtimes, obs)] == expected.tolist()
        chosen.append(expected)
    assert len(torch.stack(chosen).unique()) > 1  # the choices did change: holding them was tested
