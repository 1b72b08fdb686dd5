"""Smoke tests of real SocketCAN on vcan0: python-can and can-utils.

These need a real vcan0, which tests/run.sh provides (natively, or inside
User-Mode Linux through .ci/uml-vcan).  No fixed sleeps: everything polls
with a deadline, generous because everything is slow inside UML.
"""

from __future__ import annotations

import io
import os
import selectors
import signal
import subprocess
import time
from collections.abc import Callable

import can
import pytest
from vcan_tools import CANDUMP_LINE, can_utils
from can.io import CanutilsLogReader

pytestmark = pytest.mark.vcan

DEADLINE_S = 20.0  # per wait; a frame on vcan normally arrives in < 1 ms

# `candump -L` line: "(1700000000.123456) vcan0 123#DEADBEEF"


def _bus(channel: str, *ids: int) -> can.BusABC:
    """A socketcan bus receiving only the given 11-bit ids (robust to other traffic)."""
    filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]
    return can.Bus(interface="socketcan", channel=channel, can_filters=filters or None)


def _recv_id(bus: can.BusABC, arbitration_id: int, timeout: float = DEADLINE_S) -> can.Message:
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        msg = bus.recv(timeout=left)
        if msg is not None and msg.arbitration_id == arbitration_id and not msg.is_extended_id:
            return msg
    pytest.fail(f"no frame with id {arbitration_id:#x} within {timeout} s")


def _same_frame(got: can.Message, sent: can.Message) -> None:
    assert got.arbitration_id == sent.arbitration_id
    assert got.is_extended_id == sent.is_extended_id
    assert got.dlc == sent.dlc
    assert bytes(got.data) == bytes(sent.data)
    assert got.equals(sent, timestamp_delta=None, check_channel=False, check_direction=False)


def test_two_python_can_buses_exchange_a_frame(vcan_channel: str) -> None:
    sent = can.Message(arbitration_id=0x321, is_extended_id=False, data=bytes.fromhex("0123456789ABCDEF"))
    with _bus(vcan_channel) as tx, _bus(vcan_channel, 0x321) as rx:
        tx.send(sent, timeout=DEADLINE_S)
        got = _recv_id(rx, 0x321)
    _same_frame(got, sent)
    assert got.channel == vcan_channel
    # (is_rx is False here: python-can flags frames that another local socket
    # sent, MSG_DONTROUTE, as not received; on vcan every frame is local.)


def test_cansend_frame_reaches_python_can(vcan_channel: str) -> None:
    cansend = can_utils("cansend")
    with _bus(vcan_channel, 0x123) as rx:
        subprocess.run([cansend, vcan_channel, "123#DEADBEEF"], check=True, timeout=60, capture_output=True)
        got = _recv_id(rx, 0x123)
    expected = can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes.fromhex("DEADBEEF"))
    _same_frame(got, expected)


class _Lines:
    """Lines of a subprocess's stdout, read without blocking past a deadline."""

    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        assert proc.stdout is not None
        self._proc = proc
        self._fd = proc.stdout.fileno()
        os.set_blocking(self._fd, False)
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._fd, selectors.EVENT_READ)
        self._buf = b""
        self._eof = False
        self.seen: list[str] = []

    def close(self) -> None:
        self._sel.close()

    def wait_for(self, pred: Callable[[str], bool], timeout: float) -> str | None:
        """First new line satisfying pred within timeout, else None."""
        deadline = time.monotonic() + timeout
        while True:
            while b"\n" in self._buf:
                raw, self._buf = self._buf.split(b"\n", 1)
                line = raw.decode(errors="replace").rstrip("\r")
                self.seen.append(line)
                if pred(line):
                    return line
            left = deadline - time.monotonic()
            if left <= 0 or self._eof:
                return None
            if self._sel.select(timeout=left):
                chunk = os.read(self._fd, 65536)
                if chunk:
                    self._buf += chunk
                else:
                    self._eof = True


def _frame_id(line: str) -> int | None:
    m = CANDUMP_LINE.match(line)
    return int(m.group(3), 16) if m else None


def test_candump_captures_python_can_frame(vcan_channel: str) -> None:
    candump = can_utils("candump")
    probe_id, frame_id = 0x7A5, 0x456
    proc = subprocess.Popen(
        [candump, "-L", f"{vcan_channel},{probe_id:03X}:7FF,{frame_id:03X}:7FF"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        stdin=subprocess.DEVNULL,
    )
    lines = _Lines(proc)
    try:
        with _bus(vcan_channel) as bus:
            # candump is ready once it prints one of our probe frames (probes
            # sent before its socket is bound are simply not seen).
            deadline = time.monotonic() + DEADLINE_S
            ready = None
            while ready is None and time.monotonic() < deadline:
                if proc.poll() is not None:
                    pytest.fail(f"candump exited early ({proc.returncode}): {proc.stderr.read().decode()}")
                bus.send(can.Message(arbitration_id=probe_id, is_extended_id=False, data=b"probe"))
                ready = lines.wait_for(lambda ln: _frame_id(ln) == probe_id, timeout=0.2)
            assert ready is not None, f"candump printed no probe frame within {DEADLINE_S} s: {lines.seen}"

            sent = can.Message(arbitration_id=frame_id, is_extended_id=False, data=bytes.fromhex("1122334455667788"))
            bus.send(sent, timeout=DEADLINE_S)
            line = lines.wait_for(lambda ln: _frame_id(ln) == frame_id, timeout=DEADLINE_S)
            assert line is not None, f"candump did not print frame {frame_id:#x}: {lines.seen}"
    finally:
        lines.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)  # candump's clean shutdown
            try:
                proc.wait(timeout=DEADLINE_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        proc.stdout.close()
        proc.stderr.close()
    assert proc.returncode == 0, f"candump did not stop cleanly on SIGINT: {proc.returncode}"

    m = CANDUMP_LINE.match(line)
    assert m is not None and m.group(2) == vcan_channel, line
    (parsed,) = list(CanutilsLogReader(io.StringIO(line + "\n")))
    assert parsed.channel == vcan_channel
    _same_frame(parsed, sent)
