"""`fixlab validate` takes no observation from a probe whose run failed: the probe is
failed, with the run's reason (services.outcome), neither kept nor lost, and the line's
boundary, explanation, validation.json and figure say so."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest

from protocol.config import ServiceConfig, load_config
from services.validate import Line, Probe, explain, figure, search, validations, virtual_probe
from services.virtual import VirtualLab

CONFIG = load_config(None)


def test_a_probe_whose_world_refused_the_arms_setpoints_is_failed_not_kept(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """The audit's probe: the world turned the arm slower than the robot planned for (two
    hosts configured apart), refused its setpoints, the run failed, and the probe counted
    as a target kept at 1 Hz."""
    started = VirtualLab.started

    def slow_arm(config: ServiceConfig | None = None, **options: Any) -> VirtualLab:
        lab = started(config, **options)
        world = lab.world_loop.world
        world._speed_rad_s = world._speed_rad_s * 0.2  # type: ignore[attr-defined]
        return lab

    monkeypatch.setattr(VirtualLab, "started", slow_arm)
    (found,) = validations([24.5], [1.0], ramps=False, model=CONFIG.model, config=CONFIG,
                           probe_at=lambda focal_mm: virtual_probe(focal_mm), quiet=True,
                           saturation=False)
    (line,) = found.lines
    (probe,) = line.probes  # the first failed: the line is searched no further
    assert probe.failed.startswith("the run failed: the world refused")
    assert "arc setpoints" in probe.failed
    assert not probe.lost and not probe.observed and math.isnan(probe.max_visual_error_deg)
    assert line.simulated is None
    assert explain(line, CONFIG) == (f"the probe at {probe.value:.3g} deg failed: "
                                     f"{probe.failed}")
    assert probe.failed in found.table()
    (saved,) = found.to_json()["lines"]
    assert saved["probes"][0]["failed"] == probe.failed and saved["simulated"] is None
    assert [p.suffix for p in figure(found, CONFIG.model, tmp_path / "failed")] == [".png",
                                                                                  ".svg"]


def test_a_failed_probe_while_bisecting_does_not_move_the_boundary() -> None:
    line = Line("sinusoid", 1.0, 10.0, 7.44, 0.9)
    reason = "the run failed: the world refused 20 of the target robot's arc setpoints"
    # Kept up to 95 % of the prediction, lost at 105 %; the first bisection's run failed.
    answers = iter([(False, ""), (False, ""), (False, ""), (True, ""), (False, reason)])
    probing = search(line)
    value = next(probing)
    with pytest.raises(StopIteration):
        while True:
            lost, failed = next(answers)
            value = probing.send(Probe(value, lost, math.nan if failed else 5.0,
                                       failed=failed))
    assert [p.value for p in line.probes] == pytest.approx([7.0, 8.5, 9.5, 10.5, 10.0])
    assert line.simulated == pytest.approx(10.0)  # between 9.5 kept and 10.5 lost
    text = explain(line, CONFIG)
    assert text.endswith(f"; 1 probe failed and was left out (the first, at 10 deg: {reason})")
