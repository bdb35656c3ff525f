"""The paper's methods as presets (issue 16): each trains two tiny iterations and leaves a policy that
loads, acts and evaluates; each ablation removes exactly what it names, checked where it would show
if the ablation did nothing (the actor's input, the estimator's parts and losses, the indicator
column, the reward terms, the constraint list, the motors' torque)."""

from __future__ import annotations

import dataclasses
import json
import os

import pytest
import torch

from conftest import TINY_RUN
from mujica import cli, robot
from mujica.config import ConfigError
from mujica.env.observations import INDICATOR_INDEX, NUM_CRITIC_OBS, NUM_POLICY_OBS
from mujica.learn.config import TrainConfig
from mujica.learn.estimator import EstimatorConfig, EstimatorLearner
from mujica.learn.policy import load_policy
from mujica.presets import METHODS, PRESETS, SELECTOR_PRESETS, UNCONSTRAINED_TORQUE_CAP, preset

FULL_FEATURES = 3 + 18 + 4 + 16  # velocity, collision, wheel distance, latent
DROPPED = {"no-velocity": ("velocity", "velocity", 3), "no-wheel-height": ("wheel_distance", "wheel_distance", 4),
           "no-collision": ("collision", "collision_logits", 18)}  # preset: (head, part, size)
LOSS = {"velocity": "velocity_loss", "collision": "collision_loss", "wheel_distance": "wheel_distance_loss"}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """{method: runner} of two-iteration tiny runs of every method (read them, do not resume them)."""
    from mujica.train import train

    out = {}
    for name in METHODS:
        cfg = preset(name)
        for item in (*TINY_RUN, f"log_root={str(tmp_path_factory.mktemp(name))!r}"):
            cfg = cfg.override(item)
        out[name] = train(cfg)
    return out


def policy_file(runner) -> str:
    return os.path.join(runner.log_dir, "policy.pt")


def actor_inputs(runner) -> int:
    return runner.alg.actor[0].in_features


# --- the list ----------------------------------------------------------------------------------------
def test_the_methods_are_listed_with_the_papers_words(capsys):
    assert METHODS == ("mujica", "no-velocity", "no-wheel-height", "no-collision", "dreamwaq-p3o", "vanilla-ppo",
                       "no-indicator-shared", "no-indicator-separate", "no-dc-constraint")
    cli.main(["presets"])
    out = capsys.readouterr().out
    listed = [line.split()[0] for line in out.splitlines() if not line.startswith(" ")]
    assert set(METHODS) <= set(listed) and len(listed) == len(set(listed)) == len(PRESETS) + len(SELECTOR_PRESETS)
    assert {"selector-cpu", "selector-paper"} <= set(listed)
    for name in METHODS:
        assert f'paper: "{PRESETS[name].paper}"' in out
    assert "w/o Wheel Height: Training without wheel-ground distance estimation" in out
    assert "context-aided VAE estimator network" in out


def test_ours_is_the_cpu_preset_and_vanilla_ppo_the_ppo_one():
    assert preset("mujica") == preset("cpu") and preset("vanilla-ppo") == preset("ppo")


def test_every_method_differs_from_ours_only_in_what_it_names():
    """The config fields each method changes, and nothing else."""
    ours = _flat(preset("mujica").to_dict())
    changed = {name: {k for k, v in _flat(preset(name).to_dict()).items() if ours[k] != v} for name in METHODS}
    reward_fields = {k for k in ours if k.startswith("env.skills.") and k.split(".")[3:4] == ["rewards"]}
    assert changed["mujica"] == set()
    for name in DROPPED:
        assert changed[name] == {"estimator.heads"}
    assert changed["vanilla-ppo"] == {"algo"}
    assert changed["dreamwaq-p3o"] == {"estimator.model", "estimator.heads", "estimator.memory", "estimator.frame_dims"}
    assert changed["no-indicator-separate"] == {"env.obs.skill_indicator"}
    assert {"env.obs.skill_indicator"} < changed["no-indicator-shared"] <= {"env.obs.skill_indicator"} | reward_fields
    assert changed["no-dc-constraint"] == {"env.motor.envelope", "env.motor.torque_cap", "constraints",
                                           "p3o.cost_limits", "p3o.kappa_schedule.held", "p3o.envelope.coef"}


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


