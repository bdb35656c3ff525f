"""Training runs, atomic checkpoints, resume, refusal of a foreign checkpoint, and the CLI."""

import glob
import json
import os

import pytest
import torch

from mujica import cli
from mujica.config import ConfigError
from mujica.learn.checkpoint import latest_checkpoint
from mujica.learn.config import TrainConfig
from mujica.learn.policy import load_policy
from mujica.presets import preset
from mujica.train import prepare, train


def tiny(tmp_path, **over) -> TrainConfig:
    cfg = preset("cpu")
    for item in (
        "env.num_envs=16", "env.num_threads=1", "num_steps_per_env=8", "iterations=3", "save_interval=2",
        f"log_root={str(tmp_path)!r}", "device='cpu'",
        # the presets train on the grid: a small one, one row per skill
        "env.terrain.num_levels=2", "env.skills.move.rows=(1, 0, 0, 0, 0, 0)",
        "env.skills.recover.rows=(1, 0, 0, 0, 0, 0)", "env.skills.climb.rows=1",
    ):
        cfg = cfg.override(item)
    for k, v in over.items():
        cfg = cfg.override(f"{k}={v!r}")
    return cfg


def all_parameters(runner) -> dict:
    """Copies: a state_dict's tensors are the live weights, which later updates change."""
    return {**{f"p3o.{k}": v.clone() for k, v in runner.alg.model.state_dict().items()},
            **{f"est.{k}": v.clone() for k, v in runner.estimator.estimator.state_dict().items()}}


