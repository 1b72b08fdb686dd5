"""Twin fuzz: a node fed every frame of a hostile bus behaves exactly like its twin fed only the
frames it should act on.

Each tick, random frames (valid ones for the node, valid ones for others, and every kind of
garbage: wrong DLC, unknown id, remote, error, extended, CAN FD, bad enum values, the node's own
transmit ids) go to node A; node B, built from the same config, gets only those an *independent
oracle* says the node must act on. The oracle knows nothing of holocart's code: it reads the DBC
with cantools (strict length, receivers and senders, VAL_ tables) and the robot config. After
every tick the two nodes must agree on everything they do (state, error bits, setpoints, motor
current, odometry) and on every frame they send, except the counters of what they refused.
"""

from __future__ import annotations

import random
from pathlib import Path

import can
import cantools
import pytest

from holocart.firmware.config import load_robot
from holocart.firmware.controller.node import MotionController
from holocart.firmware.driver.node import MotorDriver
from fakes import FirstOrderMotor, RecordingBus
from rigs import FakeDrivers

ROOT = Path(__file__).resolve().parents[1]
DB = cantools.database.load_file(str(ROOT / "bus" / "holocart.dbc"))
CFG = load_robot(ROOT / "configs" / "mecanum4.yaml")
#: signals whose values the two twins may disagree on: what each refused
REFUSAL_COUNTERS = {"rejected"}


def receivers(m) -> set[str]:
    return {r for s in m.signals for r in s.receivers}


class Oracle:
    """Which frames a node must act on, from the DBC and the config alone."""

    def __init__(self, rx_names: set[str], tx_ids: set[int], enum_checks: dict[str, set[str]],
                 addressed=None):
        self.rx = {DB.get_message_by_name(n).frame_id: DB.get_message_by_name(n) for n in rx_names}
        self.tx_ids = tx_ids
        self.enum_checks = enum_checks      # message name -> signals whose value must be in VAL_
        self.addressed = addressed          # optional (message, decoded) -> bool

    def acts_on(self, msg: can.Message) -> bool:
        if msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame:
            return False
        if msg.arbitration_id in self.tx_ids:
            return True                     # another node sending with our id: an id clash
        if msg.is_fd:
            return False
        m = self.rx.get(msg.arbitration_id)
        if m is None or msg.dlc != m.length or len(msg.data) != m.length:
            return False
        values = DB.decode_message(m.frame_id, bytes(msg.data), decode_choices=True)
        for sig in self.enum_checks.get(m.name, ()):
            if not isinstance(values[sig], cantools.database.namedsignalvalue.NamedSignalValue):
                return False                # a value the VAL_ table does not name
        if self.addressed is not None and not self.addressed(m, values):
            return False
        return True


class Garbage:
    """Random frames: a share valid for the node, the rest foreign or broken in every way."""

    def __init__(self, rng: random.Random, mine: list, valid_makers: list):
        self.rng = rng
        self.mine = mine                    # ids the node receives or sends
        self.all_ids = [m.frame_id for m in DB.messages]
        self.valid_makers = valid_makers    # callables rng -> can.Message (well-formed traffic)

    def frame(self) -> can.Message:
        rng = self.rng
        r = rng.random()
        if r < 0.12:
            msg = rng.choice(self.valid_makers)(rng)
            if rng.random() < 0.1:          # the same frame as CAN FD: to be refused
                msg = can.Message(arbitration_id=msg.arbitration_id, data=msg.data, is_fd=True,
                                  is_extended_id=False)
            return msg
        fid = rng.choice(self.mine) if r < 0.5 else rng.choice(self.all_ids) if r < 0.75 else rng.randrange(0x800)
        ext = rng.random() < 0.03
        if ext:
            fid = rng.randrange(1 << 29)
        kind = rng.random()
        if kind < 0.03:
            return can.Message(is_error_frame=True, arbitration_id=fid & 0x7FF, data=rng.randbytes(rng.randrange(9)))
        if kind < 0.06:
            return can.Message(arbitration_id=fid, is_extended_id=ext, is_remote_frame=True, dlc=rng.randrange(9))
        if kind < 0.08:
            return can.Message(arbitration_id=fid, is_extended_id=ext, is_fd=True,
                               data=rng.randbytes(rng.choice([1, 2, 8, 12, 64])))
        try:
            length = DB.get_message_by_frame_id(fid).length
        except KeyError:
            length = 8
        n = length if rng.random() < 0.6 else rng.randrange(9)
        return can.Message(arbitration_id=fid, is_extended_id=ext, data=rng.randbytes(n))


