"""CANopen CiA 402 for the motion controller's side of the drivers: the CANopen master of real or
emulated CiA 402 drives, from the drives' EDS (`drivers.cia402.eds`).

Nothing here waits: every step is a frame sent in the controller's tick, every answer a frame the
receive handler stores.

- Boot, per node: NMT reset communication, the boot-up awaited (`boot_timeout_s`, then again),
  identity (0x1018 vendor and product) checked against the EDS, then expedited SDO downloads, one in
  flight per node: modes of operation (0x6060), quick stop and abort connection options (0x605A,
  0x6007), the PDO maps (below) with RPDO1's event timer = `drivers.watchdog_timeout_s` (the drive's
  RPDO deadline), 0x1017 and 0x1016; only objects and sub-indices the EDS has (a vendor's leaves
  optional ones out). Communication objects whose EDS value is already what the master wants are not
  written: a reset communication has just restored them (what keeps the boot of holocart's own
  drives within a few SYNC periods). Then NMT start. A boot-up from a started node (it rebooted)
  restarts its boot; an SDO abort is logged and the node's boot fails (its wheels report FAULT with
  the abort's code).
- The PDO maps, packed in order into as few PDOs of at most 8 bytes (and of at most as many entries
  as the EDS's mapping record has) as the objects need (`pdo_layout`): RPDOs controlword 0x6040 and
  target velocity 0x60FF per channel; TPDOs on every SYNC: statusword 0x6041, mode display 0x6061,
  velocity 0x606C, position 0x6064 and torque 0x6077 (if the EDS has it) per channel. RPDOs are
  event-driven in profile velocity, synchronous (type 1) in cyclic synchronous velocity.
- Every SYNC period (`sync_period_ms`): the RPDOs of every started node, then SYNC (0x080). The
  master's heartbeat (0x700 + `master_node_id`, state operational) every `master_heartbeat_ms`.
- The power state machine, one transition per SYNC period as the statusword says: ENABLE steps to
  OPERATION ENABLED (shutdown, switch on, enable operation; an ENABLE during the power-up boot waits
  for it: supervision is re-armed while a node's first boot lasts, at most `boot_timeout_s` after
  the ENABLE); DISABLE is shutdown (READY TO SWITCH ON: no torque); QUICK_STOP and the e-stop are
  the quick stop command (0x605A says how the drive stops); CLEAR_ERRORS (the controller's RESET) is
  controlword 0 then the rising edge of bit 7.
- In: TPDOs (positions unwrapped from int32, odometry in device position units), EMCY (the code
  is the wheel's error word until an error reset EMCY, and is logged with CANopen's description),
  heartbeats (status; a node not OPERATIONAL reports DISABLED). Supervision: a heartbeat older
  than 3 heartbeat periods or TPDOs older than `controller.feedback_timeout_s` is
  FEEDBACK_TIMEOUT, an EMCY or FAULT statusword is DRIVER_ERROR, a drive not in OPERATION
  ENABLED in ACTIVE is DRIVER_DISABLED.
"""

from __future__ import annotations

import logging
import struct
from collections import deque
from dataclasses import dataclass
from functools import partial
from typing import TYPE_CHECKING, Any

import can
from canopen.emcy import EmcyError

from holocart.bus import canopen_ids as ids
from holocart.bus.codec import Protocol
from holocart.bus.hostframes import host_protocol
from holocart.firmware.config import RobotConfig
from holocart.firmware.controller.lifecycle import DriverCommand
from holocart.firmware.driver.lifecycle import DriverState
from holocart.firmware.errors import ProtocolError
from holocart.firmware.profiles.cia402 import objects as o
from holocart.firmware.profiles.cia402.objects import CW, State
from holocart.firmware.profiles.cia402.pdo import INVALID
from holocart.firmware.profiles.cia402.units import AxisUnits, quick_stop_decel

if TYPE_CHECKING:
    from canopen import objectdictionary as od

    from holocart.firmware.controller.node import MotionController

log = logging.getLogger(__name__)

__all__ = ["Cia402DriverClient", "PdoPlan", "pdo_layout", "HEARTBEAT_PERIODS"]

#: a heartbeat older than this many heartbeat periods means the node is silent
HEARTBEAT_PERIODS = 3.0
_ENABLE, _DISABLE, _QUICK = "enable", "disable", "quick_stop"

