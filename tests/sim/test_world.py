"""SimWorld as a Backend: commands, refusals, the dead-man stop, and field timing."""

import itertools
import math

import pytest

from protocol.backend import Backend, CommandRefused, SteppedBackend
from protocol.config import WorldConfig
from sim.world import SimWorld


@pytest.fixture
def world() -> SimWorld:
    return SimWorld(WorldConfig(noise_dn=0.0))


def run(world: SimWorld, seconds: float) -> list[tuple[str, str]]:
    events = []
    for _ in range(round(seconds / world.dt_s)):
        events += world.step(render_inline=False).events
    return events


def test_it_is_a_backend(world: SimWorld) -> None:
    assert isinstance(world, Backend)
    # ...and the whole of what the world service steps (services.world.core is typed on it)
    assert isinstance(world, SteppedBackend)


@pytest.mark.parametrize("command, words", [
    (lambda w: w.set_pan_command(math.nan), "finite"),
    (lambda w: w.set_pan_command(math.inf), "finite"),
    (lambda w: w.set_pan_command(10.0), "300 deg/s"),
    (lambda w: w.set_zoom(5.0), "12.5-125 mm"),
    (lambda w: w.set_zoom(math.nan), "lens"),
    (lambda w: w.set_target_arc(70.0, 1.34), "out of the target arm's reach"),
    (lambda w: w.set_target_arc(0.0, -1.0), "positive radius"),
])
def test_bad_commands_are_refused_and_the_last_valid_one_held(world: SimWorld, command,  # type: ignore[no-untyped-def]
                                                              words: str) -> None:
    world.set_pan_command(0.01)
    world.set_zoom(39.8)
    world.set_target_arc(2.0, 1.34)
    with pytest.raises(CommandRefused, match=words):
        command(world)
    assert world._increment_deg == 0.01 and world._focal_goal_mm == 39.8
    run(world, 1.0)
    assert world.truth()[0] == pytest.approx(2.0, abs=0.01) and world.focal_mm == 39.8


def test_the_zoom_moves_at_its_speed_one_step_a_field(world: SimWorld) -> None:
    # 24.5 -> 100.8 mm is ln(4.11) / ln(10) = 61 % of the lens's range: 0.61 s at 1 s a range.
    world.set_zoom(100.8)
    seen = []
    for _ in range(round(1.0 / world.dt_s)):
        exposure = world.step(render_inline=False).exposure
        if exposure is not None:
            seen.append((exposure.end_s, exposure.focal_mm))
    arrived_s = next(end_s for end_s, focal_mm in seen if focal_mm == 100.8)
    assert arrived_s == pytest.approx(0.614, abs=2 / 59.94)
    focals = [focal_mm for _, focal_mm in seen]
    assert focals == sorted(focals)  # monotonic, each field at one focal length
    steps = [b / a for a, b in itertools.pairwise(focals) if b != a]
    assert max(steps) == pytest.approx(10 ** (1 / 59.94), rel=1e-9)


def test_dead_man_stop_after_200_ms(world: SimWorld) -> None:
    world.set_pan_command(0.02)  # 1.1 deg/s
    events = run(world, 0.15)
    moving = world.motor.velocity_dps
    assert moving > 1.0 and "dead_man" not in [kind for kind, _ in events]
    events = run(world, 0.1)
    assert [kind for kind, _ in events] == ["dead_man"]
    run(world, 0.3)  # the motor lag runs down
    assert abs(world.motor.velocity_dps) < 1e-3 * moving
    world.set_pan_command(0.0)
    assert [kind for kind, _ in run(world, 0.01)] == ["resumed"]


def test_fields_at_59_94_hz_with_their_exposure(world: SimWorld) -> None:
    exposures = []
    for _ in range(round(2.0 / world.dt_s)):
        result = world.step(render_inline=False)
        if result.exposure is not None:
            exposures.append(result.exposure)
    assert len(exposures) == pytest.approx(2.0 * 59.94, abs=1)
    for exposure in exposures:
        # 16.7 ms, clamped to the field period (16.68 ms): the sensor integrates the whole field
        assert exposure.end_s - exposure.start_s == pytest.approx(1 / 59.94)
        assert 8 <= len(exposure.samples) <= 10  # the 565 Hz steps inside 16.7 ms
    periods = [b.start_s - a.start_s for a, b in itertools.pairwise(exposures)]
    assert periods == pytest.approx([1 / 59.94] * len(periods))


def test_grab_field_hands_each_field_once(world: SimWorld) -> None:
    fields = []
    for _ in range(40):
        world.step()
        field = world.grab_field()
        if field is not None:
            fields.append(field)
    assert len(fields) == 4  # 40 steps of 1/565 s hold 4 fields of 1/59.94 s
    assert fields[0].image.shape == (480, 640) and fields[0].image.dtype.name == "uint8"
    assert world.grab_field() is None


def test_the_motor_saturates_and_says_so_once(world: SimWorld) -> None:
    # A 2 deg increment asks for 108 deg/s, within what a command may ask (300) but over
    # the motor's 60 deg/s: it is taken, the motor clips, and the world says so.
    def commanded(increment_deg: float, seconds: float) -> list[tuple[str, str]]:
        events = []
        for _ in range(round(seconds / world.dt_s)):  # (a command each step: no dead man)
            world.set_pan_command(increment_deg)
            events += world.step(render_inline=False).events
        return [e for e in events if e[0] != "resumed"]

    events = commanded(2.0, 0.3)
    assert [kind for kind, _ in events] == ["motor_saturated"]
    assert "velocity and acceleration limit" in events[0][1]
    assert world.motor.velocity_dps == pytest.approx(60.0, rel=1e-3)
    # 5.4 deg/s: the velocity comes down at the acceleration limit, then within the limits
    events = commanded(0.1, 0.5)
    assert [kind for kind, _ in events] == ["motor_unsaturated"]
    assert "steps at the velocity limit" in events[0][1]
    world.set_pan_command(0.1)
    assert world.step(render_inline=False).pan_saturated is False
