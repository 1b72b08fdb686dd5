"""holocart.dbc's host frames for the motion controller: what a host (a user's program, `holocart
twist`, the bench) sends it and what it reports back.

In: `TwistCommand` (body or field frame, a rolling sequence number), `ControllerCommand` (ENABLE,
DISABLE, RESET) and `EStop`. Out: `ControllerState` at `controller.state_rate_hz`, `OdomPose` and
`OdomTwist` at `controller.odometry_rate_hz`. The lifecycle's states and fault flags are sent as
they are: the DBC's VAL_ tables carry the same names and values (checked at construction). The
state frame's counters (overruns, id clashes, rejected frames) roll over modulo 256; the last two
restart at RESET.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from holocart.bus.codec import Protocol
from holocart.bus.hostframes import holocart_protocol
from holocart.firmware.config import RobotConfig
from holocart.firmware.controller.lifecycle import ControllerEvent, ControllerFault, ControllerState
from holocart.firmware.errors import ProtocolError
from holocart.firmware.runtime.node import Periodic

if TYPE_CHECKING:
    from holocart.firmware.controller.node import MotionController

__all__ = ["HolocartHostWire"]

_STATE_SIGNALS = ("state", "saturated", "cmd_timeout", "fault", "drivers_ok", "last_seq", "overruns",
                  "id_clashes", "rejected")


class HolocartHostWire:
    """Binds a MotionController's host side to holocart.dbc (see the module docstring)."""

    @staticmethod
    def protocol(cfg: RobotConfig) -> Protocol:
        return holocart_protocol(cfg.host_id_base)

    def __init__(self, ctl: MotionController, cfg: RobotConfig):
        self.ctl = ctl
        proto = ctl.proto
        cc = cfg.controller
        st = self._st = proto["ControllerState"]
        if proto.names(st.name, "state") != {s.name: s.value for s in ControllerState}:
            raise ProtocolError(f"{st.name}.state: the VAL_ table {proto.choices(st.name, 'state')} is not the "
                                f"controller lifecycle's {[(s.value, s.name) for s in ControllerState]}")
        if proto.flags(st.name, "fault") != {f.name: f.value for f in ControllerFault}:
            raise ProtocolError(f"{st.name}.fault: the VAL_ table {proto.choices(st.name, 'fault')} is not the "
                                f"controller's fault flags {[(f.value, f.name) for f in ControllerFault]}")
        try:
            self._st_index = {s: st.signal_names.index(s) for s in _STATE_SIGNALS}
        except ValueError as exc:
            raise ProtocolError(f"{st.name}: {exc}") from None
        self._st_vals = [0] * len(st.signal_names)
        self._rejected_base = 0     # the wire counters count since the last RESET (they wrap)
        self._clash_base = 0

        cmd = proto["ControllerCommand"]
        self._cmd_i = cmd.signal_names.index("command")
        codes = proto.names(cmd.name, "command")
        try:
            self._events = {codes[e.value]: e for e in (ControllerEvent.ENABLE, ControllerEvent.DISABLE,
                                                        ControllerEvent.RESET)}
        except KeyError as exc:
            raise ProtocolError(f"{cmd.name}.command: the VAL_ table lacks {exc}") from None

        tw = proto["TwistCommand"]
        self._tw_i = tuple(tw.signal_names.index(s) for s in ("vx", "vy", "wz", "frame", "seq"))
        frames = proto.names(tw.name, "frame")
        self._frames = {frames["BODY"]: False, frames["FIELD"]: True}

        ctl.handlers[tw.frame_id] = self._on_twist
        ctl.handlers[cmd.frame_id] = self._on_command
        ctl.handlers[proto["EStop"].frame_id] = self._on_estop

        ctl.periodic.append(Periodic(st.name, 1.0 / cc.state_rate_hz, self._send_state))
        self._pose_c = proto["OdomPose"]
        self._pose_i = tuple(self._pose_c.signal_names.index(s) for s in ("x", "y", "heading"))
        self._pose_vals = [0.0] * len(self._pose_c.signal_names)
        self._otw_c = proto["OdomTwist"]
        self._otw_i = tuple(self._otw_c.signal_names.index(s) for s in ("vx", "vy", "wz", "slip"))
        self._otw_vals = [0.0] * len(self._otw_c.signal_names)
        ctl.periodic.append(Periodic(self._pose_c.name, 1.0 / cc.odometry_rate_hz, self._send_odom))
        ctl.tx_ids = ctl.tx_ids | {st.frame_id, self._pose_c.frame_id, self._otw_c.frame_id}

    # --- in --------------------------------------------------------------------------------------
    def _on_twist(self, v: tuple, _t: float) -> None:
        vx, vy, wz, frame, seq = (v[i] for i in self._tw_i)
        field = self._frames.get(frame)
        if field is None:
            self.ctl.rejected["bad_value"] += 1
            return
        self.ctl.on_twist(vx, vy, wz, field, seq)

    def _on_command(self, v: tuple, _t: float) -> None:
        event = self._events.get(v[self._cmd_i])
        if event is None:
            self.ctl.rejected["bad_command"] += 1
            return
        self.ctl.on_command(event)

    def _on_estop(self, _v: tuple, _t: float) -> None:
        self.ctl.on_estop()

    def on_reset(self) -> None:
        """RESET restarts the state frame's id-clash and rejected counters."""
        self._rejected_base = self.ctl.rejected_total
        self._clash_base = self.ctl.id_clashes

    # --- out -------------------------------------------------------------------------------------
    def _send_state(self, now: float) -> None:
        c = self.ctl
        v = self._st_vals
        i = self._st_index
        v[i["state"]] = c.state
        v[i["saturated"]] = 1 if c.saturated else 0
        v[i["cmd_timeout"]] = 1 if c.cmd_timeout else 0
        v[i["fault"]] = c.fault_bits
        v[i["drivers_ok"]] = c.drivers_ok
        v[i["last_seq"]] = c.last_seq
        v[i["overruns"]] = c.overruns                           # wrap modulo 256 (HcWrap)
        v[i["id_clashes"]] = c.id_clashes - self._clash_base
        v[i["rejected"]] = c.rejected_total - self._rejected_base
        c.send(self._st, v, now)

    def _send_odom(self, now: float) -> None:
        o = self.ctl.odometry
        v = self._pose_vals
        i = self._pose_i
        v[i[0]] = o.x
        v[i[1]] = o.y
        v[i[2]] = o.psi
        self.ctl.send(self._pose_c, v, now)
        v = self._otw_vals
        i = self._otw_i
        v[i[0]] = o.vx
        v[i[1]] = o.vy
        v[i[2]] = o.wz
        v[i[3]] = o.slip
        self.ctl.send(self._otw_c, v, now)
