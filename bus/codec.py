"""Fast frame codecs compiled from a DBC (bus/holocart.dbc, ODrive's CAN Simple DBCs) at load time.

cantools is the reference (and is used to load the DBC), but its encode/decode cost ~14/3.5 µs
per frame, too slow for a 1 kHz control loop simulated many times faster than real time. Here every
message gets an encoder and a decoder generated as straight-line Python from the cantools signal
objects (start bit, length, signedness, byte order, scale, offset, range, value tables): one
integer shift/mask per signal and one ``int.to_bytes`` / ``int.from_bytes`` per frame. Nothing in
this module knows a bit offset, scale or id of its own; ``tests/test_bus_codec.py`` proves the
results byte-for-byte identical to cantools (encode) and value-for-value identical (decode, with
``decode_choices=False, scaling=True``) for every message in the DBC.

Rules the codecs apply (all read from the DBC):

* scaling is cantools': raw = round((value - offset) / scale) on encode (Python's round, half to
  even), value = raw * scale + offset on decode; signals whose cantools conversion is integral
  (scale 1 and offset 0, or integer scale and offset) decode to ``int``, others to ``float``.
  Enumerated signals decode to their raw ``int`` (like ``decode_choices=False``).
* out-of-range values (outside the signal's DBC ``[min|max]``, or NaN) saturate to the range and
  are reported by the ``*_checked`` encoders, which return the flag with the frame; values never
  wrap ...
* ... except signals with the DBC signal attribute ``HcWrap = 1`` (DriverFeedback ``position``,
  a 24-bit counter): those are encoded modulo 2^length and never count as saturated.
* unused bits are 0 (cantools ``padding=False``).
* IEEE float signals (DBC ``SIG_VALTYPE_ ... : 1`` float32, ``: 2`` float64, as ODrive's) are
  packed with :mod:`struct` inside the generated code: raw = (value - offset) / scale rounded to
  the float's precision (IEEE round to nearest, as cantools/bitstruct), value = raw * scale +
  offset. They saturate like the others: at the DBC range if it gives one, else at the
  format's largest finite value; NaN goes to 0 (flagged), so no NaN or infinity is ever sent.
  Received NaN or infinities decode as such (the receiver checks them).
* messages without signals (DLC 0, e.g. ODrive's ``Estop``) encode to ``b''``.
* multiplexed signals are not supported: :class:`Protocol` refuses a DBC that has them unless
  told to leave those messages out (ODrive's ``RxSdo``/``TxSdo``, which no profile needs).

Received frames are classified by :meth:`Protocol.decode_message`, which raises
:class:`FrameError` with a ``.reason`` in :data:`FRAME_ERROR_REASONS` for frames a node must count
and drop (never let through as an exception that stops the node).
"""

from __future__ import annotations

import copy
import functools
import math
import re
import struct
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import can
from cantools.database.conversion import IdentityConversion, LinearIntegerConversion

from holocart.bus.dbc import database
from holocart.firmware.errors import ProtocolError

#: every value FrameError.reason can take
FRAME_ERROR_REASONS = ("unknown_id", "bad_dlc", "remote", "error_frame", "extended", "fd")

_new_message = can.Message.__new__

_NODE_SUFFIX = re.compile(r"^(?P<kind>[A-Za-z]+)_(?P<n>\d+)$")


class FrameError(ValueError):
    """A received frame that is not a valid holocart frame; ``.reason`` says why.

    ``reason`` is one of :data:`FRAME_ERROR_REASONS`: ``unknown_id`` (no such id in the DBC),
    ``bad_dlc`` (DLC / data length differs from the DBC), ``remote`` (RTR frame),
    ``error_frame`` (an error frame reported by the interface), ``extended`` (29-bit id; the
    protocol is 11-bit only). ``arbitration_id`` is the frame's id.
    """

    __slots__ = ("reason", "arbitration_id")

    def __init__(self, reason: str, arbitration_id: int = -1, detail: str = ""):
        self.reason = reason
        self.arbitration_id = arbitration_id
        text = f"{reason}: id 0x{arbitration_id:X}" if arbitration_id >= 0 else reason
        super().__init__(f"{text} ({detail})" if detail else text)


