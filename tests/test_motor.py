"""The DC-motor envelope, checked against MuJoCo's own <dcmotor>, and the PD law."""

import math

import mujoco
import pytest
import torch

from mujica import robot
from mujica.motor import Motor, MotorConfig, calf_factor, torque_limits


def limits_at(speed: float, joint: int, q: float = 0.0, **kw):
    q_all = torch.zeros(1, 16)
    q_all[0, joint] = q
    qd = torch.zeros(1, 16)
    qd[0, joint] = speed
    lo, hi = torque_limits(q_all, qd, **kw)
    return float(lo[0, joint]), float(hi[0, joint])


def test_shape_and_order():
    lo, hi = torque_limits(torch.zeros(5, 16), torch.zeros(5, 16))
    assert lo.shape == hi.shape == (5, 16)
    # SDK order: FR, FL, RR, RL x (hip, thigh, calf), then 4 wheels. Only the calves (2, 5, 8, 11)
    # have a 35.55 N*m peak (scaled by their angle: 34.93 cos(-1.5 + 1.5945) at the standing pose)
    # and a 20.07 rad/s no-load speed; every other joint 23.7 N*m and 30.1 rad/s.
    q = torch.tensor([[0.0, 0.8, -1.5] * 4 + [0.0] * 4])
    calf = 34.93 * math.cos(-1.5 + 1.5945)  # 34.77 N*m
    _, hi = torque_limits(q, torch.zeros(1, 16))
    assert hi[0].tolist() == pytest.approx([calf if j in (2, 5, 8, 11) else 23.7 for j in range(16)], rel=1e-5)
    # at 25 rad/s: 2 x 23.7 x (1 - 25 / 30.1) = 8.03 N*m left; a calf is past its no-load speed and brakes
    _, hi = torque_limits(q, torch.full((1, 16), 25.0))
    fast = [2 * calf * (1 - 25 / 20.07) if j in (2, 5, 8, 11) else 2 * 23.7 * (1 - 25 / 30.1) for j in range(16)]
    assert hi[0].tolist() == pytest.approx(fast, rel=1e-5)
    assert float(hi[0, 2]) < 0 < float(hi[0, 1])


@pytest.mark.parametrize("joint", [0, 1, 12])
def test_flat_then_linear(joint):
    assert limits_at(0.0, joint)[1] == pytest.approx(23.7)
    assert limits_at(15.05, joint)[1] == pytest.approx(23.7, abs=1e-3)  # knee at half no-load speed
    assert limits_at(22.575, joint)[1] == pytest.approx(23.7 / 2, rel=1e-4)  # halfway down the slope
    assert limits_at(30.1, joint)[1] == pytest.approx(0.0, abs=1e-4)  # no-load speed
    assert limits_at(-22.575, joint)[0] == pytest.approx(-23.7 / 2, rel=1e-4)  # mirrored for -qd


@pytest.mark.parametrize("speed", [5.0, 20.0, 29.0])
def test_braking_has_full_torque(speed):
    lo, hi = limits_at(speed, 1)
    assert lo == pytest.approx(-23.7)  # torque against the motion
    lo, hi = limits_at(-speed, 1)
    assert hi == pytest.approx(23.7)


def test_knee_point_is_a_parameter():
    assert limits_at(20.0, 0, knee_fraction=0.7)[1] == pytest.approx(23.7)
    assert limits_at(20.0, 0, knee_fraction=0.5)[1] < 23.7


def test_calf_scaled_by_angle_as_in_fig3():
    calf = robot.CALF_IDS[0]
    for angle, chart in [(-2.72, 15.0), (-2.09, 30.0), (-1.78, 35.0), (-0.84, 25.0)]:
        assert limits_at(0.0, calf, q=angle)[1] == pytest.approx(chart, abs=1.5)
    # the whole curve is scaled: at 13 rad/s the chart reads 25 N*m at -1.47 rad
    assert limits_at(13.0, calf, q=-1.47)[1] == pytest.approx(25.0, abs=1.5)
    assert limits_at(20.07, calf, q=-1.47)[1] == pytest.approx(0.0, abs=1e-3)
    assert float(calf_factor(torch.tensor(-1.59))) == pytest.approx(34.93 / 35.55, abs=1e-3)


def test_envelope_off_keeps_constant_cap():
    lo, hi = limits_at(29.0, 1, envelope=False)
    assert (lo, hi) == pytest.approx((-23.7, 23.7))
    assert limits_at(29.0, 2, q=-2.7, envelope=False)[1] == pytest.approx(35.55)


