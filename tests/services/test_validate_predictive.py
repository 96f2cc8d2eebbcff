"""`fixlab validate --law predictive` with the motor's limits: the predictive law's motor bound
(analysis.predictive.sinusoid_motor_bound, the loop's fundamental) against an independent
reckoning, its motor lines where that bound is below the field of view's, and `--config`,
which sets the simulated lab (a pan motor with raised limits: no motor line, and the table
and validation.json say which motor ran)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import msgspec
import numpy as np
import pytest

from analysis import predictive
from analysis.model import SampledLoop
from protocol.config import load_config
from services.cli.studies import with_law
from services.validate import line_for, motor_bound, saturation_line
from tests.conftest import fixlab

CONFIG = load_config(None)
PREDICTIVE = msgspec.structs.replace(
    CONFIG, head=msgspec.structs.replace(CONFIG.head, law="predictive"))
FAST = """\
[world]
pan_max_velocity_dps = 250.0
pan_max_acceleration_dps2 = 10000.0
[model]
pan_max_velocity_dps = 250.0
pan_max_acceleration_dps2 = 10000.0
"""


def test_the_motor_bound_is_the_pan_s_velocity_and_lag_at_the_fundamental() -> None:
    # Independently: a pan A |G| sin(w t) asks the motor (T_A v' + v = commanded) for a
    # commanded velocity w A |G| |1 + i w T_A| and an acceleration w^2 A |G|; the command's
    # hold and delay, a few ms, move them by under 1 % below 1 Hz (an instant loop here).
    model = CONFIG.model
    law = predictive.Predictor.from_head(PREDICTIVE.head)
    instant = SampledLoop(control_rate_hz=1e6, plant_delay_s=0.0)
    for freq_hz in (0.25, 0.5, 1.0):
        bound = predictive.sinusoid_motor_bound(model, law, freq_hz, instant)
        g = abs(complex(predictive.closed_loop_response(model, law, freq_hz, instant)))
        w = 2 * math.pi * freq_hz
        velocity = w * g * abs(1 + 1j * w * model.T_A_s)
        np.testing.assert_allclose(bound.velocity_per_amplitude_per_s, velocity, rtol=1e-4)
        np.testing.assert_allclose(bound.acceleration_per_amplitude_per_s2, w * w * g,
                                   rtol=1e-4)
        assert bound.max_amplitude_deg == pytest.approx(min(
            model.pan_max_velocity_dps / velocity, model.pan_max_acceleration_dps2 / (w * w * g)),
            rel=1e-4)
    # The velocity binds at low frequencies, the acceleration at high ones.
    assert predictive.sinusoid_motor_bound(model, law, 0.5).binding == "velocity"
    assert predictive.sinusoid_motor_bound(model, law, 2.0).binding == "acceleration"
    with pytest.raises(ValueError):
        predictive.sinusoid_motor_bound(model, law, 0.0)


def test_motor_lines_for_the_predictive_law_where_the_motor_binds_first(tmp_path: Path
                                                                       ) -> None:
    model = CONFIG.model
    for freq_hz in (0.5, 1.0, 2.0):  # at 24.5 mm the default motor binds at every one
        view = line_for(model, PREDICTIVE, 24.5, freq_hz)
        line = saturation_line(model, PREDICTIVE, view)
        assert line is not None and line.predicted < view.predicted
        assert line.predicted == motor_bound(model, PREDICTIVE, freq_hz).max_amplitude_deg
    (tmp_path / "fast.toml").write_text(FAST)
    fast = with_law("predictive", load_config(tmp_path / "fast.toml"))
    for freq_hz in (1.0, 2.0):  # raised limits: the field of view binds first
        assert saturation_line(fast.model, fast, line_for(fast.model, fast, 24.5,
                                                          freq_hz)) is None


@pytest.mark.timeout(300)  # a virtual run and the CLI's start-up, on a loaded machine
def test_validate_takes_the_simulated_lab_from_config(tmp_path: Path) -> None:
    config = tmp_path / "fast-motor.toml"
    config.write_text(FAST)
    out = tmp_path / "validation"
    # Two probes of the 2 Hz line (the least a line takes): enough to see which lines there
    # are and what ran.
    done = fixlab("validate", "--law", "p", "--freq-hz", "2", "--no-ramps", "--probes", "2",
                  "--jobs", "1", "--config", str(config), "--out", str(out), "--quiet",
                  home=tmp_path, timeout_s=280)
    assert done.returncode == 0, done.stderr
    result = json.loads((out / "validation.json").read_text())
    assert result["motor"] == {"pan_max_velocity_dps": 250.0,
                               "pan_max_acceleration_dps2": 10000.0}
    # With the default motor the acceleration binds first at 2 Hz (a motor line); here not.
    assert [line["kind"] for line in result["lines"]] == ["sinusoid"]
    assert "pan motor 250 deg/s, 10000 deg/s^2" in done.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text("[world]\npan_max_velocity_dps = -1.0\n")
    refused = fixlab("validate", "--config", str(bad), home=tmp_path)
    assert refused.returncode == 2 and "pan_max_velocity_dps" in refused.stderr
    typo = tmp_path / "typo.toml"
    typo.write_text("[world]\npan_max_velocity = 100.0\n")
    refused = fixlab("validate", "--config", str(typo), home=tmp_path)
    assert refused.returncode == 2 and "pan_max_velocity" in refused.stderr
