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

Where the settings come from, first match wins per setting (:func:`resolve_bus`):

1. ``--bus SPEC`` (what the user typed for this command);
2. python-can's own configuration, for the commands that talk to a bus other programs share
   (``python_can=True``: the node and host commands): ``CAN_INTERFACE`` / ``CAN_CHANNEL`` /
   ``CAN_BITRATE`` / ``CAN_CONFIG``, ``~/.canrc`` and the other files ``can.util.load_config``
   reads: the machine's adapter, set up once for every python-can program;
3. the robot config's ``bus:`` section (what the robot file was written for).

The bus is then opened with exactly that (``ignore_config=True``): nothing else is merged in
behind the user's back.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can
import can.interfaces

from holocart.firmware.config import MAX_BITRATE, MIN_BITRATE
from holocart.firmware.errors import BusError


def known_interfaces() -> tuple[str, ...]:
    """Interfaces python-can can open here (built-in ones and entry points such as lockstep)."""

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


#: keyword arguments a spec may not give, and why (a spec's values are text: these need objects,
#: or have their own place in the spec)
_RESERVED = {
    "interface": "give the interface first: INTERFACE[:CHANNEL]",
    "channel": "give the channel after the interface: INTERFACE:CHANNEL",
    "clock": "the lockstep bus takes its clock from the command that runs it",
    "ignore_config": "holocart resolves the bus settings itself",
    "config_context": "holocart resolves the bus settings itself",
}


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
        if key in _RESERVED:
            raise BusError(f"bad bus spec {spec!r}: {key} cannot be set as KEY=VALUE: {_RESERVED[key]}")
        value = _value(val)
        if isinstance(value, float) and not math.isfinite(value):
            raise BusError(f"bad bus spec {spec!r}: {key} must be a finite number, got {val.strip()}")
        kwargs[key] = value
    return interface, chan, kwargs


def _configured_interface() -> Any:
    """The interface python-can's configuration names (can.rc, environment, files), or None."""
    for src in (can.rc, can.util.load_environment_config(), can.util.load_file_config()):
        value = src.get("interface") or src.get("bustype")
        if value:
            return value
    return None


def python_can_config() -> dict[str, Any]:
    """What python-can's own configuration says, through ``can.util.load_config``: ``can.rc``,
    ``CAN_INTERFACE`` / ``CAN_CHANNEL`` / ``CAN_BITRATE`` / ``CAN_CONFIG``, then the files
    (``~/can.conf``, ``/etc/can.conf``, ``~/.can``, ``~/.canrc`` on Linux). ``{}`` when it names
    no interface (its other settings alone do not say which bus to open)."""
    try:
        conf = dict(can.util.load_config())
    except can.CanInterfaceNotImplementedError:
        named = _configured_interface()
        if not named:
            return {}
        raise BusError(f"python-can configuration (CAN_INTERFACE or ~/.canrc) names unknown CAN interface "
                       f"{named!r} (known: {', '.join(known_interfaces())})") from None
    except (ValueError, TypeError) as exc:  # e.g. CAN_CONFIG that is not JSON, a bad port or state
        raise BusError(f"python-can configuration (CAN_* variables or ~/.canrc): {_first_line(exc)}") from None
    if not conf.get("interface"):
        return {}
    return {k: v for k, v in conf.items() if v is not None}


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


@dataclass(frozen=True)
class BusChoice:
    """The bus a command will open: interface, ``can.Bus`` keyword arguments, and where the
    interface came from (``--bus``, ``python-can config`` or ``robot config``)."""

    interface: str
    kwargs: dict[str, Any] = field(default_factory=dict)
    source: str = "robot config"

    @property
    def channel(self) -> Any:
        return self.kwargs.get("channel")

    @property
    def bitrate(self) -> int | None:
        return self.kwargs.get("bitrate")

    def describe(self) -> str:
        """e.g. "socketcan channel 'vcan0'"."""
        return f"{self.interface} channel {self.channel!r}" if self.channel is not None else self.interface

    @property
    def in_process(self) -> bool:
        """True for the buses that only reach buses of this same process (virtual, lockstep)."""
        return self.interface in ("virtual", "lockstep")


