"""Query parameters, parsed the same way by every queryable: unknown names are an error,
numbers are plain ASCII decimals (no exponent, nan, inf, hex or other scripts' digits),
and every error says which parameter and what is allowed, without echoing more than a
short piece of what was given.

Pure: the runner turns a QueryError into a `reply_err` with an ErrorReply
(services/runner.py `declare_queryable`).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping

from protocol.messages import ErrorKind, ErrorReply
from services.reporting import shorten

# A plain decimal: digits, an optional point and more digits; a sign allowed in front.
_DECIMAL = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)", re.ASCII)
_WHOLE = re.compile(r"[+-]?[0-9]+", re.ASCII)
MAX_NUMBER_CHARS = 32
DECIMAL_TEXT = "a plain decimal number such as 24.5 (ASCII digits; no exponent, nan or inf)"


class QueryError(ValueError):
    """A query parameter that is missing, unknown, malformed or out of range (or a query
    the service cannot answer now: then `parameter` is the one at fault, or "")."""

    def __init__(self, message: str, *, parameter: str | None = None,
                 allowed: str | None = None, kind: ErrorKind = "refused") -> None:
        super().__init__(message)
        self.parameter = parameter or ""
        self.allowed = allowed or ""
        self.kind: ErrorKind = kind  # "busy": not now, asking again later may succeed

    def reply(self) -> ErrorReply:
        return ErrorReply(error=shorten(str(self), 400), parameter=shorten(self.parameter),
                          allowed=shorten(self.allowed, 400), kind=self.kind)


def only(params: Mapping[str, str], allowed: Iterable[str]) -> None:
    """QueryError for the first parameter not in `allowed`."""
    names = sorted(set(allowed))
    unknown = sorted(set(params) - set(names))
    if unknown:
        takes = ", ".join(names) if names else "no parameters"
        raise QueryError(f"unknown parameter {shorten(unknown[0])}; this query takes {takes}",
                         parameter=unknown[0], allowed=takes)


def number(params: Mapping[str, str], name: str, *, allowed: str,
           within: tuple[float, float], low_inclusive: bool = False,
           high_inclusive: bool = True) -> float:
    """The parameter `name` as a plain decimal number inside `within`; `allowed` says the
    range (and unit) for the error."""
    raw = params.get(name)
    if raw is None or raw.strip() == "":
        raise QueryError(f"missing parameter {name}: give a number in {allowed}",
                         parameter=name, allowed=allowed)
    text = raw.strip()
    if len(text) > MAX_NUMBER_CHARS or not _DECIMAL.fullmatch(text):
        raise QueryError(f"parameter {name}={shorten(raw)} is not a number: give {DECIMAL_TEXT}"
                         f"; allowed {allowed}", parameter=name, allowed=allowed)
    value = float(text)
    low, high = within
    above = value >= low if low_inclusive else value > low
    below = value <= high if high_inclusive else value < high
    if not (above and below):
        raise QueryError(f"parameter {name}={shorten(raw)} is out of range; allowed {allowed}",
                         parameter=name, allowed=allowed)
    return value


def whole(params: Mapping[str, str], name: str, *, within: tuple[int, int]) -> int:
    """The parameter `name` as a whole number in [low, high]."""
    low, high = within
    allowed = f"a whole number in [{low}, {high}]"
    raw = params.get(name, "")
    text = raw.strip()
    if len(text) > MAX_NUMBER_CHARS or not _WHOLE.fullmatch(text) or not (
            low <= int(text) <= high):
        raise QueryError(f"parameter {name}={shorten(raw)}: need {allowed}", parameter=name,
                         allowed=allowed)
    return int(text)


def choice(params: Mapping[str, str], name: str, options: Iterable[str]) -> str:
    """The parameter `name`, which must be one of `options`."""
    names = list(options)
    raw = params.get(name)
    if raw not in names:
        allowed = " | ".join(names)
        given = "missing" if raw is None else f"{name}={shorten(raw)}"
        raise QueryError(f"{given}: give {name}= one of {allowed}", parameter=name,
                         allowed=allowed)
    return raw
