"""A run is judged by its session as the recorder closed it (services.outcome
.session_problems, applied in services.plans.carry_out for both engines): a session the
recorder ended failed (a write that failed), or whose data streams (the head's record, the
world's truth) have gaps or sequence resets, did not record what the run claims."""

from __future__ import annotations

import errno
from pathlib import Path
from typing import Any

import pytest

from protocol.config import ServiceConfig
from protocol.keys import Keys
from protocol.messages import SessionInfo
from services.bus import Sample
from services.campaign import RunRecord
from services.outcome import session_problems
from services.plans import sinusoid
from services.recorder import store
from services.recorder.recording import Recording
from services.virtual import VirtualLab

SHORT = {"kind": "sinusoid", "amplitude_deg": "1.0", "period_s": "1.0", "cycles": "2"}
KEYS = Keys()


def _info(**ended: Any) -> SessionInfo:
    return SessionInfo(name="s1", path="/x/s1.mcap", experiment={}, started_at="",
                       **{"state": "completed", **ended})


def test_a_session_that_ended_otherwise_or_with_gaps_in_its_data_is_a_problem() -> None:
    assert session_problems(_info(), KEYS) == []
    (failed,) = session_problems(_info(state="failed", reason="disk full"), KEYS)
    assert failed.kind == "recording"
    assert failed.text == "the recording failed: session s1 was closed failed: disk full"
    # A run that failed closed its session failed: that is no problem of the session's.
    assert session_problems(_info(state="failed", reason="never acquired"), KEYS,
                            closed_as="failed") == []
    texts = [p.text for p in session_problems(_info(
        gaps={KEYS.head_record: 7, KEYS.world_truth: 2}, seq_resets={KEYS.world_truth: 1}),
        KEYS)]
    assert texts == [
        "the head's record has gaps: session s1 misses 7 messages of fixlab/head/record",
        "the world's truth has gaps: session s1 misses 2 messages of fixlab/world/truth",
        "the world's truth is not one stream: session s1 counted 1 sequence resets on "
        "fixlab/world/truth (a sender that restarted, or a second sender)"]
    # Camera fields are kept sparse by design (and their drops are the world's to judge);
    # the other streams are not what the run is measured by.
    assert session_problems(_info(gaps={KEYS.world_field: 40, KEYS.vision_error: 3,
                                        KEYS.target_pose: 1}), KEYS) == []


def test_a_run_whose_session_write_failed_ends_failed_with_the_sessions_reason(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """The audit's run: one write failed with EIO, the recorder closed the session failed,
    and the run said "completed" (so would campaign.json)."""
    original = store.SessionWriter.record_all
    calls = {"n": 0}

    def flaky(self: store.SessionWriter, *args: Any) -> Any:
        calls["n"] += 1
        if calls["n"] == 5:
            raise OSError(errno.EIO, "Input/output error")
        return original(self, *args)

    monkeypatch.setattr(store.SessionWriter, "record_all", flaky)
    lab = VirtualLab.started()
    result = lab.run(SHORT, focal_mm=24.5, folder=tmp_path, name="eio")
    assert calls["n"] >= 5
    assert result.session is not None and result.session.state == "failed"
    assert "Input/output error" in result.session.reason
    assert result.outcome == "failed"
    assert result.reason == (f"the recording failed: session {result.session.name} was "
                             f"closed failed: {result.session.reason}")
    assert [p.kind for p in result.problems] == ["recording"]
    record = RunRecord(0, sinusoid(1.0, 1.0))
    record.end(result)
    assert (record.state, record.reason) == ("failed", result.reason)
    assert record.session == result.session.path


def test_a_run_whose_head_record_has_gaps_ends_failed_naming_the_key_and_count(
        tmp_path: Path) -> None:
    """Messages the head sent that never reached the recorder: the run's data has holes.
    The vision's errors lost the same way are counted, but fail nothing."""
    lab = VirtualLab(ServiceConfig())
    lab.advance(1.0)
    keys, seen = lab.keys, {"record": 0, "vision": 0}
    accept = lab.recorder.accept

    def lossy(session: Recording, sample: Sample) -> None:
        for name, key in (("record", keys.head_record), ("vision", keys.vision_error)):
            if sample.key == key:
                seen[name] += 1
                if 200 <= seen[name] < 203:  # three, mid-run
                    return
        accept(session, sample)

    lab.recorder.accept = lossy  # type: ignore[method-assign]
    result = lab.run(SHORT, focal_mm=24.5, folder=tmp_path, name="lossy")
    assert result.session is not None
    assert result.session.gaps == {keys.head_record: 3, keys.vision_error: 3}
    said = (f"the head's record has gaps: session {result.session.name} misses 3 messages "
            f"of {keys.head_record}")
    assert result.outcome == "failed" and result.reason == said
    assert keys.vision_error not in result.reason
    # The session says so itself, as the run does (read alone, it is not "completed").
    assert result.session.state == "failed" and result.session.reason == said