def sent_frames(msgs: list[can.Message], skip: set[str]) -> list[tuple]:
    """Frames a node sent, decoded, without the refusal counters."""
    out = []
    for m in msgs:
        try:
            msg = DB.get_message_by_frame_id(m.arbitration_id)
        except KeyError:
            out.append((m.arbitration_id, bytes(m.data)))
            continue
        vals = msg.decode(bytes(m.data))
        out.append((m.arbitration_id, m.timestamp,
                    tuple(sorted((k, v) for k, v in vals.items() if k not in skip))))
    return out


# ================================================================================== the controller
class _Tee:
    """The fake drivers' bus: they read what controller A sent, their feedback goes to both."""

    def __init__(self, a: RecordingBus, b: RecordingBus):
        self.a, self.b = a, b
        self.pending: list[can.Message] = []   # A's frames, handed over after each tick

    def take(self):
        msgs, self.pending = self.pending, []
        return msgs

    def inject(self, *msgs):
        self.a.inject(*msgs)
        self.b.inject(*msgs)


def _controller_makers(cfg):
    twist = DB.get_message_by_name("TwistCommand")
    cmd = DB.get_message_by_name("ControllerCommand")

    def mk(m, vals):
        return can.Message(arbitration_id=m.frame_id, data=m.encode(vals), is_extended_id=False)

    return [
        lambda r: mk(twist, {"vx": r.uniform(-2, 2), "vy": r.uniform(-2, 2), "wz": r.uniform(-3, 3),
                             "frame": r.randrange(2), "seq": r.randrange(256)}),
        lambda r: mk(cmd, {"command": r.choice([1, 1, 3, 3, 2, 0, 9])}),
        lambda r: mk(DB.get_message_by_name("EStop"), {"source": 0}) if r.random() < 0.02 else
        mk(cmd, {"command": r.choice([1, 3])}),
    ]


def run_controller_twins(n_frames: int, seed: int, per_tick: int = 100) -> dict:
    rng = random.Random(seed)
    bus_a, bus_b = RecordingBus(), RecordingBus()
    a, b = MotionController(CFG, bus_a), MotionController(CFG, bus_b)
    tee = _Tee(bus_a, bus_b)
    drivers = FakeDrivers(CFG, tee)
    period = 1.0 / CFG.controller.loop_rate_hz
    node_ids = {w.node_id for w in CFG.wheels}
    rx = {m.name for m in DB.messages if "Controller" in receivers(m)
          and (not m.name.rsplit("_", 1)[-1].isdigit() or int(m.name.rsplit("_", 1)[-1]) in node_ids)}
    # what the controller transmits, as observed on the wire during a warm-up tick
    a.poll(0.0); a.tick(0.0); b.poll(0.0); b.tick(0.0)
    tx = {m.arbitration_id for m in bus_a.sent} | {DB.get_message_by_name(n).frame_id for n in
                                                    ("ControllerState", "OdomPose", "OdomTwist", "DriverCommand")}
    bus_a.take(); bus_b.take()
    oracle = Oracle(rx, tx, {"ControllerCommand": {"command"}, "TwistCommand": {"frame"},
                             **{f"DriverFeedback_{n}": {"state"} for n in node_ids}})
    gen = Garbage(rng, sorted(oracle.rx) + sorted(tx), _controller_makers(CFG))
    t = 0.0
    sent = acted = 0
    states = set()
    while sent < n_frames:
        t += period
        if int(round(t / period)) % 2 == 0:
            drivers.step(t)                   # feedback at 500 Hz, into both
        for _ in range(min(per_tick, n_frames - sent)):
            msg = gen.frame()
            bus_a.inject(msg)
            if oracle.acts_on(msg):
                bus_b.inject(msg)
                acted += 1
            sent += 1
        for node in (a, b):
            node.poll(t)
            node.tick(t)
        raw_a = bus_a.take()
        tee.pending.extend(raw_a)
        fa, fb = sent_frames(raw_a, REFUSAL_COUNTERS), sent_frames(bus_b.take(), REFUSAL_COUNTERS)
        assert fa == fb, f"t={t:.3f}: the twins sent different frames"
        assert (a.state, a.fault_bits, a.wheel_setpoints, a.wheel_torques, a.cmd_twist, a.odom_pose,
                a.odom_twist, a.last_seq, a.id_clashes) == \
               (b.state, b.fault_bits, b.wheel_setpoints, b.wheel_torques, b.cmd_twist, b.odom_pose,
                b.odom_twist, b.last_seq, b.id_clashes), f"t={t:.3f}"
        states.add(a.state_name)
        # the fake drivers saw A's frames through the tee; B's are compared above
        drivers.frames.clear()
    bus_a.shutdown()
    bus_b.shutdown()
    return {"a": a, "b": b, "acted": acted, "sent": sent, "states": states}