#: an entry: (index, sub-index, bytes, wheel slot or None)
Entry = tuple[int, int, int, "int | None"]


@dataclass(frozen=True)
class PdoPlan:
    """The master's PDOs of one node: what it maps and where."""

    node_id: int
    slots: dict[int, int]                          # channel -> wheel slot
    rpdos: tuple[tuple[int, tuple[Entry, ...]], ...]   # (COB-ID, entries) of RPDO1..
    tpdos: tuple[tuple[int, tuple[Entry, ...]], ...]
    n_rpdo: int                                    # PDOs the EDS has
    n_tpdo: int


def _pack(objs: list[Entry], caps: list[int]) -> list[list[Entry]]:
    """The objects in order into PDOs of at most 8 bytes and of at most caps[k] entries (the
    mapping record's sub-indices in the EDS; a vendor's may have fewer than 8)."""
    out: list[list[Entry]] = [[]]
    for e in objs:
        cur = out[-1]
        cap = caps[len(out) - 1] if len(out) <= len(caps) else 8
        if cur and (sum(x[2] for x in cur) + e[2] > 8 or len(cur) >= cap):
            out.append([])
        out[-1].append(e)
    return out


def _capacities(d: od.ObjectDictionary, map_base: int) -> list[int]:
    """Per PDO the number of mapping entries its mapping record (map_base + k) has in the EDS."""
    from canopen import objectdictionary as odm

    caps = []
    for k in range(512):
        obj = d.get(map_base + k)
        if obj is None or isinstance(obj, odm.ODVariable):
            break
        caps.append(sum(1 for s in range(1, 65) if s in obj))
    return caps


def _has(d: od.ObjectDictionary, index: int, sub: int) -> bool:
    """The EDS defines this object (and sub-index): what a master may write."""
    from canopen import objectdictionary as odm

    obj = d.get(index)
    return obj is not None and (isinstance(obj, odm.ODVariable) or sub in obj)


def _eds(cfg: RobotConfig, node_id: int) -> od.ObjectDictionary:
    c = cfg.drivers.cia402
    d = o.load_od(c.eds_path(), node_id, c.channels_per_node)
    o.check_mode(d, c.eds_path(), c.mode_code)
    return d


def pdo_layout(cfg: RobotConfig) -> list[PdoPlan]:
    """Per node (in node id order) the PDOs the master configures."""
    nodes: dict[int, dict[int, int]] = {}
    for slot, w in enumerate(cfg.wheels):
        nodes.setdefault(w.node_id, {})[w.channel] = slot
    out = []
    for node_id in sorted(nodes):
        d = _eds(cfg, node_id)
        chans = sorted(nodes[node_id].items())
        r: list[Entry] = [(o.CONTROLWORD, 0, 2, None)]
        r += [(o.TARGET_VELOCITY, o.axis_sub(d, o.TARGET_VELOCITY, ch), 4, slot) for ch, slot in chans]
        t: list[Entry] = [(o.STATUSWORD, 0, 2, None), (o.MODE_DISPLAY, 0, 1, None)]
        for index, size in ((o.VELOCITY, 4), (o.POSITION, 4), (o.TORQUE, 2)):
            if index in d:
                t += [(index, o.axis_sub(d, index, ch), size, slot) for ch, slot in chans]
        n_r = sum(1 for k in range(512) if o.RPDO_COM + k in d)
        n_t = sum(1 for k in range(512) if o.TPDO_COM + k in d)
        r_caps, t_caps = _capacities(d, o.RPDO_MAP)[:n_r], _capacities(d, o.TPDO_MAP)[:n_t]
        empty = [f"0x{base + k:04X}" for base, caps in ((o.RPDO_MAP, r_caps), (o.TPDO_MAP, t_caps))
                 for k, cap in enumerate(caps) if cap == 0]
        if empty:
            raise ProtocolError(f"{cfg.drivers.cia402.eds_path()}: the PDO mapping record {empty[0]} has no "
                                "mapping entries (sub-index 1..)")
        rp, tp = _pack(r, r_caps), _pack(t, t_caps)
        if len(rp) > min(n_r, len(r_caps)) or len(tp) > min(n_t, len(t_caps)):
            raise ProtocolError(f"{cfg.drivers.cia402.eds_path()}: node {node_id} needs {len(rp)} RPDOs and "
                                f"{len(tp)} TPDOs (mapping records of {r_caps} and {t_caps} entries), the EDS "
                                f"has {min(n_r, len(r_caps))} and {min(n_t, len(t_caps))}")
        out.append(PdoPlan(node_id, dict(chans),
                           tuple((ids.rpdo_cob(k + 1, node_id), tuple(e)) for k, e in enumerate(rp)),
                           tuple((ids.tpdo_cob(k + 1, node_id), tuple(e)) for k, e in enumerate(tp)),
                           n_r, n_t))
    return out


