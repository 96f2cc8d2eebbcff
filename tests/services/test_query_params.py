"""The one parameter parser every queryable uses (services/params.py)."""

import msgspec
import pytest

from protocol.messages import ErrorReply
from services.params import QueryError, choice, number, only, whole
from services.target_robot.core import MotionRefused, parse_motion

WITHIN = dict(allowed="(0, 100] mm", within=(0.0, 100.0))


@pytest.mark.parametrize("raw, value", [("24.5", 24.5), ("+3", 3.0), (" 7 ", 7.0), (".5", 0.5),
                                        ("100", 100.0), ("2.", 2.0)])
def test_plain_decimals_are_numbers(raw: str, value: float) -> None:
    assert number({"x": raw}, "x", **WITHIN) == value  # type: ignore[arg-type]


@pytest.mark.parametrize("raw", ["1e300", "1E2", "nan", "NaN", "inf", "-inf", "0x10",
                                 "\u0661\u0662", "\uff12\uff14", "1_000", "", "1.2.3", "--1",
                                 "1" * 40])
def test_anything_else_is_not(raw: str) -> None:
    with pytest.raises(QueryError) as caught:
        number({"x": raw}, "x", **WITHIN)  # type: ignore[arg-type]
    assert caught.value.parameter == "x" and caught.value.allowed == "(0, 100] mm"


def test_a_huge_value_is_not_echoed() -> None:
    raw = "9" * 1_000_000
    with pytest.raises(QueryError) as caught:
        number({"x": raw}, "x", **WITHIN)  # type: ignore[arg-type]
    reply = caught.value.reply()
    assert len(msgspec.json.encode(reply)) < 1000
    assert "(1000000 chars)" in reply.error


def test_every_error_reply_has_parameter_and_allowed() -> None:
    for exc in (QueryError("busy", kind="busy"),
                QueryError("bad", parameter="x", allowed="1 | 2")):
        encoded = msgspec.json.decode(msgspec.json.encode(exc.reply()))
        assert set(encoded) == {"error", "parameter", "allowed", "kind"}
        assert encoded["kind"] == exc.kind  # busy or refused: typed, not in the text
    assert msgspec.json.decode(msgspec.json.encode(ErrorReply(error="e")))["parameter"] == ""


def test_unknown_parameters_whole_numbers_and_choices() -> None:
    with pytest.raises(QueryError, match="unknown parameter y; this query takes x"):
        only({"x": "1", "y": "2"}, ["x"])
    with pytest.raises(QueryError, match="takes no parameters"):
        only({"y": "2"}, [])
    assert whole({"n": "12"}, "n", within=(0, 20)) == 12
    for raw in ("1.5", "21", "\u0661", "1e1"):
        with pytest.raises(QueryError, match=r"a whole number in \[0, 20\]"):
            whole({"n": raw}, "n", within=(0, 20))
    assert choice({"k": "a"}, "k", ["a", "b"]) == "a"
    with pytest.raises(QueryError, match=r"a \| b"):
        choice({"k": "c" * 500}, "k", ["a", "b"])


@pytest.mark.parametrize("params, parameter", [
    ({"kind": "ramp", "velocity_dps": "1e1"}, "velocity_dps"),
    ({"kind": "sinusoid", "amplitude_deg": "1", "period_s": "nan"}, "period_s"),
    ({"kind": "sinusoid", "amplitude_deg": "1", "period_s": "1", "cycles": "2.5"}, "cycles"),
    ({"kind": "ramp", "velocity_dps": "5", "speed": "1"}, "speed"),
    ({"kind": "jump"}, "kind"),
])
def test_target_motion_parameters(params: dict[str, str], parameter: str) -> None:
    with pytest.raises(MotionRefused) as caught:
        parse_motion(params)
    assert caught.value.parameter == parameter and caught.value.allowed
