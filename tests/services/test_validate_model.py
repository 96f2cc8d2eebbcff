"""`fixlab validate --model`: the model predicts, and its own K_V says where the error in the
image reaches FOV/2 (the lab's K_V used to stand in for every model's)."""

from __future__ import annotations

import msgspec
import pytest

from protocol.config import ServiceConfig
from protocol.messages import FixationModel
from services.validate import explain, line_for, predicted_boundary


def test_a_line_predicted_by_an_identified_model_uses_its_k_v() -> None:
    lab = ServiceConfig()
    paper = lab.model
    identified = msgspec.structs.replace(paper, K_V=0.8, source="an identified model")
    by_paper = line_for(paper, lab, 24.5, 2.0)
    by_model = line_for(identified, lab, 24.5, 2.0)
    assert by_paper.predicted == pytest.approx(4.449, abs=1e-3)
    assert by_paper.predicted_in_image == pytest.approx(by_paper.predicted / 0.9)
    assert by_model.predicted == predicted_boundary(identified, lab, 24.5, 2.0)
    assert by_model.predicted != by_paper.predicted  # K_V is in the loop gain too
    assert by_model.predicted_in_image == pytest.approx(by_model.predicted / 0.8)
    ramp = line_for(identified, lab, 24.5, None)
    assert ramp.kind == "ramp" and ramp.predicted_in_image == ramp.predicted


def test_the_explanation_quotes_the_models_k_v() -> None:
    lab = ServiceConfig()
    model = FixationModel(K_V=0.8)
    line = line_for(model, lab, 24.5, 2.0)
    line.simulated = line.predicted_in_image
    text = explain(line, lab)
    assert "K_V = 0.8 times" in text and "25% conservative" in text