# --- each trains and leaves a policy that loads, acts and evaluates ----------------------------------------
@pytest.mark.parametrize("name", METHODS)
def test_each_method_trains_and_its_policy_loads_and_acts(runs, name):
    runner = runs[name]
    assert runner.iteration == 2
    path = policy_file(runner)
    policy = load_policy(path, num_envs=3)
    obs = torch.randn(3, NUM_POLICY_OBS, generator=torch.Generator().manual_seed(0))
    actions = policy(obs)
    assert actions.shape == (3, robot.NUM_JOINTS) and torch.isfinite(actions).all()
    # the checkpoint gives the same policy as the policy file
    again = load_policy(runner.last_checkpoint, num_envs=3)
    torch.testing.assert_close(again(obs), actions, rtol=0, atol=0)


@pytest.mark.parametrize("name", METHODS)
def test_each_methods_policy_runs_an_evaluation_task(runs, name):
    from mujica.evaluate.run import EvalConfig, run_task
    from mujica.evaluate.tasks import TASK

    path = policy_file(runs[name])
    cfg = EvalConfig(tasks=("stairs_recovery",), levels=(1,), seeds=1, robots=1, num_threads=1)
    out = run_task(path, load_policy(path).spec, TASK["stairs_recovery"], cfg, 0)
    assert out["records"]["time_out"].tolist() == [True]
    if out["estimates"] is None:  # rsl_rl's PPO: no estimator
        return
    from mujica.evaluate.run import summarize_cells

    est = summarize_cells("stairs_recovery", [1], [out])[0]["estimator"]
    # a dash for each estimate the policy does not make (a dropped head; DreamWaQ's has the velocity only)
    error = {"velocity": "velocity_error", "collision_logits": "collision_accuracy",
             "wheel_distance": "wheel_distance_error"}
    parts = dict(load_policy(path).estimator.parts)
    assert {k for k, v in est.items() if v is None} == {e for part, e in error.items() if part not in parts}


# --- the estimator ablations ---------------------------------------------------------------------------
@pytest.mark.parametrize("name", [*DROPPED, "mujica"])
def test_an_estimator_ablation_loses_its_head_its_features_and_its_loss(runs, name):
    runner = runs[name]
    head, part, size = DROPPED.get(name, (None, None, 0))
    est = runner.estimator.estimator
    assert est.num_features == FULL_FEATURES - size
    assert est.head.out_features == FULL_FEATURES - size  # not predicted at all
    assert actor_inputs(runner) == NUM_POLICY_OBS + FULL_FEATURES - size
    kept = [p for p in ("velocity", "collision_logits", "wheel_distance") if p != part]
    assert [p for p, _ in est.parts] == [*kept, "latent"]
    logged = {k.removeprefix("/estimator/") for k in runner.last_log if k.startswith("/estimator/")}
    assert {LOSS[h] for h in LOSS if h != head} | {"swav_loss", "total_loss"} <= logged
    if head is not None:
        assert LOSS[head] not in logged
    # the file keeps it: a loaded policy has the same parts and actor input
    policy = load_policy(policy_file(runner))
    assert policy.estimator.parts == est.parts and policy.actor[0].in_features == actor_inputs(runner)
    policy(torch.zeros(1, NUM_POLICY_OBS))
    assert set(policy.last_estimate) == {*kept, "latent"}


