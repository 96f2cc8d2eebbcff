"""The sampled-data fit takes each session's measured delays (its recorded timing) where it
has them, and the modelled ones where it has not: sessions recorded by the virtual runner
with clocks that relate (so that its hops are latencies) in two labs whose messages take
2 ms longer in one, and sessions without a recorded timing."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from analysis.identify import Identification, LoopTiming, identify
from protocol.config import PHYSICS_RATE_HZ, ServiceConfig
from services.session_analysis import identify_sessions, results_json, session_loop
from services.sessions import session_streams
from services.virtual import CLOCKS, VirtualLab
from services.virtual_timing import VirtualTiming

OLD_SESSION = Path(__file__).parent.parent / "fixtures" / "session-v1.mcap"
# The module's six virtual runs take 15-30 s here, several times that on a loaded machine.
pytestmark = pytest.mark.timeout(300)
STEP_S = 1.0 / PHYSICS_RATE_HZ
SLOWER_S = 0.002  # lab B's every message takes this much longer than lab A's
# Three frequencies (the fit needs 3), each run just long enough for its point.
RUNS = (("0.5", "1.25", "4"), ("1", "0.8", "4"), ("0.5", "0.5", "5"))  # amplitude, period, cycles
# Every clock alike (offset 0 and the same drift: the head's phase against the world's
# still moves, as with the runner's own clocks), so the hops compare.
ALIKE = {service: (0.0, 150.0) for service in CLOCKS}


def _sessions(folder: Path, timing: VirtualTiming, clocks: dict[str, tuple[float, float]]
              ) -> list[Path]:
    lab = VirtualLab(ServiceConfig(), timing=timing, clocks=clocks)
    lab.advance(1.0)
    for amplitude, period, cycles in RUNS:
        result = lab.run({"kind": "sinusoid", "amplitude_deg": amplitude, "period_s": period,
                          "cycles": cycles}, focal_mm=24.5, folder=folder,
                         name=f"sinusoid-{period}s")
        assert result.timing is not None
    return sorted(folder.glob("*.mcap"))


@pytest.fixture(scope="module")
def labs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[Path]]:
    """Lab A at the virtual runner's timing, lab B with every message SLOWER_S later."""
    base = VirtualTiming()
    return {"A": _sessions(tmp_path_factory.mktemp("a"), base, ALIKE),
            "B": _sessions(tmp_path_factory.mktemp("b"), dataclasses.replace(
                base, transport_s=base.transport_s + SLOWER_S), ALIKE)}


@pytest.fixture(scope="module")
def fits(labs: dict[str, list[Path]]) -> dict[str, Identification]:
    return {name: identify_sessions(paths) for name, paths in labs.items()}


def test_each_run_is_fitted_with_the_delays_its_session_measured(
        fits: dict[str, Identification]) -> None:
    for ident in fits.values():
        assert len(ident.used_sinusoids()) == 3
        for point in ident.sinusoids:
            assert point.timing is not None and point.timing.source == "measured", point.timing
            assert "head -> world" in point.timing.detail
    a = [p.timing.loop.plant_delay_s for p in fits["A"].sinusoids if p.timing]
    b = [p.timing.loop.plant_delay_s for p in fits["B"].sinusoids if p.timing]
    # Lab A's plant delay is the runner's modelled one (two hops and two loops' wake-ups, on
    # average over the loops' phases), within a step: the loops run at the same rate, so a
    # command's round trip is a whole number of steps (as the live lab's sessions show too).
    modelled_s = VirtualTiming().plant_delay_s
    assert all(abs(d - modelled_s) < STEP_S for d in a), a
    # Lab B's messages take 2 ms longer each way: its plant delay 4 ms longer, to within the
    # step its round trip is rounded to.
    grown_s = sorted(b)[1] - sorted(a)[1]
    assert abs(grown_s - 2 * SLOWER_S) < STEP_S, (a, b)


def test_the_measured_delays_keep_the_identified_motor_at_the_simulated_one(
        fits: dict[str, Identification]) -> None:
    """With each lab's own delays, both identify the simulated plant's T_A; lab B's runs
    fitted with lab A's delays (its hops ignored) absorb the 4 ms into T_A."""
    b = fits["B"]
    assert b.plant is not None and b.sampled_fit is not None
    true_T_A = b.plant["T_A_s"]
    errors = {}
    for name, ident in fits.items():
        assert ident.sampled_fit is not None and ident.sampled_fit.converged
        errors[name] = ident.sampled_fit.T_A_s / true_T_A - 1
    a_timing = next(p.timing for p in fits["A"].sinusoids if p.timing is not None)
    assumed = [dataclasses.replace(p, timing=LoopTiming(loop=a_timing.loop, source="modelled",
                                                        detail="lab A's"))
               for p in b.sinusoids]
    wrong = identify(assumed, [], b.known, a_timing.loop).sampled_fit
    assert wrong is not None
    wrong_error = wrong.T_A_s / true_T_A - 1
    print(f"T_A against the plant's {true_T_A:g} s: A {errors['A']:+.1%}, B {errors['B']:+.1%},"
          f" B with A's delays {wrong_error:+.1%}")
    # (the paper's reconstruction of a sampled loop leaves a few % of bias in T_A either way)
    assert abs(errors["B"] - errors["A"]) < 0.03
    assert abs(wrong_error - errors["A"]) > 3 * abs(errors["B"] - errors["A"])


def test_results_say_which_delays_each_run_was_fitted_with(
        fits: dict[str, Identification]) -> None:
    results = json.loads(json.dumps(results_json(fits["B"])))
    assert "measured in 3 of 3 runs" in results["loop"]["delays"]
    for point in results["sinusoids"]:
        assert point["timing"]["source"] == "measured"
        assert point["timing"]["plant_delay_s"] > VirtualTiming().plant_delay_s
    assert results["loop"]["plant_delay_s"] == pytest.approx(
        sorted(p["timing"]["plant_delay_s"] for p in results["sinusoids"])[1])


def test_a_session_without_timing_takes_the_modelled_delays() -> None:
    """A session from before sessions recorded their timing (the format-1 fixture)."""
    streams = session_streams(OLD_SESSION)
    assert streams.recorded.timing is None
    timing = session_loop(streams)
    assert timing.source == "modelled" and "no recorded timing" in timing.detail
    assert timing.loop.plant_delay_s == pytest.approx(VirtualTiming().plant_delay_s)


def test_a_session_whose_clocks_differ_takes_its_recorded_model(tmp_path: Path) -> None:
    """The virtual runner's own clocks differ (each service its own workstation): its hops
    are no latencies, and the fit takes the timing the runner recorded it modelled."""
    slow = VirtualTiming(transport_s=0.001)
    lab = VirtualLab(ServiceConfig(), timing=slow)
    lab.advance(1.0)
    lab.run({"kind": "sinusoid", "amplitude_deg": "1", "period_s": "1", "cycles": "3"},
            focal_mm=24.5, folder=tmp_path, name="sinusoid")
    (path,) = tmp_path.glob("*.mcap")
    timing = session_loop(session_streams(path))
    assert timing.source == "modelled" and "clocks differ" in timing.detail, timing
    assert timing.loop.plant_delay_s == pytest.approx(slow.plant_delay_s)
    assert timing.loop.vision_transport_s == pytest.approx(slow.transport_s)
