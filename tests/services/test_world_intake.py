"""The world's command intake (services/world/core.py CommandIntake): what it refuses of
arc setpoints, pan and zoom commands, and how it reports refusals, stepped by hand."""

import itertools
import math
from collections.abc import Callable, Iterator

import msgspec
import pytest

from protocol.config import WorldConfig
from protocol.messages import ArcSetpoint, PanCommand, ZoomCommand
from services.world.core import CommandIntake
from sim.world import SimWorld


@pytest.fixture(scope="module")
def world() -> SimWorld:
    return SimWorld(WorldConfig(noise_dn=0.0))


def fresh(world: SimWorld) -> tuple[SimWorld, CommandIntake]:
    """A new world (its scene is costly: the module's one is only used for its settings)."""
    new = SimWorld(world.settings)
    return new, CommandIntake(new)


_ARC_SEQ = itertools.count()


def arc(arc_deg: float, velocity_dps: float = 0.0, *, seq: int | None = None,
        stamp_s: float = 1.0, radius_m: float = 1.34) -> ArcSetpoint:
    return ArcSetpoint(stamp_s=stamp_s, seq=next(_ARC_SEQ) if seq is None else seq,
                       arc_deg=arc_deg, radius_m=radius_m, velocity_dps=velocity_dps)


def pan(increment_deg: float, seq: int = 0) -> PanCommand:
    return PanCommand(stamp_s=1.0, seq=seq, increment_deg=increment_deg)


def steps(world: SimWorld, intake: CommandIntake, n: int, *, arcs: list[ArcSetpoint] | None = None,
          pans: list[PanCommand] | None = None, real_time_factor: float = 1.0,
          senders: int = 1) -> list[tuple[str, str]]:
    """Step n times with these commands each step, numbered in order (`senders` > 1: the
    i-th command of a step from sender i % senders, each numbering its own); the runner's
    clock runs at world time over `real_time_factor`."""
    said = []
    for _ in range(n):
        numbered = []
        for i, command in enumerate(pans or []):
            sender = i % senders
            numbered.append(msgspec.structs.replace(command, seq=_SEQS[sender]))
            _SEQS[sender] += 1
        said += intake.apply(zooms=[], arcs=arcs or [], pans=numbered,
                             now_s=world.time_s / real_time_factor)
        world.step(render_inline=False)
    return said


_SEQS = [10**6, 0]  # the head's and a forger's sequence numbers


def test_an_arc_jump_beyond_the_joints_rates_is_refused_and_the_arm_stays(world: SimWorld
                                                                          ) -> None:
    world, intake = fresh(world)
    said = steps(world, intake, 1, arcs=[arc(15.0)])
    assert [kind for kind, _ in said] == ["refused"]
    assert "joint" in said[0][1] and "50 ms" in said[0][1]
    steps(world, intake, 300)
    target_deg, radius_m, _ = world.truth()
    assert abs(target_deg) < 0.01 and radius_m == pytest.approx(1.34, abs=1e-3)


@pytest.mark.parametrize("velocity_dps, words", [
    (1e300, "|velocity| <= 1000"),
    (200.0, "speed limit"),  # the arm allows ~45 deg/s of arc here
])
def test_an_arc_velocity_beyond_the_arm_is_refused(world: SimWorld, velocity_dps: float,
                                                   words: str) -> None:
    world, intake = fresh(world)
    said = steps(world, intake, 1, arcs=[arc(0.0, velocity_dps)])
    assert len(said) == 1 and said[0][0] == "refused" and words in said[0][1]
    steps(world, intake, 300)
    _, radius_m, _ = world.truth()
    assert radius_m == pytest.approx(1.34, abs=1e-3)


