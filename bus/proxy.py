"""BusProxy: a python-can bus that wraps another one (base of LoadMeter and FaultInjector).

A proxy is itself a :class:`can.BusABC`, so wrappers stack (``LoadMeter(FaultInjector(bus))``)
and anything that takes a bus takes a proxy. Attributes the proxy does not define are looked up
on the wrapped bus (``proxy.stats`` of a lockstep bus works). Shutting a proxy down shuts the
wrapped bus down too, unless it was created with ``own=False``.
"""

from __future__ import annotations

import time
from typing import Any, Callable

import can
from can import BusABC, BusState, Message


class BusProxy(BusABC):
    """Forwards everything to ``inner``; subclasses override ``send`` / ``recv``."""

    def __init__(self, inner: BusABC, own: bool = True):
        self._inner = inner
        self._own = own
        self._forward_filters = False  # BusABC.__init__ calls set_filters(None): keep inner's
        self.channel_info = f"{type(self).__name__}({getattr(inner, 'channel_info', inner)})"
        super().__init__(channel=str(getattr(inner, "channel_info", "")), can_filters=None)
        self._forward_filters = True

    @property
    def inner(self) -> BusABC:
        return self._inner

    def _time_source(self, clock: Callable[[], float] | None) -> Callable[[], float]:
        """`clock` if given, else the wrapped bus's own clock (a lockstep bus), else monotonic."""
        if clock is None:
            clock = getattr(self._inner, "clock", None)
        return clock if callable(clock) else time.monotonic

    def __getattr__(self, name: str) -> Any:
        # only called for attributes the proxy lacks; never recurse on our own slots
        if name.startswith("__") or name in ("_inner", "_own", "_forward_filters"):
            raise AttributeError(name)
        return getattr(self._inner, name)

    # -- forwarded API -------------------------------------------------------------------------
    def send(self, msg: Message, timeout: float | None = None) -> None:
        self._inner.send(msg, timeout)

    def recv(self, timeout: float | None = None) -> Message | None:
        return self._inner.recv(timeout)

    def _recv_internal(self, timeout: float | None):
        return self.recv(timeout), True

    def set_filters(self, filters=None) -> None:
        self._filters = filters or None
        if self._forward_filters:
            self._inner.set_filters(filters)

    @property
    def filters(self):
        return self._inner.filters

    @filters.setter
    def filters(self, filters) -> None:
        self.set_filters(filters)

    @property
    def state(self) -> BusState:
        return self._inner.state

    @state.setter
    def state(self, value: BusState) -> None:
        self._inner.state = value

    @property
    def protocol(self) -> can.CanProtocol:
        return self._inner.protocol

    def flush_tx_buffer(self) -> None:
        self._inner.flush_tx_buffer()

    def fileno(self) -> int:
        return self._inner.fileno()

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        if self._own:
            self._inner.shutdown()
