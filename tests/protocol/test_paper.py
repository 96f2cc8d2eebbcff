"""The paper's numbers exist once, in protocol/paper.py, and every default that is the
paper's comes from there."""

from __future__ import annotations

import ast
import dataclasses
import io
import tokenize

import pytest

from analysis.model import SampledLoop
from protocol.config import PHYSICS_RATE_HZ, ServiceConfig
from protocol.messages import FixationModel
from protocol.paper import PAPER
from tests.conftest import REPO


def test_the_table_is_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        PAPER.K_V = 1.0  # type: ignore[misc]


def test_the_defaults_are_the_papers() -> None:
    model = FixationModel()
    assert (model.K_V, model.K_C, model.K_A, model.T_A_s, model.T_V_s, model.field_rate_hz,
            model.discrete_gain) == (0.9, 0.2, 55.0, 0.025, 0.050, 59.94, 0.2)
    assert (model.K_V, model.K_C, model.K_A, model.T_A_s, model.T_V_s) == (
        PAPER.K_V, PAPER.K_C, PAPER.K_A, PAPER.T_A_s, PAPER.T_V_s)
    lab = ServiceConfig()
    assert lab.head.K_C == PAPER.K_C and lab.head.rate_hz == PAPER.encoder_rate_hz == 565.0
    assert lab.vision.latency_s == PAPER.T_V_s
    assert lab.world.field_rate_hz == PAPER.field_rate_hz
    assert lab.world.focal_mm == PAPER.focal_mm == 24.5
    assert lab.world.radius_m == PAPER.sinusoid_radius_m == 1.34
    assert PHYSICS_RATE_HZ == PAPER.encoder_rate_hz
    loop = SampledLoop()
    assert (loop.field_rate_hz, loop.latency_s, loop.control_rate_hz) == (
        PAPER.field_rate_hz, PAPER.T_V_s, PAPER.encoder_rate_hz)


# Numbers that are the paper's and only the paper's (its lag, rates and focal length).
PAPERS_OWN = {0.025, 59.94, 565.0, 24.5, 1.34, 1.37}
CHECKED = ["protocol/config.py", "protocol/messages.py", "protocol/keys.py",
           "analysis/model.py", "services/session_analysis.py", "services/validate.py",
           *sorted(str(p.relative_to(REPO)) for p in (REPO / "services/cli").glob("*.py"))]


def test_no_module_types_the_papers_numbers_again() -> None:
    typed = []
    for path in CHECKED:
        source = (REPO / path).read_text()
        for token in tokenize.generate_tokens(io.StringIO(source).readline):
            if token.type != tokenize.NUMBER:
                continue
            value = ast.literal_eval(token.string)
            if not isinstance(value, complex) and value in PAPERS_OWN:
                typed.append(f"{path}:{token.start[0]}: {token.string}")
    assert typed == []