# ================================================================================== the driver
def _driver_makers(cfg, slot: int):
    node = cfg.wheels[slot].node_id
    (group,) = [m for m in DB.messages if m.name.startswith("WheelSetpoints_")
                and f"speed_{slot}" in [s.name for s in m.signals]]
    dcmd = DB.get_message_by_name("DriverCommand")

    def mk(m, vals):
        return can.Message(arbitration_id=m.frame_id, data=m.encode(vals), is_extended_id=False)

    def setpoint(r):
        vals = {s.name: 0.0 for s in group.signals}
        vals[f"speed_{slot}"] = r.uniform(-20, 20) if r.random() < 0.97 else r.choice([-40.0, 30.0])
        vals[f"torque_{slot}"] = r.uniform(-0.5, 0.5)
        return mk(group, vals)

    return [
        setpoint, setpoint, setpoint,
        lambda r: mk(dcmd, {"node": r.choice([0, node, node, node + 1]),
                            "command": r.choice([1, 1, 1, 2, 3, 3, 4, 0, 7])}),
        lambda r: mk(DB.get_message_by_name("EStop"), {"source": 1}) if r.random() < 0.03 else setpoint(r),
    ], group


def run_driver_twins(n_frames: int, seed: int, slot: int = 1, per_tick: int = 20) -> dict:
    rng = random.Random(seed)
    cfg = CFG
    node = cfg.wheels[slot].node_id
    bus_a, bus_b = RecordingBus(), RecordingBus()
    mot_a = FirstOrderMotor.from_motor(cfg.wheel_motor(slot), max_substep_s=1e-3)
    mot_b = FirstOrderMotor.from_motor(cfg.wheel_motor(slot), max_substep_s=1e-3)
    a, b = MotorDriver(cfg, slot, bus_a, mot_a), MotorDriver(cfg, slot, bus_b, mot_b)
    makers, group = _driver_makers(cfg, slot)
    rx = {"EStop", "DriverCommand", group.name}           # packed setpoints: this config's mode
    assert cfg.bus.protocol.setpoints == "packed"
    tx = {DB.get_message_by_name(f"DriverFeedback_{node}").frame_id,
          DB.get_message_by_name(f"DriverHeartbeat_{node}").frame_id}
    oracle = Oracle(rx, tx, {"DriverCommand": {"command"}},
                    addressed=lambda m, v: m.name != "DriverCommand" or getattr(v["node"], "value", v["node"]) in (0, node))
    gen = Garbage(rng, sorted(oracle.rx) + sorted(tx), makers)
    period = 1.0 / cfg.drivers.loop_rate_hz
    t = 0.0
    sent = acted = 0
    states = set()
    while sent < n_frames:
        t += period
        mot_a.step(period)
        mot_b.step(period)
        for _ in range(min(per_tick, n_frames - sent)):
            msg = gen.frame()
            bus_a.inject(msg)
            if oracle.acts_on(msg):
                bus_b.inject(msg)
                acted += 1
            sent += 1
        for d in (a, b):
            d.poll(t)
            d.tick(t)
        assert sent_frames(bus_a.take(), REFUSAL_COUNTERS) == sent_frames(bus_b.take(), REFUSAL_COUNTERS), f"t={t:.3f}"
        assert a.telemetry() == b.telemetry() and mot_a.commanded_a == mot_b.commanded_a, f"t={t:.3f}"
        assert a.id_clashes == b.id_clashes
        states.add(a.state_name)
    bus_a.shutdown()
    bus_b.shutdown()
    return {"a": a, "b": b, "acted": acted, "sent": sent, "states": states}


# ================================================================================== tests
def test_controller_twins_agree_on_a_hostile_bus():
    out = run_controller_twins(100_000, seed=11)
    a = out["a"]
    assert out["states"] == {"INACTIVE", "ACTIVE", "FAULT"}
    assert 0 < out["acted"] < out["sent"] and sum(a.rejected.values()) > 0.3 * out["sent"]
    assert a.rejected["fd"] > 0 and a.rejected["bad_dlc"] > 0 and a.id_clashes > 0
    assert out["b"].rejected_total == 0        # the oracle fed B nothing a node must refuse


def test_driver_twins_agree_on_a_hostile_bus():
    out = run_driver_twins(100_000, seed=12)
    a = out["a"]
    assert out["states"] == {"DISABLED", "ENABLED", "FAULT"}
    assert 0 < out["acted"] < out["sent"] and a.rejected["fd"] > 0 and a.id_clashes > 0
    assert not out["b"].rejected                # the oracle fed B nothing a node must refuse


@pytest.mark.slow
@pytest.mark.parametrize("run", [run_controller_twins, run_driver_twins], ids=["controller", "driver"])
def test_a_million_frames_per_node_change_nothing_the_twin_does_not_also_do(run):
    out = run(1_000_000, seed=13)
    assert out["sent"] == 1_000_000 and len(out["states"]) == 3