def resolve_bus(bus_cfg: Any, spec: str | None = None, *, python_can: bool = False,
                clock: Callable[[], float] | None = None, **extra: Any) -> BusChoice:
    """The bus settings: ``spec`` (``--bus``) over python-can's configuration (only with
    ``python_can=True``) over the config's ``bus:`` section. A layer that names another interface
    than the one below it drops that layer's ``options`` (they belong to its interface).
    Raises BusError (one line) for a bad spec, an unknown interface or a bad bitrate."""
    interface = getattr(bus_cfg, "interface", None) or "virtual"
    channel = getattr(bus_cfg, "channel", None)
    bitrate = getattr(bus_cfg, "bitrate", None)
    options = dict(getattr(bus_cfg, "options", None) or {})
    source = "robot config"
    layer: tuple[str, str | None, dict[str, Any]] | None = None
    if spec is not None:        # (an empty --bus is a mistake, not "no --bus")
        layer = parse_bus_spec(spec)
        source = "--bus"
    elif python_can:
        conf = python_can_config()
        if conf:
            conf = dict(conf)
            layer = (str(conf.pop("interface")), conf.pop("channel", None), conf)
            source = "python-can config"
    if layer is not None:
        l_iface, l_chan, l_kwargs = layer
        if l_iface != interface:
            options = {}  # the config's options belong to its own interface
        interface = l_iface
        if l_chan is not None:
            channel = l_chan
        options.update(l_kwargs)
    if interface not in known_interfaces():
        hint = f"; {_INSTALL[interface]}" if interface in _INSTALL else ""
        raise BusError(f"unknown CAN interface {interface!r} (known: {', '.join(known_interfaces())}){hint}")
    kwargs: dict[str, Any] = {}
    if channel is not None:
        kwargs["channel"] = channel
    if bitrate is not None:
        kwargs["bitrate"] = bitrate
    kwargs.update(options)
    if "bitrate" in kwargs and kwargs["bitrate"] is not None:
        b = kwargs["bitrate"]
        if isinstance(b, bool) or not isinstance(b, int) or not MIN_BITRATE <= b <= MAX_BITRATE:
            raise BusError(f"bitrate must be an integer {MIN_BITRATE}..{MAX_BITRATE} bit/s ({source}), got {b!r}")
    _check_network(interface, kwargs, source)
    if interface == "lockstep" and clock is not None:
        kwargs["clock"] = clock
    kwargs.update(extra)
    return BusChoice(interface, kwargs, source)


#: interfaces that are a package away, and the package
_INSTALL = {"remote": "the remote interface is PyPI's python-can-remote: pip install python-can-remote"}


def _check_network(interface: str, kwargs: dict[str, Any], source: str) -> None:
    """The network interfaces that put nodes on other hosts on one bus need their address: said in
    one line here instead of as the interface's own TypeError when it is opened.

    - ``remote`` (python-can-remote): the server's websocket URL as the channel,
      ``remote:ws://HOST:PORT/`` (``wss://`` with TLS);
    - ``socketcand``: the daemon's host and port and the CAN channel on that host,
      ``socketcand:can0,host=HOST,port=29536``.
    """
    if interface == "remote":
        from urllib.parse import urlsplit

        url = kwargs.get("channel")
        example = "e.g. --bus remote:ws://192.0.2.10:54701/"
        if not isinstance(url, str) or not url:
            raise BusError(f"the remote interface needs the server's websocket URL as its channel ({source}), {example}")
        parts = urlsplit(url)
        try:
            port = parts.port
        except ValueError:
            port = None
        if parts.scheme not in ("ws", "wss") or not parts.hostname or port is None:
            raise BusError(f"remote channel {url!r} ({source}): expected ws://HOST:PORT/ or wss://HOST:PORT/, {example}")
    elif interface == "socketcand":
        example = "e.g. --bus socketcand:can0,host=192.0.2.10,port=29536"
        missing = [k for k in ("channel", "host", "port") if kwargs.get(k) in (None, "")]
        if missing:
            raise BusError(f"the socketcand interface needs {', '.join(missing)} ({source}): the daemon's host and "
                           f"port and the CAN channel there, {example}")
        port = kwargs["port"]
        if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
            raise BusError(f"socketcand port must be an integer 1..65535 ({source}), got {port!r}")


def bus_kwargs(bus_cfg: Any, spec: str | None = None, clock: Callable[[], float] | None = None,
               **extra: Any) -> tuple[str, dict[str, Any]]:
    """(interface, keyword arguments for ``can.Bus``) from the config and an optional spec."""
    choice = resolve_bus(bus_cfg, spec, clock=clock, **extra)
    return choice.interface, choice.kwargs


def open_choice(choice: BusChoice) -> can.BusABC:
    """Open a resolved bus with exactly its settings; any failure is one-line BusError."""
    try:
        return can.Bus(interface=choice.interface, ignore_config=True, **choice.kwargs)
    except BusError:
        raise
    except Exception as exc:  # an interface may raise anything for a bad argument: never a traceback
        raise BusError(f"cannot open {choice.describe()}: {_first_line(exc)}") from exc


def open_bus(bus_cfg: Any, spec: str | None = None, clock: Callable[[], float] | None = None,
             *, python_can: bool = False, **extra: Any) -> can.BusABC:
    """Open the bus of a ``BusConfig`` (``cfg.bus``), overridden by ``spec`` (``--bus``) and,
    with ``python_can=True``, by python-can's own configuration (see :func:`resolve_bus`).

    ``clock`` is used by the lockstep interface only (the simulated time); ``extra`` keyword
    arguments go to ``can.Bus`` last (e.g. ``receive_own_messages=True``). Raises
    :class:`BusError` (a ValueError with a one-line message) for a bad spec, an unknown
    interface, or a bus python-can cannot open.
    """
    return open_choice(resolve_bus(bus_cfg, spec, python_can=python_can, clock=clock, **extra))
