"""Learning checks (slow: run with `pytest -m slow`, 30 to 65 minutes each on 2 cores).

The environment issue's floor: 30 minutes of training tracks commands up to 1 m/s within 0.25 m/s
with under 5% falls; the learning issue's: the estimator beats predicting zero and chance on
held-out robots, and P3O's constraint cuts DC-motor violations to a third of PPO's."""

import os

import pytest

from mujica.bench import bench_constraint, bench_learn
from mujica.evaluate.run import EvalConfig, evaluate_policy


@pytest.mark.slow
def test_p3o_with_the_estimator_learns_flat_ground_moving_in_30_minutes(tmp_path):
    result = bench_learn(minutes=30.0, log_root=str(tmp_path), preset_name="flat")
    print(result)
    assert result["lin_vel_error"] <= 0.25
    assert result["fall_rate"] < 0.05
    assert result["estimator_velocity_error"] < 0.5 * result["zero_velocity_error"]
    assert result["estimator_collision_accuracy"] > result["collision_base_rate"]
    # the evaluation issue's floor: this flat-ground policy holds 1 m/s on slope moving, level 1
    cfg = EvalConfig(tasks=("slope_moving",), levels=(1,))
    cell = evaluate_policy(os.path.join(result["log_dir"], "policy.pt"), str(tmp_path / "eval"), cfg)["cells"][0]
    print(cell)
    assert cell["success"] >= 0.8


@pytest.mark.slow
def test_rsl_rl_ppo_baseline_learns_flat_ground_moving_in_30_minutes(tmp_path):
    result = bench_learn(minutes=30.0, log_root=str(tmp_path), preset_name="flat-ppo")
    print(result)
    assert result["lin_vel_error"] <= 0.25
    assert result["fall_rate"] < 0.05


@pytest.mark.slow
def test_p3o_violates_the_dc_motor_envelope_a_third_as_often_as_ppo_at_comparable_tracking(tmp_path, monkeypatch):
    """60 minutes each, side by side on one core each, then evaluated on unseen robots (65 min in all)."""
    monkeypatch.chdir(tmp_path)  # the runs and the plot go here
    result = bench_constraint(minutes=60.0)
    print(result)
    p3o, ppo = result["p3o"], result["ppo"]
    # the policy as trained (actions sampled): the expectation P3O's constraint bounds
    assert result["sampled_violation_ratio"] <= 1 / 3
    # comparable tracking: P3O's errors at most a quarter larger than PPO's, falls still rare
    for mode_p3o, mode_ppo in ((p3o, ppo), (p3o["sampled"], ppo["sampled"])):
        assert mode_p3o["lin_vel_error"] <= 1.25 * mode_ppo["lin_vel_error"]
        assert mode_p3o["fall_rate"] < 0.05
    # the mean action (deployment) saturates rarely for both; P3O's still clearly less often
    assert result["violation_ratio"] <= 0.5
