"""holocart installs as one package: firmware/, bus/ and sim/ are holocart.firmware, holocart.bus
and holocart.sim, nothing generic lands at the top level of site-packages, every subpackage is
listed in pyproject.toml, and the console script and the python-can entry point resolve."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import can

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_every_folder_with_python_is_a_listed_subpackage_of_holocart():
    st = PYPROJECT["tool"]["setuptools"]
    assert st["package-dir"] == {"holocart.firmware": "firmware", "holocart.bus": "bus", "holocart.sim": "sim"}
    folders = {"holocart." + str(p.parent.relative_to(ROOT)).replace("/", ".")
               for room in ("firmware", "bus", "sim") for p in (ROOT / room).rglob("__init__.py")}
    assert folders == set(st["packages"])


def test_only_holocart_is_importable_from_outside_the_checkout(tmp_path):
    code = ("import importlib.util as u, holocart.firmware, holocart.bus, holocart.sim; "
            "print([n for n in ('firmware', 'bus', 'sim') if u.find_spec(n) is not None])")
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"          # no generic top-level package a user's code could clash with


def test_the_console_script_says_its_version():
    exe = Path(sys.executable).with_name("holocart")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "holocart.sim.cli"]
    r = subprocess.run(cmd + ["--version"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == f"holocart {PYPROJECT['project']['version']}"


def test_the_lockstep_interface_resolves_through_the_entry_point():
    assert PYPROJECT["project"]["entry-points"]["can.interface"]["lockstep"] == "holocart.bus.lockstep:LockstepBus"
    bus = can.Bus(interface="lockstep", channel="packaging-test")
    try:
        assert type(bus).__module__ == "holocart.bus.lockstep"
    finally:
        bus.shutdown()
