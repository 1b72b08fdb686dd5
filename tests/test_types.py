"""The package type-checks: mypy at its default settings finds no error in holocart.

The folders install as holocart.firmware, holocart.bus and holocart.sim through setuptools'
package-dir mapping, which mypy cannot follow from an editable install; the test lays the same
tree out with symbolic links and checks it as the package `holocart`.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_mypy_finds_no_error_in_the_package(tmp_path):
    pkg = tmp_path / "holocart"
    pkg.mkdir()
    for room in ("firmware", "bus", "sim"):
        (pkg / room).symlink_to(ROOT / room, target_is_directory=True)
    r = subprocess.run([sys.executable, "-m", "mypy", "-p", "holocart", "--explicit-package-bases",
                        "--cache-dir", str(tmp_path / ".mypy_cache")],
                       cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert "Success: no issues found" in r.stdout
