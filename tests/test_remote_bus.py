"""Nodes across hosts: `holocart controller` and `holocart drivers` as two processes on one bus
through python-can's network interfaces.

A python-can-remote server (PyPI `python-can-remote`, the `remote` interface) bound to 127.0.0.1
on a free port, in front of a python-can virtual bus, stands for the machine that owns the bus;
the two node processes and a third python-can client (this test, reading OdomPose and
ControllerState) connect to it with `--bus remote:ws://127.0.0.1:PORT/`. The robot moves when
`holocart twist` drives it over the same bus, and the controller faults (feedback timeout) when
the drivers process is killed. Every socket is on the loopback interface. No fixed sleeps: each
wait polls the frames read from the bus against a generous deadline (a loaded 2-core machine).
The `remote` and `socketcand` bus specs pass through the bus factory; bad ones are one line.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from holocart.bus.codec import comment_bits, protocol
from holocart.bus.factory import BusError, resolve_bus
from holocart.firmware.config import BusConfig, load_robot

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "configs" / "mecanum4.yaml"
#: the nodes at 100 Hz (every frame crosses a websocket to the server and back out to each other
#: client, in Python threads), as the vcan test, with supervision timeouts (0.5 s, 0.6 s) that a
#: busy host's scheduling hiccup cannot trip: the test needs the fault when the drivers die only
SETS = ["controller.loop_rate_hz=100", "drivers.loop_rate_hz=100", "drivers.feedback_rate_hz=100",
        "controller.odometry_rate_hz=50", "controller.state_rate_hz=50", "plant.step_s=0.005",
        "controller.feedback_timeout_s=0.5", "drivers.watchdog_timeout_s=0.6", "motor.encoder_cpr=512"]
NODE_ARGS = [a for s in SETS for a in ("--set", s)] + ["--spin-us", "0", "--max-gap-ms", "20"]
DEADLINE_S = 60.0

P = protocol()
ST = P["ControllerState"]
ODOM = P["OdomPose"]
STATE = {name: v for v, name in P.choices("ControllerState", "state").items()}
FAULT_BIT = {name: 1 << bit for name, bit in comment_bits(ST.signal("fault").comment).items()}
FEEDBACK_IDS = {P.node("DriverFeedback", w.node_id).frame_id for w in load_robot(CONFIG, SETS).wheels}

SERVER = """\
from can_remote import RemoteServer
server = RemoteServer("127.0.0.1", 0, interface="virtual", channel="holocart-remote", ignore_config=True)
print(server.server_port, flush=True)
server.serve_forever()
"""


def _holocart() -> list[str]:
    here = Path(sys.executable).with_name("holocart")
    return [str(here)] if here.exists() else [sys.executable, "-m", "holocart.sim.cli"]


class Rig:
    """The server, the node processes, and this test's own client on the remote bus."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen] = {}
        self.stopped: set[str] = set()
        self.client: can.BusABC | None = None
        self.odom: list[dict] = []
        self.states: list[dict] = []
        self.seen: set[int] = set()

    def spawn(self, name: str, argv: list[str], stdout=None) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "wb")
        p = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=stdout or log,
                             stderr=log if stdout else subprocess.STDOUT, cwd=ROOT)
        log.close()
        self.procs[name] = p
        return p

    def output(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def start_server(self) -> str:
        p = self.spawn("server", [sys.executable, "-c", SERVER], stdout=subprocess.PIPE)
        line = p.stdout.readline().decode().strip()     # the server says its port once it listens
        assert line.isdigit(), f"server did not start: {line!r} {self.output('server')}"
        return f"ws://127.0.0.1:{int(line)}/"

    def alive(self) -> None:
        for name, p in self.procs.items():
            if p.poll() is not None and name not in self.stopped:
                pytest.fail(f"{name} exited with {p.returncode}:\n{self.output(name)[-3000:]}", pytrace=False)

    def pump(self, budget_s: float = 0.05) -> None:
        """Read what the bus carries, for at most `budget_s` (frames never stop coming)."""
        end = time.monotonic() + budget_s
        while time.monotonic() < end:
            msg = self.client.recv(0.02)
            if msg is None:
                return
            self.seen.add(msg.arbitration_id)
            if msg.arbitration_id == ODOM.frame_id:
                self.odom.append(ODOM.decode(bytes(msg.data)))
            elif msg.arbitration_id == ST.frame_id:
                self.states.append(ST.decode(bytes(msg.data)))

    def wait_for(self, what: str, pred, timeout: float = DEADLINE_S):
        deadline = time.monotonic() + timeout
        while True:
            self.pump()
            got = pred()
            if got:
                return got
            self.alive()
            if time.monotonic() > deadline:
                pytest.fail(f"timed out after {timeout} s waiting for {what}", pytrace=False)

    def close(self) -> None:
        if self.client is not None:
            self.client.shutdown()
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
            p.wait(timeout=30)
            if p.stdout:
                p.stdout.close()


@pytest.fixture
def rig(tmp_path):
    r = Rig(tmp_path)
    try:
        yield r
    finally:
        r.close()


def test_controller_and_drivers_as_two_processes_through_a_python_can_remote_server(rig):
    url = rig.start_server()
    bus = f"remote:{url}"
    rig.spawn("drivers", _holocart() + ["drivers", str(CONFIG), "--bus", bus] + NODE_ARGS)
    rig.spawn("controller", _holocart() + ["controller", str(CONFIG), "--bus", bus] + NODE_ARGS)
    rig.client = can.Bus(interface="remote", channel=url, ignore_config=True)   # a third python-can program
    rig.wait_for("ControllerState and every driver's feedback",
                 lambda: ST.frame_id in rig.seen and FEEDBACK_IDS <= rig.seen)
    assert rig.states[-1]["state"] == STATE["INACTIVE"]
    start = rig.odom[-1] if rig.odom else {"x": 0.0, "y": 0.0}

    twist = rig.spawn("twist", _holocart() + ["twist", "0.3", "0", "0", "--for", "2", "--bus", bus])
    rig.wait_for("the twist stream to end", lambda: twist.poll() is not None)
    assert twist.returncode == 0, rig.output("twist")
    assert "(0 failed)" in rig.output("twist")
    rig.stopped.add("twist")
    moved = rig.wait_for("the odometry to show the robot moved forward",
                         lambda: rig.odom and rig.odom[-1]["x"] - start["x"] > 0.25 and rig.odom[-1])
    assert abs(moved["y"] - start["y"]) < 0.05 and abs(moved["heading"]) < 0.1   # straight ahead
    assert any(s["state"] == STATE["ACTIVE"] for s in rig.states)
    # the controller still hears every driver: active, no fault
    rig.wait_for("an ACTIVE state with every driver ok", lambda: rig.states[-1]["state"] == STATE["ACTIVE"]
                 and rig.states[-1]["fault"] == 0)

    n = len(rig.states)
    rig.stopped.add("drivers")
    rig.procs["drivers"].send_signal(signal.SIGKILL)
    fault = rig.wait_for("the controller to fault when the drivers die",
                         lambda: next((s for s in rig.states[n:] if s["state"] == STATE["FAULT"]), None))
    assert fault["fault"] & FAULT_BIT["feedback timeout"], fault
    assert rig.procs["controller"].poll() is None       # the controller itself keeps running
    assert "Traceback" not in rig.output("controller")


def _closed_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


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
        r = subprocess.run(_holocart() + cmd + ["--bus", f"remote:ws://127.0.0.1:{_closed_port()}/",
                                                 "--duration" if cmd[0] != "twist" else "--for", "0.1"],
                           capture_output=True, text=True, timeout=120, cwd=ROOT, stdin=subprocess.DEVNULL)
        assert r.returncode == 2, r.stderr
        assert r.stderr.count("\n") == 1 and "Connection refused" in r.stderr and "Traceback" not in r.stderr
