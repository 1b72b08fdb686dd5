"""CANopen CiA 402 for one emulated motor driver: a velocity drive as a CANopen master sees it.

The node is a python `canopen.LocalNode` built from the drive's EDS (`drivers.cia402.eds`): its
object dictionary, SDO server (expedited and segmented) and EMCY producer are the library's.
holocart fills what the library leaves out of a device, on the driver's own tick (no thread, no
wall clock: lockstep runs stay deterministic; `canopen`'s periodic-send API is refused):

- NMT (0x000, 2 bytes): start / stop / pre-operational / reset node / reset communication. A
  reset sends exactly one boot-up (0x700 + id, ``00``) and the node is PRE-OPERATIONAL; reset
  node also restores the EDS values and restarts the drive (position from 0). Heartbeats
  (``7f`` / ``05`` / ``04``) at the producer time 0x1017, changed at once by an SDO write.
- SDO: the library's server; a segment of no transfer in progress and a block download are
  answered here (abort 0x05040001, counted `bad_command`), and writes that would break the
  node's communication (restricted COB-IDs, mappings it cannot run) are aborted (pdo.check_write).
- PDOs (holocart/firmware/profiles/cia402/pdo.py): the maps are read from the object dictionary
  when the node starts, so a master's remapping in PRE-OPERATIONAL takes effect. A received
  RPDO is written into the object dictionary (synchronous ones, transmission types 0..240, at
  the next SYNC; event-driven ones at once); a shorter one is dropped with EMCY 0x8210. TPDOs of
  types 1..240 go out every n-th SYNC, type 0 at a SYNC after the statusword changed, types
  254 / 255 at their event timer and when the statusword changes (no sooner than the inhibit
  time). Every RPDO feeds the driver's watchdog, whose timeout is RPDO1's event timer
  (0x1400:5, the RPDO deadline of CiA 301; 0 = off).
- Heartbeat consumer 0x1016: a watched node silent for longer than its time (watched from its
  first heartbeat on) gives EMCY 0x8130 and, when OPERATION ENABLED, the abort connection
  option 0x6007: 0 nothing, 1 fault, 2 disable voltage, 3 quick stop.
- The power state machine (objects.py): controlword 0x6040 (by RPDO or SDO) steps it, the fault
  reset is the rising edge of bit 7; OPERATION ENABLED closes the driver's loop. A driver fault
  (its monitors, the e-stop) goes through FAULT REACTION ACTIVE (while the driver stops the
  wheel as its stop mode says) to FAULT with an EMCY whose code names it; a fault reset clears
  it (EMCY 0x0000). Quick stop: the target ramps to zero at 0x6085 (options 2, 6) or 0x6084
  (1, 5), then SWITCH ON DISABLED (1, 2) or stays in QUICK STOP ACTIVE (5, 6); option 0 lets the
  wheel coast at once.
- Modes 0x6060 (from power-on `drivers.cia402.mode`): profile velocity (3: the target 0x60FF
  reached along 0x6083 / 0x6084) and cyclic synchronous velocity (9: the target at once). 0x6502
  advertises exactly those two (of them, those the EDS's own 0x6502 lists); other modes are
  refused (SDO abort 0x06090030). Statusword bit 10: target reached (within 0x606D); bit 12: in
  PV speed zero (within 0x606F), in CSV the target followed.
- 0x6064 / 0x606C / 0x6077 come from the driver's encoder count, speed estimate and current, in
  device units (units.py), per channel: a dual-axis node (`drivers.cia402.channels_per_node` 2)
  has them at sub-index 1 / 2 and drives two wheels, whose drivers share this node (the wheel on
  channel 1 runs it, the other is driven through it).
"""

from __future__ import annotations

import logging
import math
import struct
import weakref
from functools import partial
from typing import TYPE_CHECKING, Any

import can
import canopen
from canopen.sdo import SdoAbortedError

from holocart.bus import canopen_ids as ids
from holocart.bus.codec import Protocol
from holocart.bus.hostframes import host_protocol
from holocart.firmware.config import RobotConfig
from holocart.firmware.driver.lifecycle import DriverState
from holocart.firmware.driver.stop_ramp import STOP_HOLD_MAX_S, STOP_SETTLE_S
from holocart.firmware.errors import ProtocolError
from holocart.firmware.profiles.cia402 import objects as o
from holocart.firmware.profiles.cia402.objects import CW, State
from holocart.firmware.profiles.cia402.pdo import Pdo, check_write, read_pdos, read_u
from holocart.firmware.profiles.cia402.units import AxisUnits, quick_stop_decel
from holocart.firmware.runtime.node import Periodic

if TYPE_CHECKING:
    from holocart.firmware.driver.node import MotorDriver

log = logging.getLogger(__name__)

__all__ = ["Cia402DriverWire", "NoThreadsNetwork"]

#: the SDO abort code of a value the drive does not take
ABORT_VALUE_RANGE = 0x06090030
#: ... and of a request that no transfer in progress expects, or a block download (not served)
ABORT_COMMAND = 0x05040001
_SEGMENT_DOWN, _SEGMENT_UP, _BLOCK_DOWN, _ABORT = 0x00, 0x60, 0xC0, 0x80    # SDO command specifiers

