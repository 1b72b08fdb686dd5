"""Open the python-can bus a robot config (or a ``--bus SPEC`` string) asks for.

A bus spec is ``INTERFACE[:CHANNEL][,KEY=VALUE...]``::

    socketcan:vcan0                  SocketCAN on vcan0
    virtual:holocart                 python-can's in-process virtual bus, channel holocart
    lockstep                         the simulated-time bus (bus.lockstep), channel from the config
    lockstep:sim,bitrate=500000
    pcan:PCAN_USBBUS1,bitrate=500000 any python-can interface, with its keyword arguments

Values are parsed as int, float, true/false/none where they look like one, else kept as text.
The config's ``bus:`` section gives the defaults: interface, channel, bitrate and ``options``
(extra keyword arguments, used only when the spec names the same interface as the config).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import can


class BusError(ValueError):
    """A bus spec is malformed, names an unknown interface, or the bus cannot be opened.

    ``str()`` is a one-line message for the user.
    """


def known_interfaces() -> tuple[str, ...]:
    """Interfaces python-can can open here (built-in ones and entry points such as lockstep)."""
    import can.interfaces

    return tuple(sorted(set(can.interfaces.VALID_INTERFACES) | {"lockstep"}))


def _value(text: str) -> Any:
    low = text.strip().lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    if low in ("none", "null"):
        return None
    for conv in (int, lambda s: int(s, 0), float):
        try:
            return conv(text.strip())
        except ValueError:
            pass
    return text.strip()


def parse_bus_spec(spec: str) -> tuple[str, str | None, dict[str, Any]]:
    """``'pcan:PCAN_USBBUS1,bitrate=500000'`` -> ``('pcan', 'PCAN_USBBUS1', {'bitrate': 500000})``."""
    if not isinstance(spec, str) or not spec.strip():
        raise BusError("empty bus spec (expected INTERFACE[:CHANNEL][,KEY=VALUE...], e.g. socketcan:vcan0)")
    spec = spec.strip()
    head, _, rest = spec.partition(",")
    interface, sep, channel = head.partition(":")
    interface = interface.strip()
    if not interface or not interface.replace("_", "").replace("-", "").isalnum():
        raise BusError(f"bad bus spec {spec!r}: expected INTERFACE[:CHANNEL][,KEY=VALUE...]")
    chan: str | None = channel.strip() if sep else None
    if chan == "":
        chan = None
    kwargs: dict[str, Any] = {}
    for item in rest.split(",") if rest else []:
        if not item.strip():
            continue
        key, eq, val = item.partition("=")
        key = key.strip()
        if not eq or not key.isidentifier():
            raise BusError(f"bad bus spec {spec!r}: {item.strip()!r} is not KEY=VALUE")
        kwargs[key] = _value(val)
    return interface, chan, kwargs


def bus_kwargs(bus_cfg: Any, spec: str | None = None, clock: Callable[[], float] | None = None,
               **extra: Any) -> tuple[str, dict[str, Any]]:
    """(interface, keyword arguments for ``can.Bus``) from the config and an optional spec."""
    interface = getattr(bus_cfg, "interface", None) or "virtual"
    channel = getattr(bus_cfg, "channel", None)
    bitrate = getattr(bus_cfg, "bitrate", None)
    options = dict(getattr(bus_cfg, "options", None) or {})
    if spec:
        s_iface, s_chan, s_kwargs = parse_bus_spec(spec)
        if s_iface != interface:
            options = {}  # the config's options belong to its own interface
        interface = s_iface
        if s_chan is not None:
            channel = s_chan
        options.update(s_kwargs)
    if interface not in known_interfaces():
        raise BusError(f"unknown CAN interface {interface!r} (known: {', '.join(known_interfaces())})")
    kwargs: dict[str, Any] = {}
    if channel is not None:
        kwargs["channel"] = channel
    if bitrate is not None:
        kwargs["bitrate"] = int(bitrate)
    kwargs.update(options)
    if interface == "lockstep" and clock is not None:
        kwargs["clock"] = clock
    kwargs.update(extra)
    return interface, kwargs


def open_bus(bus_cfg: Any, spec: str | None = None, clock: Callable[[], float] | None = None,
             **extra: Any) -> can.BusABC:
    """Open the bus of a ``BusConfig`` (``cfg.bus``), overridden by ``spec`` (``--bus``).

    ``clock`` is used by the lockstep interface only (the simulated time); ``extra`` keyword
    arguments go to ``can.Bus`` last (e.g. ``receive_own_messages=True``). Raises
    :class:`BusError` (a ValueError with a one-line message) for a bad spec, an unknown
    interface, or a bus python-can cannot open.
    """
    interface, kwargs = bus_kwargs(bus_cfg, spec, clock, **extra)
    try:
        return can.Bus(interface=interface, **kwargs)
    except BusError:
        raise
    except (can.CanError, OSError, ValueError, TypeError, ImportError) as exc:
        chan = kwargs.get("channel")
        where = f"{interface} channel {chan!r}" if chan is not None else interface
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise BusError(f"cannot open {where}: {text}") from exc
