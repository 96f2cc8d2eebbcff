"""The world's choice of renderer from measured costs, and its health report (the pure parts
in services/world/core.py; tests/e2e/test_world_renderer.py runs them in the live world)."""

import math

import pytest

from services.world.core import (
    RendererRefused,
    WorldHealth,
    choose_renderer,
    percentile,
)
from sim.render_cost import SapienCost

RATE = 59.94
PROJECTION_S = [0.004, 0.005, 0.006, 0.005, 0.020]
NO_DEVICE = SapienCost(device=False, detail="SAPIEN finds no Vulkan device (failed to find "
                                            "a rendering device)")
# The defect's machine: lavapipe, ten sub-steps at ~75 ms each.
SLOW = SapienCost(device=True, detail="llvmpipe (LLVM 15.0.6, 256 bits)", shader="minimal",
                  sub_steps=10,
                  first_render_s=3.0, field_s=[0.81])
# lavapipe under load: the first render (shader compilation) outlasts start-up's patience.
TIMED_OUT = SapienCost(device=True, detail="llvmpipe (LLVM 15.0.6, 256 bits)",
                       shader="minimal", timed_out_s=6.0)
FAST = SapienCost(device=True, detail="NVIDIA RTX", sub_steps=10, first_render_s=0.4,
                  field_s=[0.003, 0.004, 0.004, 0.005, 0.006])


def test_auto_never_picks_a_sapien_that_cannot_hold_the_field_rate() -> None:
    choice = choose_renderer("auto", field_rate_hz=RATE, projection_s=PROJECTION_S,
                             sapien=SLOW)
    assert choice.renderer == "projection"
    assert "llvmpipe" in choice.reason and "810.0 ms" in choice.reason
    assert "over the 10.0 ms budget" in choice.reason and "16.68 ms field period" in choice.reason
    assert choice.sapien_ms_p90 == pytest.approx(810.0)
    # The projection renderer's own measured cost is what the world reports.
    assert choice.render_ms_p50 == pytest.approx(5.0)
    assert choice.details()["renderer_reason"] == choice.reason


def test_auto_picks_sapien_where_it_holds_the_rate() -> None:
    choice = choose_renderer("auto", field_rate_hz=RATE, projection_s=PROJECTION_S,
                             sapien=FAST)
    assert choice.renderer == "sapien" and "within the 10.0 ms budget" in choice.reason
    assert choice.render_ms_p90 == pytest.approx(6.0)


def test_auto_without_a_device_says_so() -> None:
    choice = choose_renderer("auto", field_rate_hz=RATE, projection_s=PROJECTION_S,
                             sapien=NO_DEVICE)
    assert choice.renderer == "projection"
    assert choice.reason.startswith("no Vulkan device for SAPIEN's renderer here")


def test_a_sapien_that_drew_no_field_at_start_up_is_too_slow() -> None:
    choice = choose_renderer("auto", field_rate_hz=RATE, projection_s=PROJECTION_S,
                             sapien=TIMED_OUT)
    assert choice.renderer == "projection" and choice.sapien_ms_p90 is None
    assert "(minimal shader) on llvmpipe" in choice.reason
    assert "drew no field within 6 s of start-up" in choice.reason
    assert "far over the 10.0 ms budget" in choice.reason


@pytest.mark.parametrize("sapien", [SLOW, TIMED_OUT, NO_DEVICE],
                         ids=["too-slow", "timed-out", "no-device"])
def test_an_explicit_sapien_that_cannot_serve_is_refused(sapien: SapienCost) -> None:
    with pytest.raises(RendererRefused, match=r"world\.renderer = sapien"):
        choose_renderer("sapien", field_rate_hz=RATE, projection_s=PROJECTION_S, sapien=sapien)


def test_a_configured_projection_renderer_is_not_second_guessed() -> None:
    choice = choose_renderer("projection", field_rate_hz=RATE, projection_s=PROJECTION_S,
                             sapien=None)
    assert choice.renderer == "projection" and "configured" in choice.reason


def test_percentile_is_nearest_rank() -> None:
    assert percentile([3.0, 1.0, 2.0], 0.5) == 2.0
    assert percentile(list(range(1, 101)), 0.99) == 99
    assert percentile([5.0], 0.9) == 5.0
    assert math.isnan(percentile([], 0.5))


def test_health_reports_real_time_slips_and_the_window() -> None:
    choice = choose_renderer("auto", field_rate_hz=RATE, projection_s=PROJECTION_S,
                             sapien=NO_DEVICE)
    dt = 1 / 565
    health = WorldHealth(choice, dt, started_wall_s=100.0)
    first = health.report(wall_s=101.0, steps=565, slips=0, fields=60, fields_dropped=0,
                          late_s=[0.0005] * 99 + [0.004], render_s=[0.006, 0.007, 0.008],
                          stamp_s=5.0, seq=0)
    assert first.real_time_factor == pytest.approx(1.0)
    assert first.window_real_time_factor == pytest.approx(1.0)
    assert first.sim_time_s == pytest.approx(1.0)
    assert first.step_late_ms_p99 == pytest.approx(0.5)
    assert first.render_ms_p50 == pytest.approx(7.0)
    assert first.renderer == "projection" and first.renderer_reason == choice.reason
    # A second in which the world did half a second of steps, slipped, dropped fields and
    # rendered nothing: the window says so, the totals carry on, the render median stands.
    second = health.report(wall_s=102.0, steps=565 + 282, slips=3, fields=70,
                           fields_dropped=12, late_s=[0.05, 0.06], render_s=[],
                           stamp_s=6.0, seq=1)
    assert second.window_real_time_factor == pytest.approx(282 / 565)
    assert second.real_time_factor == pytest.approx(847 / 565 / 2)
    assert second.window_s == pytest.approx(1.0)
    assert (second.slips, second.fields_dropped, second.fields) == (3, 12, 70)
    assert second.step_late_ms_p99 == pytest.approx(60.0)
    assert second.render_ms_p50 == pytest.approx(7.0)


def test_a_field_exposed_before_a_slip_keeps_its_time_after_it() -> None:
    """The physics loop slipped at world time 10 s (it resumed 0.3 s late): a field exposed
    at 9.99 s and rendered after the slip is stamped with the epoch it was simulated in, so
    its readout stays positive (stamped with the new one it lay 0.3 s in the future, and
    vision refused it as absurd)."""
    from services.world.core import WorldTimeStamps

    stamps = WorldTimeStamps(100.0, lambda s: s)
    assert stamps.stamp(9.99) == pytest.approx(109.99)
    stamps.resumed(10.0, 100.3)  # now 110.3 on the world clock, world time 10 s
    assert stamps.stamp(9.99) == pytest.approx(109.99)  # before the slip: its own epoch
    assert stamps.stamp(10.0) == pytest.approx(110.0)
    assert stamps.stamp(10.01) == pytest.approx(110.31)  # after: the new one
    rendered_at_s = 110.305
    assert rendered_at_s - stamps.stamp(9.99) > 0  # the readout
