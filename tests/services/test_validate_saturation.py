"""`fixlab validate`'s saturation lines: where the pan motor binds before the field of view,
virtual probes bisect the amplitude between "within the motor's limits" and "saturated"
(a limit holding the pan back for ONSET_SHARE of the motion), against analysis.saturation's
bound; the figure draws both, validation.json says predicted, simulated and their ratio."""

from __future__ import annotations

import json
from pathlib import Path

import msgspec
import pytest

from analysis.saturation import ONSET_SHARE
from protocol.config import load_config
from services.validate import (
    SATURATION_BOUNDARY,
    figure,
    line_for,
    motor_bound,
    saturation_line,
    validations,
    virtual_probe,
)

CONFIG = load_config(None)
# The motor constants an identification of this world recovers (analysis.identify).
MODEL = msgspec.structs.replace(CONFIG.model, K_A=CONFIG.world.K_A, T_A_s=CONFIG.world.T_A_s,
                                source="the world's motor constants")


def test_a_saturation_line_only_where_the_motor_binds_first() -> None:
    at_short = saturation_line(MODEL, CONFIG, line_for(MODEL, CONFIG, 24.5, 2.0))
    assert at_short is not None and at_short.kind == "saturation"
    assert at_short.binding == "acceleration" and at_short.predicted < 4.449
    # At 100.8 mm the field of view is the narrower bound at 2 Hz.
    assert saturation_line(MODEL, CONFIG, line_for(MODEL, CONFIG, 100.8, 2.0)) is None
    # The predictive law's line is its own motor bound (analysis.predictive's).
    predictive = msgspec.structs.replace(
        CONFIG, head=msgspec.structs.replace(CONFIG.head, law="predictive"))
    line = saturation_line(MODEL, predictive, line_for(MODEL, predictive, 24.5, 2.0))
    assert line is not None and line.predicted == motor_bound(
        MODEL, predictive, 2.0).max_amplitude_deg


# About 30 s of virtual runs (12 probes at about 2.6 s each).
@pytest.mark.slow  # 36 s of probes; the default suite's grid test draws motor lines too
def test_the_simulated_onset_is_within_10_percent_of_the_prediction(tmp_path: Path) -> None:
    (found,) = validations([24.5], [1.0, 2.0], ramps=False, model=MODEL, config=CONFIG,
                           probe_at=lambda focal_mm: virtual_probe(focal_mm, 0, "projection",
                                                                   CONFIG),
                           view=False, quiet=True)
    assert [(line.kind, line.freq_hz, line.binding) for line in found.lines] == [
        ("saturation", 1.0, "velocity"), ("saturation", 2.0, "acceleration")]
    result = json.loads(json.dumps(found.to_json()))
    assert result["saturation_boundary"] == SATURATION_BOUNDARY
    for line in result["lines"]:
        assert line["simulated"] is not None, line["explanation"]
        assert line["ratio"] == pytest.approx(line["simulated"] / line["predicted"])
        assert abs(line["ratio"] - 1.0) <= 0.10, line["explanation"]
        within = [p for p in line["probes"] if p["saturated_share"] < ONSET_SHARE]
        beyond = [p for p in line["probes"] if p["saturated_share"] >= ONSET_SHARE]
        assert max(p["value"] for p in within) < line["simulated"] < min(
            p["value"] for p in beyond)
        assert "against the motor's bound" in line["explanation"]
    assert "motor" in found.table() and SATURATION_BOUNDARY in found.table()
    written = figure(found, MODEL, tmp_path / "validation")
    assert [p.suffix for p in written] == [".png", ".svg"]
    assert written[0].stat().st_size > 10_000