def _default(d: od.ObjectDictionary, index: int, sub: int) -> int | None:
    """The EDS value of an object (what a reset restores), or None if it has none."""
    if index not in d:
        return None
    from canopen import objectdictionary as odm

    obj = d[index]
    if not isinstance(obj, odm.ODVariable):
        if sub not in obj:
            return None
        obj = obj[sub]
    v = obj.value if obj.value is not None else obj.default
    return int(v) if isinstance(v, int) else None


class _Node:
    """The master's view of one drive: its boot, its SDO queue, its state."""

    def __init__(self, plan: PdoPlan, d: od.ObjectDictionary):
        self.plan = plan
        self.id = plan.node_id
        self.od = d
        self.phase = "reset"           # reset -> boot -> config -> run | failed
        self.deadline = 0.0
        self.sdo: deque[tuple[str, int, int, bytes]] = deque()   # ("w" / "r", index, sub, data)
        self.in_flight: tuple[str, int, int, bytes] | None = None
        self.statusword: int | None = None
        self.state: State | None = None
        self.want = _DISABLE
        self.reset_steps = 0           # fault reset: 2 = send 0, 1 = send 0x80
        self.emcy = 0
        self.last_raw: dict[int, int] = {}
        self.boots = 0
        self.started = False           # started once since power-up (its first boot is over)
        self.sdo_done = 0              # SDO transfers answered since the boot-up


