"""LoadMeter: bus load of any python-can bus, from the exact bit length of every frame it sees.

``meter = LoadMeter(bus, window_s=0.1)`` is a :class:`can.BusABC` that forwards to ``bus`` and
accounts every frame sent through it and every frame received from it: bits
(:func:`bus.bits.frame_bits`), frames per id, the load over a sliding window and its peak. A node
only sees its own frames and what it receives, so to meter a whole bus wrap a bus that receives
everything (a listen-only node, or a lockstep bus, whose channel also keeps exact totals of its
own: ``LockstepBus.stats``).

Time comes from ``clock`` (default: the lockstep bus's simulated clock if the wrapped bus has
one, else ``time.monotonic``); a frame is accounted at the moment it passes the meter.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

from can import BusABC, Message

from holocart.bus.bits import frame_bits
from holocart.bus.proxy import BusProxy


class LoadMeter(BusProxy):
    """Sliding-window bus load (percent of ``bitrate``) of the frames passing through."""

    def __init__(self, inner: BusABC, window_s: float = 1.0, bitrate: int | None = None,
                 clock: Callable[[], float] | None = None, count_sent: bool = True,
                 count_received: bool = True, own: bool = True):
        super().__init__(inner, own=own)
        if window_s <= 0:
            raise ValueError(f"window_s must be > 0, got {window_s}")
        self.window_s = float(window_s)
        self.bitrate = int(bitrate or getattr(inner, "bitrate", None) or 1_000_000)
        self.clock = self._time_source(clock)
        self.count_sent = count_sent
        self.count_received = count_received
        self.reset()

    def reset(self) -> None:
        """Forget all counts (the window, peak and totals)."""
        self._events: deque[tuple[float, int]] = deque()
        self._window_bits = 0
        self.frames = 0
        self.bits = 0
        self.per_id: dict[int, int] = {}
        self.bits_per_id: dict[int, int] = {}
        self.peak_pct = 0.0
        self.peak_at: float | None = None
        self.started: float | None = None

    # -- accounting ----------------------------------------------------------------------------
    def _account(self, msg: Message) -> None:
        now = self.clock()
        if self.started is None:
            self.started = now
        if msg.is_error_frame:
            n = 0
        else:
            n = frame_bits(msg.arbitration_id, msg.data, msg.is_extended_id, msg.is_remote_frame, msg.dlc)
        self.frames += 1
        self.bits += n
        aid = msg.arbitration_id
        self.per_id[aid] = self.per_id.get(aid, 0) + 1
        self.bits_per_id[aid] = self.bits_per_id.get(aid, 0) + n
        self._events.append((now, n))
        self._window_bits += n
        self._expire(now)
        # the window's content only grows when a frame arrives, so the peak is seen at a frame
        pct = 100.0 * self._window_bits / (self.bitrate * self.window_s)
        if pct > self.peak_pct:
            self.peak_pct = pct
            self.peak_at = now

    def _expire(self, now: float) -> None:
        ev = self._events
        limit = now - self.window_s
        while ev and ev[0][0] <= limit:
            self._window_bits -= ev.popleft()[1]

    # -- readings ------------------------------------------------------------------------------
    def load_pct(self, now: float | None = None) -> float:
        """Load over the last ``window_s`` seconds up to ``now`` (default: the clock)."""
        now = self.clock() if now is None else now
        self._expire(now)
        return 100.0 * self._window_bits / (self.bitrate * self.window_s)

    def mean_pct(self, now: float | None = None) -> float:
        """Average load since the first frame."""
        if self.started is None:
            return 0.0
        now = self.clock() if now is None else now
        span = now - self.started
        return 100.0 * self.bits / (self.bitrate * span) if span > 0 else 0.0

    def snapshot(self) -> dict:
        """Plain-data summary (for reports)."""
        return {"frames": self.frames, "bits": self.bits, "load_pct": self.load_pct(),
                "peak_pct": self.peak_pct, "mean_pct": self.mean_pct(), "window_s": self.window_s,
                "bitrate": self.bitrate, "per_id": dict(self.per_id)}

    # -- bus -----------------------------------------------------------------------------------
    def send(self, msg: Message, timeout: float | None = None) -> None:
        self._inner.send(msg, timeout)
        if self.count_sent:
            self._account(msg)

    def recv(self, timeout: float | None = None) -> Message | None:
        msg = self._inner.recv(timeout)
        if msg is not None and self.count_received:
            self._account(msg)
        return msg
