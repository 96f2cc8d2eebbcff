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
