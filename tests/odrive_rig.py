"""Test rig for the ODrive profile: emulated ODrive axes (holocart's drivers with the plant behind
them) on a lockstep bus in simulated time, and a peer bus on the same wire that a test speaks CAN
Simple on; ODrive's own DBCs (as PyPI odrive-can ships them) to decode what the axes send.

Not a test module: the ODrive tests import it (tests/test_odrive_*.py).
"""

from __future__ import annotations

import functools
import itertools
import logging
import struct
from pathlib import Path

import can
import cantools
import odrive_can

from holocart.firmware.config import load_robot
from holocart.firmware.runtime.clock import SimClock
from holocart.sim.bench.nodes import DriversSide

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "mecanum4_odrive.yaml"
#: ODrive's DBCs as PyPI odrive-can 2.1.0 ships them (not holocart's vendored copies)
PEER_DBC = {fw: Path(odrive_can.__file__).parent / "dbc" / f"odrive-cansimple-{v}.dbc"
            for fw, v in (("0.6", "0.6.10"), ("0.5", "0.5.6"))}
BROADCAST = 0x3F
_ids = itertools.count()

# command ids (ODrive CAN Simple, both firmware lines unless noted)
GET_VERSION, HEARTBEAT, ESTOP, GET_ERROR, ADDRESS, SET_AXIS_STATE = 0x00, 0x01, 0x02, 0x03, 0x06, 0x07
GET_ENCODER, SET_CONTROLLER_MODE, SET_INPUT_VEL, SET_INPUT_TORQUE, SET_LIMITS = 0x09, 0x0B, 0x0D, 0x0E, 0x0F
GET_IQ, REBOOT, CLEAR_ERRORS, SET_VEL_GAINS, GET_TORQUES = 0x14, 0x16, 0x18, 0x1B, 0x1C


@functools.lru_cache(maxsize=None)
def peer_db(fw: str = "0.6") -> cantools.database.can.Database:
    """ODrive's DBC, strict, with every node id folded onto the Axis0 messages (frame_id_mask)."""
    lg = logging.getLogger("cantools")
    level = lg.level
    lg.setLevel(logging.ERROR)   # (it warns once per folded message)
    try:
        db = cantools.database.load_file(str(PEER_DBC[fw]), strict=True, frame_id_mask=0x1F)
    finally:
        lg.setLevel(level)
    assert isinstance(db, cantools.database.can.Database)
    return db


def odrive_cfg(*sets: str, config: Path = CONFIG):
    """The shipped ODrive robot with its axes' watchdog off (ODrive's default; a test that wants
    it sets it), and `sets` (--set syntax)."""
    return load_robot(config, ["drivers.odrive.watchdog_timeout_s=0", *sets])


def fid(node: int, cmd: int) -> int:
    return node << 5 | cmd


class AxisBench:
    """The robot's emulated ODrive axes and the plant, on a lockstep wire, plus `peer`: a bus of
    the test's own. `run(dt)` advances simulated time and collects what the peer received."""

    def __init__(self, cfg=None):
        self.cfg = cfg if cfg is not None else odrive_cfg()
        self.clock = SimClock()
        channel = f"odrive-rig-{next(_ids)}"
        self.buses: list[can.BusABC] = []

        def open_bus() -> can.BusABC:
            return can.Bus(interface="lockstep", channel=channel, clock=self.clock.now,
                           bitrate=self.cfg.bus.bitrate)

        self.side = DriversSide.build(self.cfg, open_bus, self.buses)
        self.axes = self.side.nodes
        self.plant = self.side.plant
        self.peer = open_bus()
        self.buses.append(self.peer)
        self.sched = self.side.schedule(self.clock)
        self.rx: list[can.Message] = []

    def close(self) -> None:
        for b in self.buses:
            b.shutdown()

    # --- the peer -------------------------------------------------------------------------------
    def send(self, arbitration_id: int, data: bytes = b"", rtr: bool = False, dlc: int | None = None) -> None:
        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, is_remote_frame=rtr,
                          dlc=dlc if dlc is not None else len(data))
        self.peer.send(msg)

    def run(self, dt: float) -> list[can.Message]:
        """Advance dt (s); the frames the peer received meanwhile (also appended to `rx`)."""
        out: list[can.Message] = []
        end = self.clock.now() + dt
        step = 0.001
        while self.clock.now() < end - 1e-12:
            self.sched.run_until(min(end, self.clock.now() + step))
            while (m := self.peer.recv(0)) is not None:
                out.append(m)
        self.rx += out
        return out

    def request(self, node: int, cmd: int, rtr: bool = True, settle: float = 0.003) -> list[can.Message]:
        """Ask for a Get_* (RTR, or an empty data frame); the answers on that id."""
        self.send(fid(node, cmd), rtr=rtr)
        return [m for m in self.run(settle) if m.arbitration_id == fid(node, cmd)]

    def set_state(self, node: int, state: int, dlc: int = 8) -> None:
        self.send(fid(node, SET_AXIS_STATE), struct.pack("<I", state).ljust(dlc, b"\0")[:dlc])

    def set_vel(self, node: int, turns_s: float, torque_ff: float = 0.0) -> None:
        self.send(fid(node, SET_INPUT_VEL), struct.pack("<ff", turns_s, torque_ff))

    def heartbeats(self, node: int, frames: list[can.Message] | None = None) -> list[tuple[float, int, int, int]]:
        """(time, Axis_Error, Axis_State, Procedure_Result) of every heartbeat of `node` (0.6 layout)."""
        out = []
        for m in self.rx if frames is None else frames:
            if m.arbitration_id == fid(node, HEARTBEAT) and not m.is_remote_frame:
                err, state, result = struct.unpack_from("<IBB", m.data)
                out.append((m.timestamp, err, state, result))
        return out

    def last_heartbeat(self, node: int) -> tuple[float, int, int, int]:
        return self.heartbeats(node)[-1]

    def encoder(self, node: int, frames: list[can.Message] | None = None) -> list[tuple[float, float, float]]:
        """(time, Pos_Estimate, Vel_Estimate) of every encoder frame of `node`."""
        return [(m.timestamp, *struct.unpack("<ff", m.data)) for m in (self.rx if frames is None else frames)
                if m.arbitration_id == fid(node, GET_ENCODER) and not m.is_remote_frame]
