"""The target robot's motions: ruckig trajectories, the arm's limits, refusals."""

import math

import numpy as np
import pytest

from services.target_robot.core import (
    ArmKinematics,
    MotionGenerator,
    MotionRefused,
    MotionSpec,
    Setpoint,
    brake,
    check_motion,
    parse_motion,
)
from sim.puma560 import JOINT_SPEED_LIMITS_DPS
from sim.scene import FixationScene

DT = 1 / 250


@pytest.fixture(scope="module")
def arms() -> dict[float, ArmKinematics]:
    scene = FixationScene()

    def arm(radius_m: float) -> ArmKinematics:
        return ArmKinematics(lambda arc, q0: scene.solve_arc(arc, radius_m, initial_q=q0),
                             radius_m)

    return {radius_m: arm(radius_m) for radius_m in (1.34, 1.37)}


def points(spec: MotionSpec, arm: ArmKinematics, **kwargs: float) -> list[Setpoint]:
    return list(MotionGenerator(spec, arm, dt_s=DT, **kwargs))


def test_sinusoid_starts_and_ends_at_rest_without_a_jerk(arms: dict[float, ArmKinematics]
                                                         ) -> None:
    spec = MotionSpec(kind="sinusoid", radius_m=1.34, amplitude_deg=2.5, period_s=2.0,
                      cycles=3)
    path = points(spec, arms[1.34])
    arc = np.array([p.arc_deg for p in path])
    vel = np.array([p.velocity_dps for p in path])
    acc = np.array([p.acceleration_dps2 for p in path])
    assert abs(arc[0]) < 0.01 and abs(arc[-1]) < 1e-6 and abs(vel[-1]) < 1e-6
    jerk = np.diff(acc) / DT
    generator = MotionGenerator(spec, arms[1.34], dt_s=DT)
    assert np.max(np.abs(jerk)) <= generator.jerk_limit * 1.001  # jerk-limited throughout
    # In the motion's steady state it is the reference sinusoid -A cos(w t), to within 1 % of
    # the amplitude (less than one control step's worth of motion, A w dt = 1.3 %).
    motion = [i for i, p in enumerate(path) if p.phase == "motion"]
    w = 2 * math.pi / spec.period_s
    steady = motion[len(motion) // 3:]
    t = (np.array(steady) - motion[0] + 1) * DT
    assert np.max(np.abs(arc[steady] + 2.5 * np.cos(w * t))) < 0.01 * 2.5


def test_ramp_cruises_at_exactly_the_velocity_forward_and_back(
        arms: dict[float, ArmKinematics]) -> None:
    spec = MotionSpec(kind="ramp", radius_m=1.37, velocity_dps=16.0, arc_deg=20.0)
    checked = check_motion(spec, arms[1.37], start_radius_m=1.34, dt_s=DT)
    assert len(checked.cruise_s) == 2
    path = points(spec, arms[1.37], start_radius_m=1.34)
    assert path[0].phase == "to_radius" and path[0].radius_m < 1.35
    assert all(p.radius_m == 1.37 for p in path if p.phase != "to_radius")
    for (begin, end), direction in zip(checked.cruise_s, (1, -1), strict=True):
        cruise = path[round(begin / DT): round(end / DT)]
        assert all(p.velocity_dps == pytest.approx(direction * 16.0) for p in cruise)
        assert end - begin == pytest.approx((20.0 - 16.0**2 / 357.0) / 16.0, abs=0.1)
    motion = [p.arc_deg for p in path if p.phase == "motion"]
    assert max(motion) == pytest.approx(10.0, abs=1e-6)
    assert min(motion) == pytest.approx(-10.0, abs=1e-6)


@pytest.mark.parametrize("spec, words", [
    (MotionSpec(kind="sinusoid", radius_m=1.34, amplitude_deg=0.5, period_s=0.2),
     "arc acceleration of 493 deg/s^2"),
    (MotionSpec(kind="ramp", radius_m=1.37, velocity_dps=60.0), "arc velocity of 60 deg/s"),
    (MotionSpec(kind="sinusoid", radius_m=1.34, amplitude_deg=5.0, period_s=0.5),
     "arc velocity of 62.8 deg/s"),
])
def test_motions_beyond_the_arm_are_refused_by_how_much(
        arms: dict[float, ArmKinematics], spec: MotionSpec, words: str) -> None:
    with pytest.raises(MotionRefused, match="% too much") as refused:
        check_motion(spec, arms[spec.radius_m])
    assert words in str(refused.value)


def test_the_papers_tables_are_within_the_arm(arms: dict[float, ArmKinematics]) -> None:
    table1 = {5.0: (10, 9, 8, 7, 6, 5), 2.5: (4, 3, 2), 1.0: (1, 0.9, 0.8, 0.7, 0.6),
              0.5: (0.5, 0.4, 0.3)}
    for amplitude, periods in table1.items():
        for period in periods:
            check_motion(MotionSpec(kind="sinusoid", radius_m=1.34, amplitude_deg=amplitude,
                                    period_s=period, cycles=2), arms[1.34])
    for velocity in (2, 10, 22, 32):  # Table 2's range
        check_motion(MotionSpec(kind="ramp", radius_m=1.37, velocity_dps=velocity), arms[1.37])


def test_joint_rates_stay_within_limits_on_an_accepted_motion(
        arms: dict[float, ArmKinematics]) -> None:
    spec = MotionSpec(kind="ramp", radius_m=1.37, velocity_dps=32.0)
    check_motion(spec, arms[1.37])
    path = points(spec, arms[1.37])
    vel, _ = arms[1.37].joint_rates(np.array([p.arc_deg for p in path]),
                                    np.array([p.velocity_dps for p in path]),
                                    np.array([p.acceleration_dps2 for p in path]))
    assert np.all(np.max(np.abs(vel), axis=0) <= np.array(JOINT_SPEED_LIMITS_DPS))


def test_brake_comes_to_rest(arms: dict[float, ArmKinematics]) -> None:
    spec = MotionSpec(kind="ramp", radius_m=1.37, velocity_dps=20.0)
    generator = MotionGenerator(spec, arms[1.37], dt_s=DT)
    stop = list(brake(Setpoint(2.0, 20.0, 0.0, "motion", 1.37), generator))
    assert stop[-1].velocity_dps == pytest.approx(0.0, abs=1e-6)
    assert stop[-1].arc_deg > 2.0  # it slows down along the way, not back


@pytest.mark.parametrize("params, words", [
    ({}, "missing: give kind= one of sinusoid | ramp"),
    ({"kind": "circle"}, "kind=circle: give kind= one of sinusoid | ramp"),
    ({"kind": "sinusoid", "period_s": "1"}, "missing parameter amplitude_deg"),
    ({"kind": "sinusoid", "amplitude_deg": "x", "period_s": "1"}, "not a number"),
    ({"kind": "sinusoid", "amplitude_deg": "-1", "period_s": "1"}, "out of range"),
    ({"kind": "sinusoid", "amplitude_deg": "nan", "period_s": "1"}, "not a number"),
    ({"kind": "sinusoid", "amplitude_deg": "1", "period_s": "1", "cycles": "2.5"},
     "whole number"),
    ({"kind": "ramp", "velocity_dps": "10", "amplitude_deg": "1"}, "unknown parameter"),
])
def test_bad_requests(params: dict[str, str], words: str) -> None:
    with pytest.raises(MotionRefused, match=words.replace("=", ".")):
        parse_motion(params)


def test_good_requests_and_the_papers_radii() -> None:
    sine = parse_motion({"kind": "sinusoid", "amplitude_deg": "1", "period_s": "1"})
    assert (sine.radius_m, sine.cycles) == (1.34, 4)
    ramp = parse_motion({"kind": "ramp", "velocity_dps": "10"})
    assert (ramp.radius_m, ramp.arc_deg) == (1.37, 20.0)
