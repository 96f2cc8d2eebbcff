import pytest

from protocol.clock import ServiceClock, Stamper


class FakeSource:
    """A monotonic source the test advances by hand."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_offset_and_drift() -> None:
    source = FakeSource()
    clock = ServiceClock(offset_s=0.25, drift_ppm=100.0, source=source)
    start = clock.now_s()
    assert start == pytest.approx(100.0 * (1 + 100e-6) + 0.25, abs=1e-12)
    source.t += 10.0
    # 100 ppm over 10 s is 1 ms.
    assert clock.now_s() - start == pytest.approx(10.0 + 0.001, abs=1e-12)


def test_two_services_disagree_as_configured() -> None:
    source = FakeSource()
    head = ServiceClock(offset_s=0.0, source=source)
    vision = ServiceClock(offset_s=-1.5, drift_ppm=-50.0, source=source)
    assert head.now_s() - vision.now_s() == pytest.approx(1.5 + 100.0 * 50e-6, abs=1e-12)


@pytest.mark.parametrize("kwargs", [{"offset_s": float("nan")}, {"drift_ppm": float("inf")},
                                    {"drift_ppm": -1e6}])
def test_bad_clock_settings_are_refused(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        ServiceClock(offset_s=kwargs.get("offset_s", 0.0), drift_ppm=kwargs.get("drift_ppm", 0.0))


def test_stamper_counts_each_channel_from_zero() -> None:
    source = FakeSource()
    stamper = Stamper(ServiceClock(offset_s=1.0, source=source))
    assert stamper.next("a") == (101.0, 0)
    source.t += 1
    assert stamper.next("a") == (102.0, 1)
    assert stamper.next("b") == (102.0, 0)


def test_a_reading_maps_back_to_its_source_time() -> None:
    clock = ServiceClock(offset_s=1000.0, drift_ppm=150.0, source=lambda: 2.0)
    assert clock.now_s() == clock.reading_at(2.0) == pytest.approx(2.0 * 1.00015 + 1000.0)
    assert clock.source_at(clock.reading_at(12.5)) == pytest.approx(12.5, abs=1e-12)
