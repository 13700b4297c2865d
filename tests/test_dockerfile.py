"""The Dockerfile cannot be built on this machine (no Docker engine): lint it with hadolint."""

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def test_dockerfile_passes_hadolint() -> None:
    hadolint = shutil.which("hadolint")
    if hadolint is None:
        pytest.fail("hadolint is missing: install the test extra (pip install -e '.[test]')")
    proc = subprocess.run([hadolint, str(ROOT / "Dockerfile")], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_dockerfile_installs_the_cpu_torch_then_the_package_with_the_cli_entrypoint() -> None:
    text = (ROOT / "Dockerfile").read_text()
    assert "torch==2.13.0" in text
    assert text.index("torch==2.13.0") < text.index('pip install --no-cache-dir ".[postgres]"')
    assert 'ENTRYPOINT ["pnoise"]' in text
    assert 'VOLUME ["/data"]' in text
