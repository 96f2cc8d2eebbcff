"""Where the lab keeps its state on this machine: one function, importable by any service
without importing the lab supervisor (services/lab.py starts and stops processes)."""

from __future__ import annotations

import os
from pathlib import Path


def fixlab_home() -> Path:
    """Where the lab keeps its state, logs and volumes: $FIXLAB_HOME or ~/.fixlab."""
    return Path(os.environ.get("FIXLAB_HOME", Path.home() / ".fixlab")).expanduser()