def test_a_stream_within_the_limits_is_followed_even_bunched(world: SimWorld) -> None:
    """30 deg/s of arc at 250 Hz (after a 300 deg/s^2 start), with the setpoints of 40 ms
    held back and then delivered at once (the world takes the newest), is all accepted."""
    world, intake = fresh(world)

    def setpoint(t_s: float) -> ArcSetpoint:
        if t_s < 0.1:
            return arc(150.0 * t_s**2, 300.0 * t_s)
        return arc(1.5 + 30.0 * (t_s - 0.1), 30.0)

    said: list[tuple[str, str]] = []
    sent = 0
    while world.time_s < 0.4:
        due = [setpoint(i * 0.004) for i in range(sent, int(world.time_s / 0.004) + 1)]
        held_back = 0.2 < world.time_s < 0.24
        said += intake.apply(zooms=[], arcs=[] if held_back else due, pans=[],
                              now_s=world.time_s)
        sent += 0 if held_back else len(due)
        world.step(render_inline=False)
    assert [s for s in said if s[0] == "refused"] == []
    assert world.truth()[0] == pytest.approx(1.5 + 30.0 * 0.3, abs=0.3)


def test_absurd_stamps_and_sequence_numbers_are_refused(world: SimWorld) -> None:
    world, intake = fresh(world)
    said = intake.apply(zooms=[], arcs=[], now_s=0.0,
                        pans=[PanCommand(stamp_s=1e300, seq=0, increment_deg=0.1)])
    said += intake.apply(zooms=[], arcs=[], pans=[pan(0.1, seq=-1)], now_s=0.001)
    said += steps(world, intake, 1, arcs=[arc(0.0, seq=2**60)])
    said += intake.apply(zooms=[ZoomCommand(stamp_s=-1e13, seq=0, focal_mm=30.0)], arcs=[],
                         pans=[], now_s=world.time_s)
    assert [kind for kind, _ in said] == ["refused"] * 4
    assert "stamp_s" in said[0][1] and "seq" in said[1][1] and "seq" in said[2][1]
    assert world.focal_mm == 24.5 and world.motor.velocity_dps == 0.0


def test_a_pan_flood_is_refused_and_the_pan_held_at_rest(world: SimWorld) -> None:
    """The head's 0 and a forger's top-speed increment, both every step (1130 Hz in all):
    the world refuses the flood within a window and holds the pan still."""
    world, intake = fresh(world)
    limit = world.settings.max_pan_speed_dps / world.settings.K_A
    forged = 0.99 * limit
    said = steps(world, intake, round(2.0 / world.dt_s), pans=[pan(0.0), pan(forged)],
                 senders=2)
    assert abs(world.motor.pan_deg) < 5.0  # unchecked: at the 90 deg stop within 0.4 s
    assert abs(world.motor.velocity_dps) < 1.0
    refusals = [detail for kind, detail in said if kind == "refused"]
    assert "more than one sender" in refusals[0] and "holding the pan" in refusals[0]
    assert len(refusals) < 20  # rate-limited: a few a second and a count
    assert any("more pan refusals" in detail for detail in refusals)
    # When the flood ends the head's commands are taken again.
    said = steps(world, intake, round(1.5 / world.dt_s), pans=[pan(0.02)])
    assert ("resumed", "pan commands back to one sender") in said
    assert world.motor.velocity_dps == pytest.approx(0.02 * world.settings.K_A, rel=0.05)


def test_the_heads_stream_is_no_flood_bunched_or_on_a_slow_world(world: SimWorld) -> None:
    world, intake = fresh(world)
    said = steps(world, intake, 200, pans=[pan(0.01)])
    # a 50 ms gap in the stream: nothing for 28 steps, then the 28 commands at once
    said += steps(world, intake, 28)
    said += steps(world, intake, 1, pans=[pan(0.01)] * 28)
    # the stream arrives bunched: 250 ms of it at once (a sender or the router stalled)
    said += steps(world, intake, 1, pans=[pan(0.01)] * 141)
    # the world loop stalled 300 ms: it takes the 170 commands sent meanwhile at once
    said += intake.apply(zooms=[], arcs=[], now_s=world.time_s + 0.3,
                         pans=[pan(0.01, seq=_SEQS[0] + i) for i in range(170)])
    _SEQS[0] += 170
    said += steps(world, intake, 200, pans=[pan(0.01)], real_time_factor=world.time_s /
                  (world.time_s + 0.3))
    said += steps(world, intake, 200, pans=[pan(0.01)])
    # a world at half real time takes the head's 565 Hz two a step
    said += steps(world, intake, 200, pans=[pan(0.01)] * 2, real_time_factor=0.5)
    assert [s for s in said if s[0] == "refused"] == []
    assert world.motor.velocity_dps == pytest.approx(0.01 * world.settings.K_A, rel=0.05)