def dcmotor_force(peak: float, no_load: float, knee: float, speed: float, command: float) -> float:
    """Torque delivered by MuJoCo's <dcmotor> with a current-limited driver (peak torque) whose
    stall torque puts the back-EMF line through (knee * no_load, peak)."""
    stall = peak / (1.0 - knee)
    volts = 48.0
    xml = f"""<mujoco><worldbody><body><joint name="j" axis="0 1 0"/><geom size="0.1" mass="1"/></body></worldbody>
    <actuator><dcmotor joint="j" input="ff" nominal="{volts} {stall} {no_load}" saturation="{peak} 0 0"
     controller="0 0 0 0 0 {volts}"/></actuator></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    data.qvel[0] = speed
    data.ctrl[0] = command
    mujoco.mj_forward(model, data)
    return float(data.actuator_force[0])


@pytest.mark.parametrize("joint", [robot.HIP_IDS[0], robot.THIGH_IDS[1], robot.WHEEL_IDS[2]])
@pytest.mark.parametrize("knee", [0.5, 0.3])
def test_matches_mujoco_dcmotor_at_every_speed(joint, knee):
    peak, no_load = robot.PEAK_TORQUE[joint], robot.NO_LOAD_SPEED[joint]
    for speed in torch.linspace(-45.0, 45.0, 61).tolist():
        lo, hi = limits_at(speed, joint, knee_fraction=knee)
        assert hi == pytest.approx(dcmotor_force(peak, no_load, knee, speed, 1e4), abs=1e-3), speed
        assert lo == pytest.approx(dcmotor_force(peak, no_load, knee, speed, -1e4), abs=1e-3), speed


def test_pd_signs_and_gain():
    motor = Motor(MotorConfig(kp=40.0, kd=1.0, wheel_kd=0.5), 1)
    target = motor.targets(torch.zeros(1, 16))
    q = target.clone()
    q[0, 1] += 0.1  # thigh past its target: pulled back
    qd = torch.zeros(1, 16)
    qd[0, 2] = 2.0  # calf moving: damped
    qd[0, 12] = -3.0  # wheel slower than its target of 0: driven forward
    gain = torch.ones(1, 16)
    tau = motor.desired_torque(target, q, qd, gain)
    assert float(tau[0, 1]) == pytest.approx(-4.0)
    assert float(tau[0, 2]) == pytest.approx(-2.0)
    assert float(tau[0, 12]) == pytest.approx(1.5)
    assert torch.allclose(motor.desired_torque(target, q, qd, 1.2 * gain), 1.2 * tau)
    wheel_target = motor.targets(torch.full((1, 16), 0.5))
    assert float(wheel_target[0, 12]) == pytest.approx(5.0)  # wheel action scale 10 rad/s
    assert float(wheel_target[0, 0]) == pytest.approx(0.125)  # hip: default 0 + 0.25 * 0.5


def test_applied_is_clipped_and_limit_flagged():
    motor = Motor(MotorConfig(), 1)
    target = motor.targets(torch.zeros(1, 16))
    q = target.clone()
    q[0, 0] += 1.0  # 40 N*m desired on the hip, beyond its 23.7 peak
    qd = torch.zeros(1, 16)
    qd[0, 3] = 25.0  # FL hip spinning fast: its limit in that direction has fallen to ~8 N*m
    out = motor(target, q, qd, torch.ones(1, 16))
    assert float(out.desired[0, 0]) == pytest.approx(-40.0)
    assert float(out.applied[0, 0]) == pytest.approx(-23.7)
    assert bool(out.at_limit[0, 0]) and not bool(out.at_limit[0, 1])
    off = Motor(MotorConfig(envelope=False), 1)
    qd2 = torch.zeros(1, 16)
    qd2[0, 1] = 28.0
    q2 = target.clone()
    q2[0, 1] -= 1.0  # wants 40 - 28 = +12 N*m at 28 rad/s: over the envelope (~3 N*m), under the cap
    out = off(target, q2, qd2, torch.ones(1, 16))
    assert float(out.applied[0, 1]) == pytest.approx(float(out.desired[0, 1]))
    assert bool(out.at_limit[0, 1])  # still counted against the envelope (paper's ablation metric)


def test_the_models_dc_motors_give_the_reference_torque_point_by_point():
    """MuJoCo's <dcmotor>s of the MJCF, with mujica.motor's per-robot parameters (randomized gains,
    motors off, the calf's limit at its angle), against Motor's PD-then-envelope law: over random
    joint angles, speeds in [-45, 45] rad/s and position errors in [-1, 1] rad, every joint."""
    from mujica.sim import ResetState, make_simulator

    n = 600
    g = torch.Generator().manual_seed(0)
    u = lambda *shape: 2 * torch.rand(*shape, generator=g) - 1  # noqa: E731
    q = torch.tensor(robot.DEFAULT_JOINT_POS) + 0.6 * u(n, 16)
    q[:, list(robot.CALF_IDS)] = -2.6 + 1.7 * torch.rand(n, 4, generator=g)  # across the calf's range
    qd = 45.0 * u(n, 16)
    gain = 0.8 + 0.4 * torch.rand(n, 16, generator=g)
    active = torch.rand(n, generator=g) > 0.2
    sim = make_simulator("cpu", robot.model_path(), n, num_threads=1)
    sim.reset(torch.arange(n), ResetState(torch.tensor([[0.0, 0.0, 2.0]]).expand(n, 3), torch.tensor([[1.0, 0, 0, 0]]).expand(n, 4),
                                          q, qd, torch.zeros(n, 3), torch.zeros(n, 3)))
    motor = Motor(MotorConfig(), n)
    motor.write(sim, gain, active, q)
    target = torch.where(motor.is_leg, q + u(n, 16), qd + 10.0 * u(n, 16))
    sim.step(target, 1)  # the force of this substep is computed at (q, qd)
    length, velocity = sim.actuator_state
    assert torch.allclose(length, q, atol=1e-6) and torch.allclose(velocity, qd, atol=1e-4)
    reference = torch.where(active[:, None], motor(target, q, qd, gain).applied, 0.0)  # off: no torque at all
    assert float((sim.applied_torque - reference).abs().max()) < 1e-4
    saturated = motor.saturation(target, q, qd, gain)[1] & active[:, None]
    assert 0.05 < float(saturated.float().mean()) < 0.95  # the points cover both sides of the envelope


def test_excess_grows_past_the_envelope_where_the_limit_count_is_flat():
    """Motor.excess (the torque_excess reward's): 0 inside the envelope, the overshoot in peak torques past
    it, so a target 2 rad away is told apart from one 1 rad away while both count one joint at the limit."""
    motor = Motor(MotorConfig(kp=40.0, kd=0.0), 1)
    target = motor.targets(torch.zeros(1, 16))
    qd, gain = torch.zeros(1, 16), torch.ones(1, 16)
    out = []
    for err in (0.5, 1.0, 2.0):  # hip desired 20, 40, 80 N*m against its 23.7 peak
        q = target.clone()
        q[0, 0] -= err
        desired, at = motor.saturation(target, q, qd, gain)
        excess = motor.excess(desired, q, qd)
        assert torch.equal(excess[0, 1:], torch.zeros(15))
        out.append((bool(at[0, 0]), float(excess[0, 0])))
    assert out[0] == (False, 0.0)
    assert out[1][0] and out[2][0]  # both at the limit ...
    assert out[1][1] == pytest.approx((40.0 - 23.7) / 23.7) and out[2][1] == pytest.approx((80.0 - 23.7) / 23.7)
    q = target.clone()
    q[0, 0] += 2.0  # the other side
    assert float(motor.excess(motor.saturation(target, q, qd, gain)[0], q, qd)[0, 0]) == pytest.approx(out[2][1])


def test_action_envelope_is_the_first_substeps_torque_as_an_affine_function_of_the_action():
    """Motor.action_envelope (P3O's envelope loss): slope * action + offset is desired_torque at the
    targets of that action, and lo / hi are torque_limits, all in peak torques."""
    g = torch.Generator().manual_seed(3)
    motor = Motor(MotorConfig(), 5)
    q = torch.tensor(robot.DEFAULT_JOINT_POS) + 0.5 * torch.randn(5, 16, generator=g)
    qd = 8.0 * torch.randn(5, 16, generator=g)
    gain = 0.8 + 0.4 * torch.rand(5, 16, generator=g)
    action = torch.randn(5, 16, generator=g)
    slope, offset, lo, hi = motor.action_envelope(q, qd, gain).unbind(1)
    peak = torch.tensor(robot.PEAK_TORQUE)
    desired = motor.desired_torque(motor.targets(action), q, qd, gain)
    torch.testing.assert_close((slope * action + offset) * peak, desired, rtol=0, atol=1e-4)
    limits = torque_limits(q, qd)
    torch.testing.assert_close(lo * peak, limits[0]), torch.testing.assert_close(hi * peak, limits[1])
    assert float(((slope * action + offset) - hi).clamp(min=0).sum()) > 0  # some joints past it