@pytest.mark.parametrize("head", ["velocity", "collision", "wheel_distance"])
def test_a_dropped_head_s_target_never_reaches_the_update(head):
    """NaN targets for the dropped head leave every weight finite: its loss is not computed. The same
    NaNs with the head kept poison the update (the test can tell)."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    steps, n, num_obs = 3, 8, 12
    batch = {"history": torch.randn(steps, n, 6, num_obs, generator=g), "hidden": torch.zeros(steps, n, 64),
             "starts": torch.zeros(steps, n, dtype=torch.bool), "next_obs": torch.randn(steps, n, num_obs, generator=g),
             "velocity": torch.randn(steps, n, 3, generator=g), "collision": torch.zeros(steps, n, 18),
             "wheel_distance": torch.rand(steps, n, 4, generator=g), "valid": torch.ones(steps, n, dtype=torch.bool)}
    batch[head] = torch.full_like(batch[head], float("nan"))
    results = {}
    for heads in (tuple(h for h in LOSS if h != head), tuple(LOSS)):
        learner = EstimatorLearner(num_obs, EstimatorConfig(heads=heads), generator=torch.Generator().manual_seed(0))
        stats = learner.update(**batch)
        results[heads] = all(bool(torch.isfinite(p).all()) for p in learner.estimator.parameters())
        if head not in heads:
            assert LOSS[head] not in stats and all(v == v for v in stats.values()), stats
    assert list(results.values()) == [True, False]


def test_heads_are_checked_and_old_estimator_configs_have_all_three():
    with pytest.raises(ConfigError, match="EstimatorConfig.heads"):
        EstimatorConfig(heads=("velocity", "height"))
    with pytest.raises(ConfigError, match="EstimatorConfig.heads"):
        EstimatorConfig(heads=("velocity", "velocity"))
    saved = EstimatorConfig().to_dict()
    del saved["heads"]
    assert EstimatorConfig.from_dict(saved).heads == ("velocity", "collision", "wheel_distance")


# --- DreamWaQ + P3O --------------------------------------------------------------------------------------
DREAMWAQ_FEATURES = 3 + 16  # v_hat and the posterior mean


def test_dreamwaq_p3o_puts_a_beta_vae_in_place_of_our_estimator(runs):
    from mujica.learn.estimator import ContextEstimator

    ours, theirs = runs["mujica"], runs["dreamwaq-p3o"]
    est = theirs.estimator.estimator
    assert isinstance(est, ContextEstimator) and not hasattr(est, "prototypes") and not hasattr(est, "gru")
    assert [p for p, _ in est.parts] == ["velocity", "latent", "latent_log_var"]
    assert est.head.out_features == 3 + 2 * 16 and est.decoder[-1].out_features == NUM_POLICY_OBS
    assert est.encoder[0].in_features == 6 * NUM_POLICY_OBS  # the flattened window
    assert actor_inputs(theirs) == NUM_POLICY_OBS + DREAMWAQ_FEATURES
    logged = {k.removeprefix("/estimator/") for k in theirs.last_log if k.startswith("/estimator/")}
    assert {"velocity_loss", "reconstruction_loss", "kl_loss", "total_loss", "velocity_error"} <= logged
    assert not logged & {"swav_loss", "collision_loss", "wheel_distance_loss", "collision_accuracy"}
    # the rest is ours: P3O with both constraints
    assert theirs.num_costs == ours.num_costs == 3 and type(theirs.alg) is type(ours.alg)  # DC per skill group, collision
    # no state between steps: the window is its memory
    assert est.hidden_size == 0 and theirs.policy.hidden.shape == (theirs.env.num_envs, 0)
    policy = load_policy(policy_file(theirs))
    assert isinstance(policy.estimator, ContextEstimator) and policy.actor[0].in_features == actor_inputs(theirs)


def test_dreamwaq_p3o_exports_and_runs_from_onnx_as_in_torch(runs, tmp_path):
    import numpy as np

    from mujica.deploy.export import export_onnx
    from mujica.deploy.onnx_policy import OnnxPolicy

    out = str(tmp_path / "dreamwaq.onnx")
    summary = export_onnx(policy_file(runs["dreamwaq-p3o"]), out)
    assert "hidden" not in summary["inputs"] and summary["outputs"]["estimate"] == ["batch", 3 + 2 * 16]
    onnx, torch_policy = OnnxPolicy(out), load_policy(policy_file(runs["dreamwaq-p3o"]))
    rng = np.random.default_rng(0)
    for _ in range(8):  # the window fills over the calls: both sides keep theirs
        obs = rng.normal(size=NUM_POLICY_OBS).astype(np.float32)
        np.testing.assert_allclose(onnx(obs), torch_policy(torch.from_numpy(obs)[None])[0].numpy(), atol=1e-5)
    np.testing.assert_allclose(onnx.last_estimate["velocity"], torch_policy.last_estimate["velocity"][0].numpy(),
                               atol=1e-5)


def _vae_batch(steps=4, n=64, num_obs=12, seed=0):
    """Windows whose velocity (3 values of the newest frame) and next observation (a function of 6 of its
    values: the velocity's 3 and 3 only a latent can carry) follow from the window: learnable targets."""
    g = torch.Generator().manual_seed(seed)
    history = torch.randn(steps, n, 6, num_obs, generator=g)
    mix = torch.randn(6, num_obs, generator=g)
    return {"history": history, "hidden": torch.zeros(steps, n, 0), "starts": torch.zeros(steps, n, dtype=torch.bool),
            "next_obs": torch.tanh(history[..., -1, :6] @ mix), "velocity": history[..., -1, :3].clone(),
            "collision": torch.zeros(steps, n, 18), "wheel_distance": torch.zeros(steps, n, 4),
            "valid": torch.ones(steps, n, dtype=torch.bool)}


def test_dreamwaq_estimator_learns_its_targets_and_its_kl_is_the_gaussians():
    from mujica.learn.estimator import ContextEstimator

    cfg = preset("dreamwaq-p3o").estimator
    first, trained = {}, {}
    for beta in (cfg.kl_weight, 100.0):  # the KL term acts: a large beta squeezes the latent, and o_{t+1} with it
        torch.manual_seed(0)
        learner = EstimatorLearner(12, dataclasses.replace(cfg, kl_weight=beta), generator=torch.Generator().manual_seed(0))
        batch = _vae_batch()
        first[beta] = learner.update(**batch)
        for _ in range(150):
            trained[beta] = learner.update(**batch)
        assert trained[beta]["velocity_loss"] < 0.2 * first[beta]["velocity_loss"]
    ours, squeezed = trained[cfg.kl_weight], trained[100.0]
    assert ours["reconstruction_loss"] < 0.2 * first[cfg.kl_weight]["reconstruction_loss"]
    assert ours["velocity_error"] < 0.2 * ours["zero_velocity_error"]
    assert squeezed["kl_loss"] < 0.2 * ours["kl_loss"] and squeezed["reconstruction_loss"] > 3 * ours["reconstruction_loss"]
    # the KL term is D_KL(N(mu, sigma^2) || N(0, I)), in nats per sample, weighted beta / num_obs
    est = ContextEstimator(12, cfg)
    mu, log_var = torch.tensor([[0.5, -1.0] + [0.0] * 14]), torch.tensor([[0.0, 2.0 * torch.log(torch.tensor(2.0))] + [0.0] * 14])
    out = torch.cat([torch.zeros(1, 3), mu, log_var], 1)
    kl, weight = est.losses(out, torch.zeros(1, 12), torch.zeros(1, 3), None, None, torch.Generator())["kl_loss"]
    expected = 0.5 * 0.25 + 0.5 * (4.0 + 1.0 - 1.0 - 2.0 * float(torch.log(torch.tensor(2.0))))
    assert float(kl) == pytest.approx(expected, rel=1e-5) and weight == pytest.approx(cfg.kl_weight / 12)


def test_dreamwaq_updates_are_reproducible_from_their_generator():
    """z is drawn from the learner's generator alone: the global RNG's state neither changes the update
    nor is consumed by it."""
    cfg = preset("dreamwaq-p3o").estimator
    stats = []
    for seed, draws in ((0, 0), (0, 5), (1, 0)):
        torch.manual_seed(0)  # same initial weights
        learner = EstimatorLearner(12, cfg, generator=torch.Generator().manual_seed(seed))
        torch.randn(draws)  # the global stream moved on, or not
        before = torch.get_rng_state()
        stats.append(learner.update(**_vae_batch())["reconstruction_loss"])
        assert torch.equal(torch.get_rng_state(), before)
    assert stats[0] == stats[1] != stats[2]


def test_dreamwaq_refuses_our_heads_or_a_carried_memory():
    with pytest.raises(ConfigError, match="EstimatorConfig.model"):
        EstimatorConfig(model="dreamwaq", memory="window")  # all three heads
    with pytest.raises(ConfigError, match="EstimatorConfig.model"):
        EstimatorConfig(model="dreamwaq", heads=("velocity",))  # carried memory
    EstimatorConfig(model="dreamwaq", heads=("velocity",), memory="window")


# --- vanilla PPO -----------------------------------------------------------------------------------------
def test_vanilla_ppo_acts_on_o_t_alone_and_its_critic_reads_the_privileged_observation(runs):
    runner = runs["vanilla-ppo"]
    assert runner.alg.__class__.__module__.startswith("rsl_rl")
    assert runner.cfg["obs_groups"] == {"actor": ["policy"], "critic": ["critic"]}
    first = lambda model: next(m for m in model.modules() if isinstance(m, torch.nn.Linear)).in_features  # noqa: E731
    assert first(runner.alg.actor) == NUM_POLICY_OBS and first(runner.alg.critic) == NUM_CRITIC_OBS
    policy = load_policy(policy_file(runner))
    assert policy.estimator is None and policy.actor[0].in_features == NUM_POLICY_OBS


# --- without the indicator -------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["no-indicator-shared", "no-indicator-separate", "mujica"])
def test_without_the_indicator_every_robot_observes_zeta_0(runs, name):
    runner = runs[name]
    env = runner.env
    assert len(set(env.zeta.flatten().tolist())) == 3  # the robots do have three skills
    obs = env.get_observations()
    column = torch.cat([obs["policy"][:, INDICATOR_INDEX], obs["critic"][:, INDICATOR_INDEX]])
    held = name != "mujica"
    assert bool((column == 0).all()) == held
    # the trained policy reads 0 whatever it is given: the observation's zeta or an override
    policy = load_policy(policy_file(runner), num_envs=2)
    obs = torch.randn(2, NUM_POLICY_OBS, generator=torch.Generator().manual_seed(1))
    reference = policy(obs, skill_indicator=0.0)
    for zeta in (1.0, -1.0):
        policy.reset()
        same = torch.equal(policy(obs, skill_indicator=zeta), reference)
        assert same == held


def test_the_export_of_a_policy_without_the_indicator_ignores_the_indicator_fed_to_it(runs, tmp_path):
    import numpy as np

    from mujica.deploy.export import export_onnx
    from mujica.deploy.onnx_policy import OnnxPolicy

    out = str(tmp_path / "p.onnx")
    export_onnx(policy_file(runs["no-indicator-separate"]), out)
    onnx = OnnxPolicy(out)
    obs = np.random.default_rng(0).normal(size=NUM_POLICY_OBS).astype(np.float32)
    first = onnx(obs, skill_indicator=0.0)
    onnx.reset()
    np.testing.assert_array_equal(onnx(obs, skill_indicator=1.0), first)
    torch_policy = load_policy(policy_file(runs["no-indicator-separate"]))
    np.testing.assert_allclose(torch_policy(torch.from_numpy(obs)[None], skill_indicator=1.0)[0].numpy(), first,
                               atol=1e-5)


def test_shared_reward_gives_every_skill_the_union_and_separate_keeps_each_skills_own(runs):
    ours = runs["mujica"].env.skill_rewards
    union = {}  # a term the skills weight apart (recovery's get-up smoothness) at moving's weight
    for weights in ours.values():
        for term, weight in weights.items():
            union.setdefault(term, weight)
    shared = runs["no-indicator-shared"].env.skill_rewards
    assert all(weights == union for weights in shared.values()) and len(shared) == 3
    assert len(union) > max(len(w) for w in ours.values())  # the union is more than any one skill's
    assert runs["no-indicator-separate"].env.skill_rewards == ours
    assert ours["move"] != ours["recover"]


def test_the_shared_reward_refuses_terms_the_skills_weight_differently():
    from mujica.skills import default_skills

    skills = default_skills().override("climb.rewards.track_lin_vel=1.0")
    with pytest.raises(ConfigError, match="track_lin_vel"):
        skills.shared_rewards()


# --- without the DC-motor constraint ------------------------------------------------------------------------
def test_without_the_dc_constraint_p3o_has_one_cost_and_the_motors_no_envelope(runs):
    ours, free = runs["mujica"], runs["no-dc-constraint"]
    assert ours.num_costs == 3 and len(ours.alg.cost_critics) == 3
    assert free.cfg.constraints == ("collision",) and free.num_costs == 1 and len(free.alg.cost_critics) == 1
    assert free.constraint_ids == [free.env.cost_names.index("collision")]
    assert free.alg.cfg.cost_limits == (ours.cfg.p3o.cost_limits[ours.cfg.constraints.index("collision")],)
    assert "/p3o/mean_cost_0" in free.last_log and "/p3o/mean_cost_1" not in free.last_log
    # the env still counts the DC-motor violations (Fig. 5's measure) though P3O no longer sees them
    assert "dc_motor" in free.env.cost_names
    # full actions push the legs far past their peak torque without the envelope, never with it
    peak = torch.tensor(robot.PEAK_TORQUE)
    worst = {}
    for name, runner in (("mujica", ours), ("no-dc-constraint", free)):
        env = runner.env
        torque = torch.zeros(robot.NUM_JOINTS)
        for step in range(10):
            sign = 1.0 if step % 4 < 2 else -1.0
            env.step(torch.full((env.num_envs, robot.NUM_JOINTS), sign * env.cfg.clip_actions))
            torque = torch.maximum(torque, env.applied_torque.abs().amax(0))
        worst[name] = torque
    assert bool((worst["mujica"] <= peak + 1e-3).all())
    assert float((worst["no-dc-constraint"] / peak).max()) > 2.0
    assert float(worst["no-dc-constraint"].max()) <= UNCONSTRAINED_TORQUE_CAP + 1e-3


def test_constraints_are_costs_and_each_has_its_limit_before_a_run_folder_is_made(tmp_path):
    from mujica.train import train

    with pytest.raises(ConfigError, match="constraints"):
        TrainConfig(constraints=("torque",), p3o=dataclasses.replace(TrainConfig().p3o, cost_limits=(0.1,)))
    cfg = preset("mujica")
    for item in (*TINY_RUN, f"log_root={str(tmp_path)!r}", "constraints=('collision',)"):
        cfg = cfg.override(item)  # one --set at a time: a limit too many is only refused when P3O is built
    with pytest.raises(ConfigError, match="cost_limits has 3 values for 1 costs"):
        train(cfg)
    assert list(tmp_path.iterdir()) == []
    train(cfg.override("p3o.cost_limits=(0.05,)").override("p3o.kappa_schedule.held=(False,)"))  # and with its limit it trains


def test_the_torque_cap_is_the_motors_limit_without_the_envelope_only():
    from mujica.motor import Motor, MotorConfig, actuator_constants

    assert actuator_constants(MotorConfig(torque_cap=200.0)) == actuator_constants(MotorConfig())
    free = actuator_constants(MotorConfig(envelope=False, torque_cap=200.0))
    assert free["peak"] == (200.0,) * robot.NUM_JOINTS
    assert free["R"] == actuator_constants(MotorConfig(envelope=False))["R"]  # the motors' own constants
    motor = Motor(MotorConfig(envelope=False, torque_cap=200.0), 1)
    target = torch.tensor([robot.DEFAULT_JOINT_POS])
    q = target.clone()
    q[0, 1] -= 2.0  # 80 N*m asked of a thigh: more than its 23.7 peak, under the cap
    out = motor(target, q, torch.zeros(1, 16), torch.ones(1, 16))
    assert float(out.applied[0, 1]) == pytest.approx(80.0) and bool(out.at_limit[0, 1])


# --- configs saved before these fields ----------------------------------------------------------------------
def test_a_config_saved_before_the_method_fields_reads_as_ours():
    saved = preset("cpu").to_dict()
    del saved["constraints"], saved["estimator"]["heads"], saved["env"]["obs"]["skill_indicator"]
    del saved["env"]["motor"]["torque_cap"]
    for field in ("model", "decoder_dims", "reconstruction_weight", "kl_weight"):  # DreamWaQ's (issue 16)
        del saved["estimator"][field]
    for skill, weights in saved["env"]["rewards"].items():
        if isinstance(weights, dict):  # only the terms each skill had then
            for term in [t for t, w in weights.items() if w == 0.0 and not (skill == "move" and t == "leg_pose")]:
                del weights[term]
    # constraints absent meant the two costs over every skill, as before the recipe split them
    assert TrainConfig.from_dict(json.loads(json.dumps(saved))) == dataclasses.replace(
        preset("cpu"), constraints=TrainConfig().constraints)


# --- mujica bench methods ------------------------------------------------------------------------------------
def test_bench_methods_trains_each_at_one_budget_resumes_evaluates_and_reports(tmp_path, capsys):
    from mujica.bench import bench_methods
    from mujica.evaluate.run import EvalConfig

    tiny = tuple(t for t in TINY_RUN if not t.startswith("iterations="))
    per_iteration = 16 * 8  # env.num_envs x num_steps_per_env of TINY_RUN
    kwargs = dict(methods=("mujica", "vanilla-ppo"), seeds=1, out=str(tmp_path), overrides=tiny, quiet=True,
                  eval_cfg=EvalConfig(tasks=("stairs_recovery",), levels=(1,), seeds=1, robots=1, num_threads=1),
                  sequential_episodes=1)
    first = bench_methods(steps=2 * per_iteration, **kwargs)
    assert set(first["runs"]) == {"mujica-seed0", "vanilla-ppo-seed0"}
    assert {r["budget"]["env_steps"] for r in first["runs"].values()} == {2 * per_iteration}
    report = open(first["report"]).read()
    assert "mujica seed 0" in report and "vanilla-ppo seed 0" in report
    assert os.path.isfile(os.path.join(tmp_path, "eval", "mujica-seed0", "sequential.json"))  # Table III's row
    assert not os.path.exists(os.path.join(tmp_path, "eval", "vanilla-ppo-seed0", "sequential.json"))
    stamp = {k: os.path.getmtime(os.path.join(tmp_path, "eval", k, "results.json")) for k in first["runs"]}
    # again at the same budget: nothing trains, nothing is evaluated again
    again = bench_methods(steps=2 * per_iteration, **kwargs)
    assert {k: r["run_dir"] for k, r in again["runs"].items()} == {k: r["run_dir"] for k, r in first["runs"].items()}
    assert stamp == {k: os.path.getmtime(os.path.join(tmp_path, "eval", k, "results.json")) for k in first["runs"]}
    # a larger budget resumes the same runs and evaluates them again
    more = bench_methods(steps=3 * per_iteration, **kwargs)
    for key, run in more["runs"].items():
        assert run["run_dir"] == first["runs"][key]["run_dir"] and run["budget"]["iterations"] == 3
    saved = json.load(open(os.path.join(tmp_path, "eval", "mujica-seed0", "results.json")))
    assert saved["policy"]["budget"]["iterations"] == 3


def test_bench_methods_refuses_an_unknown_method_or_no_budget_before_any_work(tmp_path):
    from mujica.bench import bench_methods

    with pytest.raises(ConfigError, match="rma"):
        bench_methods(("rma",), steps=100, out=str(tmp_path))
    with pytest.raises(ConfigError, match="one budget"):
        bench_methods(("mujica",), out=str(tmp_path))
    with pytest.raises(ConfigError, match="one budget"):
        bench_methods(("mujica",), steps=100, budget_minutes=1.0, out=str(tmp_path))
    assert list(tmp_path.iterdir()) == []
