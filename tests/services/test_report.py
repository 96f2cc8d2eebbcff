"""The campaign report page: hostile names and reasons stay text, every figure has a caption
that says what it shows, the fits' numbers carry their ± , and the page says how the
campaign was run (seed and settings from the sessions), with which software (versions,
commit), and links to each run's session."""

from __future__ import annotations

import json
import subprocess
from html.parser import HTMLParser
from importlib import metadata
from pathlib import Path
from typing import Any

import msgspec
import pytest

from analysis.figures import with_sigma
from protocol.config import ServiceConfig
from protocol.keys import Keys
from services.campaign import Campaign, RunRecord
from services.plans import RunStep
from services.recorder.store import open_session
from services.report import render_report, run_settings, session_link, software
from services.runner import config_record
from services.session_analysis import write_results
from tests.analysis.test_figures import small_identification

HOSTILE = "<script>alert('x')</script>"
SEED = 7


class Page(HTMLParser):
    """The parts of a page the tests look at."""

    def __init__(self) -> None:
        super().__init__()
        self.tags: list[str] = []
        self.links: list[str] = []
        self.images: list[str] = []
        self.captions: list[str] = []
        self._in_caption = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.append(tag)
        found = dict(attrs)
        if tag == "a" and found.get("href"):
            self.links.append(str(found["href"]))
        if tag == "img":
            self.images.append(str(found.get("src")))
        if tag == "figcaption":
            self._in_caption = True
            self.captions.append("")

    def handle_endtag(self, tag: str) -> None:
        if tag == "figcaption":
            self._in_caption = False

    def handle_data(self, data: str) -> None:
        if self._in_caption:
            self.captions[-1] += data


def _session(folder: Path, name: str) -> Path:
    """A real session file recording each service's configuration (world seed SEED)."""
    base = ServiceConfig()
    config = msgspec.structs.replace(base, world=msgspec.structs.replace(base.world, seed=SEED))
    writer, info = open_session(folder, Keys("fixlab"), name, {"kind": "sinusoid"}, frames=0)
    for service in ("world", "vision", "head-controller", "target-robot", "recorder"):
        writer.add_config(service, config_record(service, "virtual", config,
                                                 {"runner": "virtual"}))
    return Path(writer.close(msgspec.structs.replace(info, state="completed")).path)


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> tuple[Campaign, dict[str, Any], str]:
    """A campaign folder with two real sessions (one a run named with markup), results and
    figures from a small identification, and the rendered page."""
    folder = tmp_path_factory.mktemp("campaign")
    inside = _session(folder / "sessions", "sinusoid-5deg-10s")
    outside = _session(tmp_path_factory.mktemp("elsewhere"), "ramp-10dps")
    runs = [RunRecord(0, RunStep(HOSTILE, {"kind": "sinusoid"}, 24.5), "completed",
                      str(inside), "", 30.0),
            RunRecord(1, RunStep("ramp-10dps-39.8mm", {"kind": "ramp"}, 39.8), "completed",
                      str(outside), "", 20.0),
            RunRecord(2, RunStep("ramp-99dps", {"kind": "ramp"}, 39.8), "refused", None,
                      "<img src=x onerror=alert(1)> too fast", 0.0)]
    plan = f"plan{HOSTILE}.toml"
    about = Campaign(folder, plan, runs, "virtual", {"wall_s": 51.0})
    written = write_results(small_identification(), about.report_dir)
    results = json.loads(written[0].read_text(encoding="utf-8"))
    results["warnings"].append(f"a warning with {HOSTILE}")
    page = render_report(results, [p.name for p in written], about,
                         settings=run_settings([inside, outside]), made_with=software(),
                         page_dir=about.report_dir)
    (about.report_dir / "report.html").write_text(page, encoding="utf-8")
    return about, results, page


def test_hostile_names_and_reasons_are_text(campaign: tuple[Campaign, dict[str, Any], str]
                                             ) -> None:
    _, _, page = campaign
    parsed = Page()
    parsed.feed(page)
    assert "script" not in parsed.tags
    assert "<script>" not in page and "&lt;script&gt;alert(" in page
    assert "<img src=x" not in page and "&lt;img src=x onerror=alert(1)&gt;" in page
    assert parsed.images == ["figure4.png", "figure5.png", "figure7.png"]


def test_every_figure_has_a_caption_that_says_what_it_shows(
        campaign: tuple[Campaign, dict[str, Any], str]) -> None:
    about, _, page = campaign
    parsed = Page()
    parsed.feed(page)
    four, five, seven = parsed.captions
    assert four.startswith("Figure 4. Frequency response")
    assert "paper's own G(s)" in four and "measured points minus each fit" in four
    assert "log scale" in five and "half the field of view" in five
    assert "forward" in seven and "backward" in seven and "T/K" in seven
    assert all(".png" not in caption for caption in parsed.captions)
    for figure in ("figure4.png", "figure5.png", "figure7.png"):
        assert (about.report_dir / figure).stat().st_size > 10_000


def test_fitted_numbers_carry_their_sigma(campaign: tuple[Campaign, dict[str, Any], str]
                                          ) -> None:
    _, results, page = campaign
    fit = results["fit"]
    assert with_sigma(fit["T_A_s"], fit["sigma_T_A_s"]) in page
    assert with_sigma(fit["K_A"], fit["sigma_K_A"]) in page
    slope = results["ramp"]["slope_s"]["39.8"]
    assert with_sigma(slope, results["ramp"]["sigma_slope_s"]["39.8"]) in page
    assert "±" in with_sigma(fit["K_A"], fit["sigma_K_A"])


def test_with_sigma_rounds_to_the_sigmas_second_digit() -> None:
    assert with_sigma(0.024691, 0.000163) == "0.02469 ± 0.00016"
    assert with_sigma(54.8123, 0.113) == "54.81 ± 0.11"
    assert with_sigma(123.4, 12.0) == "123 ± 12"
    assert with_sigma(0.025) == "0.025"
    assert with_sigma(None) == "-" and with_sigma(float("nan"), 0.1) == "-"


def test_the_page_says_how_and_with_what_it_was_run(
        campaign: tuple[Campaign, dict[str, Any], str]) -> None:
    _, _, page = campaign
    assert f"<tr><th>world seed</th><td>{SEED} (in 2 sessions)</td></tr>" in page
    assert f"--virtual --seed {SEED}" in page
    assert "<tr><th>runner</th><td>virtual</td></tr>" in page
    for package in ("fixlab", "numpy", "scipy", "sapien", "eclipse-zenoh"):
        assert f"<tr><th>{package}</th><td>{metadata.version(package)}</td></tr>" in page
    head = subprocess.run(["git", "-C", str(Path(__file__).parent), "rev-parse", "HEAD"],
                          capture_output=True, text=True, check=True).stdout.strip()
    assert f"<code>{head}</code>" in page
    assert "the tree was dirty" in page or "clean tree" in page


def test_sessions_are_linked_relative_inside_the_campaign_folder(
        campaign: tuple[Campaign, dict[str, Any], str]) -> None:
    about, _, page = campaign
    parsed = Page()
    parsed.feed(page)
    inside, outside = (Path(r.session) for r in about.runs[:2] if r.session)
    relative = f"../sessions/{inside.name}"
    assert relative in parsed.links
    assert (about.report_dir / relative).resolve() == inside.resolve()
    assert outside.as_uri() in parsed.links
    assert session_link(None, about.report_dir) is None
    assert session_link(str(about.folder / "sessions" / "a:b#c.mcap"), about.report_dir) == (
        "../sessions/a%3Ab%23c.mcap")
