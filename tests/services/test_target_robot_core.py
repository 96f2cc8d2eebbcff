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
    chirp_cycles,
    manoeuvre_components,
    parse_motion,
    reference,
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


def test_a_motion_past_the_arms_reach_is_refused_before_it_starts() -> None:
    """The world refuses each arc setpoint its inverse kinematics cannot solve; a motion
    that asked for them held the arm mid-run and then snapped it back (the plate swung
    70 mm and rolled 10 deg within one field). The check refuses it first, whatever the
    joints' speed (an idealized arm twelve times the Puma's rates), and takes what the arm
    does reach."""
    scene = FixationScene()
    arm = ArmKinematics(lambda arc, q0: scene.solve_arc(arc, 1.34, initial_q=q0), 1.34,
                        limit_scale=12.0)
    low_deg, high_deg = arm.reach_deg
    assert 20.0 < high_deg < 45.0 and -45.0 < low_deg < -20.0
    with pytest.raises(ValueError):  # one step on, the arm's inverse kinematics fails
        scene.solve_arc(high_deg + 0.1, 1.34)
    scene.solve_arc(high_deg, 1.34)
    beyond = MotionSpec(kind="sinusoid", radius_m=1.34, amplitude_deg=high_deg + 0.3,
                        period_s=1.0)
    with pytest.raises(MotionRefused, match="the arm reaches") as refused:
        check_motion(beyond, arm)
    assert f"{high_deg:.3g} deg: lower the amplitude" in str(refused.value)
    check_motion(MotionSpec(kind="sinusoid", radius_m=1.34, amplitude_deg=high_deg - 0.3,
                            period_s=1.0), arm)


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
    ({}, "missing: give kind= one of sinusoid | ramp | steps"),
    ({"kind": "circle"}, "kind=circle: give kind= one of sinusoid | ramp | steps"),
    ({"kind": "sinusoid", "period_s": "1"}, "missing parameter amplitude_deg"),
    ({"kind": "sinusoid", "amplitude_deg": "x", "period_s": "1"}, "not a number"),
    ({"kind": "sinusoid", "amplitude_deg": "-1", "period_s": "1"}, "out of range"),
    ({"kind": "sinusoid", "amplitude_deg": "nan", "period_s": "1"}, "not a number"),
    ({"kind": "sinusoid", "amplitude_deg": "1", "period_s": "1", "cycles": "2.5"},
     "whole number"),
    ({"kind": "sinusoid", "amplitude_deg": "1", "period_s": "1", "cycles": "1"},
     "cycles"),  # (the first cycle is left out of the fit: one leaves nothing to measure)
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


# --- motions that change during the run ---------------------------------------------------

STEPS = MotionSpec(kind="steps", radius_m=1.34, amplitudes_deg=(1.0, 3.0, 1.5), period_s=1.0,
                   cycles=2)
CHIRP = MotionSpec(kind="chirp", radius_m=1.34, amplitude_deg=1.0, f0_hz=0.2, f1_hz=1.0,
                   duration_s=8.0)
MANOEUVRE = MotionSpec(kind="manoeuvre", radius_m=1.34, seed=3, duration_s=8.0,
                       amplitude_deg=2.0)
RAMPS = MotionSpec(kind="ramps", radius_m=1.37, velocities_dps=(5.0, 15.0, 8.0), arc_deg=20.0)


@pytest.mark.parametrize("spec", [STEPS, CHIRP, MANOEUVRE])
def test_references_have_their_own_derivatives(spec: MotionSpec) -> None:
    """The analytic velocity and acceleration against central differences of the position
    (oracle; 1e-4 s steps: the difference's error is ~ h^2 x''' / 6, far below 1e-3)."""
    ref = reference(spec)
    assert ref is not None
    t = np.arange(0.0, ref.duration_s, 1e-4)
    x, v, a = ref.states(t)
    assert np.max(np.abs(np.gradient(x, t)[1:-1] - v[1:-1])) < 1e-3
    assert np.max(np.abs(np.gradient(v, t)[1:-1] - a[1:-1])) < 1e-2
    assert np.max(np.abs(x)) <= ref.span_deg + 1e-9
    end = ref.states(np.array([ref.duration_s]))
    assert abs(end[0][0] - ref.end_deg) < 1e-9 and abs(end[1][0]) < 1e-9  # ends at rest


@pytest.mark.parametrize("spec", [STEPS, CHIRP, MANOEUVRE, RAMPS])
def test_changing_motions_start_and_end_at_rest_within_the_limits(
        arms: dict[float, ArmKinematics], spec: MotionSpec) -> None:
    checked = check_motion(spec, arms[spec.radius_m], dt_s=DT)
    generator = MotionGenerator(spec, arms[spec.radius_m], dt_s=DT)
    path = list(generator)
    arc = np.array([p.arc_deg for p in path])
    vel = np.array([p.velocity_dps for p in path])
    acc = np.array([p.acceleration_dps2 for p in path])
    assert abs(arc[0]) < 0.01 and abs(arc[-1]) < 1e-6 and abs(vel[-1]) < 1e-6
    assert np.max(np.abs(np.diff(acc)) / DT) <= generator.jerk_limit * 1.001
    assert checked.peak_velocity_dps <= generator.velocity_limit
    settle = [p for p in path if p.phase == "settle"]
    assert len(settle) == round(1.0 / DT) and len({p.arc_deg for p in settle}) == 1


