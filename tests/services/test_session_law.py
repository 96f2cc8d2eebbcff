"""Identification knows the control law each session ran under: predictive-law sessions
are fitted with that law's model and the estimator the head recorded (not a module
default), P-law sessions exactly as before, and the two are never fitted together."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import msgspec
import pytest

from analysis.identify import fit_g_of_s
from analysis.predictive import Predictor
from protocol.config import HeadConfig, ServiceConfig, load_config
from services.plans import run_plan
from services.session_analysis import (
    _fit_json,
    identify_by_law,
    identify_sessions,
    recorded_law,
    results_json,
    session_law,
)
from services.sessions import SessionError, SessionFile, read_session
from services.virtual import VirtualLab
from tests.conftest import fixlab

# Not the head's defaults (alpha 0.5, beta 1.2, K_P 12/s): the fit must take the estimator
# the session recorded. With the defaults instead, the same points fit T_A 25 % and K_A
# 4.8 % off the plant (measured), far outside the tolerances below.
ALPHA, BETA, K_P_PER_S = 0.6, 1.0, 10.0
# Short runs at 1 deg: 0.5 to 2.5 Hz, where the predictive law's response departs from 1.
PERIODS_S = (("2.0", "3"), ("1.0", "4"), ("0.6", "5"), ("0.4", "6"))


def _lab(law: str, **head: float) -> VirtualLab:
    config = load_config(None)
    config = msgspec.structs.replace(config, head=msgspec.structs.replace(
        config.head, law=law, **head))
    return VirtualLab.started(config, seed=5, arm_limit_scale=4.0)


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Path], list[Path]]:
    """(FIXLAB_HOME, predictive-law sessions, P-law sessions), all in home/sessions."""
    home = tmp_path_factory.mktemp("home")
    folder = home / "sessions"
    found: dict[str, list[Path]] = {"predictive": [], "p": []}
    for law, head, periods in (
            ("predictive", {"alpha": ALPHA, "beta": BETA, "K_P_per_s": K_P_PER_S}, PERIODS_S),
            ("p", {}, PERIODS_S[:3])):
        lab = _lab(law, **head)
        for period, cycles in periods:
            run = lab.run({"kind": "sinusoid", "amplitude_deg": "1.0", "period_s": period,
                           "cycles": cycles}, focal_mm=24.5, folder=folder,
                          name=f"{law}-sinusoid-1deg-{period}s")
            assert run.session is not None
            found[law].append(Path(run.session.path))
    return home, found["predictive"], found["p"]


def test_predictive_sessions_identify_the_simulated_plant(
        sessions: tuple[Path, list[Path], list[Path]]) -> None:
    _, predictive, _ = sessions
    ident = identify_sessions(predictive)
    world = load_config(None).world  # the simulated plant: T_A 22.3 ms, K_A 54.1 1/s
    assert ident.law == "predictive"
    assert ident.law_parameters == asdict(Predictor.from_head(msgspec.structs.replace(
        HeadConfig(), alpha=ALPHA, beta=BETA, K_P_per_s=K_P_PER_S)))
    assert ident.paper_fit is None and ident.sampled_fit is None  # the P law's: not its loop
    fit = ident.law_fit
    assert fit is not None and fit.converged and fit.form == "law"
    # Tolerances from what was measured: this set fits T_A +1.3 %, K_A +1.7 % (a set of 5
    # runs at the default estimator, +2.2 % and +1.9 %); the P law's sampled-data fit of the
    # same plant misses T_A by 2.2 %: the models replace each sampler by its fundamental.
    assert fit.T_A_s == pytest.approx(world.T_A_s, rel=0.05)
    assert fit.K_A == pytest.approx(world.K_A, rel=0.03)
    results = results_json(ident)
    assert results["law"] == "predictive"
    assert results["fit"] is None and results["fit_sampled"] is None
    assert results["fit_law"]["law"] == "predictive"
    assert results["fit_law"]["T_A_s"] == fit.T_A_s
    extension = results["extension"]
    one_hz = next(row for row in extension["sinusoid"] if row["freq_hz"] == 1.0)
    assert one_hz["ratio"] > 2  # the "at least 2x the P law's" at 24.5 mm, 1 Hz
    assert extension["ramp_steady_error"]["ratio"] < 0.2


def test_p_law_sessions_are_fitted_as_before(
        sessions: tuple[Path, list[Path], list[Path]]) -> None:
    _, _, p_law = sessions
    ident = identify_sessions(p_law)
    assert ident.law == "p" and ident.law_fit is None
    used = ident.used_sinusoids()
    assert len(used) == 3
    f, g, ph = ([p.freq_hz for p in used], [p.gain for p in used],
                [p.phase_deg for p in used])
    results = results_json(ident)
    # The very fits the P law had before there were two laws, number for number.
    assert results["fit"] == _fit_json(fit_g_of_s(f, g, ph, ident.known), "p")
    assert results["fit_sampled"] == _fit_json(
        fit_g_of_s(f, g, ph, ident.known, loop=ident.loop), "p")
    assert results["fit_law"] is None and results["extension"] is None
    assert ident.plant_paths  # (the plant path is the P law's alone)


def test_sessions_of_two_laws_are_never_fitted_together(
        sessions: tuple[Path, list[Path], list[Path]]) -> None:
    _, predictive, p_law = sessions
    mixed = [predictive[0], p_law[0], predictive[1], p_law[1], predictive[2], p_law[2]]
    found = identify_by_law(mixed)
    assert [i.law for i in found] == ["p", "predictive"]
    assert {p.session for p in found[0].sinusoids} == {p.stem for p in p_law}
    assert {p.session for p in found[1].sinusoids} == {p.stem for p in predictive[:3]}
    with pytest.raises(SessionError, match="different control laws"):
        identify_sessions(mixed)


def test_the_law_a_run_asked_for_comes_before_the_heads_configured_one(
        sessions: tuple[Path, list[Path], list[Path]], tmp_path: Path) -> None:
    _, predictive, p_law = sessions
    assert recorded_law(predictive[0]) == session_law(read_session(predictive[0])) == (
        "predictive")
    assert recorded_law(p_law[0]) == "p"
    head = {"json": json.dumps({"config": msgspec.to_builtins(ServiceConfig())})}
    asked = SessionFile(tmp_path / "x.mcap", {
        "fixlab.session": {"experiment": json.dumps({"law": "predictive"})},
        "fixlab.config.head-controller": head}, [])
    assert session_law(asked) == "predictive"  # (the head's config says p)
    assert session_law(SessionFile(tmp_path / "y.mcap", {}, [])) == "p"  # before the laws


def test_analyze_prints_the_law_and_writes_each_laws_results_apart(
        sessions: tuple[Path, list[Path], list[Path]], tmp_path: Path) -> None:
    home, predictive, p_law = sessions
    one = fixlab("analyze", predictive[0].stem, home=home)
    assert one.returncode == 0, one.stderr
    assert "control law: predictive" in one.stdout
    out = tmp_path / "out"
    done = fixlab("analyze", *(p.stem for p in [*predictive, *p_law]), "--out", str(out),
                  home=home)
    assert done.returncode == 0, done.stderr
    assert "control law: p\n" in done.stdout and "control law: predictive (" in done.stdout
    for law in ("p", "predictive"):
        results = json.loads((out / law / "results.json").read_text())
        assert results["law"] == law
        assert (out / law / "figure4.png").exists()


def test_a_run_without_a_law_after_a_switch_is_the_law_the_head_ran(tmp_path: Path) -> None:
    """The head keeps the law a run switched it to; the next run, asking none, ran under
    that law, and its session says so (the head's config details say the law it runs)."""
    from services.plans import run_of

    lab = _lab("p")
    params = {"kind": "sinusoid", "amplitude_deg": "1.0", "period_s": "1.0", "cycles": "2"}
    switched = lab.carry_out(run_plan(run_of(params, 24.5, law="predictive")), folder=tmp_path)
    unasked = lab.run(params, focal_mm=24.5, folder=tmp_path, name="unasked")
    assert switched.session is not None and unasked.session is not None
    assert "law" not in read_session(Path(unasked.session.path)).experiment
    assert recorded_law(Path(unasked.session.path)) == "predictive"
    assert recorded_law(Path(switched.session.path)) == "predictive"
