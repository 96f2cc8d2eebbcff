"""The campaign report shows the timing each run had, as its session recorded it: the head's
period, each hop's latency, fields dropped and the real-time factor, the delays the fit took
for it, and a flag where its timing left what the model assumes (services.outcome's
timing_notes, the one judgement); a line for the campaign's worst; virtual runs labelled as
such, and a session from before sessions recorded their timing said to have none."""

from __future__ import annotations

import dataclasses
import html
import json
import shutil
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import pytest

from protocol.config import ServiceConfig
from services.campaign import Campaign, RunRecord
from services.outcome import DEFAULT_LIMITS
from services.plans import run_of
from services.report import campaign_timing, write_report
from services.sessions import SessionFile, read_session
from services.virtual import CLOCKS, VirtualLab
from services.virtual_timing import VirtualTiming

OLD_SESSION = Path(__file__).parent.parent / "fixtures" / "session-v1.mcap"
# The module's three virtual runs take 15-30 s here, several times that on a loaded machine.
pytestmark = pytest.mark.timeout(240)
ALIKE = {service: (0.0, 150.0) for service in CLOCKS}  # clocks that relate: hops compare
# Every message 6 ms on its way: each hop's p99 past the model's 5 ms.
SLOW = dataclasses.replace(VirtualTiming(), transport_s=0.006)


