from pathlib import Path

import pytest

from protocol.config import ConfigError, ServiceConfig, load_config


def test_defaults_are_the_papers() -> None:
    config = ServiceConfig()
    assert config.connect == ("tcp/127.0.0.1:7447",)
    assert (config.model.K_V, config.model.K_C, config.model.K_A) == (0.9, 0.2, 55.0)
    assert (config.model.T_A_s, config.model.T_V_s) == (0.025, 0.050)
    assert config.model.field_rate_hz == 59.94


def test_toml_file(tmp_path: Path) -> None:
    path = tmp_path / "lab.toml"
    path.write_text('prefix = "lab2"\nclock_drift_ppm = 40.0\n[model]\nK_C = 0.3\n'
                    '[optics]\nfocal_max_mm = 150.0\n')
    config = load_config(path)
    assert config.prefix == "lab2"
    assert config.clock_drift_ppm == 40.0
    assert config.model.K_C == 0.3 and config.model.K_A == 55.0
    assert config.optics.focal_max_mm == 150.0


@pytest.mark.parametrize("text, match", [
    ("prefx = 'x'\n", "prefx"),
    ("[model]\nK_Q = 1\n", "K_Q"),
    ("clock_drift_ppm = 'fast'\n", "clock_drift_ppm"),
    ("prefix = 'a/*'\n", "prefix"),
    ("[optics]\nfocal_min_mm = 200.0\n", "focal_min_mm"),
    ("= broken", "config"),
])
def test_bad_config_files(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_config(path)


def test_missing_config_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nope.toml")