def test_pan_increments_beyond_the_motor_are_refused(world: SimWorld) -> None:
    world, intake = fresh(world)
    said = steps(world, intake, 10, pans=[pan(6.0)])
    said += steps(world, intake, 10, pans=[pan(math.inf)])
    assert len(said) == 3 and all(kind == "refused" for kind, _ in said)  # 3 a second
    assert "300 deg/s" in said[0][1] and world.motor.velocity_dps == 0.0


def test_one_sender_beyond_one_command_a_step_has_the_excess_refused(world: SimWorld) -> None:
    world, intake = fresh(world)
    said = steps(world, intake, round(1.0 / world.dt_s), pans=[pan(0.01)] * 3)
    refusals = [detail for kind, detail in said if kind == "refused"]
    assert refusals and "more than one a physics step" in refusals[0]
    # of the 1695 sent beyond one a step, after the 0.5 s burst
    assert intake.refused["pan"] > 1000 and set(intake.refused) == {"pan"}
    assert not any("more than one sender" in detail for detail in refusals)


def test_a_stream_the_world_fell_behind_on_is_taken_up_again_within_the_arms_rates(
        world: SimWorld) -> None:
    # A 10 deg/s arc stream; the world stalls for 0.4 s of the runner's clock (a
    # SIGSTOP, a loaded machine) while the robot goes on. Before: every later setpoint was
    # refused as a jump, for good. Now it is taken up, and the drives slew within the limits.
    world, intake = fresh(world)
    velocity_dps, now_s, sent_deg = 10.0, 0.0, 0.0
    dt_s = world.dt_s
    refusals = []

    def stream_for(duration_s: float) -> None:
        nonlocal now_s, sent_deg
        for _ in range(round(duration_s / dt_s)):
            now_s += dt_s
            sent_deg = min(velocity_dps * now_s, 6.0)
            speed = velocity_dps if sent_deg < 6.0 else 0.0
            refusals.extend(intake.apply(zooms=[], arcs=[arc(sent_deg, speed)], pans=[],
                                         now_s=now_s))
            world.step(render_inline=False)

    stream_for(0.1)
    now_s += 0.4  # the stall: the runner's clock moves on, the world does not step
    before = [d for _, d in refusals]
    positions = []
    for _ in range(565):
        stream_for(dt_s)
        positions.append(world.truth()[0])
    assert before == [] and not [d for _, d in refusals if "refused" in d], refusals
    assert world.truth()[0] == pytest.approx(6.0, abs=0.05)
    # the target never moved faster than the arm allows (joint 1 carries the arc: 120 deg/s)
    speeds = [abs(b - a) / dt_s for a, b in itertools.pairwise(positions)]
    assert max(speeds) < 130.0


def test_a_jump_after_the_stream_stopped_is_still_refused(world: SimWorld) -> None:
    world, intake = fresh(world)
    intake.apply(zooms=[], arcs=[arc(0.0)], pans=[], now_s=1.0)
    world.step(render_inline=False)
    said = intake.apply(zooms=[], arcs=[arc(15.0)], pans=[], now_s=100.0)
    assert any("15 deg" in d and "refused" in d for _, d in said), said


def arc_limits(world: SimWorld) -> tuple[float, float]:
    """The arc's speed (deg/s) and acceleration (deg/s^2) that no joint exceeds at 0 deg."""
    per_deg = abs(world._dq_per_deg)
    return (float(min(world._speed_rad_s / per_deg)),
            float(min(world._accel_rad_s2 / per_deg)))


