"""The holocart protocol on real SocketCAN (vcan0): python-can, can-utils and cantools.

Run inside User-Mode Linux: ``.ci/uml-vcan python3 -m pytest -m vcan tests/test_bus_vcan.py -q``
(tests/run.sh does it). Nothing sleeps: every wait polls against a deadline, generous because
each syscall is slow under UML. Frame counts stay modest for the same reason.
"""

from __future__ import annotations

import math
import os
import random
import selectors
import signal
import subprocess
import time

import can
import pytest
from vcan_tools import CANDUMP_LINE, can_utils

from holocart.bus.codec import protocol
from holocart.bus.dbc import database

pytestmark = pytest.mark.vcan

DEADLINE_S = 20.0
PROBE_ID = 0x6A5  # not in the DBC: used to tell when candump listens, and to end a burst
END_ID = 0x6A6


def _socketcan(channel: str, ids=None) -> can.BusABC:
    filters = None if ids is None else [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]
    return can.Bus(interface="socketcan", channel=channel, can_filters=filters)


def _exact_values(codec, rnd: random.Random) -> tuple:
    """Random in-range values that the wire represents exactly (decode(encode(v)) == v)."""
    raw = []
    for sp in codec.signals:
        lo, hi = (0, sp.raw_max) if sp.wrap else (sp.minimum, sp.maximum)
        raw.append(rnd.randint(math.ceil(lo), math.floor(hi)) if sp.is_int else rnd.uniform(lo, hi))
    return codec.decode_seq(codec.encode_seq(raw))


def _recv(bus: can.BusABC, count: int) -> list[can.Message]:
    out = []
    deadline = time.monotonic() + DEADLINE_S
    while len(out) < count and (left := deadline - time.monotonic()) > 0:
        msg = bus.recv(timeout=min(left, 1.0))
        if msg is not None:
            out.append(msg)
    return out


def test_every_message_type_round_trips_between_two_socketcan_buses(vcan_channel):
    proto = protocol()
    rnd = random.Random(3)
    sent = [(c, _exact_values(c, rnd)) for c in proto]
    with _socketcan(vcan_channel) as tx, _socketcan(vcan_channel, [c.frame_id for c in proto]) as rx:
        for codec, values in sent:
            tx.send(codec.message_seq(values), timeout=DEADLINE_S)
        got = _recv(rx, len(sent))
    assert len(got) == len(sent), f"received {len(got)} of {len(sent)} frames"
    for (codec, values), msg in zip(sent, got):  # one sender: the order is kept
        dec_codec, dec_values = proto.decode_message(msg)
        assert dec_codec is codec
        assert dec_values == values
        assert not msg.is_extended_id and msg.dlc == codec.length and msg.channel == vcan_channel


class _Candump:
    """``candump -L`` in the background, its lines read with deadlines (no sleeps)."""

    def __init__(self, channel: str):
        self.proc = subprocess.Popen([can_utils("candump"), "-L", channel], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, stdin=subprocess.DEVNULL)
        self.fd = self.proc.stdout.fileno()
        os.set_blocking(self.fd, False)
        self.sel = selectors.DefaultSelector()
        self.sel.register(self.fd, selectors.EVENT_READ)
        self.buf = b""
        self.lines: list[str] = []

    def read_until(self, pred, timeout: float) -> bool:
        """Collect lines until one satisfies pred (True) or the timeout passes (False)."""
        deadline = time.monotonic() + timeout
        while True:
            while b"\n" in self.buf:
                raw, self.buf = self.buf.split(b"\n", 1)
                line = raw.decode(errors="replace").strip()
                self.lines.append(line)
                if pred(line):
                    return True
            left = deadline - time.monotonic()
            if left <= 0 or self.proc.poll() is not None:
                return False
            if self.sel.select(timeout=left):
                chunk = os.read(self.fd, 1 << 16)
                if not chunk:
                    return False
                self.buf += chunk

    def wait_ready(self, bus: can.BusABC) -> None:
        """Probe until candump prints a probe frame: then its socket is bound."""
        deadline = time.monotonic() + DEADLINE_S
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, f"candump exited: {self.proc.stderr.read().decode()}"
            bus.send(can.Message(arbitration_id=PROBE_ID, data=b"ready?", is_extended_id=False))
            if self.read_until(lambda ln: _line_id(ln) == PROBE_ID, timeout=0.25):
                return
        pytest.fail(f"candump never printed a probe frame: {self.lines[-5:]}")

    def close(self) -> None:
        self.sel.close()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=DEADLINE_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc.stdout.close()
        self.proc.stderr.close()


