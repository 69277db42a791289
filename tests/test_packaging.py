"""The built wheel carries conf/ and runs rl-train from a fresh venv outside the repository."""

from __future__ import annotations

import site
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from .conftest import REPO, TINY, run_cli


@pytest.mark.slow  # builds and installs a wheel into a new venv (tens of seconds): make test, not make test-fast
def test_wheel_carries_configs_and_runs_outside_the_repo(tmp_path):
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", str(wheels), str(REPO)],
                   check=True, capture_output=True, text=True)
    (wheel,) = wheels.glob("rl_cli-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "rl_cli/conf/train.yaml" in names and "rl_cli/conf/algo/td3.yaml" in names

    venv = tmp_path / "venv"
    subprocess.run([getattr(sys, "_base_executable", sys.executable), "-m", "venv", str(venv)], check=True)
    # Dependencies come from this test environment (a plain path entry: its .pth files, including the
    # editable rl_cli, are not processed), rl_cli itself only from the wheel.
    (site_dir,) = (venv / "lib").glob("python3*/site-packages")
    (site_dir / "deps.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet", "--no-deps", str(wheel)],
                   check=True, capture_output=True, text=True)
    where = subprocess.run([str(venv / "bin" / "python"), "-c", "import rl_cli.config.paths as p; print(p.CONF_DIR)"],
                           check=True, capture_output=True, text=True, cwd=tmp_path).stdout.strip()
    assert Path(where).is_relative_to(venv)

    work = tmp_path / "elsewhere"
    work.mkdir()
    result = run_cli([*TINY, "total_steps=200", "learning_starts=100", "eval.every=100"], cwd=work,
                     exe=venv / "bin" / "rl-train")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1].startswith("final eval return: ")
    assert list((work / "outputs" / "runs").glob("*/checkpoints/last.pt"))
