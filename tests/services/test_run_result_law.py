"""A run's summary compares with the model of the law the run ran under: for a predictive-law
session, the predictive law's loop with the estimator the head recorded (not the paper's
G(s)), whether the law was the run's asked one or the head's configured one; live runs take
it from the head's config record (run_result.head_law)."""

from __future__ import annotations

import json
from pathlib import Path

import msgspec
import pytest

from analysis import predictive
from analysis.model import closed_loop_response, model_loop
from analysis.predictive import Predictor
from protocol.config import load_config
from services.plans import RunStep, run_plan
from services.run_result import analyze_session, head_law, report
from services.runner import config_record
from services.virtual import VirtualLab

# Not the head's defaults (alpha 0.5, beta 1.2, K_P 12/s): the summary must take the
# estimator the session recorded.
HEAD = {"alpha": 0.6, "beta": 1.0, "K_P_per_s": 10.0}
SINUSOID = {"kind": "sinusoid", "amplitude_deg": "1.0", "period_s": "1.0", "cycles": "4"}
RAMP = {"kind": "ramp", "velocity_dps": "10.0"}


def _lab(law: str) -> VirtualLab:
    config = load_config(None)
    config = msgspec.structs.replace(config, head=msgspec.structs.replace(
        config.head, law=law, **HEAD))
    return VirtualLab.started(config, seed=3, arm_limit_scale=4.0)


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A predictive-law lab's sinusoid and ramp; a P-law lab's sinusoid, and one it ran
    under the predictive law because the run asked for it (head/law)."""
    folder = tmp_path_factory.mktemp("sessions")
    found: dict[str, Path] = {}
    lab = _lab("predictive")
    for name, params in (("predictive-sinusoid", SINUSOID), ("predictive-ramp", RAMP)):
        run = lab.run(params, focal_mm=24.5, folder=folder, name=name)
        assert run.session is not None and not run.lost
        found[name] = Path(run.session.path)
    lab = _lab("p")
    run = lab.run(SINUSOID, focal_mm=24.5, folder=folder, name="p-sinusoid")
    assert run.session is not None
    found["p-sinusoid"] = Path(run.session.path)
    asked = lab.carry_out(run_plan(RunStep("asked-sinusoid", dict(SINUSOID), 24.5,
                                           law="predictive")), folder=folder)
    assert asked.session is not None and asked.law == "predictive"
    found["asked-sinusoid"] = Path(asked.session.path)
    return found


def test_a_predictive_session_is_compared_with_its_own_model(
        sessions: dict[str, Path]) -> None:
    result = analyze_session(sessions["predictive-sinusoid"])
    recorded = Predictor.from_head(msgspec.structs.replace(load_config(None).head, **HEAD))
    assert result.law == "predictive" and result.predictor == recorded
    g = complex(predictive.closed_loop_response(result.model, recorded, 1.0,
                                                model_loop(result.model)))
    paper = complex(closed_loop_response(result.model, 1.0))
    text = report(result)
    assert f"(the predictive law's model predicts {abs(g):.3f})" in text
    assert "predictive law" in text.splitlines()[0] and "G(s) predicts" not in text
    # The prediction is this law's: the camera's measured gain is within 5 % of it (the
    # short run's fit of the ground truth), and it is not the P law's.
    assert result.summary.gain == pytest.approx(abs(g), rel=0.05)
    assert abs(abs(g) - abs(paper)) > 0.1


def test_a_run_that_asked_for_the_law_is_compared_with_it(sessions: dict[str, Path]) -> None:
    asked = analyze_session(sessions["asked-sinusoid"])
    assert asked.law == "predictive" and asked.predictor is not None
    p = analyze_session(sessions["p-sinusoid"])
    assert p.law == "p" and p.predictor is None
    g = complex(closed_loop_response(p.model, 1.0))
    assert f"(G(s) predicts {abs(g):.3f})" in report(p)


def test_a_predictive_ramp_says_its_law_s_errors(sessions: dict[str, Path]) -> None:
    result = analyze_session(sessions["predictive-ramp"])
    assert result.predictor is not None
    loop = model_loop(result.model)
    turn_deg = predictive.ramp_error_deg(result.model, result.predictor, 10.0, loop)
    text = report(result)
    assert f"the predictive law's model: 0.0000 s steady, {turn_deg:.3f} deg at the turn" in text
    assert "the paper's v T/K" not in text


def test_the_head_s_config_record_says_the_law() -> None:
    config = load_config(None)
    config = msgspec.structs.replace(config, head=msgspec.structs.replace(config.head, **HEAD))
    record = json.dumps(config_record("head-controller", "client", config,
                                      {"law": "predictive"}))
    assert head_law(record) == ("predictive", Predictor.from_head(config.head))
    assert head_law(record, asked="p") == ("p", None)
    configured = json.dumps(config_record("head-controller", "client", config, {}))
    assert head_law(configured) == ("p", None)  # (its configured head.law)