def refusal_times(world: SimWorld, intake: CommandIntake,
                  setpoint: Callable[[float], ArcSetpoint], duration_s: float) -> list[float]:
    """Stream `setpoint(t)` at 250 Hz (each taken at the first physics step after it is
    due); when the world refused one."""
    refused_at, sent = [], 0
    while world.time_s < duration_s:
        due = [setpoint(i * 0.004) for i in range(sent, int(world.time_s / 0.004) + 1)]
        sent += len(due)
        before = intake.refused["arc"]
        intake.apply(zooms=[], arcs=due, pans=[], now_s=world.time_s)
        if intake.refused["arc"] > before:
            refused_at.append(world.time_s)
        world.step(render_inline=False)
    return refused_at


def triangle(t_s: float, peak: float, slope: float) -> tuple[float, float]:
    """A triangle wave between +-peak at +-slope a second (starting at 0, rising): its
    value and its integral."""
    period_s = 4 * peak / slope
    phase_s = t_s % period_s
    value = (slope * phase_s if phase_s < period_s / 4
             else 2 * peak - slope * phase_s if phase_s < 3 * period_s / 4
             else slope * phase_s - 4 * peak)
    # (the integral over whole periods is 0; within one, that of the linear pieces)
    q1, q3 = period_s / 4, 3 * period_s / 4
    if phase_s < q1:
        area = slope * phase_s**2 / 2
    elif phase_s < q3:
        area = slope * q1**2 / 2 + (2 * peak * (phase_s - q1)
                                    - slope * (phase_s**2 - q1**2) / 2)
    else:
        area = slope * (q1**2 + phase_s**2 - q3**2) / 2 - 4 * peak * (phase_s - q3)
    return value, area


@pytest.mark.parametrize("times_the_limit", [3.0, 0.9])
def test_a_stream_asking_more_acceleration_than_the_arm_is_refused_after_its_burst(
        world: SimWorld, times_the_limit: float) -> None:
    """A 250 Hz stream whose arc velocity swings +-10 deg/s at 3x the joints' acceleration
    limit: each setpoint's change is within the 50 ms burst (before: none was refused), but
    the stream outruns the budget the limit refills within ~25 ms, and is refused from
    then on but for the setpoints that come back to what the arm was last sent. At 0.9x,
    none is."""
    world, intake = fresh(world)
    _, accel_dps2 = arc_limits(world)

    def setpoint(t_s: float) -> ArcSetpoint:
        velocity_dps, arc_deg = triangle(t_s, 10.0, times_the_limit * accel_dps2)
        return arc(arc_deg, velocity_dps)

    refused_at = refusal_times(world, intake, setpoint, 1.0)
    if times_the_limit < 1.0:
        assert refused_at == []
    else:
        assert 0.015 < refused_at[0] < 0.04  # the burst: 50 ms of the limit, spent at 2x
        assert intake.refused["arc"] > 125  # of the 250


@pytest.mark.parametrize("times_the_limit", [3.0, 0.9])
def test_a_stream_of_steps_faster_than_the_arm_is_refused_after_its_burst(
        world: SimWorld, times_the_limit: float) -> None:
    """A 250 Hz stream that moves the arc +-2 deg at 3x the joints' speed limit with no
    velocity said (each setpoint a step from where the drive is, within the 50 ms burst:
    before, none was refused) is refused after ~25 ms; at 0.9x it is followed."""
    world, intake = fresh(world)
    speed_dps, _ = arc_limits(world)

    def setpoint(t_s: float) -> ArcSetpoint:
        return arc(triangle(t_s, 2.0, times_the_limit * speed_dps)[0], 0.0)

    refused_at = refusal_times(world, intake, setpoint, 1.0)
    if times_the_limit < 1.0:
        assert refused_at == []
    else:
        assert 0.015 < refused_at[0] < 0.04
        assert intake.refused["arc"] > 125


