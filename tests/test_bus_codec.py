"""The compiled codecs (bus/codec.py) against cantools, for every message of the DBC."""

from __future__ import annotations

import math

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from holocart.bus.codec import FRAME_ERROR_REASONS, FrameError, protocol
from holocart.bus.dbc import database

PROTO = protocol()
DB = database()
NAMES = [c.name for c in PROTO]

# A synthetic DBC exercising what holocart.dbc does not use (yet): big-endian signals crossing
# bytes, offsets, integer-valued scales (cantools' LinearIntegerConversion), negative scales,
# short DLCs, a DBC range wider than the bits can hold (raw clamp) and no range at all.
SYNTH_DBC = '''VERSION ""
NS_ :
BS_:
BU_: A B
BO_ 1 Mixed: 5 A
 SG_ be12 : 7|12@0- (0.5,100) [-924|1123.5] "x" B
 SG_ be4 : 11|4@0+ (1,0) [0|15] "" B
 SG_ le7 : 16|7@1+ (2,-10) [-10|244] "" B
 SG_ be9 : 31|9@0+ (1,0) [0|511] "" B
 SG_ neg : 32|7@1- (-0.25,1) [-14.75|17] "" B
BO_ 2 Short: 2 A
 SG_ wide : 0|10@1+ (0.1,0) [0|200] "" B
 SG_ lone : 10|3@1- (1,0) [-4|3] "" B
BO_ 3 NoRange: 3 A
 SG_ free : 0|20@1- (0.001,0.5) [0|0] "" B
'''


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    path = tmp_path_factory.mktemp("dbc") / "synth.dbc"
    path.write_text(SYNTH_DBC)
    return protocol(str(path)), database(str(path))


def _in_range(sp):
    """Values cantools accepts with strict=True: inside [min|max], as ints or floats."""
    lo, hi = sp.minimum, sp.maximum
    if sp.wrap:
        lo, hi = 0, sp.raw_max
    floats = st.floats(min_value=lo, max_value=hi, allow_nan=False)
    if sp.is_int:
        ints = st.integers(min_value=math.ceil(lo), max_value=math.floor(hi))
        return st.one_of(ints, floats)
    return floats


def _values(codec):
    return st.tuples(*[_in_range(sp) for sp in codec.signals])


def _same(a, b):
    return a == b and type(a) is type(b)


def _check_encode(codec, cdb, values):
    ours, saturated = codec.encode_seq_checked(values)
    ref = cdb.get_message_by_name(codec.name).encode(dict(zip(codec.signal_names, values)),
                                                     strict=True, padding=False)
    assert ours == ref, (codec.name, values, ours.hex(), ref.hex())
    assert not saturated and codec.encode_seq(values) == ours


def _check_decode(codec, cdb, data):
    ours = codec.decode_seq(data)
    ref = cdb.get_message_by_name(codec.name).decode(data, decode_choices=False, scaling=True)
    assert tuple(ref) == codec.signal_names
    for name, a in zip(codec.signal_names, ours):
        assert _same(a, ref[name]), (codec.name, name, a, ref[name], data.hex())


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_encode_matches_cantools_every_message(name, data):
    codec = PROTO[name]
    _check_encode(codec, DB, data.draw(_values(codec)))


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_decode_matches_cantools_every_message(name, data):
    codec = PROTO[name]
    _check_decode(codec, DB, data.draw(st.binary(min_size=codec.length, max_size=codec.length)))


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_roundtrip_within_half_a_step(name, data):
    codec = PROTO[name]
    values = data.draw(_values(codec))
    out = codec.decode_seq(codec.encode_seq(values))
    for sp, v, w in zip(codec.signals, values, out):
        assert abs(w - v) <= abs(sp.scale) / 2 + 1e-9 * max(1.0, abs(v)), (sp.name, v, w)


def test_synthetic_layouts_match_cantools(synth):
    proto, cdb = synth
    src = proto["Mixed"].source
    assert "'big'" in src and "_lin_int" in src

    @settings(max_examples=400, deadline=None)
    @given(data=st.data())
    def run(data):
        for codec in proto:
            _check_encode(codec, cdb, data.draw(_values(codec)))
            _check_decode(codec, cdb, data.draw(st.binary(min_size=codec.length, max_size=codec.length)))

    run()
    # a DBC range wider than the bits hold saturates at what the bits hold (never wraps)
    short = proto["Short"]
    assert short.signal("wide").maximum == pytest.approx(102.3)
    data, saturated = short.encode_seq_checked((150.0, 0))
    assert short.decode_seq(data)[0] == pytest.approx(102.3) and saturated
    # no range in the DBC ([0|0]): the raw range is the range
    free = proto["NoRange"]
    data, saturated = free.encode_seq_checked((1e9,))
    assert free.decode_seq(data)[0] == pytest.approx(0.5 + (2**19 - 1) * 0.001) and saturated