#: (id(cfg), node id) -> {channel: the driver of that channel} (a dual-axis node's wheels)
_CHANNELS: dict[tuple[int, int], weakref.WeakValueDictionary[int, Any]] = {}
#: (id(cfg), node id) -> how often a channel's driver was (re)built: the owner's axes are current
_GENERATION: dict[tuple[int, int], int] = {}


class NoThreadsNetwork(canopen.Network):
    """A canopen Network that sends through the node's own transmit and never starts a thread:
    holocart's tick does what canopen's periodic tasks would (heartbeats, PDOs)."""

    def __init__(self, send: Any):
        super().__init__(None)
        self._send_frame = send

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self._send_frame(can_id, bytes(data))

    def send_periodic(self, can_id: int, data: bytes, period: float, remote: bool = False) -> Any:
        raise RuntimeError("holocart's emulated CANopen node sends periodic frames from its tick: "
                           "canopen's periodic-send threads are not used")


class _Axis:
    """One channel of the node: its driver, units and the velocity the ramp generator commands."""

    __slots__ = ("driver", "units", "channel", "subs", "target", "cmd_rad_s", "inertia")

    def __init__(self, driver: MotorDriver, units: AxisUnits, channel: int, subs: dict[int, int], inertia: float):
        self.driver = driver
        self.units = units
        self.channel = channel
        self.subs = subs               # per-axis object index -> its sub-index for this channel
        self.target = 0                # 0x60FF, device units
        self.cmd_rad_s = 0.0           # what the profile generator commands now (wheel rad/s)
        self.inertia = inertia         # at the wheel: the ramp's feed-forward torque


