"""What every firmware node shares: interrupt-like frame intake, counted rejects, periodic transmits.

A node is state set up once, `on_frame(msg)` (the CAN receive interrupt: decode and store, no
work) and `tick(now)` (the main-loop body). It owns no threads; a scheduler calls `poll(now)`
to drain its bus and then `tick(now)`, under a simulated or a real clock alike. Both record
`now` in `_now`: the handlers read it as the receive time of the frames they handle.
"""

from __future__ import annotations

import logging
from collections import Counter
from typing import Callable

import can
from can.typechecking import CanFilter

from holocart.bus.codec import MessageCodec, Protocol
from holocart.bus.lockstep import LockstepBus, message

log = logging.getLogger(__name__)


class Periodic:
    """One row of a periodic transmit table: call `send(now)` every `period_s`."""

    __slots__ = ("name", "period_s", "send", "next_s")

    def __init__(self, name: str, period_s: float, send: Callable[[float], None], phase_s: float = 0.0):
        self.name = name
        self.period_s = period_s
        self.send = send
        self.next_s = phase_s

    def service(self, now: float) -> None:
        """Send if due; keeps the grid (no drift), skipping missed slots instead of bursting."""
        if now + 1e-12 >= self.next_s:
            self.send(now)
            self.next_s += self.period_s
            if self.next_s <= now:
                self.next_s = now + self.period_s


