"""The code base stays ruff clean (the same check as `make lint`)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

from .conftest import REPO


def test_ruff_clean():
    ruff = Path(sys.executable).parent / "ruff"
    exe = str(ruff) if ruff.exists() else shutil.which("ruff")
    assert exe, "ruff is missing: install the dev extra"
    result = subprocess.run([exe, "check", str(REPO)], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout
