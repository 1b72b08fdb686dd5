"""A python-can bus in simulated time: exact wire time, arbitration, deterministic.

``can.Bus(interface="lockstep", channel="sim", clock=sim_time)`` (registered as a python-can
interface by the project's entry point) opens a :class:`LockstepBus`. All buses that name the
same channel in one process share one simulated wire (a :class:`LockstepChannel`), like
python-can's ``virtual`` interface, but:

* **time is simulated**: ``clock`` is any zero-argument callable returning seconds (the
  simulator's time). Nothing happens between calls; the wire is evaluated lazily up to
  ``clock()`` whenever a bus on the channel sends or receives. Without a clock the channel gets a
  :class:`ManualClock` (``bus.clock.advance(dt)``).
* **each frame takes its exact wire time**, ``bus.bits.frame_bits(...) / bitrate`` (stuff bits,
  CRC, ACK, EOF and intermission included), starting when the wire is idle.
* **arbitration**: when the wire becomes idle, the pending frame with the lowest identifier wins
  (CAN's bitwise arbitration order: a standard id beats an extended one with the same base id, a
  data frame beats a remote frame); frames that tie are sent first-come first-served. A frame
  sent at time t also competes with frames sent later at the *same* t (a transmission starting at
  t is only decided once the clock has moved past t), as on a real bus where nodes that start
  together arbitrate.
* **delivery**: receivers see a frame only once ``clock()`` has passed its end of transmission;
  ``msg.timestamp`` is that end time. The sender does not receive its own frames unless
  ``receive_own_messages=True``. ``can_filters`` work (applied on delivery, like hardware filters:
  a frame a bus does not accept is never queued for it). Who receives a frame of a given id from
  a given sender is worked out once and cached (a "route"), so filters cost nothing per frame.
* **frames as tuples inside**: on the wire and in the receive queues a frame is one immutable
  tuple, shared by every receiver, ``(timestamp, arbitration_id, data bytes, is_extended_id,
  is_remote_frame, dlc, is_rx)`` (:data:`FRAME_FIELDS`). A :class:`can.Message` is built only
  where python-can's API hands one out: ``recv()`` builds a fresh one for its caller (so a
  receiver may keep or change it), :func:`message` builds one from a tuple. Code that lives next
  to the bus in the same process reads the tuples themselves: ``recv_frames(limit)`` drains the
  queue in one call, ``send_data(id, data)`` queues a standard data frame without a Message
  (the firmware nodes and the bench use both; any other python-can bus gets Messages).
* **monitoring**: ``bus.set_monitor(fn)`` turns a bus into a passive listener of the wire:
  ``fn(frame)`` is called with the frame tuple of every frame as it completes (a log's
  ``list.append`` will do; :func:`message` turns one into a Message); the exact bits of those
  frames are in the channel's statistics.
* ``recv()`` is overridden and never blocks: simulated time does not pass while waiting, so with
  nothing delivered yet it returns ``None`` whatever the timeout.
* **statistics**: every channel counts frames, bits and busy time exactly, per id
  (:class:`ChannelStats`), for the bench's bus-load report.

Channels live until their last bus shuts down (then a new bus with that name starts afresh) or
until :func:`close_channel` / :func:`reset_channel` / :func:`close_all`.
"""

from __future__ import annotations

import heapq
import logging
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from can import BusABC, BusState, CanOperationError, Message
from can.typechecking import AutoDetectedConfig

from holocart.bus.bits import frame_bits

LOG = logging.getLogger(__name__)

DEFAULT_BITRATE = 1_000_000
DEFAULT_TX_QUEUE = 1024


class ManualClock:
    """A clock you move by hand: ``c = ManualClock(); c.advance(0.001); c() -> 0.001``."""

    __slots__ = ("t",)

    def __init__(self, t: float = 0.0):
        self.t = float(t)

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> float:
        if dt < 0:
            raise ValueError(f"cannot advance a clock by {dt} s")
        self.t += dt
        return self.t

    def set(self, t: float) -> None:
        self.t = float(t)

    def __repr__(self) -> str:
        return f"ManualClock({self.t!r})"


@dataclass
class ChannelStats:
    """Exact accounting of one lockstep channel (only completed transmissions count)."""

    frames: int = 0
    bits: int = 0
    busy_s: float = 0.0
    per_id: dict[int, int] = field(default_factory=dict)        # arbitration id -> frames
    bits_per_id: dict[int, int] = field(default_factory=dict)   # arbitration id -> bits
    started_s: float | None = None      # clock reading when counting started
    last_end_s: float = 0.0             # end of the last completed frame
    max_queue: int = 0                  # largest number of frames waiting for the wire
    max_latency_s: float = 0.0          # longest send() -> end of transmission
    dropped_tx: int = 0                 # sends refused because a transmit queue was full

    def load_pct(self, now: float | None = None) -> float:
        """Busy time over elapsed time since counting started (to ``now`` or the last frame end)."""
        if self.started_s is None:
            return 0.0
        end = self.last_end_s if now is None else now
        span = end - self.started_s
        return 100.0 * self.busy_s / span if span > 0 else 0.0

    def copy(self) -> "ChannelStats":
        return ChannelStats(self.frames, self.bits, self.busy_s, dict(self.per_id),
                            dict(self.bits_per_id), self.started_s, self.last_end_s,
                            self.max_queue, self.max_latency_s, self.dropped_tx)


def arbitration_key(arbitration_id: int, is_extended_id: bool, is_remote_frame: bool) -> int:
    """Integer that sorts like CAN's bitwise arbitration (lower wins): the arbitration field.

    Standard: ID[10..0] RTR IDE(0). Extended: ID[28..18] SRR(1) IDE(1) ID[17..0] RTR. Both are
    laid out on the extended frame's 32 bit positions, so a standard id beats an extended one
    with the same base id, and a data frame beats a remote frame of the same id.
    """
    rtr = 1 if is_remote_frame else 0
    if is_extended_id:
        return (arbitration_id >> 18) << 21 | 3 << 19 | (arbitration_id & 0x3FFFF) << 1 | rtr
    return arbitration_id << 21 | rtr << 20


_SEQ_BITS = 40  # pending-frame order = arbitration key << 40 | arrival sequence number
_INF = float("inf")
_EXT_KEY = 1 << 29  # route key of a 29-bit id: aid | _EXT_KEY (a standard id is its own key)
_new_message = Message.__new__

#: a delivered frame: one tuple, shared by every receiver (see the module docstring)
FRAME_FIELDS = ("timestamp", "arbitration_id", "data", "is_extended_id", "is_remote_frame", "dlc", "is_rx")
Frame = tuple[float, int, bytes, bool, bool, int, bool]


def message(frame: Frame, channel: Any = None) -> Message:
    """The :class:`can.Message` of a frame tuple (a new one each call), on ``channel``."""
    ts, aid, data, ext, rtr, dlc, is_rx = frame
    msg = _new_message(Message)
    msg.timestamp = ts
    msg.arbitration_id = aid
    msg.is_extended_id = ext
    msg.is_remote_frame = rtr
    msg.is_error_frame = False
    msg.channel = channel
    msg.dlc = dlc
    msg.data = bytearray(data)
    msg.is_fd = False
    msg.is_rx = is_rx
    msg.bitrate_switch = False
    msg.error_state_indicator = False
    return msg


