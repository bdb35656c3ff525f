"""Learning checks (slow: run with `pytest -m slow`, about 30 minutes each on 2 cores).

The environment issue's floor: 30 minutes of training tracks commands up to 1 m/s within 0.25 m/s
with under 5% falls; the learning issue's: the estimator beats predicting zero and chance on
held-out robots."""

import pytest

from mujica.bench import bench_learn


@pytest.mark.slow
def test_p3o_with_the_estimator_learns_flat_ground_moving_in_30_minutes(tmp_path):
    result = bench_learn(minutes=30.0, log_root=str(tmp_path), algo="p3o")
    print(result)
    assert result["lin_vel_error"] <= 0.25
    assert result["fall_rate"] < 0.05
    assert result["estimator_velocity_error"] < 0.5 * result["zero_velocity_error"]
    assert result["estimator_collision_accuracy"] > result["collision_base_rate"]


@pytest.mark.slow
def test_rsl_rl_ppo_baseline_learns_flat_ground_moving_in_30_minutes(tmp_path):
    result = bench_learn(minutes=30.0, log_root=str(tmp_path), algo="ppo")
    print(result)
    assert result["lin_vel_error"] <= 0.25
    assert result["fall_rate"] < 0.05