def test_types_int_for_unscaled_float_for_scaled():
    c = PROTO["DriverFeedback_1"]
    pos, speed, current, state, error = c.decode_seq(c.encode_seq((5, 1.0, 2.0, 1, 3)))
    assert type(pos) is int and type(state) is int and type(error) is int
    assert type(speed) is float and type(current) is float
    assert (pos, speed, current, state, error) == (5, 1.0, 2.0, 1, 3)


# --- saturation ----------------------------------------------------------------------------------

def _out_of_range(sp):
    big = st.floats(min_value=sp.maximum, exclude_min=True, allow_infinity=True, allow_nan=False)
    small = st.floats(max_value=sp.minimum, exclude_max=True, allow_infinity=True, allow_nan=False)
    return st.one_of(big, small, st.just(math.nan))


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_out_of_range_saturates_never_wraps(name, data):
    codec = PROTO[name]
    candidates = [i for i, sp in enumerate(codec.signals) if not sp.wrap]
    if not candidates:
        return
    values = list(data.draw(_values(codec)))
    i = data.draw(st.sampled_from(candidates))
    sp = codec.signals[i]
    bad = data.draw(_out_of_range(sp))
    values[i] = bad
    out, saturated = codec.encode_seq_checked(values)
    assert saturated and codec.encode_seq(values) == out
    assert codec.out_of_range(values) == (sp.name,)
    # what saturation means: cantools' bytes for the clipped value
    clipped = list(values)
    clipped[i] = sp.maximum if bad > sp.maximum else sp.minimum if bad < sp.minimum else min(max(0, sp.minimum), sp.maximum)
    ref = DB.get_message_by_name(name).encode(dict(zip(codec.signal_names, clipped)), strict=True)
    assert out == ref
    got = codec.decode_seq(out)[i]
    if not math.isnan(bad):  # the decoded value sits on the bound the value went past: no wrap
        assert math.isclose(got, sp.maximum if bad > 0 else sp.minimum, abs_tol=abs(sp.scale) / 2)
    # the clipped values are in range: no flag
    assert codec.encode_seq_checked(clipped) == (out, False)


def test_saturation_flag_examples():
    c = PROTO["TwistCommand"]
    data, saturated = c.encode_seq_checked((40.0, -40.0, 0.5, 0, 255))
    assert c.decode_seq(data) == (32.767, -32.768, 0.5, 0, 255) and saturated
    assert c.encode_seq_checked((1.0, 0.0, 0.0, 0, 0))[1] is False
    # 256 in an 8-bit counter: saturates at 255, does not wrap to 0
    data, saturated = c.encode_seq_checked((0, 0, 0, 0, 256))
    assert c.decode_seq(data)[4] == 255 and saturated
    data, saturated = c.encode_seq_checked((0, 0, 0, 0, -1))
    assert c.decode_seq(data)[4] == 0 and saturated
    msg, saturated = c.message_seq_checked((40.0, 0.0, 0.0, 0, 1), 2.5)
    assert saturated and msg.timestamp == 2.5 and c.decode_seq(msg.data)[0] == 32.767


def test_wrapping_signal_is_declared_in_the_dbc_and_wraps():
    wrapping = {(c.kind, sp.name) for c in PROTO for sp in c.signals if sp.wrap}
    # the feedback position (a 24-bit encoder counter) and the rolling status counters
    assert wrapping == {("DriverFeedback", "position"), ("DriverHeartbeat", "counter"),
                        ("DriverHeartbeat", "rejected"), ("DriverHeartbeat", "id_clashes"),
                        ("ControllerState", "overruns"), ("ControllerState", "id_clashes"),
                        ("ControllerState", "rejected")}
    sig = DB.get_message_by_name("DriverFeedback_2").get_signal_by_name("position")
    assert sig.dbc.attributes["HcWrap"].value == 1
    c = PROTO.node("DriverFeedback", 2)
    for pos in (2**24, 2**24 + 17, -1, -(2**24) - 3, 5 * 2**24 + 9):
        data, saturated = c.encode_seq_checked((pos, 0.0, 0.0, 0, 0))
        assert not saturated
        assert c.decode_seq(data)[0] == pos % 2**24
        assert data == DB.encode_message("DriverFeedback_2", {"position": pos % 2**24, "speed": 0,
                                                              "current": 0, "state": 0, "error": 0})


# --- API -----------------------------------------------------------------------------------------