class Cia402DriverWire:
    """Binds a MotorDriver to CANopen CiA 402 (see the module docstring)."""

    @staticmethod
    def protocol(cfg: RobotConfig) -> Protocol:
        """Only the host frames are decoded frames here: every CANopen frame is read raw."""
        return host_protocol(cfg.host_id_base)

    def __init__(self, driver: MotorDriver, cfg: RobotConfig, slot: int):
        self.driver = driver
        self.cfg = cfg
        c = self.ccfg = cfg.drivers.cia402
        w = cfg.wheels[slot]
        self.node_id = w.node_id
        self.channel = w.channel
        self.setpoint_frames: tuple[str, ...] = ()
        key = (id(cfg), w.node_id)
        for k in [k for k, v in _CHANNELS.items() if not v and k != key]:
            del _CHANNELS[k]                                 # robots that are gone
            _GENERATION.pop(k, None)
        _GENERATION[key] = _GENERATION.get(key, 0) + 1
        self._key = key
        chans = _CHANNELS.setdefault(key, weakref.WeakValueDictionary())
        replaces = chans.get(w.channel) is not None      # a rebuilt driver: the node restarts
        chans[w.channel] = driver
        self._chans = chans
        self.units = AxisUnits(cfg, slot)
        driver.set_watchdog_timeout(0.0)      # RPDO1's event timer sets it at NMT start
        self.owner = w.channel == 1 or not any(x.channel == 1 and x.node_id == w.node_id for x in cfg.wheels)
        if not self.owner:                    # driven through channel 1's node: every frame is for it
            others = {ids.NMT, ids.SYNC, ids.TIME, ids.HEARTBEAT_BASE + c.master_node_id}
            for x in cfg.wheels:
                others |= set(ids.node_ids_of(x.node_id).values())
            driver.raw_handlers.update({i: self._ignore for i in others})
            first = chans.get(1)
            owner = getattr(first, "wire", None)
            if replaces and isinstance(owner, Cia402DriverWire) and owner.owner:
                owner.reboot()          # one axis of a node restarting is the whole node restarting
            return
        self.eds = c.eds_path()
        self.od = o.load_od(self.eds, w.node_id, c.channels_per_node)
        # the modes it has: holocart's (3, 9), of those the EDS lists (a user's drive may lack one)
        eds_modes = o.eds_modes(self.od)
        self._supported = o.SUPPORTED_MODES & (o.SUPPORTED_MODES if eds_modes is None else eds_modes)
        self.local = canopen.LocalNode(w.node_id, self.od)
        # canopen's NMT slave starts a heartbeat thread on writes to 0x1017: holocart does it
        self.local._write_callbacks.remove(self.local.nmt.on_write)
        self.net = NoThreadsNetwork(self._send_frame)
        self.local.associate_network(self.net)
        self.net.unsubscribe(0, self.local.nmt.on_command)   # NMT is read here (2 bytes checked)
        self.local.add_read_callback(self._on_read)
        self.local.add_write_callback(self._on_write)
        self._axes: dict[int, _Axis] = {}
        self._axes_gen = -1
        self._values: dict[int, int] = {}        # unsigned values of settings read from the dictionary
        self._others = self._other_ids(cfg)
        self.emcy_count = 0
        self.emcy_log: list[tuple[float, int]] = []
        self.nmt = o.NMT_BOOTUP
        for ch, other in list(chans.items()):
            if replaces and other is not driver:
                other.reboot()          # the node restarts with every one of its axes
                other.set_watchdog_timeout(0.0)
        self._power_on(driver._now)
        driver.periodic.append(Periodic("cia402 node", driver.period_s, self._service))

    # --- wiring ------------------------------------------------------------------------------------
    def _other_ids(self, cfg: RobotConfig) -> set[int]:
        """The CANopen ids of the robot's other nodes and the master: frames for someone else."""
        out = {ids.SYNC, ids.TIME, ids.HEARTBEAT_BASE + self.ccfg.master_node_id}
        for w in cfg.wheels:
            if w.node_id != self.node_id:
                out |= set(ids.node_ids_of(w.node_id).values())
        return out

    def axes(self) -> dict[int, _Axis]:
        """The node's channels that have a wheel (looked up again whenever a wheel's driver was
        rebuilt)."""
        gen = _GENERATION.get(self._key, 0)
        if gen == self._axes_gen:
            return self._axes
        self._axes_gen = gen
        out = {}
        for ch, drv in list(self._chans.items()):
            ax = self._axes.get(ch)
            if ax is None or ax.driver is not drv:
                subs = {i: o.axis_sub(self.od, i, ch) for i in o.AXIS_OBJECTS if i in self.od}
                ax = _Axis(drv, AxisUnits(self.cfg, drv.slot), ch, subs,
                           self.cfg.wheel_motor(drv.slot).inertia_at_wheel_kgm2)
            out[ch] = ax
        self._axes = out
        return out

    def _bind(self) -> None:
        """Raw handlers for every id the node reads in its NMT state; tx ids; filters."""
        drv = self.driver
        nid = self.node_id
        h: dict[int, Any] = {i: self._ignore for i in self._others}
        h[ids.NMT] = self._on_nmt
        self._sync_id = read_u(self.local, o.COB_SYNC, 0, ids.SYNC) & 0x7FF
        h[self._sync_id] = self._on_sync
        h[ids.SDO_RX_BASE + nid] = self._on_sdo
        self._rpdos: dict[int, Pdo] = {}
        if self.nmt == o.NMT_OPERATIONAL:
            for p in self.rpdo_maps:
                if p.valid:
                    self._rpdos[p.cob_id] = p
                    h[p.cob_id] = partial(self._on_rpdo, p)
        for node in self._consumed:
            h[ids.HEARTBEAT_BASE + node] = partial(self._on_heartbeat, node)
        drv.raw_handlers.clear()
        drv.raw_handlers.update(h)
        self._emcy_id = read_u(self.local, o.COB_EMCY, 0, ids.EMCY_BASE + nid) & 0x7FF
        self.local.emcy.cob_id = self._emcy_id
        tx = {ids.SDO_TX_BASE + nid, ids.HEARTBEAT_BASE + nid, self._emcy_id}
        tx |= {p.cob_id for p in self.tpdo_maps if p.valid}
        drv.tx_ids = frozenset(tx - set(h))
        refilter = getattr(drv, "refilter", None)
        if refilter is not None:
            refilter()
        elif getattr(drv.bus, "filters", None):      # whoever wired the node filters its bus
            # ... with what the node reads: the other nodes' frames (counted as ignored where a bus
            # delivers everything) stay in the kernel, which a slow host's drivers process needs:
            # four drives' sockets each receiving every frame on the bus fall behind and drop SYNCs
            foreign = {i for i, fn in h.items() if fn == self._ignore}
            drv.bus.set_filters([f for f in drv.acceptance_filters() if f["can_id"] not in foreign])

    # --- power-on, resets, NMT -------------------------------------------------------------------------
    def _power_on(self, now: float) -> None:
        """Reset node: the EDS values, the config's mode, options and quick stop deceleration (the
        drivers' stop ramp), one boot-up, PRE-OPERATIONAL."""
        self.local.data_store.clear()
        self._values.clear()
        c = self.ccfg
        for index, value, fmt in ((o.QUICK_STOP_OPTION, c.quick_stop_option, "<h"),
                                  (o.ABORT_OPTION, c.abort_connection_option, "<h")):
            if index in self.od:
                self.local.data_store.setdefault(index, {})[0] = struct.pack(fmt, value)
        if o.QS_DECEL in self.od:      # the quick stop deceleration: the drivers' stop ramp
            self.local.data_store.setdefault(o.QS_DECEL, {})[0] = struct.pack("<I", quick_stop_decel(self.cfg, self.driver.slot))
        self.state = State.SWITCH_ON_DISABLED      # NOT READY -> SWITCH ON DISABLED (transition 1)
        # the configured mode of operation from power-on (a master writes 0x6060 anyway)
        self.mode = c.mode_code
        self.local.data_store.setdefault(o.MODE, {})[0] = struct.pack("<b", self.mode)
        self._cw = 0
        self._qs_hold = False
        self._zero_since: float | None = None
        self._rest_since: float | None = None
        self._dev_fault: tuple[int, int] | None = None   # a fault of the node's own (heartbeat loss)
        self._fault_code = 0
        for ax in self.axes().values():
            ax.target = 0
            ax.cmd_rad_s = 0.0
        self._reset_comm(now)

    def _reset_comm(self, now: float) -> None:
        store = self.local.data_store
        for index in [i for i in store if 0x1000 <= i < 0x2000]:
            del store[index]
        self._values.clear()
        self.nmt = o.NMT_BOOTUP
        self._bootup_due = True
        self._hb_next = math.inf
        self._pending_sync: list[tuple[Pdo, bytes]] = []
        self._sdo_open: int | None = None       # the segment request a transfer in progress expects
        self._sdo_mux = (0, 0)                  # its index and sub-index
        self._sdo_resp: int | None = None       # the command byte the server answered last
        self._read_maps()
        self._read_consumers()
        self._bind()

    def _read_maps(self) -> None:
        try:
            rpdos = read_pdos(self.local, o.RPDO_COM, o.RPDO_MAP)
            tpdos = read_pdos(self.local, o.TPDO_COM, o.TPDO_MAP)
        except ValueError as exc:
            raise ProtocolError(f"{self.eds}: {exc}") from None
        self.rpdo_maps, self.tpdo_maps = rpdos, tpdos
        self._sync_count = {p.number: 0 for p in self.tpdo_maps}
        self._tpdo_next = {p.number: 0.0 for p in self.tpdo_maps}
        self._tpdo_last = {p.number: -math.inf for p in self.tpdo_maps}
        self._tpdo_event = {p.number: False for p in self.tpdo_maps}
        self._event_tpdos = any(p.valid and p.trans_type >= 254 for p in self.tpdo_maps)
        self._last_sw = -1
        self._sw_changed = False

    def _read_consumers(self) -> None:
        """0x1016: node id -> heartbeat time (s); monitoring starts at each node's first heartbeat."""
        self._consumed: dict[int, float] = {}
        if o.CONSUMER_HB in self.od:
            n = read_u(self.local, o.CONSUMER_HB, 0)
            for s in range(1, n + 1):
                v = read_u(self.local, o.CONSUMER_HB, s)
                node, ms = (v >> 16) & 0xFF, v & 0xFFFF
                if node and ms:
                    self._consumed[node] = ms / 1000.0
        self._hb_seen: dict[int, float] = {}

    def reboot(self) -> None:
        """The drive restarts (power cycle): the driver's power-up state and NMT reset node."""
        for ax in self.axes().values():
            ax.driver.reboot()
            ax.driver.set_watchdog_timeout(0.0)
        self._power_on(self.driver._now)

    def _on_nmt(self, msg: can.Message) -> None:
        drv = self.driver
        if msg.is_remote_frame or len(msg.data) != 2:
            drv.rejected["bad_dlc"] += 1
            return
        cs, node = msg.data[0], msg.data[1]
        if node not in (0, self.node_id):
            drv.rx_ignored += 1
            return
        now = drv._now
        if cs == 0x81:
            log.info("%s: NMT reset node", drv.name)
            self.reboot()
        elif cs == 0x82:
            log.info("%s: NMT reset communication", drv.name)
            self._reset_comm(now)
        elif self.nmt == o.NMT_BOOTUP:
            return                                   # (booting: the boot-up goes out first)
        elif cs == 0x01:
            if self.nmt != o.NMT_OPERATIONAL:
                self._start(now)
        elif cs == 0x02:
            self._set_nmt(o.NMT_STOPPED)
        elif cs == 0x80:
            self._set_nmt(o.NMT_PREOP)
        else:
            drv.rejected["bad_command"] += 1

    def _set_nmt(self, state: int) -> None:
        if state != self.nmt:
            log.info("%s: NMT %s -> %s", self.driver.name, _NMT_NAMES.get(self.nmt), _NMT_NAMES.get(state))
            self.nmt = state
            self._bind()

    def _start(self, now: float) -> None:
        """NMT start: the PDO maps as the object dictionary now says (a master's remapping); maps
        the node cannot run (which check_write keeps SDO from writing) leave it where it is."""
        try:
            self._read_maps()
        except ProtocolError as exc:
            self.driver.rejected["bad_value"] += 1
            log.warning("%s: NMT start refused: %s", self.driver.name, exc)
            return
        self._read_consumers()
        p1 = self.rpdo_maps[0] if self.rpdo_maps else None
        timeout = p1.event_timer_s if p1 is not None and p1.valid else 0.0
        for ax in self.axes().values():
            ax.driver.set_watchdog_timeout(timeout)
            ax.driver.feed_watchdog()
        self._set_nmt(o.NMT_OPERATIONAL)

    def _hb_period(self) -> float:
        return read_u(self.local, o.PRODUCER_HB, 0) / 1000.0

    # --- frames in -------------------------------------------------------------------------------------
    def _ignore(self, _msg: can.Message) -> None:
        self.driver.rx_ignored += 1

    def _on_sdo(self, msg: can.Message) -> None:
        if self.nmt not in (o.NMT_PREOP, o.NMT_OPERATIONAL):
            self.driver.rx_ignored += 1
            return
        if msg.is_remote_frame or len(msg.data) != 8:
            self.driver.rejected["bad_dlc"] += 1
            return
        data = bytearray(msg.data)
        ccs = data[0] & 0xE0
        if ccs == _BLOCK_DOWN or ccs in (_SEGMENT_DOWN, _SEGMENT_UP) and ccs != self._sdo_open:
            # a segment of no transfer in progress (python canopen's server would raise on it), or a
            # block download: counted, and answered with CiA 301's abort
            self.driver.rejected["bad_command"] += 1
            index, sub = struct.unpack_from("<HB", data, 1) if ccs == _BLOCK_DOWN else self._sdo_mux
            self._send_frame(ids.SDO_TX_BASE + self.node_id, struct.pack("<BHBI", _ABORT, index, sub, ABORT_COMMAND))
            self._sdo_open = None
            return
        self._sdo_resp = None
        self.local.sdo.on_request(msg.arbitration_id, data, self.driver._now)
        self._sdo_open = self._transfer_after(ccs, data[0], self._sdo_resp)
        if ccs not in (_SEGMENT_DOWN, _SEGMENT_UP):
            self._sdo_mux = struct.unpack_from("<HB", data, 1)

    @staticmethod
    def _transfer_after(ccs: int, cmd: int, resp: int | None) -> int | None:
        """The segment request expected next, from this request and the server's answer: a
        segmented download (initiate without the expedited bit) or upload (answer 0x41) stays open
        until its last segment (bit 0) or an abort."""
        if resp is None or resp & 0xE0 == _ABORT or ccs == _ABORT:
            return None
        if ccs == 0x20:                                   # initiate download
            return None if cmd & 0x02 else _SEGMENT_DOWN
        if ccs in (0x40, 0xA0):                           # initiate upload (a block upload falls back)
            return _SEGMENT_UP if resp & 0x03 == 0x01 else None
        if ccs == _SEGMENT_DOWN:
            return None if cmd & 0x01 else _SEGMENT_DOWN
        if ccs == _SEGMENT_UP:
            return None if resp & 0x01 else _SEGMENT_UP
        return None

    def _on_sync(self, msg: can.Message) -> None:
        if self.nmt != o.NMT_OPERATIONAL:
            return
        if msg.is_remote_frame or len(msg.data) > 1:
            self.driver.rejected["bad_dlc"] += 1
            return
        pending, self._pending_sync = self._pending_sync, []
        for p, data in pending:
            self._apply_rpdo(p, data)
        changed = self._statusword_changed()
        for p in self.tpdo_maps:
            if not p.valid:
                continue
            if p.trans_type == 0:
                if changed:
                    self._send_tpdo(p)
            elif p.trans_type <= 240:
                n = self._sync_count[p.number] + 1
                if n >= p.trans_type:
                    n = 0
                    self._send_tpdo(p)
                self._sync_count[p.number] = n

    def _on_rpdo(self, p: Pdo, msg: can.Message) -> None:
        drv = self.driver
        if msg.is_remote_frame:
            drv.rejected["remote"] += 1
            return
        data = bytes(msg.data)
        if len(data) < p.length:
            drv.rejected["bad_dlc"] += 1
            self._emcy(*o.EMCY_PDO_LENGTH)
            return
        for ax in self.axes().values():
            ax.driver.feed_watchdog()
        if p.synchronous:
            self._pending_sync.append((p, data))
        else:
            self._apply_rpdo(p, data)

    def _apply_rpdo(self, p: Pdo, data: bytes) -> None:
        for index, sub, raw in p.unpack(data):
            try:
                self.local.set_data(index, sub, raw)
            except SdoAbortedError:
                self.driver.rejected["bad_value"] += 1

    def _on_heartbeat(self, node: int, msg: can.Message) -> None:
        if len(msg.data) != 1 or msg.is_remote_frame:
            self.driver.rejected["bad_dlc"] += 1
            return
        self._hb_seen[node] = self.driver._now

    # --- object dictionary callbacks (SDO, RPDO) -------------------------------------------------------
    def _setting(self, index: int, default: int) -> int:
        """An unsigned setting (sub-index 0) of the dictionary, cached until it is written."""
        v = self._values.get(index)
        if v is None:
            v = self._values[index] = read_u(self.local, index, 0, default) if index in self.od else default
        return v

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        check_write(self.local, index, subindex, data)     # (raises the SDO abort; nothing stored)
        self._values.pop(index, None)
        if index == o.CONTROLWORD:
            self._controlword(int.from_bytes(data, "little"))
        elif index == o.MODE:
            mode = struct.unpack("<b", data)[0]
            if mode != 0 and not (1 <= mode <= 32 and self._supported & (1 << (mode - 1))):
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            if mode != self.mode:
                log.info("%s: mode of operation %d", self.driver.name, mode)
                for ax in self.axes().values():
                    ax.cmd_rad_s = ax.driver.speed_rad_s if self.state == State.OPERATION_ENABLED else 0.0
            self.mode = mode
        elif index == o.TARGET_VELOCITY:
            v = struct.unpack("<i", data)[0]
            for ax in self.axes().values():
                if ax.subs.get(index) == subindex:
                    d = ax.driver
                    speed = ax.units.wheel_rad_s(v)
                    limit = d.max_speed_rad_s + 0.5 / ax.units.vel_per_rad_s   # half a unit of tolerance
                    if not -limit <= speed <= limit:
                        d.setpoint(speed, 0.0, limit)    # out of range: the driver's command fault
                        continue
                    ax.target = v
        elif index == o.PRODUCER_HB:
            ms = int.from_bytes(data, "little")
            self._hb_next = self.driver._now + ms / 1000.0 if ms and self.nmt != o.NMT_BOOTUP else math.inf
        elif index in (o.CONSUMER_HB, o.COB_SYNC, o.COB_EMCY):
            self._pending_rebind = True

    def _on_read(self, index: int, subindex: int, od: Any) -> int | None:
        if index == o.STATUSWORD:
            return self.statusword()
        if index == o.MODE_DISPLAY:
            return self.mode
        if index == o.SUPPORTED:
            return self._supported
        if index == o.CONTROLWORD:
            return self._cw
        if index == o.ERROR_REGISTER:
            return self._error_register()
        if index == o.ERROR_CODE:
            return self._fault_code
        if index in o.AXIS_OBJECTS and index != o.TARGET_VELOCITY:
            for ax in self._axes.values():
                if ax.subs.get(index) == subindex:
                    d = ax.driver
                    u = ax.units
                    if index == o.POSITION:
                        return u.position(d.estimator.count * d._rad_per_count)
                    if index == o.VELOCITY:
                        return u.velocity(d.speed_rad_s)
                    return u.torque(d.current_measured_a * d._nm_per_a)
            return 0
        return None

    def _error_register(self) -> int:
        if self.state not in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            return 0
        return next((reg for code, reg in [*o.EMCY_CODES.values(), o.EMCY_HEARTBEAT] if code == self._fault_code), 0x01)

    # --- the power state machine --------------------------------------------------------------------
    def _controlword(self, word: int) -> None:
        edge = bool(word & 0x80) and not self._cw & 0x80
        self._cw = word
        s = self.state
        if s in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            if edge and s == State.FAULT:
                self._fault_reset()
            return
        cmd = o.decode_controlword(word)
        if s == State.SWITCH_ON_DISABLED:
            if cmd == CW.SHUTDOWN:
                self._to(State.READY_TO_SWITCH_ON)
        elif s == State.READY_TO_SWITCH_ON:
            if cmd == CW.SWITCH_ON:
                self._to(State.SWITCHED_ON)
            elif cmd == CW.ENABLE_OPERATION:
                self._to(State.OPERATION_ENABLED)
            elif cmd in (CW.DISABLE_VOLTAGE, CW.QUICK_STOP):
                self._to(State.SWITCH_ON_DISABLED)
        elif s == State.SWITCHED_ON:
            if cmd == CW.ENABLE_OPERATION:
                self._to(State.OPERATION_ENABLED)
            elif cmd == CW.SHUTDOWN:
                self._to(State.READY_TO_SWITCH_ON)
            elif cmd in (CW.DISABLE_VOLTAGE, CW.QUICK_STOP):
                self._to(State.SWITCH_ON_DISABLED)
        elif s == State.OPERATION_ENABLED:
            if cmd == CW.SWITCH_ON:
                self._to(State.SWITCHED_ON)
            elif cmd == CW.SHUTDOWN:
                self._to(State.READY_TO_SWITCH_ON)
            elif cmd == CW.DISABLE_VOLTAGE:
                self._to(State.SWITCH_ON_DISABLED)
            elif cmd == CW.QUICK_STOP:
                self.quick_stop()
        elif s == State.QUICK_STOP_ACTIVE:
            if cmd == CW.DISABLE_VOLTAGE:
                self._to(State.SWITCH_ON_DISABLED)
            elif cmd == CW.ENABLE_OPERATION and self._qs_option() in (5, 6, 7, 8):
                self._to(State.OPERATION_ENABLED)

    def _qs_option(self) -> int:
        v = self._setting(o.QUICK_STOP_OPTION, 2)
        return v - 0x10000 if v & 0x8000 else v

    def _to(self, state: State) -> None:
        old = self.state
        if state == old:
            return
        self.state = state
        log.info("%s: %s -> %s", self.driver.name, old.name, state.name)
        if state == State.OPERATION_ENABLED:
            for ax in self.axes().values():
                ax.cmd_rad_s = ax.driver.speed_rad_s if self.mode == o.PV else 0.0
                if not ax.driver.enable():
                    self._check_faults()
                    return
        elif old in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE) and state not in (
                State.FAULT_REACTION_ACTIVE, State.FAULT):
            for ax in self.axes().values():
                ax.driver.disable()
                ax.cmd_rad_s = 0.0

    def quick_stop(self) -> None:
        """Transition 11: the quick stop option 0x605A says how."""
        opt = self._qs_option()
        if opt == 0:
            self._to(State.SWITCH_ON_DISABLED)       # disable drive function: coast
            return
        self.state = State.QUICK_STOP_ACTIVE
        self._qs_hold = False
        self._zero_since = self._rest_since = None
        log.info("%s: QUICK STOP ACTIVE (option %d)", self.driver.name, opt)

    def _fault_reset(self) -> None:
        for ax in self.axes().values():
            ax.driver.clear_errors()
        if any(ax.driver.state == DriverState.FAULT for ax in self.axes().values()):
            return
        self._dev_fault = None
        self._fault_code = 0
        self.state = State.SWITCH_ON_DISABLED
        log.info("%s: fault reset, SWITCH ON DISABLED", self.driver.name)
        self.local.emcy.reset(0)
        self.emcy_log.append((self.driver._now, 0))

    def _check_faults(self) -> None:
        """A driver fault: FAULT REACTION ACTIVE (with its EMCY), FAULT once the wheels stopped."""
        s = self.state
        faulted = [ax.driver for ax in self.axes().values() if ax.driver.state == DriverState.FAULT]
        if (faulted or self._dev_fault) and s not in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            code, reg = self._dev_fault or self._fault_emcy(faulted[0].errors)
            self._fault_code = code
            self.state = State.FAULT_REACTION_ACTIVE
            log.warning("%s: FAULT REACTION ACTIVE, EMCY 0x%04X", self.driver.name, code)
            self._emcy(code, reg)
            for ax in self.axes().values():
                if ax.driver.state != DriverState.FAULT:
                    ax.driver.quick_stop()    # the node's other axes stop under control too
        if self.state == State.FAULT_REACTION_ACTIVE and not any(d._braking for d in faulted):
            self.state = State.FAULT
        if s == State.OPERATION_ENABLED and self.state == s:
            # the driver stopped by itself (its watchdog: no RPDO within the deadline)
            if any(ax.driver.state != DriverState.ENABLED for ax in self.axes().values()):
                if any(ax.driver.error for ax in self.axes().values()):
                    self._emcy(*o.EMCY_CODES["watchdog"])
                self._to(State.SWITCH_ON_DISABLED)

    @staticmethod
    def _fault_emcy(errors: tuple[str, ...]) -> tuple[int, int]:
        for name in o.EMCY_CODES:
            if name in errors:
                return o.EMCY_CODES[name]
        return 0x1000, 0x01

    def _emcy(self, code: int, register: int) -> None:
        self.emcy_count += 1
        self.emcy_log.append((self.driver._now, code))
        self.local.emcy.send(code, register)

    def statusword(self) -> int:
        s = self.state
        word = o.statusword_of(s)
        axes = self._axes.values()
        if s == State.OPERATION_ENABLED:
            win = self._setting(o.VELOCITY_WINDOW, 500)
            thr = self._setting(o.VELOCITY_THRESHOLD, 500)
            vels = [(ax.units.velocity(ax.driver.speed_rad_s), ax.target) for ax in axes]
            if self.mode in (o.PV, o.CSV) and all(abs(v - t) <= win for v, t in vels):
                word |= o.TARGET_REACHED
            if self.mode == o.PV and all(abs(v) <= thr for v, _t in vels):
                word |= o.BIT12
            if self.mode == o.CSV:
                word |= o.BIT12
        elif s == State.QUICK_STOP_ACTIVE and self._qs_hold:
            word |= o.TARGET_REACHED
        return word

    # --- the tick ---------------------------------------------------------------------------------------
    def _service(self, now: float) -> None:
        """Once per driver tick: boot-up, heartbeats, rebinding, faults, the profile generator,
        consumer heartbeats, event-driven TPDOs."""
        if self._bootup_due:
            self._bootup_due = False
            self._send_frame(ids.HEARTBEAT_BASE + self.node_id, b"\x00")
            self.nmt = o.NMT_PREOP
            self._bind()
            period = self._hb_period()
            self._hb_next = now + period if period > 0 else math.inf
        if getattr(self, "_pending_rebind", False):
            self._pending_rebind = False
            self._read_consumers()
            self._bind()
        if now + 1e-12 >= self._hb_next:
            self._send_frame(ids.HEARTBEAT_BASE + self.node_id, bytes((self.nmt,)))
            period = self._hb_period()
            self._hb_next = self._hb_next + period if period > 0 else math.inf
            if self._hb_next <= now:
                self._hb_next = now + period
        self._check_faults()
        self._generate(self.driver.period_s, now)
        self._watch_consumers(now)
        if self.nmt == o.NMT_OPERATIONAL and self._event_tpdos:
            changed = self._statusword_changed()
            for p in self.tpdo_maps:
                if not p.valid or p.trans_type < 254:
                    continue
                n = p.number
                if changed:
                    self._tpdo_event[n] = True       # sent once the inhibit time allows
                due = p.event_timer_s > 0 and now + 1e-12 >= self._tpdo_next[n]
                if (due or self._tpdo_event[n]) and now + 1e-12 >= self._tpdo_last[n] + p.inhibit_s:
                    self._send_tpdo(p)

    def _statusword_changed(self) -> bool:
        sw = self.statusword()
        if sw != self._last_sw:
            self._last_sw = sw
            self._sw_changed = True
        changed, self._sw_changed = self._sw_changed, False
        return changed

    def _generate(self, dt: float, now: float) -> None:
        """The velocity the drive commands each axis: the target along the profile ramps (PV), at
        once (CSV), or to zero along the quick stop deceleration."""
        s = self.state
        if s not in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
            return
        qs = s == State.QUICK_STOP_ACTIVE
        opt = self._qs_option() if qs else 0
        at_rest = True
        zero = True
        for ax in self.axes().values():
            d = ax.driver
            u = ax.units
            if qs:
                rate = self._rate(o.QS_DECEL if opt in (2, 6) else o.DECEL, u)
                target = 0.0
            elif self.mode == o.PV:
                target = u.wheel_rad_s(ax.target)
                speeding_up = abs(target) > abs(ax.cmd_rad_s) and target * ax.cmd_rad_s >= 0.0
                rate = self._rate(o.ACCEL if speeding_up else o.DECEL, u)
            elif self.mode == o.CSV:
                target, rate = u.wheel_rad_s(ax.target), math.inf
            else:
                target, rate = 0.0, math.inf       # no mode: hold zero
            step = rate * dt
            v = ax.cmd_rad_s
            ff = 0.0
            if abs(target - v) <= step:
                v = target
            else:
                v += math.copysign(step, target - v)
                ff = math.copysign(ax.inertia * rate, target - v)   # the ramp's own acceleration
            ax.cmd_rad_s = v
            if d.state == DriverState.ENABLED:
                d.setpoint_clamped(v, ff)
            if v != 0.0:
                zero = False
            if v != 0.0 or abs(d.speed_rad_s) > 2.0 * d.speed_resolution_rad_s + 0.05:
                at_rest = False
        if not qs:
            return
        # every wheel holds zero until the robot is at rest (STOP_SETTLE_S in the zero band), as
        # the drivers' own stop ramp does: a Mecanum diagonal turns only two wheels
        if not zero:
            self._zero_since = self._rest_since = None
        else:
            if self._zero_since is None:
                self._zero_since = now
            if not at_rest:
                self._rest_since = None
            elif self._rest_since is None:
                self._rest_since = now
        settled = (self._rest_since is not None and now - self._rest_since >= STOP_SETTLE_S - 1e-9) or (
            self._zero_since is not None and now - self._zero_since >= STOP_HOLD_MAX_S - 1e-9)
        if settled and not self._qs_hold:
            if opt in (1, 2):
                self._to(State.SWITCH_ON_DISABLED)
            else:
                self._qs_hold = True

    def _rate(self, index: int, u: AxisUnits) -> float:
        """An acceleration object (velocity units / s) as wheel rad/s²; 0 or absent: at once."""
        if index not in self.od:
            return math.inf
        r = self._setting(index, 0)
        return r / u.vel_per_rad_s if r > 0 else math.inf

    def _watch_consumers(self, now: float) -> None:
        for node, last in list(self._hb_seen.items()):
            limit = self._consumed.get(node)
            if limit is None or now - last <= limit + 1e-12:
                continue
            del self._hb_seen[node]          # watched again from its next heartbeat
            log.warning("%s: heartbeat of node %d lost (%.0f ms)", self.driver.name, node, limit * 1e3)
            self._emcy(*o.EMCY_HEARTBEAT)
            if self.state not in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
                continue
            try:
                opt = struct.unpack("<h", self.local.get_data(o.ABORT_OPTION, 0))[0]
            except (SdoAbortedError, KeyError):
                opt = 1
            if opt == 1:
                self._dev_fault = o.EMCY_HEARTBEAT
                for ax in self.axes().values():
                    ax.driver.estop()      # a latched fault, stopped as the e-stop's stop mode says
                self._check_faults()
            elif opt == 2:
                self._to(State.SWITCH_ON_DISABLED)
            elif opt == 3 and self.state == State.OPERATION_ENABLED:
                self.quick_stop()

    # --- frames out ----------------------------------------------------------------------------------
    def _send_tpdo(self, p: Pdo) -> None:
        now = self.driver._now
        self._tpdo_last[p.number] = now
        self._tpdo_event[p.number] = False
        if p.event_timer_s > 0:
            self._tpdo_next[p.number] = now + p.event_timer_s
        self._send_frame(p.cob_id, p.pack(self.local))

    def _send_frame(self, can_id: int, data: bytes) -> None:
        drv = self.driver
        if can_id == ids.SDO_TX_BASE + self.node_id:
            self._sdo_resp = data[0]
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False, timestamp=drv._now)
        try:
            drv.bus.send(msg)
        except (can.CanError, OSError) as exc:
            drv.tx_errors += 1
            log.debug("%s: send 0x%03x failed: %s", drv.name, can_id, exc)
            return
        drv.tx_frames += 1

    def on_clear_errors(self) -> None:
        """Nothing to restart: the node's counters are CANopen's own."""


_NMT_NAMES = {o.NMT_BOOTUP: "INITIALISING", o.NMT_STOPPED: "STOPPED", o.NMT_OPERATIONAL: "OPERATIONAL",
              o.NMT_PREOP: "PRE-OPERATIONAL"}
