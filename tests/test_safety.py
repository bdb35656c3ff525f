"""The deploy safety layer, by fault injection on constructed states: no simulator, no robot."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mujica import robot
from mujica.deploy.safety import Mode, SafetyLayer
from mujica.deploy.types import LowState
from mujica.env.config import EnvConfig
from mujica.learn.policy import policy_spec
from mujica.motor import torque_limits

DT = 0.02
STAND = np.array(robot.DEFAULT_JOINT_POS)
LEGS = robot.NUM_LEG_JOINTS
THIGH, CALF, HIP, WHEEL = robot.THIGH_IDS[0], robot.CALF_IDS[0], robot.HIP_IDS[0], robot.WHEEL_IDS[0]


@pytest.fixture(scope="module")
def spec():
    return policy_spec(EnvConfig(), algo="p3o", actor_hidden_dims=(32,), estimator=None)


def state(t, q=STAND, qd=None):
    return LowState(stamp=t, joint_pos=np.array(q, dtype=float),
                    joint_vel=np.zeros(robot.NUM_JOINTS) if qd is None else np.array(qd, dtype=float))


def limits(q, qd, spec):
    lo, hi = torque_limits(torch.tensor(q)[None], torch.tensor(qd)[None], spec["motor"]["knee_fraction"])
    return lo[0].numpy(), hi[0].numpy()


def in_policy(spec, **kw):
    """A layer walked through the sequence to POLICY at t = 2.0 s, and its log."""
    lines = []
    layer = SafetyLayer(spec, log=lines.append, **kw)
    layer.start(0.0)
    layer.command(0.0, state(0.0))
    layer.command(2.0, state(2.0))
    assert layer.mode is Mode.POLICY
    return layer, lines


def assert_damping(cmd, kd=2.0, wheel_kd=0.5):
    assert np.all(cmd.kp == 0) and np.all(cmd.kd[:LEGS] == kd) and np.all(cmd.kd[LEGS:] == wheel_kd)
    assert np.all(cmd.q == 0) and np.all(cmd.dq == 0) and np.all(cmd.tau == 0)


def test_the_full_sequence(spec):
    lines = []
    layer = SafetyLayer(spec, log=lines.append)
    assert layer.mode is Mode.ZERO_TORQUE
    q0 = STAND.copy()
    q0[:LEGS] += np.tile([0.1, -0.2, 0.15], 4)  # near the stand pose: the torque limit does not bite
    for t in (0.0, 0.02, 0.04):  # zero torque until start, states or none
        cmd = layer.command(t, state(t, q0) if t else None)
        for field in (cmd.q, cmd.dq, cmd.kp, cmd.kd, cmd.tau):
            assert np.all(field == 0)
    assert not lines  # a missing state in ZERO_TORQUE is no fault
    assert layer.start(0.1)
    cmd = layer.command(0.1, state(0.1, q0))  # the angles read at its first step
    np.testing.assert_allclose(cmd.q[:LEGS], q0[:LEGS])
    cmd = layer.command(1.1, state(1.1, q0))  # half time: halfway
    np.testing.assert_allclose(cmd.q[:LEGS], (q0[:LEGS] + STAND[:LEGS]) / 2)
    assert np.all(cmd.kp[:LEGS] == layer.stand_kp) and np.all(cmd.kd[:LEGS] == layer.stand_kd)  # the stand-up's gains
    assert np.all(cmd.kp[LEGS:] == 0) and np.all(cmd.dq[LEGS:] == 0)
    assert np.all(cmd.kd[LEGS:] == spec["action"]["wheel_kd"])
    assert layer.limited == 0
    policy = np.concatenate([STAND[:LEGS] + 0.05, np.full(4, 3.0)])
    cmd = layer.command(1.5, state(1.5), policy)  # targets during the stand-up are ignored
    assert layer.mode is Mode.STAND_UP and not np.allclose(cmd.q[:LEGS], policy[:LEGS])
    cmd = layer.command(2.1, state(2.1))  # the end: the stand pose, then POLICY by itself
    np.testing.assert_allclose(cmd.q[:LEGS], STAND[:LEGS])
    assert layer.mode is Mode.POLICY
    cmd = layer.command(2.12, state(2.12), policy)  # a safe target passes unchanged
    np.testing.assert_array_equal(cmd.q[:LEGS], policy[:LEGS])
    np.testing.assert_array_equal(cmd.dq[LEGS:], policy[LEGS:])
    assert np.all(cmd.q[LEGS:] == 0) and np.all(cmd.tau == 0) and layer.limited == 0 and layer.clamped == 0
    layer.stop(2.2)
    assert_damping(layer.command(2.22, state(2.22), policy))
    assert [(f, t) for _, f, t, _ in layer.transitions] == [
        (Mode.ZERO_TORQUE, Mode.STAND_UP), (Mode.STAND_UP, Mode.POLICY), (Mode.POLICY, Mode.DAMPING)]
    assert lines == ["t=0.100 ZERO_TORQUE -> STAND_UP: start", "t=2.100 STAND_UP -> POLICY: stand-up done",
                     "t=2.200 POLICY -> DAMPING: stop"]


def test_engage_policy_before_the_stand_up_ends_is_refused(spec):
    lines = []
    layer = SafetyLayer(spec, log=lines.append, auto_engage=False)
    assert not layer.engage_policy(0.0)  # not even standing up
    layer.start(0.0)
    layer.command(0.0, state(0.0))
    assert not layer.engage_policy(1.0)
    assert layer.mode is Mode.STAND_UP
    assert lines[-1] == "t=1.000 engage_policy refused: stand-up not finished"
    layer.command(2.5, state(2.5))
    assert layer.mode is Mode.STAND_UP  # without auto_engage it holds the stand pose
    assert layer.engage_policy(2.5) and layer.mode is Mode.POLICY
    assert layer.transitions[-1] == (2.5, Mode.STAND_UP, Mode.POLICY, "policy engaged")


def test_a_stale_state_means_damping_with_the_logged_cause(spec):
    layer, lines = in_policy(spec)
    cmd = layer.command(2.1, state(2.1 - 0.063), STAND)
    assert_damping(cmd)
    assert layer.mode is Mode.DAMPING
    assert lines[-1] == "t=2.100 POLICY -> DAMPING: stale state (63 ms without LowState)"
    assert layer.transitions[-1] == (2.1, Mode.POLICY, Mode.DAMPING, "stale state (63 ms without LowState)")
    n = len(lines)
    assert_damping(layer.command(2.12, state(2.12), STAND))  # a fresh state again does not leave DAMPING
    assert len(lines) == n


def test_no_state_in_policy_means_damping(spec):
    layer, lines = in_policy(spec, damping_kd=3.0)
    assert_damping(layer.command(2.08, None, STAND), kd=3.0)
    assert lines[-1] == "t=2.080 POLICY -> DAMPING: stale state (80 ms without LowState)"


def test_a_stale_state_during_the_stand_up_means_damping(spec):
    layer = SafetyLayer(spec, log=lambda line: None)
    layer.start(0.0)
    assert_damping(layer.command(0.0, None))
    assert layer.transitions[-1][1:3] == (Mode.STAND_UP, Mode.DAMPING)


@pytest.mark.parametrize("field, index", [("joint_pos", 3), ("joint_vel", 14), ("imu_quat", 0), ("imu_gyro", 2)])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_state_means_damping(spec, field, index, bad):
    layer, lines = in_policy(spec)
    s = state(2.02)
    getattr(s, field)[index] = bad
    assert_damping(layer.command(2.02, s, STAND))
    assert lines[-1] == f"t=2.020 POLICY -> DAMPING: non-finite state ({field}[{index}])"


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_targets_mean_damping(spec, bad):
    layer, lines = in_policy(spec)
    targets = STAND.copy()
    targets[WHEEL] = bad
    assert_damping(layer.command(2.02, state(2.02), targets))
    assert lines[-1] == "t=2.020 POLICY -> DAMPING: non-finite policy target (joint 12, FR_wheel_joint)"


def test_missing_or_misshapen_targets_in_policy_mean_damping(spec):
    layer, lines = in_policy(spec)
    assert_damping(layer.command(2.02, state(2.02), None))
    assert lines[-1].endswith("POLICY -> DAMPING: no policy targets")
    layer, lines = in_policy(spec)
    assert_damping(layer.command(2.02, state(2.02), STAND[:LEGS]))
    assert lines[-1].endswith("policy targets of shape (12,), not (16,)")


def test_targets_out_of_the_joint_ranges_are_clamped(spec):
    layer, lines = in_policy(spec)
    q = STAND.copy()
    q[HIP], q[CALF] = 1.0, -2.6  # near their limits, so the clamped targets imply small torques
    targets = q.copy()
    targets[HIP], targets[CALF], targets[WHEEL] = 3.0, -3.5, 40.0
    cmd = layer.command(2.02, state(2.02, q), targets)
    assert cmd.q[HIP] == pytest.approx(1.0472) and cmd.q[CALF] == pytest.approx(-2.7227)
    assert cmd.dq[WHEEL] == pytest.approx(robot.NO_LOAD_SPEED[WHEEL])
    assert layer.clamped == 3 and layer.limited == 0
    assert layer.mode is Mode.POLICY and len(lines) == 2  # a clamp, not a fault


def test_torque_limiting_on_a_thigh_at_rest(spec):
    layer, _ = in_policy(spec)
    kp, kd = spec["action"]["kp"], spec["action"]["kd"]
    q, qd = STAND.copy(), np.zeros(robot.NUM_JOINTS)
    targets = STAND.copy()
    targets[THIGH] = q[THIGH] + 100.0 / kp  # 100 N*m, over the 23.7 peak
    cmd = layer.command(2.02, state(2.02, q, qd), targets)
    tau = kp * (cmd.q[THIGH] - q[THIGH]) - kd * qd[THIGH]
    assert tau == pytest.approx(limits(q, qd, spec)[1][THIGH], abs=1e-6)
    assert layer.limited == 1 and layer.mode is Mode.POLICY


def test_torque_limiting_at_high_speed_follows_the_back_emf(spec):
    layer, _ = in_policy(spec)
    kp, kd = spec["action"]["kp"], spec["action"]["kd"]
    q, qd = STAND.copy(), np.zeros(robot.NUM_JOINTS)
    qd[THIGH] = 25.0  # past the knee speed: less torque in the direction of motion
    tau_min, tau_max = limits(q, qd, spec)
    assert tau_max[THIGH] < robot.PEAK_TORQUE[THIGH] - 10
    targets = STAND.copy()
    targets[THIGH] = q[THIGH] + (20.0 + kd * qd[THIGH]) / kp  # 20 N*m forward: within peak, past the envelope
    cmd = layer.command(2.02, state(2.02, q, qd), targets)
    tau = kp * (cmd.q[THIGH] - q[THIGH]) - kd * qd[THIGH]
    assert tau == pytest.approx(tau_max[THIGH], abs=1e-6)
    assert layer.limited == 1


def test_torque_limiting_on_the_wheels(spec):
    layer, _ = in_policy(spec)
    kw = spec["action"]["wheel_kd"]
    q, qd = STAND.copy(), np.zeros(robot.NUM_JOINTS)
    qd[robot.WHEEL_IDS[0]], qd[robot.WHEEL_IDS[1]] = 25.0, -25.0
    targets = STAND.copy()
    targets[robot.WHEEL_IDS[0]], targets[robot.WHEEL_IDS[1]] = -30.0, 30.0  # reversal: 27.5 N*m of braking
    targets[robot.WHEEL_IDS[2]] = 20.0  # 10 N*m from rest: fine
    tau_min, tau_max = limits(q, qd, spec)
    cmd = layer.command(2.02, state(2.02, q, qd), targets)
    tau = kw * (cmd.dq[LEGS:] - qd[LEGS:])
    assert tau[0] == pytest.approx(tau_min[robot.WHEEL_IDS[0]], abs=1e-6)
    assert tau[1] == pytest.approx(tau_max[robot.WHEEL_IDS[1]], abs=1e-6)
    assert cmd.dq[robot.WHEEL_IDS[2]] == 20.0
    assert layer.limited == 2
    layer.command(2.04, state(2.04, q, qd), targets)
    assert layer.limited_total == 4


def test_the_stand_up_is_torque_limited_too(spec):
    layer = SafetyLayer(spec, log=lambda line: None)
    lying = STAND.copy()
    lying[list(robot.CALF_IDS)] = -2.7  # folded calves, far from the stand pose's -1.5
    layer.start(0.0)
    layer.command(0.0, state(0.0, lying))
    cmd = layer.command(1.5, state(1.5, lying))  # the robot has not followed: a big error
    lo, hi = limits(lying, np.zeros(robot.NUM_JOINTS), spec)
    assert np.all(cmd.kp[:LEGS] == layer.stand_kp)
    tau = cmd.kp[:LEGS] * (cmd.q[:LEGS] - lying[:LEGS])  # at rest: the stand-up's own kp is the whole torque
    assert np.all(tau <= hi[:LEGS] + 1e-9) and np.all(tau >= lo[:LEGS] - 1e-9)
    assert np.any(np.isclose(tau, lo[:LEGS]) | np.isclose(tau, hi[:LEGS]))  # and some sit on the limit
    assert layer.limited == 4


def test_the_emergency_stop_latches(spec):
    layer, lines = in_policy(spec)
    layer.emergency_stop(2.05)
    assert layer.mode is Mode.ESTOP and lines[-1] == "t=2.050 POLICY -> ESTOP: emergency stop"
    for t in (2.06, 2.08, 2.1):
        assert_damping(layer.command(t, state(t), STAND))
    assert not layer.start(2.1) and not layer.engage_policy(2.1)
    layer.stop(2.1)
    assert layer.mode is Mode.ESTOP
    layer.reset(2.2)
    assert layer.mode is Mode.ZERO_TORQUE
    assert np.all(layer.command(2.2, state(2.2)).kd == 0)
    assert [(f, t) for _, f, t, _ in layer.transitions][-2:] == [
        (Mode.POLICY, Mode.ESTOP), (Mode.ESTOP, Mode.ZERO_TORQUE)]


def test_every_transition_is_logged_once(spec):
    layer, lines = in_policy(spec)
    layer.command(2.1, None)
    layer.start(2.2)
    layer.command(2.2, state(2.2))
    layer.emergency_stop(2.3)
    layer.reset(2.4)
    assert len(layer.transitions) == 6
    transitions = [line for line in lines if "->" in line]
    assert transitions == [f"t={t:.3f} {f.name} -> {to.name}: {why}" for t, f, to, why in layer.transitions]


def test_the_default_log_is_the_module_logger(spec, caplog):
    layer = SafetyLayer(spec)
    with caplog.at_level("INFO", logger="mujica.deploy.safety"):
        layer.start(1.0)
    assert caplog.messages == ["t=1.000 ZERO_TORQUE -> STAND_UP: start"]


def test_a_stop_from_another_thread_is_never_undone_by_the_auto_engage(spec):
    layer = SafetyLayer(spec, stand_s=0.1, log=lambda line: None)
    layer.start(0.0)
    layer.command(0.0, state(0.0))
    layer.stop(0.05)  # the operator, between two steps
    cmd = layer.command(0.2, state(0.2))  # the stand-up's end would engage the policy
    assert layer.mode is Mode.DAMPING
    assert_damping(cmd)


def test_an_imu_that_reads_no_rotation_is_a_fault(spec):
    layer, _ = in_policy(spec)
    bad = state(2.1)
    bad.imu_quat = np.zeros(4)
    assert_damping(layer.command(2.1, bad, STAND.copy()))
    assert "imu_quat" in layer.transitions[-1][3]