@pytest.mark.parametrize("spec", [STEPS, CHIRP, MANOEUVRE,
                                  MotionSpec(kind="sinusoid", radius_m=1.34, amplitude_deg=0.5,
                                             period_s=0.3, cycles=20)])
def test_the_motion_is_the_reference_once_met(arms: dict[float, ArmKinematics],
                                              spec: MotionSpec) -> None:
    """After ruckig's move onto it (a few cycles from rest), the setpoint is the reference
    itself: no detours (chasing it anew each cycle strayed 0.9 deg off Table 1's fastest)."""
    ref = reference(spec)
    assert ref is not None
    motion = [p for p in points(spec, arms[1.34]) if p.phase == "motion"]
    t = (np.arange(len(motion), dtype=np.float64) + 1) * DT
    x, v, _ = ref.states(t)
    off = np.abs(np.array([p.arc_deg for p in motion]) - x)
    met = int(np.argmax(off < 1e-9))
    assert met * DT < 0.2 and np.max(off[met:]) < 1e-9
    assert np.allclose([p.velocity_dps for p in motion][met:], v[met:], atol=1e-9)


def test_steps_hold_each_amplitude_and_change_over_a_cycle(
        arms: dict[float, ArmKinematics]) -> None:
    motion = [p.arc_deg for p in points(STEPS, arms[1.34]) if p.phase == "motion"]
    per_cycle = round(1.0 / DT)
    assert len(motion) == round((3 * 3 - 1) / DT)  # 2 cycles each, 1 for each change
    for i, amplitude in enumerate(STEPS.amplitudes_deg):
        held = motion[i * 3 * per_cycle + per_cycle // 2: (i * 3 + 2) * per_cycle]
        assert max(abs(a) for a in held) == pytest.approx(amplitude, abs=0.005)


def test_a_chirp_is_rounded_to_whole_cycles_and_sweeps_its_band() -> None:
    ref = reference(CHIRP)
    assert ref is not None
    assert chirp_cycles(CHIRP) == 5 and ref.duration_s == pytest.approx(5 / 0.6)
    t = np.arange(0.0, ref.duration_s, 1e-3)
    x, _, _ = ref.states(t)
    up = t[1:][(x[:-1] < 0) & (x[1:] >= 0)]  # one upward zero crossing per cycle
    assert len(up) == 5
    assert 1 / np.diff(up)[0] < 0.45 and 1 / np.diff(up)[-1] > 0.8


def test_a_manoeuvre_is_the_same_for_the_same_seed() -> None:
    parts = manoeuvre_components(3)
    assert parts == manoeuvre_components(3) != manoeuvre_components(4)
    assert all(0.2 <= f <= 1.5 for f, _, _ in parts)
    assert sum(w for _, _, w in parts) == pytest.approx(1.0)
    ref = reference(MANOEUVRE)
    assert ref is not None
    start = ref.states(np.array([0.0]))
    assert all(abs(s[0]) < 1e-12 for s in start)  # faded in from rest


def test_ramps_cruise_at_each_legs_velocity(arms: dict[float, ArmKinematics]) -> None:
    checked = check_motion(RAMPS, arms[1.37], dt_s=DT)
    path = points(RAMPS, arms[1.37])
    assert len(checked.cruise_s) == 3
    for (begin, end), velocity in zip(checked.cruise_s, (5.0, -15.0, 8.0), strict=True):
        cruise = path[round(begin / DT): round(end / DT)]
        assert all(p.velocity_dps == pytest.approx(velocity) for p in cruise)
    motion = [p.arc_deg for p in path if p.phase == "motion"]
    assert motion[-1] == pytest.approx(10.0, abs=1e-6)  # three legs: ends at the far end


@pytest.mark.parametrize("spec, words", [
    (MotionSpec(kind="chirp", radius_m=1.34, amplitude_deg=3.0, f0_hz=0.5, f1_hz=4.0,
                duration_s=5.0), "chirp needs an arc velocity of 74.5 deg/s"),
    (MotionSpec(kind="steps", radius_m=1.34, amplitudes_deg=(1.0, 8.0), period_s=0.6),
     "steps needs an arc velocity of 83.8 deg/s"),
    (MotionSpec(kind="ramps", radius_m=1.37, velocities_dps=(5.0, 70.0)),
     "ramps needs an arc velocity of 70 deg/s"),
    (MotionSpec(kind="manoeuvre", radius_m=1.34, seed=3, duration_s=8.0, amplitude_deg=20.0),
     "manoeuvre needs an arc velocity of 38.1 deg/s"),
])
def test_changing_motions_beyond_the_arm_are_refused_with_the_figure(
        arms: dict[float, ArmKinematics], spec: MotionSpec, words: str) -> None:
    with pytest.raises(MotionRefused, match=r"% too much\): lower the") as refused:
        check_motion(spec, arms[spec.radius_m])
    assert words in str(refused.value)


@pytest.mark.parametrize("params, parameter", [
    ({"kind": "steps", "amplitudes_deg": "1,x", "period_s": "1"}, "amplitudes_deg"),
    ({"kind": "steps", "amplitudes_deg": "1,,2", "period_s": "1"}, "amplitudes_deg"),
    ({"kind": "steps", "amplitudes_deg": ",".join(["1"] * 21), "period_s": "1"},
     "amplitudes_deg"),
    ({"kind": "chirp", "amplitude_deg": "1", "f0_hz": "1e-1", "f1_hz": "1",
      "duration_s": "4"}, "f0_hz"),
    ({"kind": "chirp", "amplitude_deg": "1", "f0_hz": "0.2", "duration_s": "4"}, "f1_hz"),
    ({"kind": "ramps", "velocities_dps": "5,-3"}, "velocities_dps"),
    ({"kind": "manoeuvre", "seed": "-1", "duration_s": "4", "amplitude_deg": "1"}, "seed"),
    ({"kind": "manoeuvre", "seed": "1", "duration_s": "4", "amplitude_deg": "1",
      "period_s": "1"}, "period_s"),
])
def test_bad_changing_requests_name_the_parameter(params: dict[str, str],
                                                  parameter: str) -> None:
    with pytest.raises(MotionRefused) as refused:
        parse_motion(params)
    assert refused.value.parameter == parameter and refused.value.allowed


def test_good_changing_requests() -> None:
    steps = parse_motion({"kind": "steps", "amplitudes_deg": "1, 3,1.5", "period_s": "1"})
    assert (steps.amplitudes_deg, steps.cycles, steps.radius_m) == ((1.0, 3.0, 1.5), 4, 1.34)
    ramps = parse_motion({"kind": "ramps", "velocities_dps": "5,15,8"})
    assert (ramps.velocities_dps, ramps.arc_deg, ramps.radius_m) == ((5.0, 15.0, 8.0), 20.0,
                                                                      1.37)
    assert parse_motion({"kind": "manoeuvre", "seed": "0", "duration_s": "6",
                         "amplitude_deg": "2"}).seed == 0


def test_a_motion_whose_control_loop_fell_behind_ends_saying_how_late_and_fails() -> None:
    # The live loop gives up catching up past STALL_GIVE_UP_S: the trajectory, stepped a
    # cycle at a time, then runs late. The robot says so at the motion's end, and the run
    # is not "completed" (a stall before or after the motion is no one's business).
    from protocol.clock import ServiceClock
    from protocol.keys import Keys
    from protocol.messages import MotionStatus
    from services.outcome import motion_problems
    from services.target_robot.core import CONTROL_RATE_HZ, RobotCore, RobotLoop
    from services.virtual_bus import Scheduler, VirtualNetwork

    scene, keys, scheduler = FixationScene(), Keys(), Scheduler()
    network = VirtualNetwork(scheduler, 0.0)
    core = RobotCore(lambda arc, radius, q0: scene.solve_arc(arc, radius, initial_q=q0))
    loop = RobotLoop(network.endpoint(ServiceClock()), keys, core, lambda: scheduler.now_s)
    said = network.endpoint(ServiceClock()).take(keys.target_status, MotionStatus)
    loop.fell_behind(0.5)  # at rest: nothing runs late
    loop.start_motion({"kind": "ramp", "velocity_dps": "10.0", "arc_deg": "4.0"})
    cycles = 0
    while core.running:
        if cycles == 100:
            loop.fell_behind(0.25)
        loop.cycle(cycles / CONTROL_RATE_HZ)
        scheduler.run_until(lambda: False, cycles / CONTROL_RATE_HZ)
        cycles += 1
    scheduler.run_until(lambda: False, cycles / CONTROL_RATE_HZ + 1.0)
    ended = [r.message for r in said.all() if r.message.state == "finished"]
    assert [e.stalled_s for e in ended] == [0.25]
    [problem] = motion_problems(ended[0])
    assert problem.kind == "timing" and "fell 250 ms behind real time" in problem.text
    # The next motion starts on time again.
    loop.start_motion({"kind": "ramp", "velocity_dps": "10.0", "arc_deg": "4.0"})
    while core.running:
        loop.cycle(cycles / CONTROL_RATE_HZ)
        cycles += 1
    scheduler.run_until(lambda: False, cycles / CONTROL_RATE_HZ + 1.0)
    [again] = [r.message for r in said.all() if r.message.state == "finished"]
    assert again.stalled_s == 0.0 and motion_problems(again) == []