def test_p3o_resume_gives_the_same_next_iteration_as_an_uninterrupted_run(tmp_path):
    cfg = tiny(tmp_path, save_interval=1)  # on the grid: all three skills
    straight = train(cfg)
    run_dir = straight.log_dir
    files = sorted(os.path.basename(f) for f in glob.glob(os.path.join(run_dir, "*.pt")))
    assert files == ["model_1.pt", "model_2.pt", "model_3.pt", "policy.pt"] and not glob.glob(os.path.join(run_dir, "*.tmp"))
    assert glob.glob(os.path.join(run_dir, "events.out.tfevents.*"))
    # a run killed after iteration 2, resumed: iteration 3 is the same, bit for bit
    os.remove(os.path.join(run_dir, "model_3.pt"))
    resumed = train(cfg, resume=run_dir)
    assert resumed.iteration == 3
    assert resumed.last_log.keys() == straight.last_log.keys()
    for key, value in straight.last_log.items():
        if not key.startswith("/perf/"):
            assert resumed.last_log[key] == value, key
    a, b = all_parameters(straight), all_parameters(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert torch.equal(straight.env.get_observations()["critic"], resumed.env.get_observations()["critic"])


def test_a_checkpoint_from_before_the_carried_memory_resumes_as_the_window_run_it_was(tmp_path):
    run = train(tiny(tmp_path, iterations=2, **{"estimator.memory": "window"}))
    path = os.path.join(run.log_dir, "model_2.pt")
    state = torch.load(path, weights_only=False)
    del state["policy_hidden"], state["mujica_checkpoint"]["config"]["estimator"]["memory"]  # as written before
    torch.save(state, path)
    assert load_policy(path).estimator.cfg.memory == "window"
    with pytest.raises(ConfigError, match="estimator.memory='window' -> 'carried'"):
        train(tiny(tmp_path, iterations=3), resume=run.log_dir)  # it is not a carried-memory run
    resumed = train(resume=run.log_dir, iterations=3)
    assert resumed.iteration == 3 and resumed.cfg.estimator.memory == "window"


def test_p3o_checkpoint_from_another_config_refused(tmp_path):
    runner = train(tiny(tmp_path))
    with pytest.raises(ConfigError, match="actor_hidden_dims"):
        train(tiny(tmp_path, actor_hidden_dims=(64, 64)), resume=runner.log_dir)
    with pytest.raises(ConfigError, match="num_envs"):
        train(tiny(tmp_path).override("env.num_envs=8"), resume=runner.log_dir)
    with pytest.raises(ConfigError, match="algo"):
        train(tiny(tmp_path, algo="ppo"), resume=runner.log_dir)
    ppo = train(tiny(tmp_path, algo="ppo"))
    with pytest.raises(ConfigError, match="algo='ppo' -> 'p3o'"):
        train(tiny(tmp_path), resume=ppo.logger.log_dir)


def test_p3o_logs_costs_estimator_and_kappa(tmp_path):
    runner = train(tiny(tmp_path))
    log = runner.last_log
    for key in ("/violation/dc_motor", "/violation/collision", "/p3o/kappa", "/p3o/penalty", "/p3o/mean_cost_0",
                "/estimator/velocity_error", "/estimator/collision_accuracy", "/estimator/swav_loss",
                "/perf/env_steps_per_s", "/train/mean_episode_return"):
        assert key in log, key
    assert 0.0 <= log["/violation/dc_motor"] <= 1.0
    p3o = runner.cfg.p3o  # the kappa of the last update, on its ramp
    ramp = p3o.kappa_schedule
    ramped = ramp.start + (p3o.kappa - ramp.start) * (runner.iteration - 1) / ramp.ramp_iterations
    assert log["/p3o/kappa"] == pytest.approx(ramped)


def test_ppo_baseline_writes_whole_checkpoints_and_resumes_from_them(tmp_path):
    cfg = tiny(tmp_path, algo="ppo")
    runner = train(cfg)
    run_dir = runner.logger.log_dir
    files = sorted(os.path.basename(f) for f in glob.glob(os.path.join(run_dir, "model_*.pt")))
    assert files == ["model_0.pt", "model_2.pt"]
    assert not glob.glob(os.path.join(run_dir, "*.tmp"))
    assert glob.glob(os.path.join(run_dir, "events.out.tfevents.*"))  # TensorBoard log
    path, state, header = latest_checkpoint(run_dir)
    assert state["iter"] == 2 and header["iteration"] == 3 and "optimizer_state_dict" in state
    assert header["budget"]["env_steps"] == 3 * 8 * 16 and header["budget"]["wall_s"] > 0
    # the actor's observation normalizer travels with it
    assert any("obs_normalizer" in k for k in state["actor_state_dict"])

    # resumed: exactly the checkpoint's networks, optimizer and random state, before any new step
    resumed, log_dir, branched = prepare(resume=run_dir, iterations=5)
    assert log_dir == run_dir and branched is None and resumed.iteration == 3
    for key, value in state["actor_state_dict"].items():
        assert torch.equal(value, resumed.alg.actor.state_dict()[key]), key
    assert torch.equal(torch.get_rng_state(), state["rng"]["torch"])
    assert resumed.alg.optimizer.state_dict()["state"][0]["step"] == state["optimizer_state_dict"]["state"][0]["step"]
    longer = train(resume=run_dir, iterations=5)
    assert longer.current_learning_iteration == 4 and longer.iteration == 5
    _, after, header = latest_checkpoint(run_dir)
    assert after["iter"] == 4 and header["budget"]["env_steps"] == 5 * 8 * 16


def test_foreign_checkpoint_refused(tmp_path):
    runner = train(tiny(tmp_path, algo="ppo"))
    other = tiny(tmp_path, algo="ppo", actor_hidden_dims=(64, 64))
    with pytest.raises(ConfigError, match="actor_hidden_dims"):
        train(other, resume=runner.logger.log_dir)
    torch.save({"actor_state_dict": {}}, tmp_path / "alien.pt")
    with pytest.raises(ConfigError, match="not written by mujica train"):
        train(tiny(tmp_path, algo="ppo"), resume=str(tmp_path / "alien.pt"))


def test_cli_bench_env_prints_json(capsys):
    cli.main(["bench", "env", "--num-envs", "16", "--seconds", "0.3"])
    last = capsys.readouterr().out.strip().splitlines()[-1]
    result = json.loads(last)
    assert set(result) == {"num_envs", "backend", "terrain", "env_steps_per_s", "raw_steps_per_s", "ratio"}
    assert result["num_envs"] == 16 and result["env_steps_per_s"] > 0 and 0 < result["ratio"]


def test_presets_train_all_three_skills_on_the_grid():
    for name in ("cpu", "paper", "ppo"):
        cfg = preset(name)
        assert cfg.env.ground == "grid" and cfg.algo == ("ppo" if name == "ppo" else "p3o")
    assert preset("paper").env.num_envs == 4096 and preset("paper").iterations == 30000
    assert preset("ppo").to_dict() == preset("cpu").override("algo='ppo'").to_dict()
    with pytest.raises(ConfigError, match="unknown preset 'bogus' .*cpu, paper, ppo"):
        preset("bogus")


def test_cli_config_error_is_clear(tmp_path):
    with pytest.raises(SystemExit, match="config error: .*unknown config field 'env.bogus'"):
        cli.main(["train", "--set", "env.bogus=1"])


def test_bench_env_on_grid_compares_with_flat():
    from mujica import bench
    from mujica.terrain import TerrainConfig

    small = TerrainConfig(num_levels=2)
    result = bench.bench_env(8, seconds=0.3, terrain="grid", terrain_cfg=small)
    assert result["terrain"] == "grid" and result["grid_vs_flat"] > 0 and result["flat_env_steps_per_s"] > 0


def test_a_warm_started_run_begins_with_its_sources_weights_and_a_fresh_clock(tmp_path):
    source = train(tiny(tmp_path, iterations=2, run_name="source"))
    path = source.last_checkpoint
    # other rewards and terrains may change; the networks are the source's, the rest starts anew
    cfg = tiny(tmp_path, iterations=1, run_name="warm", init_from=path).override("env.rewards.gravity_sigma_sq=3.0")
    runner, log_dir, _ = prepare(cfg)
    a, b = all_parameters(source), all_parameters(runner)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert runner.iteration == 0 and runner.alg.updates == 0 and runner.alg.kappa == cfg.p3o.kappa_schedule.start
    assert not runner.alg.optimizer.state  # Adam's moments are not carried
    runner.learn(1)
    assert runner.budget()["init_from"]["checkpoint"] == os.path.abspath(path)
    assert runner.budget()["init_from"]["budget"]["iterations"] == 2
    runner.save(os.path.join(log_dir, "model_1.pt"))
    assert load_policy(os.path.join(log_dir, "model_1.pt")).budget["init_from"]["iteration"] == 2
    scratch, _, _ = prepare(tiny(tmp_path, iterations=1, run_name="scratch"))
    c = all_parameters(scratch)
    assert not all(torch.equal(a[k], c[k]) for k in a)  # the test can fail: a fresh run differs


def test_a_warm_start_from_other_networks_or_no_file_is_refused_before_any_folder(tmp_path):
    path = train(tiny(tmp_path, iterations=1, run_name="source")).last_checkpoint
    before = sorted(os.listdir(tmp_path))
    with pytest.raises(ConfigError, match="init_from .* other networks than this run: actor_hidden_dims"):
        prepare(tiny(tmp_path, init_from=path, actor_hidden_dims=(32, 32)))
    with pytest.raises(ConfigError, match="no checkpoint or policy file"):
        prepare(tiny(tmp_path, init_from=str(tmp_path / "missing.pt")))
    assert sorted(os.listdir(tmp_path)) == before
    with pytest.raises(ConfigError, match="warm starts are for algo='p3o'"):
        tiny(tmp_path, init_from=path, algo="ppo")


def test_a_warm_start_from_a_policy_file_takes_its_policy_and_fits_fresh_critics_before_the_actor_moves(tmp_path):
    source = train(tiny(tmp_path, iterations=2, run_name="source"))
    policy_file = os.path.join(source.log_dir, "policy.pt")
    cfg = tiny(tmp_path, iterations=2, run_name="warm", init_from=policy_file, **{"p3o.critic_warmup.iterations": 1})
    runner, _, _ = prepare(cfg)
    a, b = all_parameters(source), all_parameters(runner)
    policy_keys = [k for k in a if k.startswith(("p3o.actor.", "p3o.log_std", "p3o.actor_obs_normalizer.", "est."))]
    critic_keys = [k for k in a if k.startswith(("p3o.critic.", "p3o.cost_critics."))]
    assert policy_keys and critic_keys and all(torch.allclose(a[k], b[k], atol=1e-6) for k in policy_keys)
    assert not all(torch.equal(a[k], b[k]) for k in critic_keys)  # a policy file holds no critics
    assert runner.budget()["init_from"]["budget"]["iterations"] == 2
    runner.learn(1)  # the warm-up update: critics only
    c = all_parameters(runner)
    actor = [k for k in policy_keys if k.startswith(("p3o.actor.", "p3o.log_std"))]
    assert all(torch.equal(b[k], c[k]) for k in actor)
    assert not all(torch.equal(b[k], c[k]) for k in critic_keys)
    runner.learn(2)  # after it the actor learns
    d = all_parameters(runner)
    assert not all(torch.equal(c[k], d[k]) for k in actor)


def test_a_policy_file_for_other_networks_or_inputs_is_refused_as_a_warm_start(tmp_path):
    source = train(tiny(tmp_path, iterations=1, run_name="source"))
    policy_file = os.path.join(source.log_dir, "policy.pt")
    with pytest.raises(ConfigError, match="policy for other networks or inputs than this run: actor_hidden_dims"):
        prepare(tiny(tmp_path, init_from=policy_file, actor_hidden_dims=(32, 32)))
    with pytest.raises(ConfigError, match="observation differ"):
        prepare(tiny(tmp_path, init_from=policy_file, **{"env.obs.lin_vel_scale": 1.0}))
    with pytest.raises(ConfigError, match="no policy file or shipped policy 'no_such_policy'"):
        prepare(tiny(tmp_path, init_from="no_such_policy"))
    with pytest.raises(ConfigError, match="estimator.memory differ"):  # schema 1: a window estimator, named
        prepare(tiny(tmp_path, init_from="flat_move_p3o"))
    with pytest.raises(ConfigError, match="is a stage-2 skill selector, not a policy"):
        prepare(tiny(tmp_path, init_from="mujica_cpu_selector"))


def test_a_shipped_policy_is_a_warm_start_source_by_name(tmp_path):
    runner, _, _ = prepare(tiny(tmp_path, init_from="mujica_cpu_stage1_v4"))
    assert runner.init_from["checkpoint"].endswith(os.path.join("policies", "mujica_cpu_stage1_v4.pt"))
    assert runner.init_from["budget"]["init_from"]["iteration"] == 200  # the chain behind it stays on the card


def test_a_constraint_scoped_to_skills_covers_those_skills_robots_only(tmp_path):
    cfg = tiny(tmp_path, constraints=("dc_motor@recover", "dc_motor@move+climb", "collision"),
               num_steps_per_env=150, **{"p3o.cost_limits": (0.1, 0.05, 0.05)})  # 3 s: past the 2 s passive fall
    runner, _, _ = prepare(cfg)
    runner._collect()
    applies = runner.alg.storage.cost_applies.bool()  # (T, N, K)
    recover = runner.env.is_skill["recover"]
    assert recover.any() and (~recover).any()
    assert not applies[:, ~recover, 0].any() and applies[:, recover, 0].any()
    assert not applies[:, recover, 1].any() and applies[:, ~recover, 1].any()
    assert not applies[:, recover, 2].any()  # the skill registry: recovery pays no collision cost
    assert not runner.alg.storage.raw_costs[:, ~recover, 0].any()
    for bad, why in ((("dc_motor@fly",), "not a cost of"), (("dc_motor", "dc_motor@recover"), "already does"),
                     (("dc_motor@",), "not a cost of")):
        with pytest.raises(ConfigError, match=why):
            tiny(tmp_path, constraints=bad, **{"p3o.cost_limits": (0.1,) * len(bad)})


def test_the_cpu_preset_is_the_defaults_and_the_recipes_named_fields_only():
    """One command from scratch: `--preset cpu` is TrainConfig's defaults on the grid changed in the
    fields CPU_RECIPE names, each of them; the paper preset is that recipe at the paper's size."""
    from mujica.env.config import EnvConfig
    from mujica.learn.checkpoint import config_differences
    from mujica.learn.config import TrainConfig
    from mujica.presets import CPU_RECIPE

    named = {item.split("=", 1)[0] for item in CPU_RECIPE}
    plain = TrainConfig(env=EnvConfig(ground="grid")).to_dict()
    assert set(config_differences(plain, preset("cpu").to_dict())) == named
    paper = preset("paper")
    assert paper.env.num_envs == 4096 and paper.p3o.kappa_schedule == preset("cpu").p3o.kappa_schedule
    free = preset("no-dc-constraint")
    assert free.constraints == ("collision",) and free.p3o.kappa_schedule.held == (False,) and free.p3o.envelope.coef == 0


def test_train_without_a_preset_says_which_it_chose(monkeypatch, capsys):
    """No GPU: the cpu preset, said in one line; with CUDA and MuJoCo Warp: the paper's."""
    import argparse

    import mujica.sim as sim
    from mujica import cli

    args = argparse.Namespace(preset=None, config=None, set=[], num_envs=None, backend=None)
    monkeypatch.setattr(sim, "default_backend", lambda: "cpu")
    assert cli._train_config(args).env.num_envs == preset("cpu").env.num_envs
    assert "preset 'cpu' (no GPU" in capsys.readouterr().err
    monkeypatch.setattr(sim, "default_backend", lambda: "warp")
    cfg = cli._train_config(args)
    assert cfg.env.num_envs == 4096 and cfg.env.backend == "warp"
    assert "preset 'paper' (CUDA and MuJoCo Warp found" in capsys.readouterr().err