class LockstepChannel:
    """One simulated CAN wire shared by every LockstepBus opened on the same channel name.

    A channel is driven from one thread (the simulation's); it takes no locks on the hot path.
    """

    def __init__(self, name: str, bitrate: int = DEFAULT_BITRATE, clock: Callable[[], float] | None = None):
        self.name = name
        self.bitrate = int(bitrate)
        self.bit_time = 1.0 / self.bitrate
        self.clock: Callable[[], float] = clock if clock is not None else ManualClock()
        self.default_clock = clock is None  # a ManualClock the channel made itself
        self.buses: list[LockstepBus] = []
        self.stats = ChannelStats()
        self._monitors: tuple[Callable[[Frame], object], ...] = ()
        self._reset_wire()

    def _reset_wire(self) -> None:
        # a pending frame is a tuple (order, submit_time, bus, bits, id, extended, remote, dlc,
        # data bytes); order is unique, so heap comparisons never look past it
        self._arrivals: deque[tuple] = deque()   # in send order (non-decreasing submit time)
        self._ready: list[tuple] = []            # heap by order: arrived before the wire went idle
        self._current: tuple | None = None
        self._cur_start = 0.0
        self._cur_end = 0.0
        self._idle_at = float("-inf")            # wire idle since
        self._seq = 0
        self.now = float("-inf")                 # latest clock value processed
        self.next_event = float("inf")           # advance() has nothing to do before this

    # -- public --------------------------------------------------------------------------------
    def reset(self) -> None:
        """Drop every frame in flight or waiting, clear received queues and statistics."""
        self._reset_wire()
        self.stats = ChannelStats()
        for b in self.buses:
            b._rx.clear()
            b._tx_pending = 0

    @property
    def pending(self) -> int:
        """Frames waiting for the wire or being transmitted."""
        return len(self._arrivals) + len(self._ready) + (self._current is not None)

    @property
    def busy_until(self) -> float:
        """End of the transmission in progress (or the time the wire went idle)."""
        return self._cur_end if self._current is not None else self._idle_at

    def frame_time(self, msg: Message) -> float:
        """Wire time of a frame on this channel, in seconds."""
        return frame_bits(msg.arbitration_id, msg.data, msg.is_extended_id, msg.is_remote_frame,
                          msg.dlc) * self.bit_time

    # -- delivery routes -----------------------------------------------------------------------
    def _routes_changed(self) -> None:
        """Forget every cached route: a bus joined or left, or its filters / monitor changed."""
        for b in self.buses:
            b._routes.clear()
        self._monitors = tuple(b._monitor for b in self.buses if b._monitor is not None)

    def _route(self, sender: "LockstepBus", key: int, aid: int, ext: bool) -> tuple:
        """The receivers of a frame (aid, ext) sent by `sender`, as queue appends; cached on the
        sender. Monitoring buses are not in it (they get every frame through their monitor)."""
        out: list[Callable[[Frame], object]] = []
        for b in self.buses:
            if b._monitor is not None:
                continue
            if b is sender:
                if b.receive_own_messages and b._accepts(aid, ext):
                    out.append(b._append_own)
            elif b._accepts(aid, ext):
                out.append(b._rx.append)
        route: tuple[Callable[[Frame], object], ...] = tuple(out)
        sender._routes[key] = route
        return route

    # -- the wire ------------------------------------------------------------------------------
    def advance(self, now: float) -> None:
        """Run the wire up to simulated time ``now``: finish, deliver and start transmissions."""
        if now < self.now:
            raise ValueError(f"lockstep channel {self.name!r}: clock went backwards "
                             f"({now!r} < {self.now!r}); reset the channel for a new run")
        self.now = now
        if now < self.next_event:
            return
        arrivals, ready = self._arrivals, self._ready
        push, pop = heapq.heappush, heapq.heappop
        while True:
            if self._current is not None:
                if self._cur_end > now:
                    self.next_event = self._cur_end
                    return
                self._finish()
            # the wire is idle since _idle_at: arbitrate among frames that arrived by then
            if ready:
                start = self._idle_at
            elif arrivals:
                start = arrivals[0][1]
                if start < self._idle_at:
                    start = self._idle_at
            else:
                self.next_event = _INF
                return
            if start >= now:  # frames may still be sent at `start` and join arbitration
                self.next_event = start
                return
            while arrivals and arrivals[0][1] <= start:
                push(ready, arrivals.popleft())
            nxt = pop(ready)
            self._current = nxt
            self._cur_start = start
            self._cur_end = start + nxt[3] * self.bit_time
            waiting = len(ready) + len(arrivals) + 1
            if waiting > self.stats.max_queue:
                self.stats.max_queue = waiting

    def _finish(self) -> None:
        assert self._current is not None
        _, submit, sender, bits, aid, ext, rtr, dlc, data = self._current
        end = self._cur_end
        self._current = None
        self._idle_at = end
        sender._tx_pending -= 1
        st = self.stats
        st.frames += 1
        st.bits += bits
        st.busy_s += end - self._cur_start
        st.last_end_s = end
        per_id = st.per_id
        per_id[aid] = per_id.get(aid, 0) + 1
        st.bits_per_id[aid] = st.bits_per_id.get(aid, 0) + bits
        if end - submit > st.max_latency_s:
            st.max_latency_s = end - submit
        # one immutable tuple per frame, shared by every receiver
        rx = (end, aid, data, ext, rtr, dlc, True)
        # filters were applied when the route was made; unknown (sender, id) pairs are routed once
        key = aid | _EXT_KEY if ext else aid
        route = sender._routes.get(key)
        if route is None:
            route = self._route(sender, key, aid, ext)
        for deliver in route:
            deliver(rx)
        for monitor in self._monitors:
            monitor(rx)

    def __repr__(self) -> str:
        return (f"<LockstepChannel {self.name!r} {self.bitrate} bit/s, {len(self.buses)} buses, "
                f"{self.pending} pending>")