@dataclass(frozen=True)
class SignalSpec:
    """One signal as the codec uses it (everything copied from the cantools signal object)."""

    name: str
    start: int              # DBC start bit (LSB for little endian, MSB for big endian)
    length: int
    byte_order: str         # 'little_endian' | 'big_endian'
    is_signed: bool
    scale: float
    offset: float
    minimum: float          # saturation range: DBC [min|max] within what the bits can hold
    maximum: float
    dbc_minimum: float | None   # the range as written in the DBC (None: not given)
    dbc_maximum: float | None
    unit: str
    wrap: bool              # HcWrap = 1: encoded modulo 2^length, never saturates
    is_int: bool            # decodes to int (cantools identity / integer-linear conversion)
    choices: Mapping[int, str] | None
    comment: str | None
    shift: int              # bit position of the LSB in the little/big-endian frame integer
    raw_min: int
    raw_max: int
    is_float: bool = False  # IEEE float (length 32 or 64); raw is its bit pattern

    @property
    def mask(self) -> int:
        return (1 << self.length) - 1


def _attr(obj: Any, name: str, default: Any = None) -> Any:
    dbc = getattr(obj, "dbc", None)
    if dbc is None or name not in dbc.attributes:
        return default
    return dbc.attributes[name].value


#: the largest finite value of an IEEE float of each length
_FLOAT_MAX = {32: struct.unpack("<f", struct.pack("<I", 0x7F7FFFFF))[0], 64: float.fromhex("0x1.fffffffffffffp+1023")}


