"""An auto-zoomed run in the campaign report: its session read back gives the focal length
and visual error over the motion, a figure with the +-FOV/2 band, and a row of the summary
table (services/report.py zoom_runs, analysis/zoom_run.py)."""

from __future__ import annotations

import json
from html.parser import HTMLParser
from pathlib import Path

import msgspec
import numpy as np
import pytest

from analysis.zoom_run import count_losses
from protocol.codec import encode
from protocol.config import load_config
from protocol.keys import Keys
from protocol.messages import (
    HeadRecord,
    MotionPlan,
    MotionStatus,
    RecordEnvelope,
    SessionInfo,
    ZoomControlStatus,
)
from services.analysis_service.core import AnalysisCore
from services.campaign import Campaign, RunRecord
from services.plans import RunStep
from services.recorder.store import SessionWriter
from services.report import changing_zoom, render_report, run_settings, software, zoom_runs
from services.session_analysis import write_results
from services.virtual import VirtualLab
from tests.analysis.test_figures import small_identification


class Cells(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.cells: list[str] = []
        self.images: list[str] = []
        self._in_cell = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self._in_cell = tag == "td"
        if tag == "td":
            self.cells.append("")
        if tag == "img":
            self.images.append(str(dict(attrs).get("src")))

    def handle_data(self, data: str) -> None:
        if self._in_cell:
            self.cells[-1] += data


def test_losses_are_stretches_not_tracking_longer_than_the_limit() -> None:
    t = np.arange(0.0, 2.0, 0.01)
    tracking = np.ones_like(t, dtype=bool)
    tracking[20:25] = False  # 0.05 s: not a loss
    tracking[50:80] = False  # 0.3 s: one
    tracking[150:] = False  # to the end, 0.5 s: another
    assert count_losses(t, tracking) == 2


@pytest.fixture(scope="module")
def zoomed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    folder = tmp_path_factory.mktemp("campaign")
    lab = VirtualLab.started()
    motions = [("steps-autozoom", {"kind": "steps", "amplitudes_deg": "0.5,2.5,0.5",
                                   "period_s": "1.0", "cycles": "2"}),
               ("sinusoid-autozoom", {"kind": "sinusoid", "amplitude_deg": "2.0",
                                      "period_s": "0.8", "cycles": "6"})]
    sessions, runs = [], []
    for i, (name, params) in enumerate(motions):
        result = lab.run(params, focal_mm=24.5, folder=folder / "sessions", name=name,
                         zoom_margin=0.7)
        assert result.session is not None
        sessions.append(Path(result.session.path))
        runs.append(RunRecord(i, RunStep(name, params, 24.5, zoom_margin=0.7), "completed",
                              str(sessions[-1]), "", 20.0))
    about = Campaign(folder, "zoom.toml", runs, "virtual", {"wall_s": 20.0})
    written = write_results(small_identification(), about.report_dir)
    results = json.loads(written[0].read_text(encoding="utf-8"))
    found = zoom_runs(sessions, about.report_dir)
    page = render_report(results, [p.name for p in written], about,
                         settings=run_settings(sessions), made_with=software(),
                         page_dir=about.report_dir, zoomed=found, changing=changing_zoom(found))
    assert len(found) == 2
    return about.report_dir, page


def row_of(cells: list[str], name: str) -> list[str]:
    start = next(i for i, c in enumerate(cells)  # (the zoom table's row: name, then margin)
                 if name in c and cells[i + 1] == "0.7")
    return cells[start + 2:start + 10]


def test_the_page_has_the_runs_figure_and_summary_row(zoomed: tuple[Path, str]) -> None:
    report_dir, page = zoomed
    parsed = Cells()
    parsed.feed(page)
    assert "zoom-1.png" in parsed.images and (report_dir / "zoom-1.png").stat().st_size > 0
    fixed, mean, ratio, settled, recommended, against, losses, fraction = row_of(
        parsed.cells, "steps-autozoom")
    assert (recommended, against) == ("-", "-")  # (a changing motion has no one answer)
    fixed_mm, mean_mm, settled_mm = float(fixed), float(mean), float(settled)
    assert 12.5 <= mean_mm <= 125.0 and 12.5 <= settled_mm <= 125.0 and 12.5 <= fixed_mm <= 125
    assert float(ratio) == pytest.approx(mean_mm / fixed_mm, abs=0.01)
    assert float(losses) == 0  # (the virtual run said it was not lost)
    assert 0 < float(fraction) < 1
    # The changing motions' figure: auto's mean against the one fixed focal length that holds
    # them all (here the one changing run's own).
    assert (f"keeps the target in view in every one of them is {fixed_mm:.1f} mm" in
            " ".join(page.split()))
    assert f"{mean_mm / fixed_mm:.2f}" in page


def test_a_constant_motion_is_set_against_what_analysis_zoom_recommends(
        zoomed: tuple[Path, str]) -> None:
    """The issue's figure: the settled focal length within 10 % of analysis/zoom's answer."""
    _, page = zoomed
    parsed = Cells()
    parsed.feed(page)
    _, _, _, settled, recommended, against, _, _ = row_of(parsed.cells, "sinusoid-autozoom")
    config = load_config(None)
    answer = AnalysisCore(config.model, config.optics).zoom(
        {"amplitude_deg": "2", "freq_hz": "1.25", "margin": "0.7"}, stamp_s=0.0, seq=0)
    assert float(recommended) == pytest.approx(answer.focal_mm, abs=0.05)
    assert 60 < answer.focal_mm < 80  # (not the lens's end: the motion sets it)
    assert float(against.rstrip(" %")) == pytest.approx(
        100 * (float(settled) / answer.focal_mm - 1), abs=0.2)
    assert abs(float(against.rstrip(" %"))) <= 10


def test_a_session_without_auto_zoom_gives_no_row(tmp_path: Path) -> None:
    lab = VirtualLab.started()
    result = lab.run({"kind": "sinusoid", "amplitude_deg": "1.0", "period_s": "1.0",
                      "cycles": "2"}, focal_mm=24.5, folder=tmp_path, name="fixed")
    assert result.session is not None
    assert zoom_runs([Path(result.session.path)], tmp_path) == []


def _burst_session(path: Path, *, state: str = "completed", reason: str = "",
                   gaps: dict[str, int] | None = None) -> Path:
    """An auto-zoomed chirp's session whose head record holds a 27 ms stretch not tracking,
    received in a burst over 128 ms (the recorder held up), closed `state` with `gaps`."""
    keys = Keys()
    info = SessionInfo(name=path.stem, path=str(path), started_at="2026-12-18T00:00:00Z",
                       state="recording", experiment={"kind": "chirp", "zoom": "auto",
                                                      "zoom_margin": "0.7"})
    writer = SessionWriter(path, keys, info)
    plan = MotionPlan(stamp_s=0.0, seq=0, kind="chirp", radius_m=1.34, duration_s=6.0,
                      motion_start_s=1.0, motion_end_s=5.0, peak_velocity_dps=5.0,
                      peak_acceleration_dps2=20.0, amplitude_deg=1.0, f0_hz=0.2, f1_hz=1.0)
    started = MotionStatus(stamp_s=0.0, seq=0, state="started", kind="chirp", detail="",
                           plan=plan)
    writer.write(keys.target_status, encode(started), RecordEnvelope(received_s=100.0))
    for i in range(10):  # the zoom controller's focal length, ten times a second
        status = ZoomControlStatus(stamp_s=i * 0.1, seq=i, active=True, margin=0.7,
                                   focal_mm=60.0, zooms=0)
        writer.write(keys.zoom_status, encode(status),
                     RecordEnvelope(received_s=101.0 + i * 0.1, sender_seq=i))
    for i in range(6 * 565):
        stamp_s = 50.0 + i / 565  # the head's clock
        tracking = not 3.0 <= i / 565 < 3.027
        received_s = 100.0 + i / 565 + 0.001
        if 3.002 <= i / 565 < 3.128:  # (the stretch's first record came on time)
            received_s = 103.128 + 0.001  # held up, then taken in a burst
        record = HeadRecord(stamp_s=stamp_s, seq=i, pan_deg=0.0, visual_error_deg=0.1,
                            visual_error_age_s=0.005, increment_deg=0.0, tracking=tracking)
        writer.write(keys.head_record, encode(record), RecordEnvelope(
            received_s=received_s, sender_stamp_s=stamp_s, sender_seq=i))
    writer.close(msgspec.structs.replace(info, state=state, reason=reason, gaps=gaps or {}))
    return path


def test_a_stretch_not_tracking_is_timed_on_the_heads_clock_not_on_arrival(
        tmp_path: Path) -> None:
    """Live, the recorder fell behind and received a 27 ms stretch of the head's records not
    tracking over 128 ms: the table counted a loss that was not one."""
    found = zoom_runs([_burst_session(tmp_path / "burst-autozoom.mcap")], tmp_path)
    assert len(found) == 1 and found[0].summary.losses == 0
    assert found[0].changing and found[0].recommended_mm is None


def test_a_session_that_did_not_record_what_its_run_claims_gives_no_row(
        tmp_path: Path) -> None:
    """A session the recorder closed failed (a write failed), or whose head record has
    gaps, reached results.json's zoom_runs: its numbers are not the run's."""
    keys = Keys()
    failed = _burst_session(tmp_path / "failed-autozoom.mcap", state="failed",
                            reason="writing failed-autozoom.mcap failed: Input/output error")
    gapped = _burst_session(tmp_path / "gapped-autozoom.mcap", gaps={keys.head_record: 12})
    assert zoom_runs([failed], tmp_path) == []
    assert zoom_runs([gapped], tmp_path) == []
    # Gaps in a stream the run is not measured by (the vision's errors) leave it in.
    sparse = _burst_session(tmp_path / "sparse-autozoom.mcap", gaps={keys.vision_error: 3})
    assert [z.name for z in zoom_runs([sparse], tmp_path)] == ["sparse-autozoom"]