class Cia402DriverClient:
    """Binds a MotionController's driver side to CiA 402 drives (see the module docstring)."""

    @staticmethod
    def protocol(cfg: RobotConfig) -> Protocol:
        return host_protocol(cfg.host_id_base)

    @staticmethod
    def frame_ids(cfg: RobotConfig, what: str, slot: int) -> tuple[int, ...]:
        """setpoint: the RPDO carrying the wheel's target velocity; feedback: the TPDO carrying its
        velocity; heartbeat: its node's heartbeat."""
        w = cfg.wheels[slot]
        if what == "heartbeat":
            return (ids.HEARTBEAT_BASE + w.node_id,)
        plan = next(p for p in pdo_layout(cfg) if p.node_id == w.node_id)
        if what == "setpoint":
            return tuple(cob for cob, ents in plan.rpdos if any(e[3] == slot for e in ents))
        return tuple(cob for cob, ents in plan.tpdos if any(e[0] == o.VELOCITY and e[3] == slot for e in ents))

    @staticmethod
    def setpoint_messages(cfg: RobotConfig, slots: list[int], speed_rad_s: float) -> list[can.Message]:
        """The RPDOs carrying these wheels' target velocity, with `speed_rad_s` for them (0 for a
        node's other channel) and controlword enable operation."""
        out = []
        for plan in pdo_layout(cfg):
            for cob, ents in plan.rpdos:
                if not any(e[3] in slots for e in ents):
                    continue
                data = b""
                for index, _sub, size, slot in ents:
                    if index == o.CONTROLWORD:
                        data += struct.pack("<H", CW.ENABLE_OPERATION)
                    else:
                        v = AxisUnits(cfg, slot).velocity(speed_rad_s) if slot in slots else 0
                        data += struct.pack("<i", v)
                out.append(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
        return sorted(out, key=lambda m: m.arbitration_id)

    def __init__(self, ctl: MotionController, cfg: RobotConfig):
        self.ctl = ctl
        self.cfg = cfg
        c = self.ccfg = cfg.drivers.cia402
        self.period_s = c.sync_period_ms / 1000.0
        if self.period_s >= cfg.controller.feedback_timeout_s:
            raise ProtocolError(f"controller.feedback_timeout_s {cfg.controller.feedback_timeout_s:g} s: must be "
                                f"longer than the SYNC period (drivers.cia402.sync_period_ms {c.sync_period_ms:g})")
        self.units = [AxisUnits(cfg, i) for i in range(ctl.n)]
        self.plans = pdo_layout(cfg)
        self.nodes = [_Node(p, _eds(cfg, p.node_id)) for p in self.plans]
        if not all(_has(n.od, o.RPDO_COM, 5) for n in self.nodes):
            log.warning("%s: %s has no RPDO1 event timer (0x1400:5): the drives get no RPDO deadline from the "
                        "master (only their heartbeat consumer 0x1016 watches it)", ctl.name, c.eds_path())
        self._node_of_slot = {slot: n for n in self.nodes for slot in n.plan.slots.values()}
        fb = ctl.feedback
        for slot in range(ctl.n):
            fb.rad_per_unit[slot] = 1.0 / self.units[slot].pos_per_rad
        tx = {ids.NMT, ids.SYNC, ids.HEARTBEAT_BASE + c.master_node_id}
        for n in self.nodes:
            nid = n.id
            for cob, ents in n.plan.tpdos:
                ctl.raw_handlers[cob] = partial(self._on_tpdo, n, ents)
            ctl.raw_handlers[ids.EMCY_BASE + nid] = partial(self._on_emcy, n)
            ctl.raw_handlers[ids.HEARTBEAT_BASE + nid] = partial(self._on_heartbeat, n)
            ctl.raw_handlers[ids.SDO_TX_BASE + nid] = partial(self._on_sdo, n)
            tx |= {cob for cob, _e in n.plan.rpdos} | {ids.SDO_RX_BASE + nid}
        ctl.tx_ids = ctl.tx_ids | tx
        ctl.supervision.track_status(HEARTBEAT_PERIODS * c.heartbeat_ms / 1000.0)
        self._next_sync: float | None = None
        self._next_hb: float | None = None
        self._rx_trans = 1 if c.mode == "cyclic_sync_velocity" else 255
        self._speeds = [0.0] * ctl.n
        self.sdo_aborts: list[tuple[int, int, int, int]] = []   # (node, index, sub, code)
        self._enabled_at: float | None = None      # an ENABLE before every node's first start

    # --- boot ---------------------------------------------------------------------------------------
    def _config(self, n: _Node) -> None:
        """The SDO transfers that configure one node (after its boot-up)."""
        c = self.ccfg
        d = n.od
        q = n.sdo
        q.clear()
        n.sdo_done = 0
        for sub in (1, 2):
            if _default(d, o.IDENTITY, sub) is not None:
                q.append(("r", o.IDENTITY, sub, b""))

        def w(index: int, sub: int, value: int, fmt: str, comm: bool = False) -> None:
            if not _has(d, index, sub):
                return          # the drive does not have it (a vendor's EDS leaves optional ones out)
            if comm and _default(d, index, sub) == (value & ((1 << (8 * struct.calcsize(fmt))) - 1)):
                return          # a reset communication has just restored it
            q.append(("w", index, sub, struct.pack(fmt, value)))

        w(o.MODE, 0, c.mode_code, "<b")
        w(o.QUICK_STOP_OPTION, 0, c.quick_stop_option, "<h")
        w(o.ABORT_OPTION, 0, c.abort_connection_option, "<h")
        # the quick stop deceleration: the drivers' stop ramp (every wheel of a node shares it)
        slot0 = min(n.plan.slots.values())
        w(o.QS_DECEL, 0, quick_stop_decel(self.cfg, slot0), "<I")
        wd_ms = int(round(self.cfg.drivers.watchdog_timeout_s * 1000.0))
        for com, mp, plans, n_pdo, trans in ((o.RPDO_COM, o.RPDO_MAP, n.plan.rpdos, n.plan.n_rpdo, self._rx_trans),
                                             (o.TPDO_COM, o.TPDO_MAP, n.plan.tpdos, n.plan.n_tpdo, 1)):
            for k in range(n_pdo):
                if k >= len(plans):
                    cob = _default(d, com + k, 1)
                    if cob is not None and not cob & INVALID:
                        w(com + k, 1, cob | INVALID, "<I")
                    continue
                cob, ents = plans[k]
                words = [(index << 16) | (sub << 8) | (size * 8) for index, sub, size, _s in ents]
                same = (_default(d, mp + k, 0) == len(words)
                        and all(_default(d, mp + k, i + 1) == v for i, v in enumerate(words))
                        and _default(d, com + k, 1) == cob)
                if not same:
                    q.append(("w", com + k, 1, struct.pack("<I", cob | INVALID)))
                    q.append(("w", mp + k, 0, b"\0"))
                    for i, v in enumerate(words):
                        q.append(("w", mp + k, i + 1, struct.pack("<I", v)))
                    q.append(("w", mp + k, 0, bytes((len(words),))))
                w(com + k, 2, trans, "<B", comm=True)
                if com == o.RPDO_COM and k == 0:
                    w(com + k, 5, wd_ms, "<H", comm=True)
                if not same:
                    q.append(("w", com + k, 1, struct.pack("<I", cob)))
        w(o.PRODUCER_HB, 0, c.heartbeat_ms, "<H", comm=True)
        if c.heartbeat_consumer_ms:
            w(o.CONSUMER_HB, 1, (c.master_node_id << 16) | c.heartbeat_consumer_ms, "<I", comm=True)

    def _step_boot(self, n: _Node, now: float) -> None:
        send = self._send
        if n.phase == "reset":
            send(ids.NMT, bytes((0x82, n.id)), now)
            n.phase = "boot"
            n.deadline = now + self.ccfg.boot_timeout_s
        elif n.phase in ("boot", "config") and now >= n.deadline:
            log.warning("%s: CANopen node %d: no %s within %.3g s, resetting it again", self.ctl.name, n.id,
                        "boot-up" if n.phase == "boot" else "SDO answer", self.ccfg.boot_timeout_s)
            n.phase = "reset"
            n.in_flight = None
        elif n.phase == "config" and n.in_flight is None:
            if n.sdo:
                kind, index, sub, data = n.in_flight = n.sdo.popleft()
                if kind == "r":
                    frame = struct.pack("<BHB4x", 0x40, index, sub)
                else:
                    frame = struct.pack("<BHB", 0x23 | ((4 - len(data)) << 2), index, sub) + data.ljust(4, b"\0")
                send(ids.SDO_RX_BASE + n.id, frame, now)
                n.deadline = now + self.ccfg.boot_timeout_s
            else:
                send(ids.NMT, bytes((0x01, n.id)), now)
                n.phase = "run"
                n.started = True
                log.info("%s: CANopen node %d configured and started", self.ctl.name, n.id)

    # --- in -------------------------------------------------------------------------------------------
    def _on_sdo(self, n: _Node, msg: can.Message) -> None:
        req = n.in_flight
        data = bytes(msg.data)
        if req is None or len(data) != 8:
            self.ctl.rx_ignored += 1
            return
        kind, index, sub, _payload = req
        cmd, r_index, r_sub = struct.unpack_from("<BHB", data)
        if (r_index, r_sub) != (index, sub):
            self.ctl.rx_ignored += 1
            return
        n.in_flight = None
        n.sdo_done += 1
        if cmd == 0x80:
            code = struct.unpack_from("<I", data, 4)[0]
            self.sdo_aborts.append((n.id, index, sub, code))
            log.error("%s: CANopen node %d: SDO %s 0x%04X:%d aborted, code 0x%08X", self.ctl.name, n.id,
                      "upload" if kind == "r" else "download", index, sub, code)
            self._fail(n, code & 0xFFFF or 0xFFFF)
            return
        if kind == "r":
            size = 4 - ((cmd >> 2) & 3) if cmd & 0x01 else 4
            value = int.from_bytes(data[4:4 + size], "little")
            want = _default(n.od, index, sub)
            if want is not None and want != value:
                log.error("%s: CANopen node %d: 0x%04X:%d is 0x%08X, the EDS says 0x%08X (another device?)",
                          self.ctl.name, n.id, index, sub, value, want)
                self._fail(n, 0xFF00)

    def _fail(self, n: _Node, code: int) -> None:
        n.phase = "failed"
        n.sdo.clear()
        n.emcy = code
        fb = self.ctl.feedback
        for slot in n.plan.slots.values():
            fb.error[slot] = code
            fb.state[slot] = DriverState.FAULT

    def _on_tpdo(self, n: _Node, ents: tuple[Entry, ...], msg: can.Message) -> None:
        ctl = self.ctl
        data = bytes(msg.data)
        if msg.is_remote_frame or len(data) < sum(e[2] for e in ents):
            ctl.rejected["bad_dlc"] += 1
            return
        fb = ctl.feedback
        now = ctl.rx_now
        pos = 0
        for index, _sub, size, slot in ents:
            raw = data[pos:pos + size]
            pos += size
            if index == o.STATUSWORD:
                sw = struct.unpack("<H", raw)[0]
                n.statusword = sw
                n.state = o.state_of(sw)
                st = (DriverState.ENABLED if n.state == State.OPERATION_ENABLED else
                      DriverState.FAULT if n.state in (State.FAULT, State.FAULT_REACTION_ACTIVE) else DriverState.DISABLED)
                for s in n.plan.slots.values():
                    fb.state[s] = st
            elif slot is None:
                continue
            elif index == o.VELOCITY:
                fb.speed[slot] = self.units[slot].wheel_rad_s(struct.unpack("<i", raw)[0])
                fb.speed_new = True
                fb.time[slot] = now
                fb.count[slot] += 1
            elif index == o.POSITION:
                v = struct.unpack("<i", raw)[0]
                last = n.last_raw.get(slot)
                if last is None:
                    fb.pos[slot] = self.units[slot].sign * v
                else:
                    step = (v - last + (1 << 31)) % (1 << 32) - (1 << 31)
                    fb.pos[slot] += self.units[slot].sign * step
                n.last_raw[slot] = v
            elif index == o.TORQUE:
                m = self.cfg.wheel_motor(slot)
                nm_per_a = m.torque_constant_nm_per_a * m.gear_ratio * m.gear_efficiency
                fb.current[slot] = self.units[slot].wheel_nm(struct.unpack("<h", raw)[0]) / nm_per_a

    def _on_emcy(self, n: _Node, msg: can.Message) -> None:
        data = bytes(msg.data)
        if len(data) != 8:
            self.ctl.rejected["bad_dlc"] += 1
            return
        code, register = struct.unpack_from("<HB", data)
        fb = self.ctl.feedback
        for slot in n.plan.slots.values():
            fb.error[slot] = code
        if code != n.emcy:
            if code:
                desc = EmcyError(code, register, data[3:], 0.0).get_desc()
                log.warning("%s: CANopen node %d EMCY 0x%04X (%s), error register 0x%02X", self.ctl.name, n.id,
                            code, desc, register)
            else:
                log.info("%s: CANopen node %d EMCY error reset", self.ctl.name, n.id)
        n.emcy = code

    def _on_heartbeat(self, n: _Node, msg: can.Message) -> None:
        data = bytes(msg.data)
        if len(data) != 1:
            self.ctl.rejected["bad_dlc"] += 1
            return
        ctl = self.ctl
        fb = ctl.feedback
        state = data[0] & 0x7F
        if state == o.NMT_BOOTUP:
            if n.phase == "boot":
                n.phase = "config"
                n.boots += 1
                self._config(n)
            elif n.phase in ("run", "config"):
                if n.phase == "run" or n.sdo_done:
                    log.warning("%s: CANopen node %d booted again (a reset): configuring it again", ctl.name, n.id)
                n.phase = "config"
                n.boots += 1
                n.in_flight = None
                n.last_raw.clear()
                self._config(n)
        for slot in n.plan.slots.values():
            fb.hb_state[slot] = state
            fb.status_time[slot] = ctl.rx_now
            if state != o.NMT_OPERATIONAL and fb.state[slot] == DriverState.ENABLED:
                fb.state[slot] = DriverState.DISABLED

    # --- out ------------------------------------------------------------------------------------------
    def _send(self, can_id: int, data: bytes, now: float) -> bool:
        ctl = self.ctl
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False, timestamp=now)
        try:
            ctl.bus.send(msg)
        except (can.CanError, OSError) as exc:
            ctl.tx_errors += 1
            log.debug("%s: send 0x%03x failed: %s", ctl.name, can_id, exc)
            return False
        ctl.tx_frames += 1
        return True

    def _controlword(self, n: _Node) -> int:
        if n.reset_steps:
            n.reset_steps -= 1
            return CW.FAULT_RESET if n.reset_steps == 0 else CW.DISABLE_VOLTAGE
        s = n.state
        if n.want == _QUICK:
            return CW.QUICK_STOP
        if n.want == _DISABLE:
            return CW.DISABLE_VOLTAGE if s == State.QUICK_STOP_ACTIVE else CW.SHUTDOWN
        if s in (None, State.NOT_READY, State.FAULT, State.FAULT_REACTION_ACTIVE, State.QUICK_STOP_ACTIVE):
            return CW.DISABLE_VOLTAGE
        if s == State.SWITCH_ON_DISABLED:
            return CW.SHUTDOWN
        if s == State.READY_TO_SWITCH_ON:
            return CW.SWITCH_ON
        return CW.ENABLE_OPERATION

    def send_setpoints(self, speeds: list[float], torques: list[float], now: float) -> bool:
        """Boot steps; every SYNC period the RPDOs of every started node, then SYNC; the master's
        heartbeat."""
        for n in self.nodes:
            if n.phase != "run":
                self._step_boot(n, now)
        if self._enabled_at is not None and self.ctl.state == self.ctl.ACTIVE:
            # an ENABLE during the power-up boot: while a node's first boot lasts (at most
            # boot_timeout_s after the ENABLE), supervision is re-armed before its feedback
            # timeout could trip on a node that cannot answer yet
            if now - self._enabled_at <= self.ccfg.boot_timeout_s and any(
                    not n.started and n.phase != "failed" for n in self.nodes):
                sup = self.ctl.supervision
                if now - sup.t_active >= 0.5 * sup.timeout_s:
                    sup.activated(now)
            else:
                self._enabled_at = None
        ok = True
        c = self.ccfg
        if self._next_hb is None or now + 1e-12 >= self._next_hb:
            if c.master_heartbeat_ms:
                self._send(ids.HEARTBEAT_BASE + c.master_node_id, bytes((o.NMT_OPERATIONAL,)), now)
                p = c.master_heartbeat_ms / 1000.0
                self._next_hb = now + p if self._next_hb is None or self._next_hb + p <= now else self._next_hb + p
        if self._next_sync is not None and now + 1e-12 < self._next_sync:
            return True
        self._next_sync = now + self.period_s if self._next_sync is None or self._next_sync + self.period_s <= now \
            else self._next_sync + self.period_s
        for n in self.nodes:
            if n.phase != "run":
                continue
            cw = self._controlword(n)
            for cob, ents in n.plan.rpdos:
                data = b""
                for index, _sub, _size, slot in ents:
                    if index == o.CONTROLWORD:
                        data += struct.pack("<H", cw)
                    else:
                        assert slot is not None
                        data += struct.pack("<i", self.units[slot].velocity(speeds[slot]))
                if not self._send(cob, data, now):
                    ok = False
        if not self._send(ids.SYNC, b"", now):
            ok = False
        return ok

    def on_estop(self, now: float) -> None:
        """Quick stop every drive (0x605A says how it stops), latched until CLEAR_ERRORS."""
        for n in self.nodes:
            n.want = _QUICK

    def send_commands(self, commands: list[DriverCommand], now: float) -> None:
        """What each command changes is sent with the next SYNC period's RPDOs."""
        for cmd in commands:
            for n in self.nodes:
                if cmd == DriverCommand.ENABLE:
                    n.want = _ENABLE
                    if self._enabled_at is None and not all(x.started for x in self.nodes):
                        self._enabled_at = now
                elif cmd == DriverCommand.DISABLE:
                    if n.want != _QUICK:
                        n.want = _DISABLE
                elif cmd == DriverCommand.QUICK_STOP:
                    n.want = _QUICK
                elif cmd == DriverCommand.CLEAR_ERRORS:
                    n.want = _DISABLE
                    n.reset_steps = 2
                    if n.phase == "failed":
                        n.phase = "reset"
                        n.emcy = 0
                        for slot in n.plan.slots.values():
                            self.ctl.feedback.error[slot] = 0

    def counters(self) -> dict[str, Any]:
        return {"boots": {n.id: n.boots for n in self.nodes}, "phase": {n.id: n.phase for n in self.nodes},
                "sdo_aborts": list(self.sdo_aborts)}
