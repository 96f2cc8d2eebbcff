"""The report page of a campaign under the predictive law: it says the law, shows that
law's fit (not the P law's), a table of what it tracks against the P law at the same plant,
and figures captioned for that law; every value stays text."""

from __future__ import annotations

import json
from typing import Any

import pytest

from analysis.figures import with_sigma
from services.campaign import Campaign, RunRecord
from services.plans import RunStep
from services.report import render_report, run_settings, software
from services.session_analysis import write_results
from tests.analysis.test_figures_law import predictive_identification
from tests.services.test_report import HOSTILE, Page


@pytest.fixture(scope="module")
def page(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], str]:
    folder = tmp_path_factory.mktemp("campaign")
    runs = [RunRecord(0, RunStep(HOSTILE, {"kind": "sinusoid"}, 24.5), "completed", None, "",
                      3.0)]
    about = Campaign(folder, "short.toml", runs, "virtual", {"wall_s": 3.0})
    written = write_results(predictive_identification(), about.report_dir)
    results = json.loads(written[0].read_text(encoding="utf-8"))
    html = render_report(results, [p.name for p in written], about, settings=run_settings([]),
                         made_with=software(), page_dir=about.report_dir)
    return results, html


def test_the_page_says_the_law_and_shows_its_own_fit(page: tuple[dict[str, Any], str]) -> None:
    results, html = page
    assert results["law"] == "predictive" and results["fit"] is None
    assert "Control law: <strong>predictive</strong>" in html
    assert "<th>fit, the predictive law&#39;s sampled-data model</th>" in html
    assert "<th>fit, paper&#39;s G(s) (T_V = 50 ms)</th>" not in html
    fit = results["fit_law"]
    assert with_sigma(fit["K_A"], fit["sigma_K_A"]) in html  # with its sigma
    assert "&lt;script&gt;" in html and "<script>" not in html


def test_the_extension_table_is_the_bounds_of_both_laws(page: tuple[dict[str, Any], str]
                                                        ) -> None:
    results, html = page
    one_hz = next(r for r in results["extension"]["sinusoid"] if r["freq_hz"] == 1.0)
    row = (f"<tr><td class=\"num\">1</td><td class=\"num\">{one_hz['p_max_amplitude_deg']:.2f}"
           f"</td><td class=\"num\">{one_hz['law_max_amplitude_deg']:.2f}</td>"
           f"<td class=\"num\">{one_hz['ratio']:.2f}</td>")
    assert row in html
    assert one_hz["ratio"] > 2
    steady = results["extension"]["ramp_steady_error"]
    assert steady["law_deg"] < 0.2 * steady["p_deg"]
    assert "The predictive law against the P law" in html


def test_the_figures_are_captioned_for_the_law(page: tuple[dict[str, Any], str]) -> None:
    _, html = page
    parsed = Page()
    parsed.feed(html)
    assert parsed.images == ["figure4.png", "figure5.png", "figure7.png"]
    four, five, seven = parsed.captions
    assert "under the predictive law" in four and "P law's G(s) on the same plant" in four
    assert "the dotted grey line is the same boundary for the P law" in five
    assert "At 1 Hz it keeps" in five
    assert "about zero" in seven