class Node:
    """Base of the motion controller and the motor drivers: the frame machinery of an MCU's CAN
    peripheral and stack, for whatever wire profile fills `handlers`, `periodic` and `tx_ids`."""

    #: frame id -> handler(values_tuple, timestamp); filled by the node's wire profile
    handlers: dict[int, Callable[[tuple, float], None]]
    #: frame id -> handler(message) for ids whose frames the profile reads itself: remote frames
    #: and data frames of any length (ODrive's requests and lenient commands). Only for ids
    #: without a decoded handler; 29-bit, error and FD frames never reach them.
    raw_handlers: dict[int, Callable[[can.Message], None]]

    def __init__(self, name: str, bus: can.BusABC, proto: Protocol):
        """proto: the codecs of the frames this node's profile speaks (what it decodes, and what
        it classifies a refused frame against)."""
        self.name = name
        self.bus = bus
        #: the bus itself when it is a lockstep bus (not a proxy of one: a proxy's own recv must
        #: run): frames are drained as tuples (see poll), sent as payloads (see send)
        self._lockstep = bus if isinstance(bus, LockstepBus) else None
        self.proto = proto
        self._now = 0.0   # the time of the poll or tick in progress
        self._codec_by_id = self.proto.by_id
        #: the verdict on a frame no handler takes: a reject reason, or None for a valid frame for
        #: someone else (default: the protocol's strict DBC check; a profile whose peers send
        #: other lengths replaces it, as ODrive's lenient commands do)
        self.classify: Callable[[can.Message], str | None] = self.proto.classify
        self.handlers = {}
        self.raw_handlers = {}
        self.periodic: list[Periodic] = []
        self.rx_frames = 0
        self.rx_ignored = 0
        self.rejected: Counter[str] = Counter()
        self.tx_frames = 0
        self.tx_errors = 0
        self.tx_saturations = 0
        #: ids this node transmits: a data frame carrying one of them comes from another node
        #: (no bus delivers a node's own frames back to it), an id clash. Set by subclasses.
        self.tx_ids: frozenset[int] = frozenset()
        self.id_clashes = 0

    # --- receive side ("interrupt") ---------------------------------------------------------------
    def poll(self, now: float, limit: int = 256) -> int:
        """Drain up to `limit` pending frames from the bus into on_frame, with `now` as their
        receive time; returns how many.

        On the lockstep bus itself (``recv_frames`` hands out frame tuples, see bus.lockstep) a
        standard data frame goes straight to its handler without a can.Message, after the checks
        of on_frame in the same order; anything else, and every frame of any other bus, goes
        through on_frame."""
        self._now = now
        bus = self.bus
        if bus is not self._lockstep:
            return self._poll_messages(bus, limit)
        try:
            frames = bus.recv_frames(limit)
        except (can.CanError, OSError) as exc:
            self.rejected["bus_error"] += 1
            log.debug("%s: recv failed: %s", self.name, exc)
            return 0
        handlers = self.handlers
        by_id = self._codec_by_id
        for frame in frames:
            ts, aid, data, ext, rtr, dlc, _ = frame
            handler = handlers.get(aid)
            codec = by_id(aid) if handler is not None and not ext and not rtr else None
            if handler is None or codec is None or len(data) != codec.length or dlc != codec.length:
                self.on_frame(message(frame))   # the rare case: counted exactly as on_frame does
                continue
            self.rx_frames += 1
            try:
                handler(codec.decode_seq(data), ts)
            except Exception:  # a handler bug must not stop the node; count and log it
                self.rejected["handler_error"] += 1
                log.exception("%s: handler for 0x%03x failed", self.name, aid)
        return len(frames)

    def _poll_messages(self, bus: can.BusABC, limit: int) -> int:
        """poll() on any bus but the lockstep bus itself: recv(0) until it has nothing."""
        n = 0
        recv = bus.recv
        while n < limit:
            try:
                msg = recv(0.0)
            except (can.CanError, OSError) as exc:  # a broken interface is a counted event
                self.rejected["bus_error"] += 1
                log.debug("%s: recv failed: %s", self.name, exc)
                break
            if msg is None:
                break
            self.on_frame(msg)
            n += 1
        return n

    def on_frame(self, msg: can.Message) -> None:
        """Classify, decode and hand the frame to its handler; bad frames are counted, never raised."""
        self.rx_frames += 1
        if msg.dlc != len(msg.data) and not (msg.is_remote_frame or msg.is_error_frame):
            # the wire carries DLC bytes: a message whose data disagrees is no frame at all
            self.rejected["bad_dlc"] += 1
            return
        aid = msg.arbitration_id
        handler = self.handlers.get(aid)
        if handler is None or msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd:
            raw = self.raw_handlers.get(aid) if self.raw_handlers else None
            if raw is not None and not (msg.is_extended_id or msg.is_error_frame or msg.is_fd):
                try:
                    raw(msg)
                except Exception:  # as for decoded handlers: counted, never raised
                    self.rejected["handler_error"] += 1
                    log.exception("%s: handler for 0x%03x failed", self.name, aid)
                return
            if aid in self.tx_ids and not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame):
                self.id_clashes += 1   # another node sends with our id: report, as CAN devices do
                self.on_id_clash(aid)
                return
            reason = self.classify(msg)  # by default decode_message's verdict, without decoding
            if reason is not None:
                self.rejected[reason] += 1
                return
            self.rx_ignored += 1  # a valid frame for someone else
            return
        # a standard data frame we have a handler for: the rest of Protocol.decode_message's
        # checks (unknown id, then DLC), inline, on the hot path
        codec = self._codec_by_id(aid)
        if codec is None:
            self.rejected["unknown_id"] += 1
            return
        data = msg.data
        if len(data) != codec.length or msg.dlc != codec.length:
            self.rejected["bad_dlc"] += 1
            return
        values = codec.decode_seq(data)
        try:
            handler(values, msg.timestamp)
        except Exception:  # a handler bug must not stop the node; count and log it
            self.rejected["handler_error"] += 1
            log.exception("%s: handler for 0x%03x failed", self.name, msg.arbitration_id)

    def on_id_clash(self, frame_id: int) -> None:
        """Called from on_frame when another node sent a frame with one of our transmit ids."""

    def rejected_since(self, base: int) -> int:
        """Frames rejected since the counter stood at `base` (for the wrapping wire counters)."""
        return sum(self.rejected.values()) - base

    def acceptance_filters(self) -> list[CanFilter]:
        """python-can `can_filters` passing exactly the ids this node has a handler for, and its
        own transmit ids (to notice another node using them): what its CAN controller's hardware
        acceptance filters would be programmed with.

        The node does not apply them itself (a node test may well want to see every frame);
        whoever wires the node to its bus does: `bus.set_filters(node.acceptance_filters())`.
        Filtered frames never reach `on_frame`, so they count neither in `rx_frames` nor in
        `rx_ignored` / `rejected`.
        """
        ids = set(self.handlers) | set(self.raw_handlers) | set(self.tx_ids)
        return [CanFilter(can_id=i, can_mask=0x7FF, extended=False) for i in sorted(ids)]

    # --- transmit side ----------------------------------------------------------------------------
    def send(self, codec: MessageCodec, values, now: float) -> bool:
        """Encode `values` (signal order) with `codec` and send; failures are counted, not raised.
        The lockstep bus takes the payload without a can.Message (``send_data``); it stamps the
        frame with its own clock, which reads `now` during a tick."""
        bus = self.bus
        try:
            if bus is self._lockstep:
                data, saturated = codec.encode_seq_checked(values)
                if saturated:
                    self.tx_saturations += 1
                bus.send_data(codec.frame_id, data)
            else:
                msg, saturated = codec.message_seq_checked(values, now)
                if saturated:
                    self.tx_saturations += 1
                bus.send(msg)
        except (can.CanError, OSError) as exc:
            self.tx_errors += 1
            log.debug("%s: send 0x%03x failed: %s", self.name, codec.frame_id, exc)
            return False
        self.tx_frames += 1
        return True

    def service_periodic(self, now: float) -> None:
        for row in self.periodic:
            row.service(now)

    def tick(self, now: float) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def counters(self) -> dict:
        """Frame counters for reports and tests."""
        return {"rx": self.rx_frames, "rx_ignored": self.rx_ignored, "rejected": dict(self.rejected),
                "tx": self.tx_frames, "tx_errors": self.tx_errors, "tx_saturations": self.tx_saturations}
