"""holocart.dbc for the motion controller's side of the drivers: setpoints and commands out, feedback in.

Out: wheel setpoints every tick, packed (`WheelSetpoints_<g>`, two wheel slots per frame) or one
`WheelSetpoint_<node>` per wheel, as `bus.protocol.setpoints` says; `DriverCommand` to ALL for the
lifecycle's driver commands. In: `DriverFeedback_<node>` (the 24-bit position counter is unwrapped
here, frame by frame, into counts since the first frame) and `DriverHeartbeat_<node>` (recorded:
supervision uses the faster feedback frames).
"""

from __future__ import annotations

import math
from functools import partial
from typing import TYPE_CHECKING

import can

from holocart.bus.codec import Protocol
from holocart.bus.hostframes import holocart_protocol
from holocart.firmware.config import RobotConfig
from holocart.firmware.controller.lifecycle import DriverCommand
from holocart.firmware.driver.lifecycle import DriverState
from holocart.firmware.errors import ProtocolError

if TYPE_CHECKING:
    from holocart.firmware.controller.node import MotionController

__all__ = ["HolocartDriverClient"]


class HolocartDriverClient:
    """Binds a MotionController's driver side to holocart.dbc (see the module docstring)."""

    @staticmethod
    def protocol(cfg: RobotConfig) -> Protocol:
        return holocart_protocol(cfg.host_id_base)

    @staticmethod
    def frame_ids(cfg: RobotConfig, what: str, slot: int) -> tuple[int, ...]:
        """setpoint: the packed group or per-wheel frame carrying the slot; feedback, heartbeat:
        DriverFeedback_<node>, DriverHeartbeat_<node>."""
        p = holocart_protocol(cfg.host_id_base)
        node = cfg.wheels[slot].node_id
        if what == "setpoint":
            if cfg.bus.protocol.setpoints == "packed":
                return tuple(c.frame_id for c in p.kind("WheelSetpoints") if f"speed_{slot}" in c.signal_names)
            return (p.node("WheelSetpoint", node).frame_id,)
        kind = {"feedback": "DriverFeedback", "heartbeat": "DriverHeartbeat"}[what]
        return (p.node(kind, node).frame_id,)

    @staticmethod
    def setpoint_messages(cfg: RobotConfig, slots: list[int], speed_rad_s: float) -> list[can.Message]:
        """The setpoint frames carrying these slots, every speed in them `speed_rad_s`, every torque 0."""
        p = holocart_protocol(cfg.host_id_base)
        ids = sorted({i for s in slots for i in HolocartDriverClient.frame_ids(cfg, "setpoint", s)})
        out = []
        for fid in ids:
            c = p.by_id(fid)
            assert c is not None
            vals = [speed_rad_s if n.startswith("speed") else 0.0 for n in c.signal_names]
            out.append(c.message_seq(vals))
        return out

    def __init__(self, ctl: MotionController, cfg: RobotConfig):
        self.ctl = ctl
        proto = ctl.proto
        n = ctl.n
        fb = ctl.feedback

        # --- driver commands ----------------------------------------------------------------------
        dcmd = self._dcmd = proto["DriverCommand"]
        self._dcmd_node_i = dcmd.signal_names.index("node")
        self._dcmd_cmd_i = dcmd.signal_names.index("command")
        codes = proto.names(dcmd.name, "command")
        try:
            self._codes = {c: codes[c.value] for c in DriverCommand}
            self._all_nodes = proto.names(dcmd.name, "node")["ALL"]
        except KeyError as exc:
            raise ProtocolError(f"{dcmd.name}: the DBC's VAL_ tables lack {exc}") from None
        self._dcmd_vals = [0] * len(dcmd.signal_names)
        self._dcmd_vals[self._dcmd_node_i] = self._all_nodes

        # --- feedback, per wheel slot -------------------------------------------------------------
        fb0 = proto.node("DriverFeedback", cfg.wheels[0].node_id)
        wire_states = proto.names(fb0.name, "state")
        try:
            self._states = {wire_states[s.name]: s for s in DriverState}
        except KeyError as exc:
            raise ProtocolError(f"{fb0.name}.state VAL_ table lacks {exc}") from None
        self._fb_i = tuple(fb0.signal_names.index(s) for s in ("position", "speed", "current", "state", "error"))
        pos = fb0.signal("position")
        self._pos_mod = 1 << pos.length
        self._pos_half = self._pos_mod >> 1
        self._last_raw: list[int | None] = [None] * n
        for slot, w in enumerate(cfg.wheels):
            c = proto.node("DriverFeedback", w.node_id)
            if c.signal_names != fb0.signal_names:
                raise ProtocolError(f"{c.name} and {fb0.name} have different signals")
            ctl.handlers[c.frame_id] = partial(self._on_feedback, slot)
            hb_name = f"DriverHeartbeat_{w.node_id}"
            if hb_name in proto:
                hb = proto[hb_name]
                hbi = (hb.signal_names.index("state"), hb.signal_names.index("error"))
                ctl.handlers[hb.frame_id] = partial(self._on_heartbeat, slot, hbi)
            fb.rad_per_unit[slot] = 2.0 * math.pi / cfg.wheel_motor(slot).counts_per_wheel_rev

        # --- setpoint frames ----------------------------------------------------------------------
        # rows: (codec, values list, ((value index, slot, is_torque), ...))
        rows = []
        if cfg.bus.protocol.setpoints == "packed":
            covered: set[int] = set()
            for c in proto.kind("WheelSetpoints"):
                fill = []
                for i, sname in enumerate(c.signal_names):
                    kind, _, idx = sname.rpartition("_")
                    if kind not in ("speed", "torque") or not idx.isdigit():
                        raise ProtocolError(f"{c.name}: unexpected signal {sname}")
                    fill.append((i, int(idx), kind == "torque"))
                slots = {s for _, s, _ in fill}
                if not any(s < n for s in slots):
                    continue  # a group whose wheels this robot does not have
                covered |= slots
                rows.append((c, [0.0] * len(c.signal_names), tuple(fill)))
            missing = [s for s in range(n) if s not in covered]
            if missing:
                raise ProtocolError(f"packed setpoints: no WheelSetpoints frame carries wheel slots {missing}")
        else:
            for slot, w in enumerate(cfg.wheels):
                c = proto.node("WheelSetpoint", w.node_id)
                rows.append((c, [0.0] * len(c.signal_names),
                             ((c.signal_names.index("speed"), slot, False),
                              (c.signal_names.index("torque"), slot, True))))
        # per frame: (codec, values, ((value index, is_torque, slot), ...)); slots beyond the
        # robot's wheels stay 0.0
        self._rows = tuple((c, vals, tuple((vi, is_tq, slot) for vi, slot, is_tq in fill if slot < n))
                           for c, vals, fill in rows)
        ctl.tx_ids = ctl.tx_ids | {c.frame_id for c, _v, _f in self._rows} | {dcmd.frame_id}

    # --- in --------------------------------------------------------------------------------------
    def _on_feedback(self, slot: int, v: tuple, _t: float = 0.0) -> None:
        i = self._fb_i
        state = self._states.get(v[i[3]])
        ctl = self.ctl
        if state is None:
            ctl.rejected["bad_value"] += 1
            return
        fb = ctl.feedback
        raw = v[i[0]]
        last = self._last_raw[slot]
        if last is None:
            fb.pos[slot] = raw
        else:
            fb.pos[slot] += (raw - last + self._pos_half) % self._pos_mod - self._pos_half
        self._last_raw[slot] = raw
        fb.speed[slot] = v[i[1]]
        fb.speed_new = True
        fb.current[slot] = v[i[2]]
        fb.state[slot] = state
        fb.error[slot] = v[i[4]]
        fb.time[slot] = ctl.rx_now
        fb.count[slot] += 1

    def _on_heartbeat(self, slot: int, idx: tuple[int, int], v: tuple, _t: float) -> None:
        fb = self.ctl.feedback
        fb.hb_state[slot] = v[idx[0]]
        fb.hb_error[slot] = v[idx[1]]

    # --- out -------------------------------------------------------------------------------------
    def send_setpoints(self, speeds: list[float], torques: list[float], now: float) -> bool:
        """Every setpoint frame of this tick; False if any could not be sent."""
        ok = True
        send = self.ctl.send
        for c, vals, fill in self._rows:
            for vi, is_tq, slot in fill:
                vals[vi] = torques[slot] if is_tq else speeds[slot]
            if not send(c, vals, now):
                ok = False
        return ok

    def on_estop(self, now: float) -> None:
        """Nothing to do: holocart's drivers hear the EStop frame themselves."""

    def send_commands(self, commands: list[DriverCommand], now: float) -> None:
        """DriverCommand(ALL, ...) for each, in order."""
        dv = self._dcmd_vals
        ci = self._dcmd_cmd_i
        for cmd in commands:
            dv[ci] = self._codes[cmd]
            self.ctl.send(self._dcmd, dv, now)
