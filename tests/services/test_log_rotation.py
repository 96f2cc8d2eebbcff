"""A service given a log file ($FIXLAB_LOG_FILE, set by `fixlab up`) keeps it bounded."""

import os
import subprocess
import sys
from pathlib import Path

from services.runner import LOG_BACKUPS, LOG_FILE_ENV

REPO = Path(__file__).resolve().parents[2]


def test_the_log_file_rotates(tmp_path: Path) -> None:
    log = tmp_path / "logs" / "world.log"
    log.parent.mkdir()
    script = ("import services.runner as r; r.LOG_MAX_BYTES = 20_000; "
              "log = r.configure_logging('world'); "
              "[log.warning('refused %d %s', i, 'x' * 100) for i in range(5000)]")
    subprocess.run([sys.executable, "-c", script], cwd=REPO, check=True, timeout=60,
                   env={**os.environ, LOG_FILE_ENV: str(log)})
    files = sorted(log.parent.iterdir())
    assert [f.name for f in files] == ["world.log"] + [f"world.log.{i}" for i in
                                                        range(1, LOG_BACKUPS + 1)]
    assert all(f.stat().st_size <= 20_000 for f in files)  # 5000 lines wrote ~700 kB
    assert "refused 4999" in log.read_text()