def test_lookup_api():
    assert PROTO["TwistCommand"] is PROTO.by_id(0x100)
    assert PROTO.by_id(0x7FF) is None
    c = PROTO.node("DriverFeedback", 3)
    assert c.name == "DriverFeedback_3" and c.frame_id == DB.get_message_by_name("DriverFeedback_3").frame_id
    assert c.signal_names == tuple(s.name for s in DB.get_message_by_name("DriverFeedback_3").signals)
    assert c.length == 8 and c.kind == "DriverFeedback" and c.index == 3
    with pytest.raises(KeyError):
        PROTO["NoSuchMessage"]
    assert protocol() is PROTO


def test_dict_forms_and_enums():
    c = PROTO["ControllerCommand"]
    enable = PROTO.value("ControllerCommand", "command", "ENABLE")
    assert enable == 1
    assert c.encode({"command": "ENABLE"}) == c.encode({"command": enable}) == c.encode_seq((enable,))
    assert c.decode(c.encode({"command": "RESET"})) == {"command": 3}
    assert PROTO.choices("DriverFeedback_1", "state") == {0: "DISABLED", 1: "ENABLED", 2: "FAULT"}
    assert PROTO.choices("TwistCommand", "vx") == {}
    t = PROTO["TwistCommand"]
    assert t.encode({"vx": 1.0}) == t.encode_seq((1.0, 0, 0, 0, 0))
    with pytest.raises(KeyError):
        t.encode({"vz": 1.0})
    with pytest.raises(KeyError):
        PROTO.value("ControllerCommand", "command", "JUMP")


def test_message_seq_is_ready_to_send():
    t = PROTO["TwistCommand"]
    msg = t.message_seq((0.5, -0.25, 1.0, 1, 9), timestamp=1.5)
    assert isinstance(msg, can.Message)
    assert msg.arbitration_id == 0x100 and not msg.is_extended_id and msg.dlc == 8
    assert msg.timestamp == 1.5 and bytes(msg.data) == t.encode_seq((0.5, -0.25, 1.0, 1, 9))
    codec, vals = PROTO.decode_message(msg)
    assert codec is t and vals == (0.5, -0.25, 1.0, 1, 9)
    assert t.message({"seq": 3}).data[7] == 3


def test_message_seq_builds_the_same_message_as_the_constructor():
    # message_seq fills a can.Message slot by slot (it is on every node's transmit path)
    slots = [s for s in can.Message.__slots__ if s != "__weakref__"]
    for c in PROTO:
        vals = [0] * len(c.signals)
        fast = c.message_seq(vals, timestamp=2.25)
        ref = can.Message(arbitration_id=c.frame_id, is_extended_id=c.is_extended_id,
                          data=c.encode_seq(vals), timestamp=2.25)
        assert {s: getattr(fast, s) for s in slots} == {s: getattr(ref, s) for s in slots}
        assert type(fast.data) is bytearray and fast.equals(ref)


# --- classification of bad frames ----------------------------------------------------------------

@pytest.mark.parametrize("msg, reason", [
    (can.Message(arbitration_id=0x5A5, data=b"\0" * 8, is_extended_id=False), "unknown_id"),
    (can.Message(arbitration_id=0x100, data=b"\0" * 7, is_extended_id=False), "bad_dlc"),
    (can.Message(arbitration_id=0x101, data=b"\1\2", is_extended_id=False), "bad_dlc"),
    (can.Message(arbitration_id=0x100, is_remote_frame=True, dlc=8, is_extended_id=False), "remote"),
    (can.Message(arbitration_id=0x100, is_error_frame=True, data=b"\0" * 8, is_extended_id=False), "error_frame"),
    (can.Message(arbitration_id=0x100, data=b"\0" * 8, is_extended_id=True), "extended"),
])
def test_bad_frames_are_classified(msg, reason):
    assert reason in FRAME_ERROR_REASONS
    with pytest.raises(FrameError) as exc:
        PROTO.decode_message(msg)
    assert exc.value.reason == reason
    assert isinstance(exc.value, ValueError) and exc.value.arbitration_id == msg.arbitration_id
    assert PROTO.classify(msg) == reason


def test_valid_frames_classify_as_none():
    for c in PROTO:
        msg = c.message_seq([0] * len(c.signals))
        assert PROTO.classify(msg) is None
        assert PROTO.decode_message(msg)[0] is c


def test_flag_and_enum_meanings_are_read_from_val_tables():
    from holocart.firmware.errors import ProtocolError

    p = protocol()
    faults = p.flags("ControllerState", "fault")
    assert faults["ESTOP"] == 1 and faults["FEEDBACK_TIMEOUT"] == 2 and len(set(faults.values())) == len(faults)
    assert p.names("DriverCommand", "node") == {"ALL": 0}
    assert p.names("DriverCommand", "command")["QUICK_STOP"] == 4
    with pytest.raises(ProtocolError, match="has no VAL_ table"):
        p.names("TwistCommand", "vx")
    with pytest.raises(ProtocolError, match="not single bits"):
        p.flags("ControllerState", "state")       # 0, 1, 2: an enum, not flags
