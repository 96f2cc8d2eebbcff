"""The analysis core's `law` parameter: p (the default) or predictive, and the error reply."""

import pytest

from analysis import predictive
from analysis.model import model_loop
from protocol.config import HeadConfig
from protocol.messages import FixationModel, Optics
from services.analysis_service.core import AnalysisCore, QueryError

CORE = AnalysisCore(FixationModel(), Optics())
LAW = predictive.Predictor.from_head(HeadConfig())


def test_the_reply_says_its_law_and_p_is_unchanged() -> None:
    default = CORE.bounds({"focal_mm": "24.5", "freq_hz": "1"}, stamp_s=0.0, seq=0)
    p = CORE.bounds({"focal_mm": "24.5", "freq_hz": "1", "law": "p"}, stamp_s=0.0, seq=0)
    assert default == p and p.law == "p"
    q = CORE.bounds({"focal_mm": "24.5", "freq_hz": "1", "law": "predictive"}, stamp_s=0.0,
                    seq=0)
    assert q.law == "predictive"
    assert q.error_per_amplitude == pytest.approx(
        predictive.error_per_amplitude(FixationModel(), LAW, 1.0,
                                       model_loop(FixationModel())))
    zoom = CORE.zoom({"velocity_dps": "10", "law": "predictive"}, stamp_s=0.0, seq=0)
    assert zoom.law == "predictive"
    assert zoom.predicted_error_deg == pytest.approx(
        predictive.ramp_error_deg(FixationModel(), LAW, 10.0))


@pytest.mark.parametrize("law", ["", "pid", "Predictive", "p "])
def test_a_bad_law_is_refused_with_what_is_allowed(law: str) -> None:
    with pytest.raises(QueryError) as raised:
        CORE.bounds({"focal_mm": "24.5", "freq_hz": "1", "law": law}, stamp_s=0.0, seq=0)
    assert raised.value.parameter == "law" and raised.value.allowed == "p | predictive"