_channels: dict[str, LockstepChannel] = {}
_channels_lock = threading.Lock()


def get_channel(name: str) -> LockstepChannel | None:
    """The live channel of that name, if any bus has it open."""
    return _channels.get(name)


def channels() -> dict[str, LockstepChannel]:
    """The live channels by name (a copy)."""
    return dict(_channels)


def reset_channel(name: str) -> None:
    """Drop frames, queues and statistics of a channel (buses stay open); no-op if unknown."""
    ch = _channels.get(name)
    if ch is not None:
        ch.reset()


def close_channel(name: str) -> None:
    """Shut down every bus on the channel and forget it."""
    ch = _channels.get(name)
    if ch is None:
        return
    for b in list(ch.buses):
        b.shutdown()
    with _channels_lock:
        if _channels.get(name) is ch:
            del _channels[name]


def close_all() -> None:
    """Close every lockstep channel of the process (e.g. between tests)."""
    for name in list(_channels):
        close_channel(name)


class LockstepBus(BusABC):
    """python-can bus on a simulated wire; see the module docstring.

    :param channel: channel name; buses with the same name share a wire.
    :param clock: zero-argument callable returning the simulated time in seconds. All buses of a
        channel must use the same clock (equal callables); the first one given sets it.
    :param bitrate: bit/s of the wire (all buses of a channel must agree), default 1 Mbit/s.
    :param receive_own_messages: also deliver this bus's frames to itself (``is_rx=False``).
    :param tx_queue_len: frames this bus may have waiting for the wire before ``send`` raises
        :class:`can.CanOperationError` (a full transmit queue, like ENOBUFS on SocketCAN).
    """

    def __init__(self, channel: Any = "sim", can_filters=None, clock: Callable[[], float] | None = None,
                 bitrate: int | None = None, receive_own_messages: bool = False,
                 tx_queue_len: int = DEFAULT_TX_QUEUE, **kwargs: Any):
        name = str(channel if channel is not None else "sim")
        with _channels_lock:
            ch = _channels.get(name)
            if ch is None:
                ch = _channels[name] = LockstepChannel(name, int(bitrate or DEFAULT_BITRATE), clock)
            else:
                if bitrate is not None and int(bitrate) != ch.bitrate:
                    raise ValueError(f"lockstep channel {name!r} runs at {ch.bitrate} bit/s, "
                                     f"not {int(bitrate)}")
                if clock is not None and clock != ch.clock:
                    if ch.default_clock and ch.stats.frames == 0 and ch.pending == 0:
                        ch.clock = clock  # nothing happened on the default clock yet
                        ch.default_clock = False
                    else:
                        raise ValueError(f"lockstep channel {name!r} is driven by another clock")
        self._ch = ch
        self._clock = ch.clock
        self.channel_name = name
        self.channel_info = f"lockstep channel {name!r} at {ch.bitrate} bit/s"
        self._own = bool(receive_own_messages)
        self.tx_queue_len = int(tx_queue_len)
        self._tx_pending = 0
        self._rx: deque[Frame] = deque()
        self._matchers: tuple | None = None
        self._routes: dict[int, tuple] = {}   # route key -> receivers' appends (see _route)
        self._monitor: Callable[[Frame], object] | None = None
        super().__init__(channel=name, can_filters=can_filters, **kwargs)
        ch.buses.append(self)
        ch._routes_changed()
        for b in ch.buses:  # every bus follows the channel clock (it may have been replaced above)
            b._clock = ch.clock

    # -- python-can API ------------------------------------------------------------------------
    def send(self, msg: Message, timeout: float | None = None) -> None:
        """Queue a frame for the wire at the current simulated time (never blocks).

        Raises :class:`can.CanOperationError` when this bus's transmit queue is full or the bus
        is shut down, ValueError for frames classic CAN cannot carry.
        """
        ch = self._ch
        now = self._clock()
        if now >= ch.next_event or now < ch.now:
            ch.advance(now)
        else:
            ch.now = now
        if len(msg.data) > 8 or msg.is_fd or msg.is_error_frame or self._is_shutdown or not 0 <= msg.dlc <= 15:
            self._refuse(msg)
        # bytes(): the frame as it is now, the sender may reuse its Message
        self._queue(ch, now, msg.arbitration_id, bytes(msg.data), msg.is_extended_id, msg.is_remote_frame, msg.dlc)

    def send_data(self, arbitration_id: int, data: bytes) -> None:
        """``send()`` of a standard (11-bit) data frame given as its id and payload, without a
        :class:`can.Message` (for code next to the bus; same checks, same errors)."""
        ch = self._ch
        now = self._clock()
        if now >= ch.next_event or now < ch.now:
            ch.advance(now)
        else:
            ch.now = now
        n = len(data)
        if n > 8 or self._is_shutdown:
            self._refuse(message((now, arbitration_id, data, False, False, n, False)))
        self._queue(ch, now, arbitration_id, data if data.__class__ is bytes else bytes(data), False, False, n)

    def _queue(self, ch: LockstepChannel, now: float, aid: int, data: bytes, ext: bool, rtr: bool,
               dlc: int) -> None:
        """Put a checked frame on the wire's arrival queue at `now`."""
        if self._tx_pending >= self.tx_queue_len:
            ch.stats.dropped_tx += 1
            raise CanOperationError(f"lockstep {ch.name}: transmit queue full "
                                    f"({self.tx_queue_len} frames waiting)")
        st = ch.stats
        if st.started_s is None:
            st.started_s = now
        seq = ch._seq = ch._seq + 1
        if ext or rtr:
            order = arbitration_key(aid, ext, rtr) << _SEQ_BITS | seq
        else:
            order = aid << (21 + _SEQ_BITS) | seq
        bits = frame_bits(aid, data, ext, rtr, dlc)
        ch._arrivals.append((order, now, self, bits, aid, ext, rtr, dlc, data))
        self._tx_pending += 1
        if ch._current is None:
            start = ch._idle_at if ch._idle_at > now else now
            if start < ch.next_event:
                ch.next_event = start

    def _refuse(self, msg: Message) -> None:
        if self._is_shutdown:
            raise CanOperationError("lockstep bus is shut down")
        if msg.is_error_frame:
            raise ValueError("error frames are not sent; use bus.faults to inject them")
        raise ValueError("the lockstep bus carries classic CAN frames (at most 8 data bytes)")

    def recv(self, timeout: float | None = None) -> Message | None:
        """The next delivered frame, or None at once (simulated time does not pass while waiting)."""
        ch = self._ch
        now = self._clock()
        if now >= ch.next_event or now < ch.now:
            ch.advance(now)
        else:
            ch.now = now
        rx = self._rx
        if rx:
            return message(rx.popleft(), self.channel_name)
        return None

    def recv_frames(self, limit: int = 256) -> list[Frame]:
        """Up to `limit` delivered frames as tuples (see :data:`FRAME_FIELDS`), oldest first, in
        one call; [] when none has arrived."""
        ch = self._ch
        now = self._clock()
        if now >= ch.next_event or now < ch.now:
            ch.advance(now)
        else:
            ch.now = now
        rx = self._rx
        if not rx:
            return []
        if len(rx) <= limit:
            out = list(rx)
            rx.clear()
            return out
        pop = rx.popleft
        return [pop() for _ in range(limit)]

    def _recv_internal(self, timeout: float | None):
        return self.recv(timeout), True

    def _set_matchers(self, filters) -> None:
        if not filters:
            self._matchers = None
            return
        m = []
        for f in filters:
            can_id, can_mask = f["can_id"], f["can_mask"]
            m.append((can_id & can_mask, can_mask, f.get("extended")))
        self._matchers = tuple(m)

    def _apply_filters(self, filters) -> None:
        """python-can's hook for set_filters: new matchers, so every cached route is stale."""
        self._set_matchers(filters)
        self._ch._routes_changed()

    def _accepts(self, aid: int, ext: bool) -> bool:
        """Whether this bus's filters let a frame with this id through."""
        if self._matchers is None:
            return True
        for want, mask, extended in self._matchers:
            if (aid & mask) == want and (extended is None or extended == ext):
                return True
        return False

    def _accept(self, msg: Message) -> bool:
        return self._accepts(msg.arbitration_id, msg.is_extended_id)

    def _append_own(self, rx: Frame) -> None:
        """Deliver a frame this bus sent back to itself, with is_rx=False."""
        self._rx.append(rx[:6] + (False,))

    @property
    def receive_own_messages(self) -> bool:
        return self._own

    @receive_own_messages.setter
    def receive_own_messages(self, value: bool) -> None:
        self._own = bool(value)
        self._ch._routes_changed()

    def set_monitor(self, fn: Callable[[Frame], object] | None) -> None:
        """Listen to the whole wire: ``fn(frame)`` for every frame as it completes (its shared
        frame tuple, see :data:`FRAME_FIELDS`; :func:`message` makes a Message of it), in wire
        order, frames this bus sent included; their exact lengths add up in ``stats.bits``. A
        monitoring bus queues nothing for ``recv`` (which still runs the wire up to the clock,
        and returns None). ``None`` makes it an ordinary receiver again."""
        self._monitor = fn
        self._ch._routes_changed()

    def flush_tx_buffer(self) -> None:
        """Drop this bus's frames that have not started transmission."""
        ch = self._ch
        keep = deque(p for p in ch._arrivals if p[2] is not self)
        dropped = len(ch._arrivals) - len(keep)
        ch._arrivals = keep
        ready = [p for p in ch._ready if p[2] is not self]
        dropped += len(ch._ready) - len(ready)
        heapq.heapify(ready)
        ch._ready = ready
        self._tx_pending -= dropped

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        ch = self._ch
        if self in ch.buses:
            ch.buses.remove(self)
            self._routes.clear()
            ch._routes_changed()
        with _channels_lock:
            if not ch.buses and _channels.get(ch.name) is ch:
                del _channels[ch.name]

    @property
    def state(self) -> BusState:
        return BusState.ACTIVE

    @state.setter
    def state(self, new_state: BusState) -> None:
        raise NotImplementedError("a lockstep bus is always ACTIVE")

    def _send_periodic_internal(self, msgs, period, duration=None, autostart=True, modifier_callback=None):
        raise NotImplementedError("the lockstep bus runs in simulated time: schedule periodic frames "
                                  "with the simulation's scheduler, not send_periodic's wall-clock thread")

    @staticmethod
    def _detect_available_configs() -> list[AutoDetectedConfig]:
        return [{"interface": "lockstep", "channel": name} for name in _channels] or \
            [{"interface": "lockstep", "channel": "sim"}]

    # -- extras --------------------------------------------------------------------------------
    @property
    def channel_object(self) -> LockstepChannel:
        """The shared wire (stats, pending frames, reset)."""
        return self._ch

    @property
    def stats(self) -> ChannelStats:
        """Exact statistics of this bus's channel (advanced to the current clock)."""
        self._ch.advance(self._clock())
        return self._ch.stats

    @property
    def clock(self) -> Callable[[], float]:
        return self._ch.clock

    @property
    def bitrate(self) -> int:
        return self._ch.bitrate

    def pending_rx(self) -> int:
        """Frames delivered to this bus and not yet received."""
        self._ch.advance(self._clock())
        return len(self._rx)


__all__ = ["ChannelStats", "FRAME_FIELDS", "Frame", "LockstepBus", "LockstepChannel", "ManualClock",
           "arbitration_key", "channels", "close_all", "close_channel", "get_channel", "message", "reset_channel"]
