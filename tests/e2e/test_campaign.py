"""The paper's campaigns in virtual time, end to end through the `fixlab` command: the
sessions they record, the identification from those sessions alone, the report, and the
identified model served by the analysis service over a real router."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from analysis.model import (
    closed_loop_response,
    critical_gain,
    resonance_hz,
    stability_gain,
)
from protocol.codec import decode
from protocol.keys import Keys
from protocol.messages import BoundsReply, ErrorReply, FixationModel, ModelReply
from services.client import open_client, query
from tests.conftest import StartService, fixlab

# Whole campaigns: minutes, not the default 120 s per test.
pytestmark = [pytest.mark.e2e, pytest.mark.timeout(900)]
PAPER = FixationModel()


@pytest.fixture(scope="module")
def table1(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any], str]:
    """`fixlab campaign table1 --virtual`: (folder, results.json, printed summary)."""
    home = tmp_path_factory.mktemp("home")
    folder = home / "table1"
    done = fixlab("campaign", "table1", "--virtual", "--out", str(folder), home=home,
                  timeout_s=900)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "[run 17 of 17" in done.stderr  # the progress display
    results = json.loads((folder / "report" / "results.json").read_text())
    return folder, results, done.stdout


RAMP_PLAN = """
[[run]]
kind = "ramp"
velocity_dps = [6, 10, 16]
focal_mm = 39.8

