"""The README's key table is the one in protocol/keys.py, with who publishes and subscribes."""

from __future__ import annotations

import json
import re
from pathlib import Path

from protocol.keys import ADMIN, EVERY_SERVICE, KEY_TABLE, markdown_table
from services.cli import build_parser
from services.security import KEY_OWNERS, SERVICES
from tests.conftest import REPO, fixlab

BEGIN = "<!-- key table: generated from protocol/keys.py by `fixlab keys --markdown`"
END = "<!-- end of the key table -->"


def readme_table() -> str:
    readme = (REPO / "README.md").read_text()
    start = readme.index("\n", readme.index(BEGIN)) + 1
    return readme[start:readme.index(END, start)]


def test_the_readme_key_table_is_the_generated_one() -> None:
    assert readme_table() == markdown_table(), (
        "the README's key table is out of date: replace it with `fixlab keys --markdown`")


def test_fixlab_keys_markdown_prints_the_table(tmp_path: Path) -> None:
    done = fixlab("keys", "--markdown", home=tmp_path)
    assert done.returncode == 0 and done.stdout == markdown_table()
    as_json = json.loads(fixlab("keys", "--json", "--prefix", "lab7", home=tmp_path).stdout)
    assert [row["key"] for row in as_json] == [f"lab7/{s.suffix}" for s in KEY_TABLE]
    assert as_json[0]["publisher"] == EVERY_SERVICE


def test_every_row_names_real_publishers_and_subscribers() -> None:
    commands = {name for action in build_parser()._actions
                if hasattr(action, "choices") and isinstance(action.choices, dict)
                for name in action.choices}
    for spec in KEY_TABLE:
        assert spec.publisher in (*SERVICES, ADMIN, EVERY_SERVICE), spec.name
        assert spec.subscribers, spec.name
        for who in spec.subscribers:
            if who.startswith("fixlab "):  # a command line, e.g. `fixlab sessions --close`
                assert who.split()[1] in commands, (spec.name, who)
            else:
                assert who in SERVICES, (spec.name, who)
            assert who != spec.publisher, spec.name
        if spec.kind == "pub":  # the recorder records every published key
            assert "recorder" in spec.subscribers or spec.publisher == "recorder", spec.name


def test_the_router_rules_follow_the_publishers() -> None:
    assert KEY_OWNERS == {s.name: s.publisher for s in KEY_TABLE if s.publisher != EVERY_SERVICE}
    assert re.search(r"\| `fixlab/world/cmd/pan` \| pub \| head-controller \| world, recorder \|",
                     readme_table())


def test_every_published_key_has_a_message_type_for_the_recorder() -> None:
    # A key without one is recorded with no schema (head/status and vision/status were).
    from protocol.messages import STATUS_TYPES, STREAM_TYPES

    untyped = [spec.suffix for spec in KEY_TABLE if spec.kind == "pub"
               and spec.name not in STREAM_TYPES and spec.name not in STATUS_TYPES]
    assert untyped == []
