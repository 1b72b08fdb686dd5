"""FaultInjector: seeded, scriptable faults on any python-can bus.

``inj = FaultInjector(bus, seed=1, clock=sim_time)`` is a :class:`can.BusABC` that forwards to
``bus`` and applies the active :class:`Fault` rules to frames going out (``direction="tx"``,
the default: what this node sends) or coming in (``"rx"``: what this node receives):

=================  ======================================================================
kind               effect
=================  ======================================================================
``drop``           the frame is lost; ``burst=n`` loses n matching frames in a row per hit
``delay``          the frame is held ``delay_s`` and passed on at the first send/recv/poll after
``duplicate``      the frame is passed on ``1 + copies`` times
``reorder``        the frame is held and passed on right after the next matching frame
                   (or after ``delay_s`` at the latest, default 10 ms)
``corrupt``        ``flip_bits`` random payload bits are inverted (a node sending bad data;
                   the CAN CRC would catch wire errors), or with ``dlc=n`` the payload is cut
                   or padded to n bytes (a wrong-DLC frame)
``error_frame``    the frame is replaced by an error frame (``is_error_frame=True``), as an
                   interface reports one
``bus_off``        while active, ``send`` raises :class:`can.CanOperationError` ("bus off")
                   and nothing is received; ``state`` is ``BusState.ERROR``
``error_passive``  while active, sent frames are lost with ``probability`` (default 1: not
                   sent), receiving continues; ``state`` is ``BusState.PASSIVE``
=================  ======================================================================

Every rule may be limited to ids (``ids={0x81, 0x82}``), a time window (``start``/``end`` on the
injector's clock), a probability and a number of hits (``limit``). Rules are added and removed at
run time (``inj.add("drop", ids={0x81}, start=1.0, end=1.5)`` returns the rule; ``inj.remove(rule)``).
Randomness is per rule, seeded from the injector's seed and the rule's serial number, so a run
is repeatable and adding a rule does not change the draws of the others. ``inj.counts`` counts
what happened per kind.
"""

from __future__ import annotations

import random
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from can import BusABC, BusState, CanOperationError, Message

from holocart.bus.proxy import BusProxy

KINDS = ("drop", "delay", "duplicate", "reorder", "corrupt", "error_frame", "bus_off", "error_passive")
_STATE_KINDS = ("bus_off", "error_passive")


@dataclass(eq=False)
class Fault:
    """One fault rule; see the module docstring for the kinds."""

    kind: str
    probability: float = 1.0
    ids: frozenset[int] | None = None     # None: every id
    direction: str = "tx"                 # 'tx' | 'rx' | 'both'
    start: float | None = None            # active from this clock time (inclusive)
    end: float | None = None              # until this clock time (exclusive)
    burst: int = 1                        # drop: frames lost per hit
    delay_s: float = 0.0                  # delay: hold time; reorder: longest hold (0: 10 ms)
    copies: int = 1                       # duplicate: extra copies
    flip_bits: int = 1                    # corrupt: payload bits inverted
    dlc: int | None = None                # corrupt: force this payload length instead
    limit: int | None = None              # at most this many hits
    hits: int = 0
    serial: int = 0
    rng: random.Random = field(default_factory=random.Random, repr=False)
    _burst_left: int = field(default=0, repr=False)

    def __post_init__(self) -> None:
        # None means "the default" (scenario files leave fields out)
        if self.probability is None:
            self.probability = 1.0
        if self.delay_s is None:
            self.delay_s = 0.0
        if self.kind not in KINDS:
            raise ValueError(f"unknown fault kind {self.kind!r} (kinds: {', '.join(KINDS)})")
        if self.direction not in ("tx", "rx", "both"):
            raise ValueError(f"fault direction must be tx, rx or both, got {self.direction!r}")
        if not 0.0 <= self.probability <= 1.0:
            raise ValueError(f"fault probability must be in [0, 1], got {self.probability}")
        if self.ids is not None:
            self.ids = frozenset(self.ids)

    def active(self, now: float) -> bool:
        """Inside its time window, hit limit not reached (a started drop burst always finishes)."""
        return ((self.start is None or now >= self.start) and (self.end is None or now < self.end)
                and (self.limit is None or self.hits < self.limit or self._burst_left > 0))

    def applies(self, msg: Message, direction: str) -> bool:
        return (self.direction == "both" or self.direction == direction) and \
            (self.ids is None or msg.arbitration_id in self.ids)

    def draw(self) -> bool:
        """One Bernoulli draw (always consumes a random number, for repeatability)."""
        return self.rng.random() < self.probability


