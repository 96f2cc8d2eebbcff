"""Saying what was refused without letting the refused fill the logs: values shortened
before they are logged or echoed, and refusals reported with a rate limit.

Pure (time is passed in), so a core can use it on its own clock and both runners report
the same things.
"""

from __future__ import annotations

from dataclasses import dataclass

SHORT_CHARS = 80  # a logged or echoed value is cut to this many characters


def shorten(value: object, limit: int = SHORT_CHARS) -> str:
    """`value` as text of at most about `limit` characters, saying how long it was."""
    text = value if isinstance(value, str) else repr(value)
    if len(text) <= limit:
        return text
    return f"{text[:limit]}... ({len(text)} chars)"


@dataclass(slots=True)
class _Window:
    start_s: float
    said: int = 0
    held: int = 0


class Throttle:
    """The first `first` reports of each kind in an interval are said; the rest are counted
    and said as one summary when the interval is over (by `admit` or `summaries`)."""

    def __init__(self, *, first: int = 3, interval_s: float = 1.0) -> None:
        self.first = first
        self.interval_s = interval_s
        self._windows: dict[str, _Window] = {}

    def admit(self, kind: str, now_s: float) -> bool:
        """Whether to say this report of `kind` now (else it is counted for the summary)."""
        window = self._windows.setdefault(kind, _Window(now_s))
        if window.said < self.first and now_s - window.start_s < self.interval_s:
            window.said += 1
            return True
        if now_s - window.start_s >= self.interval_s and window.held == 0:
            self._windows[kind] = _Window(now_s, said=1)
            return True
        window.held += 1
        return False

    def summaries(self, now_s: float) -> list[tuple[str, int, float]]:
        """(kind, how many were held back, over how long) for each interval that is over
        with reports held back; those counts start again."""
        due = []
        for kind, window in self._windows.items():
            span_s = now_s - window.start_s
            if window.held and span_s >= self.interval_s:
                due.append((kind, window.held, span_s))
                self._windows[kind] = _Window(now_s, said=self.first)
        return due
