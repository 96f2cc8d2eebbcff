"""Every `fixlab` subcommand says what it does and shows an example; every option has help,
and an option whose name carries a unit says the unit."""

from __future__ import annotations

import argparse
import re
from collections.abc import Iterator

from services.cli import build_parser
from services.cli.common import command

# The unit an option's name ends in, and how its help must spell it ("..., in deg/s").
UNITS = {"-deg": "deg", "-dps": "deg/s", "-hz": "Hz", "-mm": "mm", "-s": "s", "-m": "m"}


def subcommands(parser: argparse.ArgumentParser, path: str = "fixlab"
                ) -> Iterator[tuple[str, argparse.ArgumentParser]]:
    """(`fixlab run sinusoid`, its parser) for every subcommand, at any depth."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                yield f"{path} {name}", child
                yield from subcommands(child, f"{path} {name}")


def problems(parser: argparse.ArgumentParser) -> tuple[list[str], int]:
    """What the parser's subcommands lack, and how many options were checked."""
    found, checked = [], 0
    for name, sub in subcommands(parser):
        if not sub.description or len(sub.description) < 20:
            found.append(f"{name}: no description")
        examples = (sub.epilog or "").splitlines()
        if examples[:1] != ["examples:"] or not examples[1:] or not all(
                e.startswith(f"  {name}") for e in examples[1:]):
            found.append(f"{name}: no example")
        if not issubclass(sub.formatter_class,  # type: ignore[arg-type]
                          argparse.RawDescriptionHelpFormatter):
            found.append(f"{name}: the description and examples would be re-wrapped")
        for action in sub._actions:
            if isinstance(action, argparse._SubParsersAction | argparse._HelpAction):
                continue
            checked += 1
            label = action.option_strings[-1] if action.option_strings else action.dest
            if not (action.help or "").strip():
                found.append(f"{name} {label}: no help")
                continue
            unit = next((u for suffix, u in UNITS.items() if label.endswith(suffix)), None)
            if unit and not re.search(rf"\bin {re.escape(unit)}(\W|$)", action.help or ""):
                found.append(f"{name} {label}: the help does not say 'in {unit}'")
    return found, checked


def test_every_subcommand_has_a_description_an_example_and_every_option_help() -> None:
    parser = build_parser()
    names = {name for name, _ in subcommands(parser)}
    assert {"fixlab up", "fixlab zoom", "fixlab run sinusoid", "fixlab run ramp",
            "fixlab sessions", "fixlab validate", "fixlab service"} <= names
    found, checked = problems(parser)
    assert found == []
    assert checked > 80  # the walk saw the options, not only the subcommands


def test_the_check_finds_what_is_missing() -> None:
    parser = argparse.ArgumentParser(prog="fixlab")
    sub = parser.add_subparsers()
    bare = sub.add_parser("bare")
    bare.add_argument("--cycles", type=int)
    good = command(sub, "good", "a command that says what it does", "fixlab good --period-s 1")
    good.add_argument("--period-s", type=float, help="period")
    good.add_argument("--focal-mm", type=float, help="focal length, in mm")
    found, checked = problems(parser)
    assert found == ["fixlab bare: no description", "fixlab bare: no example",
                     "fixlab bare: the description and examples would be re-wrapped",
                     "fixlab bare --cycles: no help",
                     "fixlab good --period-s: the help does not say 'in s'"]
    assert checked == 3
