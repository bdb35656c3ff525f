"""Learning checks (slow: run with `pytest -m slow`). The issue's floor: 30 minutes of training
on 2 cores tracks commands up to 1 m/s within 0.25 m/s, with under 5% falls."""

import pytest

from mujica.bench import bench_learn


@pytest.mark.slow
def test_flat_ground_moving_learns_in_30_minutes(tmp_path):
    result = bench_learn(minutes=30.0, log_root=str(tmp_path))
    print(result)
    assert result["lin_vel_error"] <= 0.25
    assert result["fall_rate"] < 0.05