class Rows(HTMLParser):
    """The cells of the page's timing table, row by row."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[list[str]] = []
        self._in_table = self._in_cell = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        if tag == "table" and ("class", "timing") in attrs:
            self._in_table = True
        elif self._in_table and tag == "tr":
            self.rows.append([])
        elif self._in_table and tag in ("td", "th"):
            self._in_cell = True
            self.rows[-1].append("")

    def handle_endtag(self, tag: str) -> None:
        if tag == "table":
            self._in_table = False
        if tag in ("td", "th"):
            self._in_cell = False

    def handle_data(self, data: str) -> None:
        if self._in_cell:
            self.rows[-1][-1] += data


def _run(folder: Path, timing: VirtualTiming, clocks: dict[str, tuple[float, float]],
         period_s: str, cycles: str) -> Path:
    lab = VirtualLab(ServiceConfig(), timing=timing, clocks=clocks)
    lab.advance(1.0)
    before = set(folder.glob("*.mcap"))
    lab.run({"kind": "sinusoid", "amplitude_deg": "1", "period_s": period_s, "cycles": cycles},
            focal_mm=24.5, folder=folder, name=f"sinusoid-{period_s}s")
    (path,) = set(folder.glob("*.mcap")) - before
    return path


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory
           ) -> tuple[str, dict[str, Any], list[SessionFile]]:
    """A campaign of four real sessions: the virtual runner's own clocks, clocks that relate
    at its timing, the same with slow messages, and a session from before fixlab.timing."""
    folder = tmp_path_factory.mktemp("campaign")
    sessions = folder / "sessions"
    sessions.mkdir()
    # (each just long enough for the fit: 2 cycles after the first second)
    paths = [_run(sessions, VirtualTiming(), dict(CLOCKS), "1", "3"),
             _run(sessions, VirtualTiming(), ALIKE, "0.8", "4"),
             _run(sessions, SLOW, ALIKE, "0.6", "5"),
             Path(shutil.copy(OLD_SESSION, sessions / OLD_SESSION.name))]
    periods = ("1", "0.8", "0.6", "0.6")  # (the old session's is a 0.6 s sinusoid)
    runs = [RunRecord(i, run_of({"kind": "sinusoid", "amplitude_deg": "1", "period_s": period},
                                24.5), "completed", str(path), "", 10.0)
            for i, (path, period) in enumerate(zip(paths, periods, strict=True))]
    page, _ = write_report(Campaign(folder, "plan.toml", runs, "virtual"))
    results = json.loads((folder / "report" / "results.json").read_text(encoding="utf-8"))
    return page.read_text(encoding="utf-8"), results, [read_session(p) for p in paths]


def test_each_run_shows_the_timing_its_session_recorded(
        report: tuple[str, dict[str, Any], list[SessionFile]]) -> None:
    page, _, sessions = report
    parsed = Rows()
    parsed.feed(page)
    head, *rows = parsed.rows
    assert len(rows) == 4
    assert "world -> vision p50 / p99 (ms)" in head and "head period p50 / p99 / max (ms)" in head
    for row, session in zip(rows, sessions, strict=True):
        timing = session.timing
        if timing is None:
            assert row[2] == "not recorded" and row[3] == "-"
            continue
        assert row[2] == "virtual time"
        assert timing.head_period is not None
        assert row[3] == (f"{timing.head_period.p50_ms:.2f} / {timing.head_period.p99_ms:.2f}"
                          f" / {timing.head_period.max_ms:.2f}")
        for cell, hop in zip(row[5:8], ("world_to_vision", "vision_to_head", "head_to_world"),
                             strict=True):
            latency = timing.hops[hop].latency
            assert cell == ("clocks differ" if latency is None else
                            f"{latency.p50_ms:.2f} / {latency.p99_ms:.2f}")
        assert timing.fields is not None and timing.fields_dropped is not None
        assert row[8] == f"{timing.fields_dropped} of {timing.fields + timing.fields_dropped}"
    # the runner's own clocks differ; with clocks alike the hops are latencies
    assert rows[0][5] == "clocks differ" and rows[1][5] != "clocks differ"


def test_a_run_outside_the_models_timing_is_flagged_with_why(
        report: tuple[str, dict[str, Any], list[SessionFile]]) -> None:
    page, results, sessions = report
    parsed = Rows()
    parsed.feed(page)
    flags = [row[-1] for row in parsed.rows[1:]]
    assert flags == ["-", "-", "FLAG", "-"]
    slow = sessions[2].timing
    assert slow is not None
    p99_ms = slow.hops["vision_to_head"].latency.p99_ms  # type: ignore[union-attr]
    assert p99_ms > DEFAULT_LIMITS.max_hop_p99_s * 1e3
    assert f"vision to head took {p99_ms:.1f} ms at p99 (the model assumes at most 5 ms)" in page
    notes = [r["notes"] for r in results["run_timing"]["runs"]]
    assert [bool(n) for n in notes] == [False, False, True, False]


def test_the_campaign_line_says_its_worst(
        report: tuple[str, dict[str, Any], list[SessionFile]]) -> None:
    page, results, sessions = report
    summary = results["run_timing"]["summary"]
    slow = sessions[2].timing
    assert slow is not None
    worst = slow.hops["head_to_world"].latency.p99_ms  # type: ignore[union-attr]
    assert f"head -> world p99 at worst {worst:.2f} ms (run 3)" in summary
    fields = sum((s.timing.fields or 0) + (s.timing.fields_dropped or 0)
                 for s in sessions if s.timing is not None)
    assert f"0 of {fields} camera fields dropped" in summary[-2]
    assert summary[-1] == "1 of 3 runs left the timing the model assumes"
    assert all(line in html.unescape(page) for line in summary)
    assert "Virtual runs" in page  # labelled: the virtual lab's timing, not this machine's


def test_the_page_says_which_delays_the_fit_took_for_each_run(
        report: tuple[str, dict[str, Any], list[SessionFile]]) -> None:
    page, results, _ = report
    parsed = Rows()
    parsed.feed(page)
    delays = [row[-2] for row in parsed.rows[1:]]
    assert delays[0].startswith("modelled: plant 1.80 ms")  # clocks differ
    assert delays[1].startswith("measured: plant")
    assert delays[2].startswith("measured: plant")
    assert delays[3] == "modelled: plant 1.80 ms (run left out)"  # no timing recorded
    slow_ms = float(delays[2].split("plant ")[1].split(" ms")[0])
    assert slow_ms > 2 * SLOW.transport_s * 1e3  # the slow lab's two hops, and the loops'
    # the old session's run is too short for the fit (2 cycles of 0.6 s)
    assert results["sinusoids"][3]["problems"]
    assert "measured in 2 of 3 runs, modelled in 1" in results["loop"]["delays"]
    assert "measured in 2 of 3 runs" in page


def test_a_failed_runs_timing_says_how_the_run_ended(
        report: tuple[str, dict[str, Any], list[SessionFile]], tmp_path: Path) -> None:
    """results.json's run_timing listed a failed run's timing as any other's, without its
    state: read as a completed run's."""
    _, _, sessions = report
    reason = "the recording failed: session s was closed failed: Input/output error"
    runs = [RunRecord(0, run_of({"kind": "sinusoid", "amplitude_deg": "1", "period_s": "1"},
                                24.5), "completed", str(sessions[0].path), "", 10.0),
            RunRecord(1, run_of({"kind": "sinusoid", "amplitude_deg": "1", "period_s": "0.8"},
                                24.5), "failed", str(sessions[1].path), reason, 10.0)]
    timing = campaign_timing(Campaign(tmp_path, "plan.toml", runs, "virtual"), {})
    saved = [row.to_json() for row in timing.runs]
    assert [(r["state"], r["reason"]) for r in saved] == [("completed", ""), ("failed", reason)]
    assert saved[1]["timing"] is not None  # (the timing it had, still shown)
    assert timing.summary[-1] == ("1 of the 2 runs did not complete (run 2 failed): their "
                                  "timing is counted above, their numbers are not in the "
                                  "results")
