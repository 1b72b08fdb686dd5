"""Shared pytest fixtures for holocart."""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator

import pytest
from hypothesis import HealthCheck, settings

from rigs import DriverRig, RemoteRig, VcanRig, close_buses

# --------------------------------------------------------------------------
# Hypothesis judges logic, never the machine's speed: no per-example deadline
# (200 ms by default) and no too-slow health check, in every test that does
# not say otherwise. The suite must pass with every core busy (tests/run.sh
# runs one worker per CPU).
settings.register_profile("holocart", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("holocart")

# --------------------------------------------------------------------------
# python-can's own configuration (CAN_INTERFACE / CAN_CHANNEL / CAN_BITRATE /
# CAN_CONFIG, ~/.canrc, ~/.can, ~/can.conf) is honoured by the node and host
# commands.  The suite must not depend on the machine's: every test runs with
# HOME in an empty folder, without those variables (subprocesses inherit
# both) and, in this process, without /etc/can.conf.  matplotlib keeps its
# font cache where it was (MPLCONFIGDIR), or each run would rebuild it.

_CAN_VARS = ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG")


@pytest.fixture(scope="session", autouse=True)
def _no_machine_python_can_config(tmp_path_factory):
    import can.util

    home = tmp_path_factory.mktemp("home")
    with pytest.MonkeyPatch.context() as mp:
        if "MPLCONFIGDIR" not in os.environ:
            cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
            mp.setenv("MPLCONFIGDIR", os.path.join(cache, "matplotlib"))
        mp.setenv("HOME", str(home))
        for name in list(os.environ):
            if name.startswith(_CAN_VARS):
                mp.delenv(name)
        mp.setattr(can.util, "CONFIG_FILES", [f for f in can.util.CONFIG_FILES if f.startswith("~")])
        yield home

# --------------------------------------------------------------------------
# Real SocketCAN (vcan0)
#
# Tests that need a real SocketCAN interface take the ``vcan_channel``
# fixture and are marked ``vcan`` automatically.  ``tests/run.sh`` runs them
# with ``-m vcan`` on a native vcan0 or inside User-Mode Linux
# (``.ci/uml-vcan``) and sets HOLOCART_REQUIRE_VCAN=1 there, so that a
# missing interface fails the run instead of skipping silently.

VCAN_CHANNEL = "vcan0"
_IFF_UP = 0x1


def vcan_required() -> bool:
    """True when a missing vcan must fail the test (HOLOCART_REQUIRE_VCAN=1)."""
    return os.environ.get("HOLOCART_REQUIRE_VCAN", "") == "1"


def vcan_missing_reason(channel: str = VCAN_CHANNEL) -> str | None:
    """None if ``channel`` exists and is up, else why it can't be used."""
    try:
        socket.if_nametoindex(channel)
    except OSError:
        return f"no {channel} network interface"
    try:
        with open(f"/sys/class/net/{channel}/flags") as f:
            flags = int(f.read().strip(), 16)
    except (OSError, ValueError):
        return None  # exists; cannot tell whether it is up: let the test try
    if not flags & _IFF_UP:
        return f"{channel} is down (ip link set up {channel})"
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no AF_CAN socket support"
    return None


def skip_or_fail(reason: str) -> None:
    """Skip, or fail when HOLOCART_REQUIRE_VCAN=1 says vcan tests must run."""
    if vcan_required():
        pytest.fail(
            f"{reason}, but HOLOCART_REQUIRE_VCAN=1 requires a real SocketCAN "
            "vcan0 (tests/run.sh runs vcan tests inside User-Mode Linux via "
            ".ci/uml-vcan)",
            pytrace=False,
        )
    pytest.skip(f"{reason} (run tests/run.sh to get a vcan0 in User-Mode Linux)")


@pytest.fixture
def vcan_channel() -> str:
    """Name of an up SocketCAN vcan interface ("vcan0"), else skip/fail."""
    reason = vcan_missing_reason(VCAN_CHANNEL)
    if reason is not None:
        skip_or_fail(reason)
    return VCAN_CHANNEL


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    # Runs before pytest's own -m selection, so `-m vcan` / `-m "not vcan"`
    # see the added marker.
    for item in items:
        if "vcan_channel" in getattr(item, "fixturenames", ()) and item.get_closest_marker("vcan") is None:
            item.add_marker(pytest.mark.vcan)
    # Under pytest-xdist (tests/run.sh's host part) every worker collects the same list and the
    # long-running tests (marked slow) go first, so that none starts last while the other workers
    # have nothing left to do. A run in one process keeps the files' order.
    if hasattr(config, "workerinput"):
        items.sort(key=lambda item: item.get_closest_marker("slow") is None)

# --------------------------------------------------------------------------
# The rigs (tests/rigs.py: in-process nodes under a simulated clock, and the
# nodes as processes on vcan0 or through a python-can-remote server).


@pytest.fixture(autouse=True)
def _close_rig_buses():
    """Shut down every RecordingBus a rig opened during the test (rigs.recording_bus)."""
    yield
    close_buses()


@pytest.fixture
def make_rig():
    """Driver rigs: make_rig(cfg=CFG, slot=0, motor=None, **motor_kw) -> rigs.DriverRig (closed after the test)."""
    return DriverRig


@pytest.fixture
def rig(make_rig) -> DriverRig:
    """One driver rig: slot 0 of the reference robot on a RecordingBus, a first-order motor behind it."""
    return make_rig()


@pytest.fixture
def vcan_rig(vcan_channel: str, tmp_path) -> Iterator[VcanRig]:
    """candump and the node processes on vcan0 (rigs.VcanRig); whatever still runs is stopped after."""
    r = VcanRig(vcan_channel, tmp_path)
    try:
        yield r
    finally:
        r.close()


@pytest.fixture
def remote_rig(tmp_path) -> Iterator[RemoteRig]:
    """A python-can-remote server on 127.0.0.1 and the node processes as its clients
    (rigs.RemoteRig); whatever still runs is stopped after."""
    r = RemoteRig(tmp_path)
    try:
        yield r
    finally:
        r.close()