def _clone(msg: Message, **changes) -> Message:
    m = Message(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame, channel=msg.channel, dlc=msg.dlc,
                data=bytearray(msg.data), is_fd=msg.is_fd, is_rx=msg.is_rx)
    for k, v in changes.items():
        setattr(m, k, v)
    return m


class FaultInjector(BusProxy):
    """A bus proxy that applies scheduled, seeded faults (see the module docstring)."""

    def __init__(self, inner: BusABC, seed: int = 0, clock: Callable[[], float] | None = None,
                 faults: Iterable[Fault] = (), own: bool = True):
        super().__init__(inner, own=own)
        self.clock = self._time_source(clock)
        self.seed = seed
        self.faults: list[Fault] = []
        self.counts: dict[str, int] = {k: 0 for k in KINDS}
        self._serial = 0
        self._tx_held: list[tuple[float, int, Message]] = []   # (due, seq, msg) delayed sends
        self._rx_held: list[tuple[float, int, Message]] = []   # delayed receptions
        self._rx_ready: deque[Message] = deque()               # frames to hand out before inner's
        self._reorder: dict[str, tuple[Fault, float, Message] | None] = {"tx": None, "rx": None}
        self._held_seq = 0
        for f in faults:
            self.add_fault(f)

    # -- rules ---------------------------------------------------------------------------------
    def add(self, kind: str, **params) -> Fault:
        """Add a rule: ``add("drop", probability=0.1, ids={0x81})``; returns it (for remove)."""
        return self.add_fault(Fault(kind, **params))

    def add_fault(self, fault: Fault) -> Fault:
        self._serial += 1
        fault.serial = self._serial
        fault.rng = random.Random(f"{self.seed}:{fault.serial}")
        self.faults.append(fault)
        return fault

    def remove(self, fault: Fault) -> None:
        """Remove a rule (no-op if it was removed already)."""
        if fault in self.faults:
            self.faults.remove(fault)

    def clear(self) -> None:
        """Remove every rule (held frames are still delivered)."""
        self.faults.clear()

    def _state_fault(self, now: float, kind: str) -> Fault | None:
        for f in self.faults:
            if f.kind == kind and f.active(now):
                return f
        return None

    @property
    def state(self) -> BusState:
        now = self.clock()
        if self._state_fault(now, "bus_off"):
            return BusState.ERROR
        if self._state_fault(now, "error_passive"):
            return BusState.PASSIVE
        return self._inner.state

    @state.setter
    def state(self, value: BusState) -> None:
        self._inner.state = value

    # -- the fault pipeline --------------------------------------------------------------------
    def _apply(self, msg: Message, direction: str, now: float) -> list[Message]:
        """Frames to pass on for one frame (possibly none, possibly several); may hold it."""
        out = [msg]
        for f in self.faults:
            if f.kind in _STATE_KINDS or not out or not f.active(now) or not f.applies(msg, direction):
                continue
            kind = f.kind
            if kind == "drop":
                if f._burst_left > 0:
                    f._burst_left -= 1
                    self.counts["drop"] += 1
                    return []
                if f.draw():
                    f.hits += 1
                    f._burst_left = max(f.burst, 1) - 1
                    self.counts["drop"] += 1
                    return []
            elif not f.draw():
                continue
            elif kind == "delay":
                f.hits += 1
                self.counts["delay"] += 1
                self._hold(direction, now + f.delay_s, out)
                return []
            elif kind == "duplicate":
                f.hits += 1
                self.counts["duplicate"] += 1
                out = [m for m in out for _ in range(1 + max(f.copies, 0))]
            elif kind == "corrupt":
                f.hits += 1
                self.counts["corrupt"] += 1
                out = [self._corrupt(f, m) for m in out]
            elif kind == "error_frame":
                f.hits += 1
                self.counts["error_frame"] += 1
                out = [_clone(m, is_error_frame=True, data=bytearray(8), dlc=8, is_remote_frame=False)
                       for m in out]
            elif kind == "reorder":
                held = self._reorder[direction]
                if held is None:
                    f.hits += 1
                    self.counts["reorder"] += 1
                    self._reorder[direction] = (f, now + (f.delay_s or 0.010), msg)
                    return []
        # a frame held for reordering goes right after the next frame that passes its rule
        held = self._reorder[direction]
        if held is not None and out and held[2] is not msg and held[0].applies(msg, direction):
            self._reorder[direction] = None
            out = out + [held[2]]
        return out

    @staticmethod
    def _corrupt(f: Fault, msg: Message) -> Message:
        m = _clone(msg)
        if f.dlc is not None:
            n = max(0, min(int(f.dlc), 8))
            m.data = bytearray(m.data[:n]) + bytearray(max(0, n - len(m.data)))
            m.dlc = n
            return m
        nbits = 8 * len(m.data)
        if nbits:
            for pos in f.rng.sample(range(nbits), min(f.flip_bits, nbits)):
                m.data[pos // 8] ^= 1 << (pos % 8)
        return m

    def _hold(self, direction: str, due: float, msgs: list[Message]) -> None:
        q = self._tx_held if direction == "tx" else self._rx_held
        for m in msgs:
            self._held_seq += 1
            q.append((due, self._held_seq, m))
        q.sort(key=lambda e: (e[0], e[1]))

    def _release(self, now: float) -> None:
        """Pass on held frames that are due (delays, and reorders that waited too long)."""
        for direction in ("tx", "rx"):
            held = self._reorder[direction]
            if held is not None and now >= held[1]:
                self._reorder[direction] = None
                self._hold(direction, now, [held[2]])
        while self._tx_held and self._tx_held[0][0] <= now:
            _, _, m = self._tx_held.pop(0)
            self._send_now(m, now)
        while self._rx_held and self._rx_held[0][0] <= now:
            _, _, m = self._rx_held.pop(0)
            self._rx_ready.append(m)

    def _send_now(self, msg: Message, now: float, timeout: float | None = None) -> None:
        ep = self._state_fault(now, "error_passive")
        if ep is not None and ep.draw():
            ep.hits += 1
            self.counts["error_passive"] += 1
            return
        self._inner.send(msg, timeout)

    def poll(self) -> None:
        """Pass on held frames that are due now (send/recv do this too)."""
        self._release(self.clock())

    @property
    def held(self) -> int:
        """Frames currently held back (delayed or waiting to be reordered)."""
        return len(self._tx_held) + len(self._rx_held) + sum(v is not None for v in self._reorder.values())

    # -- bus -----------------------------------------------------------------------------------
    def send(self, msg: Message, timeout: float | None = None) -> None:
        now = self.clock()
        if self.faults or self.held:
            self._release(now)
        if not self.faults:
            self._inner.send(msg, timeout)
            return
        if self._state_fault(now, "bus_off") is not None:
            self.counts["bus_off"] += 1
            raise CanOperationError("bus off (injected fault)")
        for m in self._apply(msg, "tx", now):
            self._send_now(m, now, timeout)

    def recv(self, timeout: float | None = None) -> Message | None:
        now = self.clock()
        if self.faults or self.held:
            self._release(now)
        while True:
            if self._rx_ready:
                return self._rx_ready.popleft()
            msg = self._inner.recv(timeout)
            if msg is None:
                return None
            if not self.faults:
                return msg
            if self._state_fault(now, "bus_off") is not None:
                self.counts["bus_off"] += 1
                continue  # a bus-off node receives nothing
            out = self._apply(msg, "rx", now)
            if out:
                self._rx_ready.extend(out[1:])
                return out[0]