def zoom_steps(world: SimWorld, intake: CommandIntake, duration_s: float,
               zooms: Callable[[int], list[ZoomCommand]], *, real_time_factor: float = 1.0
               ) -> list[tuple[str, str]]:
    """Step for `duration_s` of world time with `zooms(step)` each step; the runner's clock
    runs at world time over `real_time_factor`."""
    said = []
    for i in range(round(duration_s / world.dt_s)):
        said += intake.apply(zooms=zooms(i), arcs=[], pans=[],
                             now_s=world.time_s / real_time_factor)
        world.step(render_inline=False)
    return said


def labs_zooms(seq: Iterator[int], every: int = 57, focal_mm: float = 40.0
               ) -> Callable[[int], list[ZoomCommand]]:
    """The zoom controller's through the head: one every `every` steps (57: its 0.1 s)."""
    return lambda i: ([ZoomCommand(stamp_s=1.0, seq=next(seq), focal_mm=focal_mm)]
                      if i % every == 0 else [])


def test_the_labs_own_zooms_are_taken_bunched_restarted_or_on_a_slow_world(
        world: SimWorld) -> None:
    world, intake = fresh(world)
    head = itertools.count()
    said = zoom_steps(world, intake, 2.0, labs_zooms(head, focal_mm=30.0))
    # a 300 ms stall of the head or the router: its three zooms and a plan's at once
    said += zoom_steps(world, intake, 0.3, lambda i: [])
    said += zoom_steps(world, intake, world.dt_s, lambda i: [
        ZoomCommand(stamp_s=1.0, seq=next(head), focal_mm=30.0) for _ in range(4)])
    # the head restarted (its sequence numbers from 0 again), on a world at half real time
    said += zoom_steps(world, intake, 2.0, labs_zooms(itertools.count()),
                       real_time_factor=0.5)
    # a run's plan zooms at its start, with the zoom controller's first decision
    plan = [ZoomCommand(stamp_s=1.0, seq=next(head), focal_mm=60.0)]
    controller = labs_zooms(head, focal_mm=60.0)
    said += zoom_steps(world, intake, 2.0, lambda i: (plan if i == 0 else []) + controller(i))
    assert [s for s in said if s[0] == "refused"] == [] and intake.refused["zoom"] == 0
    assert world.focal_mm == 60.0


def test_a_second_senders_zooms_are_refused_and_the_lens_held_where_it_is(
        world: SimWorld) -> None:
    """The head's zooms (the zoom controller's, at 40 mm) and a forger's at 100 mm every
    physics step, numbered its own way: the forger's excess is refused at once, the flood
    within 0.3 s (three of the head's among them), and the lens stops where it was."""
    world, intake = fresh(world)
    head, forger = itertools.count(), itertools.count(10**6)
    lab = labs_zooms(head)

    def both(i: int) -> list[ZoomCommand]:
        return [*lab(i), ZoomCommand(stamp_s=1.0, seq=next(forger), focal_mm=100.0)]

    said = zoom_steps(world, intake, 0.5, both)
    held_mm = world.focal_mm
    said += zoom_steps(world, intake, 1.5, both)
    refusals = [detail for kind, detail in said if kind == "refused"]
    assert "more than one a field (60 Hz)" in refusals[0]
    flood = [d for d in refusals if "more than one sender" in d]
    assert len(flood) == 1 and "holding the lens where it is" in flood[0]
    assert world.focal_mm == held_mm < 60.0  # the forger's 100 mm never reached
    assert intake.refused["zoom"] > 1000  # of the 1130 forged and the 20 of the head
    # When the flood ends the head's zooms are taken again.
    said = zoom_steps(world, intake, 1.5, lab)
    assert ("resumed", "zoom commands back to one sender") in said
    assert world.focal_mm == 40.0


def test_one_sender_beyond_one_zoom_a_field_has_the_excess_refused(world: SimWorld) -> None:
    world, intake = fresh(world)
    said = zoom_steps(world, intake, 1.0, labs_zooms(itertools.count(), every=1))
    refusals = [detail for kind, detail in said if kind == "refused"]
    assert refusals and "more than one a field" in refusals[0]
    assert intake.refused["zoom"] > 400 and set(intake.refused) == {"zoom"}  # of 565
    assert not any("more than one sender" in detail for detail in refusals)
