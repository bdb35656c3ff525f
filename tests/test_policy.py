"""The policy on its own: load_policy from a checkpoint of each algorithm or a policy file, in a
process that never builds (nor imports) the environment; save_policy round trips; the estimator's
hidden state per robot; schemas, the shipped schema-1 (window-memory) policy included."""

import os
import subprocess
import sys

import pytest
import torch

from mujica.env import observations
from mujica.learn.checkpoint import CheckpointError
from mujica.learn.policy import POLICY_SCHEMA, load_policy, save_policy

SHIPPED = os.path.join(os.path.dirname(__file__), "..", "policies", "flat_move_p3o.pt")

@pytest.fixture(scope="module")
def runs(tiny_runs):
    return tiny_runs


@pytest.mark.parametrize("algo", ["p3o", "ppo"])
def test_load_policy_acts_in_a_process_that_never_imports_the_environment(runs, algo):
    code = (
        "import sys, torch\n"
        "from mujica.learn.policy import load_policy\n"
        f"policy = load_policy({runs[algo].last_checkpoint!r})\n"
        "actions = policy(torch.zeros(1, 58))\n"
        "assert actions.shape == (1, 16) and torch.isfinite(actions).all()\n"
        "loaded = [m for m in sys.modules if m.startswith(('mujica.env.env', 'mujica.sim', 'mujoco', 'mujica.learn.runner'))]\n"
        "assert not loaded, loaded\n"
        "print(policy.spec['algo'], policy.budget['env_steps'])\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == [algo, str(2 * 8 * 16)]


def test_a_p3o_checkpoint_loads_as_the_runners_own_policy(runs):
    runner = runs["p3o"]
    obs = runner.env.get_observations()
    expected = runner.get_inference_policy()
    loaded = load_policy(runner.last_checkpoint, num_envs=runner.env.num_envs)
    for _ in range(3):  # windows fill the same way
        obs_step = obs["policy"] + 0.1 * torch.randn_like(obs["policy"])
        assert torch.equal(loaded(obs_step), expected(obs_step))
    assert loaded.estimator is not None and loaded.history._buf.shape == (16, 6, 58)
    assert set(loaded.last_estimate) == {"velocity", "collision_logits", "wheel_distance", "latent"}


def test_a_checkpoint_whose_learner_settings_have_other_names_still_gives_its_policy(runs, tmp_path):
    """A policy reads env, networks and estimator of a checkpoint's config, not the learner's settings:
    a run saved before P3O's hooks were renamed (p3o.kappa_start, ...) is still evaluated and shipped."""
    from mujica.learn import checkpoint
    from mujica.learn.config import TrainConfig

    state, header = checkpoint.load_checkpoint(runs["p3o"].last_checkpoint)
    config = {**header["config"], "p3o": {**header["config"]["p3o"], "kappa_start": 0.1}}  # an old field name
    with pytest.raises(Exception, match="kappa_start"):
        TrainConfig.from_dict(config)
    old = str(tmp_path / "model_2.pt")
    checkpoint.save_checkpoint(old, {k: v for k, v in state.items() if k != checkpoint.HEADER}, algo="p3o",
                               config=config, iteration=header["iteration"], budget=header["budget"])
    obs = torch.randn(4, 58)
    assert torch.equal(load_policy(old, num_envs=4)(obs), load_policy(runs["p3o"].last_checkpoint, num_envs=4)(obs))


def test_a_ppo_checkpoint_loads_as_rsl_rls_own_policy(runs):
    runner = runs["ppo"]
    obs = runner.env.get_observations()
    rsl = runner.get_inference_policy()
    loaded = load_policy(runner.last_checkpoint, num_envs=runner.env.num_envs)
    assert torch.allclose(loaded(obs), rsl(obs), atol=1e-6) and loaded.estimator is None


def test_sampled_policies_draw_with_the_trained_std(runs):
    path = runs["p3o"].last_checkpoint
    mean = load_policy(path, num_envs=400)(torch.zeros(400, 58))
    drawn = load_policy(path, num_envs=400, sampled=True, seed=3)(torch.zeros(400, 58))
    std = runs["p3o"].alg.model.std.detach()
    assert torch.allclose((drawn - mean).std(0), std, rtol=0.2)
    again = load_policy(path, num_envs=400, sampled=True, seed=3)(torch.zeros(400, 58))
    assert torch.equal(drawn, again)


def test_policy_files_round_trip_with_spec_and_budget(runs, tmp_path):
    run_dir = runs["p3o"].log_dir
    shipped = os.path.join(run_dir, "policy.pt")  # written at the end of every run
    policy = load_policy(shipped, num_envs=2)
    spec = policy.spec
    assert spec["observation"]["size"] == observations.NUM_POLICY_OBS == 58
    assert [t[0] for t in spec["observation"]["terms"]][-1] == "skill_indicator"
    assert spec["action"]["joint_order"][0] == "FR_hip_joint" and spec["control_dt"] == pytest.approx(0.02)
    assert spec["skill_indicators"] == {"move": 0.0, "climb": 1.0, "recover": -1.0}
    assert policy.budget["iterations"] == 2 and policy.budget["code_revision"]
    assert set(policy.budget["machine"]) >= {"host", "cpu", "cores", "torch"}
    obs = torch.randn(2, 58)
    expected = load_policy(runs["p3o"].last_checkpoint, num_envs=2)(obs)  # a fresh policy's first step
    assert torch.equal(policy(obs), expected)
    # the file is small: networks only, no environment or optimizer state
    assert os.path.getsize(shipped) < os.path.getsize(runs["p3o"].last_checkpoint) / 3
    copy = str(tmp_path / "again.pt")
    save_policy(copy, policy, policy.budget)
    assert torch.load(copy, weights_only=False)["schema"] == POLICY_SCHEMA
    assert torch.equal(load_policy(copy, num_envs=2)(obs), expected)


def test_the_skill_indicator_input_and_shapes(runs):
    policy = load_policy(runs["p3o"].last_checkpoint, num_envs=3)
    obs = torch.randn(3, 58)
    with_zeta = obs.clone()
    with_zeta[:, -1] = 1.0
    assert torch.equal(policy(obs, skill_indicator=1.0),
                       load_policy(runs["p3o"].last_checkpoint, num_envs=3)(with_zeta))
    with pytest.raises(ValueError, match=r"observations must be \(3, 58\)"):
        policy(torch.zeros(3, 57))


def test_older_schemas_and_foreign_files_are_refused_saying_what_changed(runs, tmp_path):
    state = torch.load(os.path.join(runs["p3o"].log_dir, "policy.pt"), weights_only=False)
    state["schema"] = 0
    torch.save(state, tmp_path / "old_policy.pt")
    with pytest.raises(CheckpointError, match="policy '.*old_policy.pt' is of schema 0, this mujica reads 1, 2"):
        load_policy(str(tmp_path / "old_policy.pt"))
    checkpoint = torch.load(runs["p3o"].last_checkpoint, weights_only=False)
    del checkpoint["mujica_checkpoint"]  # the layout before schema 1
    torch.save(checkpoint, tmp_path / "model_2.pt")
    with pytest.raises(CheckpointError, match="schema 0, this mujica reads 1: checkpoints before schema 1 had no header"):
        load_policy(str(tmp_path / "model_2.pt"))
    torch.save({"something": 1}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not written by mujica train"):
        load_policy(str(tmp_path / "foreign.pt"))
    with pytest.raises(CheckpointError, match="no policy file"):
        load_policy(str(tmp_path / "missing.pt"))


def _streams(steps=10):
    """Observations (steps, 2, 58) of two robots: different in the first 4 steps, the same after (their
    last 6-frame windows are equal)."""
    obs = 0.3 * torch.randn(steps, 2, 58, generator=torch.Generator().manual_seed(4))
    obs[4:, 1] = obs[4:, 0]
    return obs


def test_the_policy_carries_each_robot_s_estimator_state_and_reset_zeroes_it(runs):
    policy = load_policy(runs["p3o"].last_checkpoint, num_envs=2)
    assert policy.estimator.cfg.memory == "carried" and policy.hidden.shape == (2, 64) and not policy.hidden.any()
    obs = _streams()
    for o in obs:
        actions = policy(o)
    assert torch.equal(policy.window[0], policy.window[1])
    assert not torch.allclose(actions[0], actions[1], rtol=0.0, atol=1e-3)  # the same window, another past: other actions
    assert not torch.equal(policy.last_estimate["velocity"][0], policy.last_estimate["velocity"][1])
    # reset(ids) zeroes those robots' state: robot 1 then acts as a fresh policy does, robot 0 carries on
    policy.reset(torch.tensor([1]))
    fresh = load_policy(runs["p3o"].last_checkpoint, num_envs=2)
    after = policy(obs[-1])
    assert torch.equal(after[1], fresh(obs[-1])[1]) and not torch.equal(after[0], after[1])
    assert not policy.hidden_in[1].any() and policy.hidden_in[0].any() and policy.started.tolist() == [False, True]


def test_the_shipped_schema_1_policy_loads_as_the_window_estimator_it_was_trained_with():
    state = torch.load(SHIPPED, weights_only=False)
    assert state["schema"] == 1 and "memory" not in state["spec"]["estimator"] and POLICY_SCHEMA == 2
    policy = load_policy(SHIPPED, num_envs=2)
    assert policy.estimator.cfg.memory == "window"
    for o in _streams():
        actions = policy(o)
    # the window is all it remembers (two rows of one batch may round apart in the last bit)
    assert torch.allclose(actions[0], actions[1], rtol=0.0, atol=1e-5)


def test_shipped_policies_are_found_by_name(monkeypatch):
    from mujica.learn.policy import resolve_policy

    monkeypatch.chdir(os.path.join(os.path.dirname(__file__), ".."))  # a checkout: its ./policies
    monkeypatch.delenv("MUJICA_POLICIES", raising=False)
    found = resolve_policy("flat_move_p3o")
    assert found.endswith(os.path.join("policies", "flat_move_p3o.pt")) and os.path.isfile(found)
    assert resolve_policy("flat_move_p3o", ".onnx").endswith("flat_move_p3o.onnx")
    assert resolve_policy("some/run/model_5.pt") == "some/run/model_5.pt"  # paths pass through, checked later
    with pytest.raises(CheckpointError, match=r"no policy file or shipped policy 'nope' \(looked in .*shipped there: .*flat_move_p3o"):
        resolve_policy("nope")


def test_shipped_policies_are_found_by_name_in_mujica_policies_then_here(tmp_path, monkeypatch):
    """An installed package carries no policies: $MUJICA_POLICIES names folders of them, then ./policies;
    an unknown name says where it looked."""
    import shutil

    from mujica.learn.checkpoint import CheckpointError
    from mujica.learn.policy import resolve_policy

    elsewhere = tmp_path / "shipped"
    elsewhere.mkdir()
    shutil.copy("policies/flat_move_p3o.pt", elsewhere / "mine.pt")
    monkeypatch.chdir(tmp_path)  # no ./policies here
    with pytest.raises(CheckpointError, match=r"looked in .*policies; set MUJICA_POLICIES"):
        resolve_policy("mine")
    monkeypatch.setenv("MUJICA_POLICIES", str(elsewhere))
    assert resolve_policy("mine") == str(elsewhere / "mine.pt")


def test_presets_show_prints_a_presets_whole_configuration(capsys):
    import json

    from mujica import cli
    from mujica.presets import preset

    cli.main(["presets", "--show", "cpu"])
    assert json.loads(capsys.readouterr().out) == json.loads(json.dumps(preset("cpu").to_dict()))
