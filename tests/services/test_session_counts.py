"""Sessions keep their counts through every fault: forged sequence numbers, a recorder that
died (repair), a repair an older fixlab left half done, and a model file that is not a model."""

from __future__ import annotations

import json
from pathlib import Path

import msgspec
import pytest

from protocol.codec import encode
from protocol.keys import Keys
from protocol.messages import FixationModel, HeadRecord, SessionInfo
from services.analysis_service.core import QueryError, model_problems, parse_model_file
from services.recorder.core import SessionBook
from services.recorder.store import (
    list_sessions,
    open_session,
    read_session,
    repair,
    summary_path,
)

KEYS = Keys()


def _record(seq: int) -> bytes:
    return encode(HeadRecord(stamp_s=seq / 565, seq=seq, pan_deg=0.0, visual_error_deg=0.0,
                             visual_error_age_s=0.0, increment_deg=0.0, tracking=True))


def test_two_forged_sequence_numbers_are_resets_not_a_billion_gaps() -> None:
    book = SessionBook(KEYS)
    seqs = [*range(100), 10**9, 10**9 + 50, *range(100, 200)]
    for seq in seqs:
        book.admit(KEYS.head_record, seq)
    tallies = book.tallies()
    assert tallies["seq_resets"] == {KEYS.head_record: 2}  # there and back
    # Only the forged pair's own step counts (49): the real stream has none.
    assert tallies["gaps"] == {KEYS.head_record: 49}
    assert tallies["message_counts"] == {KEYS.head_record: len(seqs)}


def test_real_gaps_are_still_counted_and_filled_by_late_arrivals() -> None:
    book = SessionBook(KEYS)
    for seq in [0, 1, 5, 3, 6, 9000]:  # 9000: a long but plausible loss
        book.admit(KEYS.head_record, seq)
    assert book.gaps[KEYS.head_record] == 3 - 1 + 8993  # 2..4, 3 came late; 7..8999
    assert not book.resets


def _unclosed_session(folder: Path, seqs: list[int]) -> Path:
    """A session whose recorder died: flushed, never closed."""
    writer, info = open_session(folder, KEYS, "died", {"kind": "sinusoid"}, 0)
    book = SessionBook(KEYS)
    for i, seq in enumerate(seqs):
        writer.record(book, KEYS.head_record, _record(seq), None, 100.0 + i / 565, None)
    writer.flush()
    return Path(info.path)


def test_repair_keeps_the_gaps_and_resets(tmp_path: Path) -> None:
    seqs = [*range(0, 50), *range(60, 120), 10**9, *range(120, 200)]
    path = _unclosed_session(tmp_path, seqs)
    assert [s.state for s in list_sessions(tmp_path)] == ["unclosed"]
    repaired, info = repair(path)
    assert info.state == "truncated"
    assert info.gaps == {KEYS.head_record: 10}
    assert info.seq_resets == {KEYS.head_record: 2}
    assert info.message_counts == {KEYS.head_record: len(seqs)}
    on_disk = msgspec.json.decode(summary_path(repaired).read_bytes(), type=SessionInfo)
    assert on_disk.gaps == info.gaps and on_disk.seq_resets == info.seq_resets
    recorded = read_session(repaired)
    assert len(recorded.on(KEYS.head_record)) == len(seqs)
    assert json.loads(recorded.metadata["fixlab.outcome"]["gaps"]) == info.gaps
    assert path.with_suffix(".mcap.truncated").exists()


def test_repair_finishes_a_repair_an_older_fixlab_left_half_done(tmp_path: Path) -> None:
    """The state a repair on a full disk used to leave: an empty .mcap beside the original
    renamed .mcap.truncated, which repair and analyze both refused."""
    path = _unclosed_session(tmp_path, list(range(300)))
    path.rename(path.with_suffix(".mcap.truncated"))
    path.write_bytes(b"")
    repaired, info = repair(path)
    assert info.message_counts == {KEYS.head_record: 300}
    assert len(read_session(repaired).on(KEYS.head_record)) == 300
    with pytest.raises(ValueError, match="repaired before"):
        repair(path)


def test_a_session_reserves_its_summary_and_an_unclosed_one_lists_as_unclosed(
        tmp_path: Path) -> None:
    path = _unclosed_session(tmp_path, [0, 1, 2])
    assert summary_path(path).stat().st_size >= 16 * 1024  # room kept for the end
    listed = list_sessions(tmp_path)
    assert [(s.name, s.state) for s in listed] == [(path.stem, "unclosed")]


@pytest.mark.parametrize(("changes", "problem"), [
    ({"K_A": -55.0, "K_C": 0.0}, "K_C = 0.0 must be positive"),
    ({"T_A_s": 0.0}, "T_A_s = 0.0 must be positive"),
    ({"field_rate_hz": 0.0}, "field_rate_hz = 0.0"),
    ({"T_V_s": -0.05}, "T_V_s = -0.05"),
    ({"discrete_gain": 0.7}, "discrete loop is stable only"),
    ({"K_A": 550.0}, "G(s) is unstable"),
])
def test_a_model_that_cannot_be_real_is_refused(changes: dict[str, float], problem: str
                                                ) -> None:
    model = msgspec.structs.replace(FixationModel(), **changes)
    raw = msgspec.json.encode({"model": model})
    with pytest.raises(QueryError, match="not a usable model") as refused:
        parse_model_file(raw, "model.json")
    assert problem in str(refused.value)
    assert refused.value.parameter == "path" and refused.value.allowed
    assert model_problems(FixationModel()) == []


def test_a_sender_that_restarts_soon_is_a_reset_not_nothing() -> None:
    # A head restarted after 5000 records counts from 0 again: every number it sends was
    # seen before, and none fills a gap. One reset, no gaps (not silence).
    book = SessionBook(KEYS)
    for seq in [*range(5000), *range(6000)]:
        book.admit(KEYS.head_record, seq)
    assert book.tallies()["seq_resets"] == {KEYS.head_record: 1}
    assert book.tallies()["gaps"] == {}
