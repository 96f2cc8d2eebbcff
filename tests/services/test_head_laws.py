"""The control laws on synthetic targets: the estimator, the reconstruction from a delayed
error, and the laws as the head controller runs them."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from protocol.config import HeadConfig, ServiceConfig
from protocol.messages import VisionError
from services.head.core import HeadController
from services.head.laws import AlphaBeta, PanHistory, PredictiveLaw, ProportionalLaw

FIELD_S = 1 / 59.94


def test_alpha_beta_follows_a_constant_velocity_target_exactly() -> None:
    # A ramp is the estimator's own model: after the two-point start it is exact.
    est = AlphaBeta(alpha=0.5, beta=1.2, field_period_s=FIELD_S)
    for k in range(40):
        est.update(k * FIELD_S, 3.0 + 7.5 * k * FIELD_S)
    assert est.velocity_dps == pytest.approx(7.5, rel=1e-9)
    assert est.angle_at(40 * FIELD_S) == pytest.approx(3.0 + 7.5 * 40 * FIELD_S, abs=1e-9)


def test_alpha_beta_counts_a_dropped_field_and_ignores_arrival_jitter() -> None:
    # Arrivals quantized to the head's 1.77 ms cycle and one field missing: the velocity
    # is still the ramp's (dt counts whole fields).
    est = AlphaBeta(alpha=0.5, beta=1.2, field_period_s=FIELD_S)
    rng = np.random.default_rng(1)
    for k in [*range(10), *range(11, 30)]:
        t = k * FIELD_S
        est.update(t + rng.uniform(0, 1 / 565), 2.0 * t)
    assert est.velocity_dps == pytest.approx(2.0, rel=1e-9)


def test_alpha_beta_lag_on_a_sinusoid_is_the_models() -> None:
    # The steady response of the recursion at 1 Hz against analysis.predictive's Hx, Hv.
    from analysis.predictive import estimator_response

    est = AlphaBeta(alpha=0.5, beta=1.2, field_period_s=FIELD_S)
    t = np.arange(600) * FIELD_S
    x, v = [], []
    for tk in t:
        est.update(float(tk), math.sin(2 * math.pi * tk))
        x.append(est.angle_deg)
        v.append(est.velocity_dps)
    late = t > 5.0
    z = np.exp(2j * np.pi * FIELD_S)
    hx, hv = estimator_response(0.5, 1.2, np.asarray(z), FIELD_S)
    for series, h in ((np.asarray(x), complex(hx)), (np.asarray(v), complex(hv))):
        fit = np.linalg.lstsq(np.column_stack([np.sin(2 * np.pi * t[late]),
                                               np.cos(2 * np.pi * t[late])]),
                              series[late], rcond=None)[0]
        assert complex(fit[0], fit[1]) == pytest.approx(h, rel=1e-6)


def test_pan_history_interpolates() -> None:
    history = PanHistory()
    for k in range(10):
        history.add(k * 0.01, 2.0 * k)
    assert history.at(0.035) == pytest.approx(7.0)
    assert history.at(-1.0) == 0.0 and history.at(1.0) == 18.0


def _law(**kw: float) -> PredictiveLaw:
    args = dict(alpha=0.5, beta=1.2, K_P_per_s=12.0, delay_s=0.0417, lead_s=0.0, K_V=0.9,
                K_A=55.0, field_period_s=FIELD_S)
    args.update(kw)
    return PredictiveLaw(**args)


def test_predictive_law_reconstructs_the_target_from_a_delayed_error() -> None:
    # The pan moves at 5 deg/s, the target at 10 deg/s; each field's error describes the
    # scene delay_s before it arrives, scaled by K_V. The law's estimate is the target.
    law, delay = _law(), 0.0417

    def target(t: float) -> float:
        return 1.0 + 10.0 * t

    def pan(t: float) -> float:
        return 5.0 * t

    now = 0.0
    for cycle in range(565):
        now = cycle / 565
        field = math.floor(now / FIELD_S)
        arrived = field * FIELD_S
        seen = arrived - delay
        error = 0.9 * (target(seen) - pan(seen))
        law.command(now, pan(now), error, arrived)
    assert law.estimator.velocity_dps == pytest.approx(10.0, rel=1e-6)
    assert law.target_deg(now) == pytest.approx(target(now), abs=1e-6)


def test_predictive_law_commands_feed_forward_plus_the_pan_error() -> None:
    law = _law(K_P_per_s=12.0)
    law.estimator.update(0.0, 2.0)
    law.estimator.update(FIELD_S, 2.0 + 4.0 * FIELD_S)
    law._received_s = 0.5  # no new measurement this cycle
    now = FIELD_S + 0.01
    increment = law.command(now, 1.5, 0.0, 0.5)
    expected = (4.0 + 12.0 * (2.0 + 4.0 * (FIELD_S + 0.01) - 1.5)) / 55.0
    assert increment == pytest.approx(expected, rel=1e-12)


def test_predictive_law_caps_the_rate() -> None:
    law = _law(max_rate_dps=100.0)
    law.command(0.0, 0.0, 9.0, 0.0)  # 10 deg off at once
    assert law.command(0.001, 0.0, 9.0, 0.0) == pytest.approx(100.0 / 55.0)


def test_proportional_law_is_the_papers() -> None:
    assert ProportionalLaw(0.2).command(1.0, 3.0, 0.5, 0.9) == pytest.approx(0.1)


def _error(value: float) -> VisionError:
    return VisionError(stamp_s=0.0, seq=0, visual_error_deg=value, score=0.9, lost=False,
                       exposure_s=0.0, processing_s=0.0005, field_seq=0, focal_mm=24.5,
                       u_px=300.0)


def test_head_controller_runs_the_configured_law_and_resets_it_when_holding() -> None:
    config = ServiceConfig(head=HeadConfig(law="predictive"))
    controller = HeadController.from_config(config)
    assert isinstance(controller.law, PredictiveLaw)
    controller.on_visual_error(_error(0.9), 0.0)
    # The first field: the target at pan + error / K_V = 1 deg, no velocity yet.
    assert controller.step(0.001).increment_deg == pytest.approx(12.0 * 1.0 / 55.0)
    controller.step(1.0)  # no error for a second: holding
    assert controller.law.estimator.count == 0
    p = HeadController.from_config(ServiceConfig())
    p.on_visual_error(_error(0.9), 0.0)
    assert isinstance(p.law, ProportionalLaw)
    assert p.step(0.001).increment_deg == pytest.approx(0.2 * 0.9)


def test_head_config_refuses_an_unknown_law_and_an_unstable_estimator() -> None:
    with pytest.raises(msgspec.ValidationError, match=r"head\.law"):
        msgspec.convert({"head": {"law": "pid"}}, ServiceConfig)
    with pytest.raises(msgspec.ValidationError, match="2 alpha"):
        msgspec.convert({"head": {"alpha": 1.5, "beta": 1.2}}, ServiceConfig)


def test_head_law_query_switches_the_law_and_says_so() -> None:
    from protocol.clock import ServiceClock
    from protocol.keys import Keys
    from protocol.messages import HeadEvent
    from services.head.core import HeadLoop
    from services.params import QueryError
    from services.virtual_bus import Scheduler, VirtualNetwork

    network = VirtualNetwork(Scheduler(), 0.0)
    keys = Keys()
    bus = network.endpoint(ServiceClock(source=lambda: 0.0))
    events = bus.take(keys.head_events, HeadEvent)
    loop = HeadLoop(bus, keys, HeadController.from_config(ServiceConfig()), lambda: 2.0)
    assert loop.controller.law.name == "p"
    assert network.query(keys.head_law, {"law": "predictive"}) == '{"law": "predictive"}'
    assert isinstance(loop.controller.law, PredictiveLaw)
    network.scheduler.run_until(lambda: False, 1.0)
    said = [r.message for r in events.all()]
    assert [(e.kind, e.detail) for e in said] == [("law", "control law set to predictive")]
    with pytest.raises(QueryError) as raised:
        network.query(keys.head_law, {"law": "pid"})
    assert raised.value.parameter == "law" and raised.value.allowed == "p | predictive"
    assert isinstance(loop.controller.law, PredictiveLaw)  # a refused query changes nothing


def test_a_run_under_a_law_sets_it_first_and_records_it() -> None:
    from services.plans import SetLaw, SetZoom, run_of, run_plan

    run = run_of({"kind": "ramp", "velocity_dps": "10.0", "arc_deg": "20.0"}, 24.5,
                 "predictive")
    steps = list(run_plan(run))
    assert steps[:2] == [SetLaw("predictive"), SetZoom(24.5)]
    assert run.experiment["law"] == "predictive"
    plain = run_of({"kind": "ramp", "velocity_dps": "10.0", "arc_deg": "20.0"}, 24.5)
    assert not any(isinstance(s, SetLaw) for s in run_plan(plain))
    assert "law" not in plain.experiment


def test_a_late_error_is_put_back_to_the_time_it_describes() -> None:
    # Errors stamped once a field; one arrives 12 ms later than the others. Its lateness
    # against the fastest transit is taken off, so the reconstruction reads the pan of the
    # time the error describes and the estimate stays the target's.
    law, delay = _law(), 0.0417
    target, pan_rate = 10.0, 40.0  # deg/s: the pan moving fast makes a wrong pan time show
    now = 0.0
    for field in range(60):
        stamp = field * FIELD_S + 0.050  # vision clock = head clock - 5 s here
        late = 0.012 if field == 45 else 0.0
        arrived = stamp - 5.0 + 0.0003 + late
        seen = arrived - late - delay  # (delay_s counts the fastest transit in)
        error = 0.9 * (target * seen - pan_rate * seen)
        now = arrived
        law.command(now, pan_rate * now, error, arrived, stamp)
        if field == 45:
            assert law.estimator.angle_deg == pytest.approx(target * seen, abs=1e-6)
    assert law.estimator.velocity_dps == pytest.approx(target, rel=1e-6)
