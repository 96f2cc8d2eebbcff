import math

import pytest

from sim.motor import MotorParams, PanMotor


def lag_integrator_step_response(t_s: float, u: float, p: MotorParams) -> float:
    """pan(t) for a step command u at rest: K_A u (t - T_A (1 - e^(-t / T_A)))."""
    return p.K_A * u * (t_s - p.T_A_s * (1.0 - math.exp(-t_s / p.T_A_s)))


@pytest.mark.parametrize("rate_hz", [565.0, 100.0, 2000.0])
def test_step_response_matches_the_first_order_lag_integrator(rate_hz: float) -> None:
    params = MotorParams()
    motor = PanMotor(params)
    dt = 1.0 / rate_hz
    u = 0.05  # deg: 2.75 deg/s at steady state
    for n in range(1, int(0.3 * rate_hz)):
        pan = motor.step(u, dt)
        expected = lag_integrator_step_response(n * dt, u, params)
        assert pan == pytest.approx(expected, rel=0.01, abs=1e-9)
    assert motor.velocity_dps == pytest.approx(params.K_A * u, rel=1e-3)


def test_time_constant() -> None:
    params = MotorParams(T_A_s=0.04, K_A=30.0)
    motor = PanMotor(params)
    t = 0.0
    while t < params.T_A_s - 1e-12:
        motor.step(1.0, 0.001)
        t += 0.001
    assert motor.velocity_dps == pytest.approx(30.0 * (1 - math.exp(-1)), rel=1e-6)


def test_mechanical_stop() -> None:
    motor = PanMotor(MotorParams(pan_limit_deg=10.0))
    for _ in range(2000):
        motor.step(1.0, 0.001)
    assert motor.pan_deg == 10.0 and motor.velocity_dps == 0.0 and motor.at_stop


@pytest.mark.parametrize("kwargs", [{"T_A_s": 0.0}, {"K_A": -1.0}, {"pan_limit_deg": 0.0}])
def test_bad_motor_parameters(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        MotorParams(**kwargs)


LIMITED = MotorParams(T_A_s=0.0223, K_A=54.1, max_velocity_dps=60.0, max_acceleration_dps2=600.0)


def test_the_velocity_limit_clips_the_commanded_velocity() -> None:
    motor = PanMotor(LIMITED)
    for _ in range(1000):  # 1 s of a command asking for 108 deg/s (short of the stop)
        motor.step(2.0, 0.001)
        assert abs(motor.velocity_dps) <= 60.0 + 1e-9
    assert motor.velocity_dps == pytest.approx(60.0) and motor.velocity_limited
    motor.step(0.5, 0.001)  # 27 deg/s: within the limit
    assert not motor.velocity_limited


def test_the_acceleration_limit_ramps_then_the_lag_takes_over() -> None:
    motor = PanMotor(LIMITED)
    # 0.5 deg asks for 27 deg/s: the lag's 1211 deg/s^2 at rest is over the limit, so the
    # velocity ramps at 600 deg/s^2 until the lag asks for less (27 - v = 600 x T_A).
    ramp_end_s = (27.05 - 600.0 * LIMITED.T_A_s) / 600.0
    t = 0.0
    while t + 0.0005 <= ramp_end_s:
        motor.step(0.5, 0.0005)
        t += 0.0005
        assert motor.velocity_dps == pytest.approx(600.0 * t) and motor.acceleration_limited
    for _ in range(400):
        motor.step(0.5, 0.0005)
    assert not motor.acceleration_limited
    assert motor.velocity_dps == pytest.approx(27.05, rel=1e-3)


@pytest.mark.parametrize("command_deg", [0.5, 2.0, -3.0])
def test_a_limited_step_is_exact_at_any_rate(command_deg: float) -> None:
    # The piecewise solution does not depend on how the time is cut.
    coarse, fine = PanMotor(LIMITED), PanMotor(LIMITED)
    for _ in range(50):
        coarse.step(command_deg, 0.004)
        for _ in range(8):
            fine.step(command_deg, 0.0005)
    assert coarse.pan_deg == pytest.approx(fine.pan_deg, rel=1e-9, abs=1e-12)
    assert coarse.velocity_dps == pytest.approx(fine.velocity_dps, rel=1e-9, abs=1e-12)