[[run]]
kind = "ramp"
velocity_dps = [3, 5]
focal_mm = 100.8
"""


@pytest.fixture(scope="module")
def ramps(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    home = tmp_path_factory.mktemp("home")
    plan = home / "ramps.toml"
    plan.write_text(RAMP_PLAN)
    folder = home / "ramps"
    done = fixlab("campaign", str(plan), "--virtual", "--out", str(folder), "--quiet",
                  home=home, timeout_s=900)
    assert done.returncode == 0, done.stdout + done.stderr
    return folder, json.loads((folder / "report" / "results.json").read_text())


def test_table1_fitted_in_the_papers_form_gives_the_papers_constants(
        table1: tuple[Path, dict[str, Any], str]) -> None:
    _, results, summary = table1
    fit = results["fit"]
    assert fit["converged"]
    assert fit["T_A_s"] == pytest.approx(0.025, rel=0.05)
    assert fit["K_A"] == pytest.approx(55.0, rel=0.05)
    assert "T_A = 0.02" in summary and "K_A = 5" in summary
    # Every run was usable, and the reconstruction from the head record alone matched the
    # ground truth to under half of what the target moves in a field at its fastest (the
    # error is held for a field, so the reconstruction is a staircase).
    assert len(results["sinusoids"]) == 17
    assert results["warnings"] == ["no ramp sessions: no ramp slopes, no figure 7"]
    for point in results["sinusoids"]:
        per_field_deg = 2 * math.pi * point["freq_hz"] * point["amplitude_deg"] / 59.94
        assert point["reconstruction_rms_deg"] < 0.5 * per_field_deg, point
        # The gain and phase from the reconstruction can differ from the truth's only by the
        # reconstruction's own error: their sinusoids differ by at most sqrt(2) times its
        # rms (the method is exact where the error the head holds is T_V = 50 ms old; here
        # it is about 51 ms: the hop and the head's cycle, which tells near resonance).
        apart = math.sqrt(2) * point["reconstruction_rms_deg"] / point["amplitude_deg"]
        assert point["gain"] == pytest.approx(point["truth_gain"], abs=apart), point
        assert point["phase_deg"] == pytest.approx(
            point["truth_phase_deg"], abs=math.degrees(math.asin(apart / point["truth_gain"]))
        ), point


def test_the_sampled_data_fit_recovers_the_worlds_true_constants(
        table1: tuple[Path, dict[str, Any], str]) -> None:
    _, results, _ = table1
    sampled, plant = results["fit_sampled"], results["plant"]
    assert sampled["converged"]
    assert sampled["T_A_s"] == pytest.approx(plant["T_A_s"], rel=0.05)
    assert sampled["K_A"] == pytest.approx(plant["K_A"], rel=0.05)
    # The plant path from the head's commands and pan readings alone is the world's motor,
    # and its delay the one the sampled-data model was given (recorded by the virtual lab).
    path = results["plant_path"]
    assert len(path["runs"]) == 17
    assert path["T_A_s"] == pytest.approx(plant["T_A_s"], rel=0.02)
    assert path["K_A"] == pytest.approx(plant["K_A"], rel=0.01)
    assert path["delay_s"] == pytest.approx(results["loop"]["plant_delay_s"], abs=0.0005)


def test_the_fitted_curve_matches_the_papers_at_1_hz_and_its_resonance(
        table1: tuple[Path, dict[str, Any], str]) -> None:
    _, results, _ = table1
    fit = results["fit"]
    g = complex(closed_loop_response(PAPER, 1.0))
    assert fit["gain_at_1hz"] == pytest.approx(abs(g), rel=0.03)
    assert fit["phase_at_1hz_deg"] == pytest.approx(math.degrees(math.atan2(g.imag, g.real)),
                                                    rel=0.03)
    assert fit["resonance_hz"] == pytest.approx(resonance_hz(PAPER), rel=0.03)
    assert fit["resonance_hz"] == pytest.approx(2.0, rel=0.05)  # "around 2 Hz"
    assert results["discrete"]["critical_gain"] == pytest.approx(4 / 27, abs=1e-9)
    assert results["discrete"]["stability_gain"] == pytest.approx((math.sqrt(5) - 1) / 2,
                                                                  abs=1e-9)
    assert critical_gain() == results["discrete"]["critical_gain"]
    assert stability_gain() == results["discrete"]["stability_gain"]


def test_the_report_has_the_figures_and_every_number(
        table1: tuple[Path, dict[str, Any], str]) -> None:
    folder, results, _ = table1
    report = folder / "report"
    for name in ("figure4", "figure5"):
        for suffix in (".png", ".svg"):
            assert (report / (name + suffix)).stat().st_size > 10_000, name + suffix
    page = (report / "report.html").read_text()
    assert 'src="figure4.png"' in page and "0.025" in page
    assert "plant path: delay (ms)" in page
    assert {"fit", "fit_sampled", "discrete", "ramp"} <= set(results)
    model = json.loads((report / "model.json").read_text())["model"]
    assert model["K_A"] == pytest.approx(results["fit"]["K_A"])
    assert "identified from 17 sinusoid" in model["source"]
    campaign = json.loads((folder / "campaign.json").read_text())
    assert all(r["state"] == "completed" for r in campaign["runs"])
    assert campaign["timings"]["lab_s"] > 200  # about 4 minutes of lab time simulated


def test_a_finished_campaign_resumes_to_nothing_and_analyze_reads_it(
        table1: tuple[Path, dict[str, Any], str], tmp_path: Path) -> None:
    folder, results, _ = table1
    again = fixlab("campaign", "table1", "--virtual", "--out", str(folder), home=tmp_path)
    assert again.returncode == 0, again.stderr
    assert "(0 to do)" in again.stderr
    out = tmp_path / "analysis"
    analyzed = fixlab("analyze", "--campaign", str(folder), "--out", str(out), home=tmp_path)
    assert analyzed.returncode == 0, analyzed.stderr
    assert "17 of 17 used" in analyzed.stdout
    redone = json.loads((out / "results.json").read_text())
    assert redone["fit"]["T_A_s"] == pytest.approx(results["fit"]["T_A_s"], rel=1e-9)
    # Another plan in the same folder is refused rather than mixed in.
    other = fixlab("campaign", "table2", "--virtual", "--out", str(folder), home=tmp_path)
    assert other.returncode == 2 and "holds another campaign" in other.stderr


def test_ramp_slopes_per_focal_length_are_t_over_k(ramps: tuple[Path, dict[str, Any]]) -> None:
    folder, results = ramps
    ramp = results["ramp"]
    # With the loop's own gain per field, K = T K_C K_A: T/K = 1/(K_C K_A) of the plant.
    expected = 1.0 / (PAPER.K_C * results["plant"]["K_A"])
    assert set(ramp["slope_s"]) == {"39.8", "100.8"}
    for slope in ramp["slope_s"].values():
        assert slope == pytest.approx(expected, rel=0.03)
        assert slope == pytest.approx(ramp["expected_slope_s"], rel=0.03)
    assert ramp["paper_slope_s"] == pytest.approx((1 / 59.94) / 0.2)
    assert (folder / "report" / "figure7.png").stat().st_size > 10_000
    assert results["warnings"] == ["no sinusoid sessions: no fit of G(s), no figures 4 and 5"]


def test_bad_plans_get_clear_errors(tmp_path: Path) -> None:
    unknown = fixlab("campaign", "table9", "--virtual", home=tmp_path)
    assert unknown.returncode == 2 and "give table1, table2, all" in unknown.stderr
    plan = tmp_path / "bad.toml"
    plan.write_text('[[run]]\nkind = "ramp"\nvelocity_dps = 5\nspeed = 3\n')
    bad = fixlab("campaign", str(plan), "--virtual", home=tmp_path)
    assert bad.returncode == 2 and "unknown key 'speed'" in bad.stderr
    missing = fixlab("analyze", "--campaign", str(tmp_path / "nothing"), home=tmp_path)
    assert missing.returncode == 1 and "no sessions" in missing.stderr


def test_the_analysis_service_serves_the_identified_model(
        table1: tuple[Path, dict[str, Any], str], start_service: StartService,
        endpoint: str, monkeypatch: pytest.MonkeyPatch) -> None:
    folder, results, _ = table1
    keys = Keys()
    # The service reads models only under its lab's folders: the campaign's is in its home.
    monkeypatch.setenv("FIXLAB_HOME", str(folder.parent))
    start_service("router", "--listen", endpoint)
    client = open_client(endpoint, timeout_s=15)
    try:
        start_service("analysis", "--connect", endpoint).wait_alive(client, keys, 15)

        def model() -> FixationModel:
            answers = query(client, keys.analysis_model)
            assert answers and answers[0].ok is not None
            return decode(answers[0].ok, ModelReply).model

        assert model().K_A == 55.0 and "paper" in model().source
        loaded = query(client, f"{keys.analysis_load}?path={folder / 'report'}")
        assert loaded and loaded[0].ok is not None, loaded
        identified = model()
        assert identified.K_A == pytest.approx(results["fit"]["K_A"])
        assert "identified" in identified.source
        bounds = query(client, keys.analysis_bounds + "?focal_mm=24.5;freq_hz=1")
        assert bounds[0].ok is not None
        reply = decode(bounds[0].ok, BoundsReply)
        assert reply.model.T_A_s == pytest.approx(results["fit"]["T_A_s"])
        bad = query(client, f"{keys.analysis_load}?path={folder / 'nothing.json'}")
        assert bad[0].error is not None and "no model file" in decode(bad[0].error,
                                                                      ErrorReply).error
        assert model().K_A == pytest.approx(results["fit"]["K_A"])  # unchanged by the error
        assert query(client, f"{keys.analysis_load}?paper=1")[0].ok is not None
        assert model().K_A == 55.0
    finally:
        client.close()