def _signal_spec(sig: Any, length_bytes: int, wrap_default: int) -> SignalSpec:
    conv = sig.conversion
    if sig.multiplexer_ids or sig.is_multiplexer:
        raise NotImplementedError(f"signal {sig.name}: multiplexed signals are not supported")
    n = sig.length
    is_float = bool(conv.is_float)
    if is_float and n not in _FLOAT_MAX:
        raise NotImplementedError(f"signal {sig.name}: {n}-bit IEEE floats are not supported (32 or 64)")
    raw_min, raw_max = (-(1 << (n - 1)), (1 << (n - 1)) - 1) if sig.is_signed else (0, (1 << n) - 1)
    scale, offset = conv.scale, conv.offset
    if is_float:  # the scaled range of the float's finite values
        lo_raw_scaled = -_FLOAT_MAX[n] * abs(scale) + offset
        hi_raw_scaled = _FLOAT_MAX[n] * abs(scale) + offset
        if not (math.isfinite(lo_raw_scaled) and math.isfinite(hi_raw_scaled)):
            lo_raw_scaled, hi_raw_scaled = -_FLOAT_MAX[64], _FLOAT_MAX[64]
        raw_min, raw_max = 0, (1 << n) - 1   # the bit pattern
    else:
        lo_raw_scaled = raw_min * scale + offset
        hi_raw_scaled = raw_max * scale + offset
    if scale < 0:
        lo_raw_scaled, hi_raw_scaled = hi_raw_scaled, lo_raw_scaled
    # saturation bounds: the DBC range, narrowed to what the bits can hold
    minimum = lo_raw_scaled if sig.minimum is None else max(sig.minimum, lo_raw_scaled)
    maximum = hi_raw_scaled if sig.maximum is None else min(sig.maximum, hi_raw_scaled)
    if sig.byte_order == "little_endian":
        shift = sig.start
    else:  # MSB at byte start//8, bit start%8; contiguous downwards in the big-endian integer
        shift = (length_bytes - 1 - sig.start // 8) * 8 + sig.start % 8 - (n - 1)
    integral = not is_float and (isinstance(conv, (IdentityConversion, LinearIntegerConversion)) or isinstance(
        getattr(conv, "_conversion", None), (IdentityConversion, LinearIntegerConversion)))
    return SignalSpec(
        name=sig.name, start=sig.start, length=n, byte_order=sig.byte_order,
        is_signed=sig.is_signed, scale=scale, offset=offset, minimum=minimum, maximum=maximum,
        dbc_minimum=sig.minimum, dbc_maximum=sig.maximum,
        unit=sig.unit or "", wrap=bool(_attr(sig, "HcWrap", wrap_default)), is_int=integral,
        choices={int(k): str(v) for k, v in conv.choices.items()} if conv.choices else None,
        comment=sig.comment, shift=shift, raw_min=raw_min, raw_max=raw_max, is_float=is_float)


def _clip(v: float, lo: float, hi: float) -> float:
    """Saturate v to [lo, hi]; NaN goes to 0 (or the nearest bound when 0 is out of range)."""
    if v > hi:
        return hi
    if v < lo:
        return lo
    return min(max(0, lo), hi)  # NaN: every comparison above was False


def _lin_int(v: float, scale: int, offset: int) -> int:
    """cantools' LinearIntegerConversion.numeric_scaled_to_raw, verbatim semantics."""
    raw = v - offset
    q, r = divmod(raw, scale)
    return round(q if r == 0 else raw / scale)


def _compile(msg: Any, specs: Sequence[SignalSpec]) -> tuple[Any, Any, str]:
    """Generate (encode_seq, decode_seq, source) for one message.

    ``encode_seq`` checks every range in one condition and packs straight away; only when a value
    is out of range (or NaN) does it fall back to ``_encode_sat``, which clips signal by signal
    and raises the saturation flag.
    """
    L = msg.length
    names = [f"v{i}" for i in range(len(specs))]
    ns: dict[str, Any] = {"_clip": _clip, "_lin_int": _lin_int,
                          # IEEE floats: value -> bit pattern -> value, one struct call each way
                          "_f32_bits": lambda v, _p=struct.Struct("<f").pack, _u=struct.Struct("<I").unpack: _u(_p(v))[0],
                          "_bits_f32": lambda r, _p=struct.Struct("<I").pack, _u=struct.Struct("<f").unpack: _u(_p(r))[0],
                          "_f64_bits": lambda v, _p=struct.Struct("<d").pack, _u=struct.Struct("<Q").unpack: _u(_p(v))[0],
                          "_bits_f64": lambda r, _p=struct.Struct("<Q").pack, _u=struct.Struct("<d").unpack: _u(_p(r))[0]}
    unpack = f"    {', '.join(names)}{',' if len(names) == 1 else ''} = values" if specs else ""
    checks: list[str] = []
    le_terms: list[tuple[str, str]] = []
    be_terms: list[tuple[str, str]] = []
    slow = ["def _encode_sat(values, _round=round):", unpack, "    s = False"]
    for i, sp in enumerate(specs):
        v = names[i]
        if sp.is_float:
            num = f"({v} - {sp.offset!r})" if sp.offset != 0 else v
            raw = f"_f{sp.length}_bits({num}{f' / {sp.scale!r}' if sp.scale != 1 else ''})"
        elif sp.is_int and (sp.scale != 1 or sp.offset != 0):
            raw = f"_lin_int({v}, {int(sp.scale)}, {int(sp.offset)})"
        elif sp.scale == 1 and sp.offset == 0:
            raw = f"_round({v})"
        else:
            num = f"({v} - {sp.offset!r})" if sp.offset != 0 else v
            raw = f"_round({num} / {sp.scale!r})"
        if (sp.wrap or sp.is_signed) and not sp.is_float:
            raw = f"({raw} & {sp.mask})"
        if not sp.wrap:
            lo, hi = repr(float(sp.minimum)), repr(float(sp.maximum))
            checks.append(f"{lo} <= {v} <= {hi}")
            slow.append(f"    if not ({lo} <= {v} <= {hi}):")
            slow.append(f"        {v} = _clip({v}, {lo}, {hi}); s = True")
        slow.append(f"    r{i} = {raw}")
        term_fast = f"({raw} << {sp.shift})" if sp.shift else raw
        term_slow = f"(r{i} << {sp.shift})" if sp.shift else f"r{i}"
        (le_terms if sp.byte_order == "little_endian" else be_terms).append((term_fast, term_slow))

    def packed(k: int) -> str:
        le = " | ".join(t[k] for t in le_terms) or "0"
        if not be_terms:
            return f"({le}).to_bytes({L}, 'little')"
        be = " | ".join(t[k] for t in be_terms)
        return f"(({le}) | int.from_bytes(({be}).to_bytes({L}, 'big'), 'little')).to_bytes({L}, 'little')"

    slow += [f"    return {packed(1)}, s"]
    fast = ["def encode_seq_checked(values, _round=round, _encode_sat=_encode_sat):", unpack]
    if checks:
        fast.append(f"    if {' and '.join(checks)}:")
        fast.append(f"        return {packed(0)}, False")
        fast.append("    return _encode_sat(values)")
    else:
        fast.append(f"    return {packed(0)}, False")

    dec = ["def decode_seq(data):"]
    if any(sp.byte_order == "little_endian" for sp in specs):
        dec.append("    u = int.from_bytes(data, 'little')")
    if any(sp.byte_order == "big_endian" for sp in specs):
        dec.append("    b = int.from_bytes(data, 'big')")
    outs = []
    for sp in specs:
        src = "u" if sp.byte_order == "little_endian" else "b"
        raw = f"(({src} >> {sp.shift}) & {sp.mask})" if sp.shift else f"({src} & {sp.mask})"
        if sp.is_float:
            raw = f"_bits_f{sp.length}({raw})"
        elif sp.is_signed:
            half = 1 << (sp.length - 1)
            raw = f"(({raw} ^ {half}) - {half})"
        if sp.scale == 1 and sp.offset == 0:
            expr = raw
        elif sp.is_int:
            expr = f"{raw} * {int(sp.scale)} + {int(sp.offset)}"
        else:
            expr = f"{raw} * {sp.scale!r}" + (f" + {sp.offset!r}" if sp.offset != 0 else "")
        outs.append(expr)
    dec.append(f"    return ({', '.join(outs)}{',' if len(outs) == 1 else ''})")
    src = "\n\n".join("\n".join(x for x in part if x) for part in (slow, fast, dec)) + "\n"
    exec(compile(src, f"<holocart codec {msg.name}>", "exec"), ns)  # noqa: S102 - generated from the DBC
    return ns["encode_seq_checked"], ns["decode_seq"], src


class MessageCodec:
    """Encoder/decoder of one DBC message.

    Fast path: :meth:`encode_seq` / :meth:`decode_seq` take/return values in :attr:`signal_names`
    order. :meth:`encode_seq_checked` and :meth:`message_seq_checked` also return whether a value
    had to be saturated to its range: the result of an encode is returned, never stored on the
    codec, which is shared (``protocol()`` is cached).
    """

    def __init__(self, msg: Any, wrap_default: int = 0):
        self.name: str = msg.name
        self.frame_id: int = msg.frame_id
        self.is_extended_id: bool = bool(msg.is_extended_frame)
        self.length: int = msg.length
        self.signals: tuple[SignalSpec, ...] = tuple(
            _signal_spec(s, msg.length, wrap_default) for s in msg.signals)
        self.signal_names: tuple[str, ...] = tuple(s.name for s in self.signals)
        self.senders: tuple[str, ...] = tuple(msg.senders)
        self.receivers: tuple[str, ...] = tuple(sorted({r for s in msg.signals for r in s.receivers}))
        self.cycle_time_ms: int | None = msg.cycle_time or None
        self.comment: str | None = msg.comment
        m = _NODE_SUFFIX.match(msg.name)
        #: message kind: the name without a trailing _<n> (e.g. 'DriverFeedback')
        self.kind: str = m["kind"] if m else msg.name
        #: the numeric name suffix (node id, or wheel group for WheelSetpoints), else None
        self.index: int | None = int(m["n"]) if m else None
        #: DBC attributes (HcRate, HcIndex, HcProtocol, GenMsgCycleTime ...) as plain values
        self.attributes: dict[str, Any] = _message_attributes(msg)
        self._defaults = tuple(0 for _ in self.signals)
        self._index = {n: i for i, n in enumerate(self.signal_names)}
        enc, dec, self.source = _compile(msg, self.signals)
        self.encode_seq_checked = enc   # type: ignore[method-assign]
        self.decode_seq = dec           # type: ignore[method-assign]

    # -- encode ----------------------------------------------------------------------------------
    def encode_seq_checked(self, values: Sequence[float]) -> tuple[bytes, bool]:  # replaced in __init__
        """Encode values given in ``signal_names`` order: (bytes, whether any value saturated)."""
        raise NotImplementedError

    def encode_seq(self, values: Sequence[float]) -> bytes:
        """Encode values given in ``signal_names`` order (out-of-range values saturate)."""
        return self.encode_seq_checked(values)[0]

    def encode(self, values: Mapping[str, Any]) -> bytes:
        """Encode a ``{signal: value}`` mapping; missing signals are 0, enum names are accepted."""
        seq = list(self._defaults)
        idx = self._index
        for k, v in values.items():
            try:
                i = idx[k]
            except KeyError:
                raise KeyError(f"{self.name} has no signal {k!r} (signals: {', '.join(self.signal_names)})") from None
            if isinstance(v, str):
                v = self.choice_value(k, v)
            seq[i] = v
        return self.encode_seq(seq)

    def message_seq(self, values: Sequence[float], timestamp: float = 0.0) -> can.Message:
        """A ``can.Message`` ready for ``bus.send()`` (values in ``signal_names`` order)."""
        return self.message_seq_checked(values, timestamp)[0]

    def message_seq_checked(self, values: Sequence[float], timestamp: float = 0.0) -> tuple[can.Message, bool]:
        """(the ``can.Message`` ready for ``bus.send()``, whether any value saturated).

        Every node transmit comes through here, so the message is filled slot by slot rather
        than through ``can.Message.__init__`` (keyword parsing, type checks): the result is the
        same message ``can.Message(arbitration_id=..., is_extended_id=..., data=..., timestamp=...)``
        builds (``tests/test_bus_codec.py`` checks that).
        """
        payload, saturated = self.encode_seq_checked(values)
        msg = _new_message(can.Message)
        msg.timestamp = timestamp
        msg.arbitration_id = self.frame_id
        msg.is_extended_id = self.is_extended_id
        msg.is_remote_frame = False
        msg.is_error_frame = False
        msg.channel = None
        data = msg.data = bytearray(payload)
        msg.dlc = len(data)
        msg.is_fd = False
        msg.is_rx = True
        msg.bitrate_switch = False
        msg.error_state_indicator = False
        return msg, saturated

    def message(self, values: Mapping[str, Any], timestamp: float = 0.0) -> can.Message:
        """A ``can.Message`` from a ``{signal: value}`` mapping."""
        return can.Message(arbitration_id=self.frame_id, is_extended_id=self.is_extended_id,
                           data=self.encode(values), timestamp=timestamp)

    # -- decode ----------------------------------------------------------------------------------
    def decode_seq(self, data: bytes | bytearray) -> tuple:  # replaced per instance in __init__
        """Decode ``length`` bytes into values in ``signal_names`` order (fast path, no checks)."""
        raise NotImplementedError

    def decode(self, data: bytes | bytearray) -> dict[str, Any]:
        """Decode into a ``{signal: value}`` dict (enums as raw ints)."""
        return dict(zip(self.signal_names, self.decode_seq(data)))

    # -- metadata --------------------------------------------------------------------------------
    def signal(self, name: str) -> SignalSpec:
        return self.signals[self._index[name]]

    def choice_value(self, signal: str, choice: str) -> int:
        ch = self.signal(signal).choices or {}
        for k, v in ch.items():
            if v == choice:
                return k
        raise KeyError(f"{self.name}.{signal} has no value {choice!r} (choices: {', '.join(ch.values()) or 'none'})")

    def out_of_range(self, values: Sequence[float]) -> tuple[str, ...]:
        """Names of the signals that :meth:`encode_seq` would saturate for these values (slow)."""
        out = []
        for sp, v in zip(self.signals, values):
            if not sp.wrap and not (sp.minimum <= v <= sp.maximum):
                out.append(sp.name)
        return tuple(out)

    def moved(self, frame_id: int, name: str | None = None, senders: tuple[str, ...] | None = None,
              receivers: tuple[str, ...] | None = None) -> MessageCodec:
        """The same layout at another id (and name): a relocated frame, or one per-node instance of
        a template (ODrive's frames are node << 5 | cmd). Shares the compiled encoder/decoder."""
        c = copy.copy(self)
        c.frame_id = int(frame_id)
        c.attributes = dict(self.attributes)
        if name is not None:
            c.name = name
            m = _NODE_SUFFIX.match(name)
            c.kind = m["kind"] if m else name
            c.index = int(m["n"]) if m else None
        if senders is not None:
            c.senders = tuple(senders)
        if receivers is not None:
            c.receivers = tuple(receivers)
        return c

    def __repr__(self) -> str:
        return f"<MessageCodec {self.name} 0x{self.frame_id:03X} [{self.length}] {', '.join(self.signal_names)}>"


def _message_attributes(msg: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    dbc = getattr(msg, "dbc", None)
    if dbc is None:
        return out
    for name, a in dbc.attributes.items():
        d = a.definition
        val = a.value
        if d.type_name == "ENUM" and isinstance(val, int):
            val = d.choices[val]
        out[name] = val
    return out


def _is_multiplexed(msg: Any) -> bool:
    return any(s.multiplexer_ids or s.is_multiplexer for s in msg.signals)


class Protocol:
    """All message codecs of one DBC, by name and by frame id, plus frame classification."""

    def __init__(self, db: Any, skip_multiplexed: bool = False):
        """skip_multiplexed: leave out messages with multiplexed signals (not supported) instead of
        refusing the DBC."""
        self.db = db
        defs = db.dbc.attribute_definitions if db and db.dbc else {}
        self._msg_defaults: dict[str, Any] = {}
        wrap_default = 0
        for name, d in defs.items():
            default = d.default_value
            if d.kind == "SG_" and name == "HcWrap":
                wrap_default = int(default or 0)
            elif d.kind == "BO_":
                self._msg_defaults[name] = default
        messages = [m for m in db.messages if not (skip_multiplexed and _is_multiplexed(m))] if db else []
        codecs = tuple(MessageCodec(m, wrap_default) for m in messages)
        for c in codecs:
            for k, v in self._msg_defaults.items():
                c.attributes.setdefault(k, v)
        self._index(codecs)

    def _index(self, codecs: tuple[MessageCodec, ...]) -> None:
        self.codecs: tuple[MessageCodec, ...] = codecs
        self._by_name = {c.name: c for c in codecs}
        self._by_id = {c.frame_id: c for c in codecs if not c.is_extended_id}
        if len(self._by_name) != len(codecs) or len(self._by_id) != sum(1 for c in codecs if not c.is_extended_id):
            names = [c.name for c in codecs]
            dup = sorted({n for n in names if names.count(n) > 1}
                         | {f"0x{c.frame_id:03X}" for c in codecs if [d.frame_id for d in codecs].count(c.frame_id) > 1})
            raise ProtocolError(f"two frames share a name or an id: {', '.join(dup)}")
        self.by_id = self._by_id.get  # type: ignore[method-assign,assignment]  # (a bound dict.get: fast)

    @classmethod
    def from_codecs(cls, codecs: Sequence[MessageCodec], db: Any = None) -> Protocol:
        """A protocol made of given codecs (relocated or per-node copies, several DBCs together);
        ProtocolError if two share a name or an id."""
        self = cls.__new__(cls)
        self.db = db
        self._msg_defaults = {}
        self._index(tuple(codecs))
        return self

    def by_id(self, frame_id: int) -> MessageCodec | None:  # replaced per instance
        return self._by_id.get(frame_id)

    def __getitem__(self, name: str) -> MessageCodec:
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyError(f"no message {name!r} in the DBC") from None

    def __contains__(self, name: object) -> bool:
        return name in self._by_name

    def __iter__(self) -> Iterator[MessageCodec]:
        return iter(self.codecs)

    def __len__(self) -> int:
        return len(self.codecs)

    def node(self, kind: str, node_id: int) -> MessageCodec:
        """The per-node message ``<kind>_<node_id>`` (e.g. ``node('DriverFeedback', 3)``)."""
        return self[f"{kind}_{node_id}"]

    def kind(self, kind: str) -> tuple[MessageCodec, ...]:
        """Every message of one kind (``DriverFeedback`` -> DriverFeedback_1..8), by id."""
        return tuple(sorted((c for c in self.codecs if c.kind == kind), key=lambda c: c.frame_id))

    def value(self, message: str, signal: str, choice: str) -> int:
        """Raw value of an enum name from the DBC VAL_ table: ``value('ControllerCommand', 'command', 'ENABLE')``."""
        return self[message].choice_value(signal, choice)

    def choices(self, message: str, signal: str) -> dict[int, str]:
        """The VAL_ table of a signal (``{}`` if it has none)."""
        return dict(self[message].signal(signal).choices or {})

    def names(self, message: str, signal: str) -> dict[str, int]:
        """The VAL_ table of a signal by name: ``{'ENABLE': 1, ...}`` (ProtocolError if it has none)."""
        table = self.choices(message, signal)
        if not table:
            raise ProtocolError(f"{message}.{signal} has no VAL_ table")
        return {v: k for k, v in table.items()}

    def flags(self, message: str, signal: str) -> dict[str, int]:
        """The VAL_ table of a bit-flag signal: ``{'ESTOP': 1, ...}``, every value one bit
        (ProtocolError otherwise: the DBC and the firmware disagree, fail at construction)."""
        table = self.names(message, signal)
        bad = [n for n, v in table.items() if v <= 0 or v & (v - 1)]
        if bad:
            raise ProtocolError(f"{message}.{signal}: VAL_ entries {bad} are not single bits")
        return table

    def classify(self, msg: can.Message) -> str | None:
        """The FrameError reason this frame would raise in :meth:`decode_message`, or None if valid."""
        if msg.is_error_frame:
            return "error_frame"
        if msg.is_extended_id:
            return "extended"
        if msg.is_remote_frame:
            return "remote"
        if msg.is_fd:
            return "fd"
        c = self._by_id.get(msg.arbitration_id)
        if c is None:
            return "unknown_id"
        if len(msg.data) != c.length or msg.dlc != c.length:
            return "bad_dlc"
        return None

    def decode_message(self, msg: can.Message) -> tuple[MessageCodec, tuple]:
        """Classify and decode a received frame: ``(codec, values)`` or raise :class:`FrameError`."""
        if msg.is_error_frame:
            raise FrameError("error_frame", msg.arbitration_id)
        if msg.is_extended_id:
            raise FrameError("extended", msg.arbitration_id)
        if msg.is_remote_frame:
            raise FrameError("remote", msg.arbitration_id)
        if msg.is_fd:
            raise FrameError("fd", msg.arbitration_id)
        c = self._by_id.get(msg.arbitration_id)
        if c is None:
            raise FrameError("unknown_id", msg.arbitration_id)
        data = msg.data
        if len(data) != c.length or msg.dlc != c.length:
            raise FrameError("bad_dlc", msg.arbitration_id, f"{len(data)} bytes, {c.name} has {c.length}")
        return c, c.decode_seq(data)


@functools.lru_cache(maxsize=None)
def protocol(path: str | None = None) -> Protocol:
    """The compiled protocol of ``path`` (default: the shipped bus/holocart.dbc), cached."""
    return Protocol(database(path))


__all__ = ["FRAME_ERROR_REASONS", "FrameError", "MessageCodec", "Protocol", "ProtocolError", "SignalSpec",
           "protocol"]

