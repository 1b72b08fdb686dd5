"""Nodes across hosts: `holocart controller` and `holocart drivers` as two processes on one bus
through python-can's network interfaces.

A python-can-remote server (PyPI `python-can-remote`, the `remote` interface) bound to 127.0.0.1
on a free port, in front of a python-can virtual bus, stands for the machine that owns the bus;
the two node processes and a third python-can client (this test, reading OdomPose and
ControllerState) connect to it with `--bus remote:ws://127.0.0.1:PORT/` (tests/rigs.py's RemoteRig,
with the robot's REMOTE_OVERRIDES). The robot moves when
`holocart twist` drives it over the same bus, and the controller faults (feedback timeout) when
the drivers process is killed. Every socket is on the loopback interface. No fixed sleeps: each
wait polls the frames read from the bus against a generous deadline (a loaded 2-core machine).
The `remote` and `socketcand` bus specs pass through the bus factory; bad ones are one line.
"""

from __future__ import annotations

import signal
import socket
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from holocart.bus.factory import BusError, resolve_bus
from holocart.firmware.config import BusConfig
from rigs import CONFIG, FAULT_BIT, ROOT, ST_STATE, RemoteRig, holocart_cmd


def test_controller_and_drivers_as_two_processes_through_a_python_can_remote_server(remote_rig: RemoteRig):
    rig = remote_rig
    rig.start()              # the server, both node processes and this test's client (rigs.RemoteRig)
    assert rig.states[-1]["state"] == ST_STATE["INACTIVE"]
    start = rig.odom[-1] if rig.odom else {"x": 0.0, "y": 0.0}

    twist = rig.spawn("twist", holocart_cmd() + ["twist", "0.3", "0", "0", "--for", "2", "--bus", rig.bus])
    rig.wait_for("the twist stream to end", lambda: twist.poll() is not None)
    assert twist.returncode == 0, rig.output("twist")
    assert "(0 failed)" in rig.output("twist")
    rig.stopped.add("twist")
    moved = rig.wait_for("the odometry to show the robot moved forward",
                         lambda: rig.odom and rig.odom[-1]["x"] - start["x"] > 0.25 and rig.odom[-1])
    assert abs(moved["y"] - start["y"]) < 0.05 and abs(moved["heading"]) < 0.1   # straight ahead
    assert any(s["state"] == ST_STATE["ACTIVE"] for s in rig.states)
    # the controller still hears every driver: active, no fault
    rig.wait_for("an ACTIVE state with every driver ok", lambda: rig.states[-1]["state"] == ST_STATE["ACTIVE"]
                 and rig.states[-1]["fault"] == 0)

    n = len(rig.states)
    rig.stop("drivers", signal.SIGKILL)
    fault = rig.wait_for("the controller to fault when the drivers die",
                         lambda: next((s for s in rig.states[n:] if s["state"] == ST_STATE["FAULT"]), None))
    assert fault["fault"] & FAULT_BIT["FEEDBACK_TIMEOUT"], fault
    assert rig.procs["controller"].poll() is None       # the controller itself keeps running
    assert "Traceback" not in rig.output("controller")


@contextmanager
def _refusing_port() -> Iterator[int]:
    """A loopback port that refuses connections: bound but not listening, and held while in use,
    so that no other test (another pytest-xdist worker's server on port 0) can be given it."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        yield s.getsockname()[1]


def test_remote_and_socketcand_specs_pass_through_the_bus_factory():
    cfg = BusConfig()
    r = resolve_bus(cfg, "remote:ws://127.0.0.1:54701/")
    assert (r.interface, r.channel) == ("remote", "ws://127.0.0.1:54701/") and r.bitrate == cfg.bitrate
    r = resolve_bus(cfg, "remote:wss://bench.example:443/can,ssl_context=none")
    assert r.channel == "wss://bench.example:443/can"
    r = resolve_bus(cfg, "socketcand:can0,host=192.0.2.10,port=29536")
    assert (r.interface, r.channel, r.kwargs["host"], r.kwargs["port"]) == ("socketcand", "can0", "192.0.2.10", 29536)
    assert not r.in_process


@pytest.mark.parametrize("spec,reason", [
    ("remote:", "remote channel 'holocart' (--bus): expected ws://HOST:PORT/"),
    ("remote:127.0.0.1:54701", "expected ws://HOST:PORT/ or wss://HOST:PORT/"),
    ("remote:http://127.0.0.1:54701/", "expected ws://HOST:PORT/"),
    ("remote:ws://127.0.0.1:99999/", "expected ws://HOST:PORT/"),
    ("socketcand:can0", "the socketcand interface needs host, port (--bus)"),
    ("socketcand:can0,host=192.0.2.10,port=0", "socketcand port must be an integer 1..65535"),
    ("socketcand:can0,host=,port=29536", "the socketcand interface needs host (--bus)"),
])
def test_a_bad_remote_or_socketcand_spec_is_one_line(spec, reason):
    with pytest.raises(BusError) as e:
        resolve_bus(BusConfig(), spec)
    assert reason in str(e.value) and "\n" not in str(e.value)


def test_a_remote_bus_nobody_serves_is_one_line_with_exit_2(tmp_path):
    for cmd in (["controller", str(CONFIG)], ["drivers", str(CONFIG)], ["twist", "0.1", "0", "0"]):
        with _refusing_port() as port:
            r = subprocess.run(holocart_cmd() + cmd + ["--bus", f"remote:ws://127.0.0.1:{port}/",
                                                        "--duration" if cmd[0] != "twist" else "--for", "0.1"],
                               capture_output=True, text=True, timeout=120, cwd=ROOT, stdin=subprocess.DEVNULL)
        assert r.returncode == 2, r.stderr
        assert r.stderr.count("\n") == 1 and "Connection refused" in r.stderr and "Traceback" not in r.stderr
