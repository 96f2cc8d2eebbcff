"""What `fixlab` prints: with --json, only JSON; into a pipe closed early, no traceback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from tests.conftest import REPO, fixlab, free_port


def nowhere() -> str:
    """An endpoint no router answers at (so the command reads the local folder)."""
    return f"tcp/127.0.0.1:{free_port()}"


def test_sessions_json_is_only_json(tmp_path: Path) -> None:
    empty = fixlab("sessions", "--json", "--connect", nowhere(), home=tmp_path / "home")
    assert empty.returncode == 0, empty.stderr
    assert json.loads(empty.stdout) == []
    folder = tmp_path / "home" / "sessions"
    folder.mkdir(parents=True)
    (folder / "20260101T000000Z-sinusoid-5deg-1s-24.5mm.mcap").write_bytes(b"")
    one = fixlab("sessions", "--json", "--connect", nowhere(), home=tmp_path / "home")
    assert [s["state"] for s in json.loads(one.stdout)] == ["unclosed"]


def test_bounds_and_zoom_json_are_only_json(tmp_path: Path) -> None:
    for args in (["bounds", "--focal-mm", "24.5", "--freq-hz", "1"],
                 ["bounds", "--focal-mm", "50", "--velocity-dps", "20"],
                 ["zoom", "--amplitude-deg", "5", "--freq-hz", "1"],
                 ["zoom", "--velocity-dps", "30"]):
        done = fixlab(*args, "--local", "--json", home=tmp_path)
        assert done.returncode == 0, done.stderr
        reply = json.loads(done.stdout)  # the whole of stdout: no title line
        assert reply["source"] == "computed locally (--local)"
        assert reply["focal_mm"] > 0, args
    text = fixlab(*args, "--local", home=tmp_path)
    assert text.stdout.splitlines()[0].endswith(":")  # the title, without --json


def test_a_reader_that_closes_early_ends_it_quietly(tmp_path: Path) -> None:
    # Enough sessions that the listing outgrows the pipe's buffer (64 KiB): fixlab is still
    # writing when the reader goes.
    folder = tmp_path / "home" / "sessions"
    folder.mkdir(parents=True)
    for i in range(600):
        (folder / f"20260101T{i:06d}Z-ramp-20dps-24.5mm.mcap").write_bytes(b"")
    for args in (["sessions", "--json"], ["sessions"]):
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", *args, "--connect", nowhere()], cwd=REPO,
            env={**os.environ, "FIXLAB_HOME": str(tmp_path / "home")},
            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        assert proc.stdout is not None and proc.stderr is not None
        head = proc.stdout.read(200)  # `| head -c 200`
        proc.stdout.close()
        stderr = proc.stderr.read().decode()
        code = proc.wait(timeout=60)
        assert head.strip(), args
        assert "Traceback" not in stderr and "BrokenPipe" not in stderr, stderr
        assert code == 141, (args, code, stderr)  # 128 + SIGPIPE, as a shell reports it


def test_help_into_a_closed_pipe_is_quiet() -> None:
    read, write = os.pipe()
    os.close(read)  # the reader is gone before fixlab writes anything
    try:
        done = subprocess.run([sys.executable, "-m", "services.cli", "--help"], cwd=REPO,
                              stdout=write, stderr=subprocess.PIPE, text=True, timeout=60)
    finally:
        os.close(write)
    assert done.stderr == ""
    assert done.returncode in (0, 141)  # (argparse itself ignores a failed write of the help)