def _line_id(line: str) -> int | None:
    m = CANDUMP_LINE.match(line)
    return int(m["id"], 16) if m else None


def test_candump_log_decodes_with_cantools_to_the_sent_values(vcan_channel):
    proto = protocol()
    db = database()
    rnd = random.Random(11)
    burst = [(c, _exact_values(c, rnd)) for c in proto for _ in range(2)]  # 70 frames
    dump = _Candump(vcan_channel)
    try:
        with _socketcan(vcan_channel) as tx:
            dump.wait_ready(tx)
            start = len(dump.lines)
            for codec, values in burst:
                tx.send(codec.message_seq(values), timeout=DEADLINE_S)
            tx.send(can.Message(arbitration_id=END_ID, data=b"end", is_extended_id=False))
            assert dump.read_until(lambda ln: _line_id(ln) == END_ID, timeout=DEADLINE_S), dump.lines[-5:]
    finally:
        dump.close()
    log = [ln for ln in dump.lines[start:] if _line_id(ln) not in (PROBE_ID, END_ID, None)]
    assert len(log) == len(burst)
    for (codec, values), line in zip(burst, log):
        m = CANDUMP_LINE.match(line)
        assert m["chan"] == vcan_channel and int(m["id"], 16) == codec.frame_id
        decoded = db.decode_message(int(m["id"], 16), bytes.fromhex(m["data"]), decode_choices=False,
                                    scaling=True)
        assert decoded == dict(zip(codec.signal_names, values)), (codec.name, line)


def test_cansend_twist_is_decoded_by_the_protocol_layer(vcan_channel):
    # TwistCommand 0x100, worked out by hand from the DBC layout (little endian, 16-bit signed):
    #   vx = 0.5 m/s   -> raw 500  = 0x01F4 -> F4 01
    #   vy = -0.25 m/s -> raw -250 = 0xFF06 -> 06 FF
    #   wz = 1.0 rad/s -> raw 1000 = 0x03E8 -> E8 03
    #   frame = 1 (FIELD) -> byte 6 = 01 ; seq = 7 -> byte 7 = 07
    proto = protocol()
    cansend = can_utils("cansend")
    with _socketcan(vcan_channel, [0x100]) as rx:
        subprocess.run([cansend, vcan_channel, "100#F40106FFE8030107"], check=True, timeout=60,
                       capture_output=True)
        (msg,) = _recv(rx, 1)
    codec, (vx, vy, wz, frame, seq) = proto.decode_message(msg)
    assert codec.name == "TwistCommand"
    assert (vx, vy, wz) == (0.5, -0.25, 1.0)
    assert frame == proto.value("TwistCommand", "frame", "FIELD") and seq == 7


def test_bad_frames_from_cansend_are_classified(vcan_channel):
    proto = protocol()
    cansend = can_utils("cansend")
    cases = {"100#0102": "bad_dlc", "5A5#00": "unknown_id", "100#R": "remote", "00000100#0000000000000000": "extended"}
    with _socketcan(vcan_channel) as rx:
        for frame in cases:
            subprocess.run([cansend, vcan_channel, frame], check=True, timeout=60, capture_output=True)
        got = _recv(rx, len(cases))
    assert [proto.classify(m) for m in got] == list(cases.values())
