"""holocart.dbc for one emulated motor driver: what it receives and sends, and what feeds its watchdog.

In: its setpoint frame (the packed `WheelSetpoints_<g>` carrying its slot, or its per-wheel
`WheelSetpoint_<node>`, as `bus.protocol.setpoints` says), `DriverCommand` for its node id or for
ALL, and `EStop`. Every one of those frames addressed to it feeds the watchdog (not the e-stop).
Out: `DriverFeedback_<node>` at `drivers.feedback_rate_hz` and `DriverHeartbeat_<node>` at
`drivers.heartbeat_rate_hz`, in every state. The lifecycle's states and error flags are sent as
they are: the DBC's VAL_ tables carry the same names and values (checked at construction).
"""

from __future__ import annotations

from functools import partial
from operator import itemgetter
from typing import TYPE_CHECKING

from holocart.bus.codec import Protocol
from holocart.bus.hostframes import holocart_protocol
from holocart.firmware.config import RobotConfig
from holocart.firmware.driver.lifecycle import DriverError, DriverState
from holocart.firmware.errors import ProtocolError
from holocart.firmware.runtime.node import Periodic

if TYPE_CHECKING:
    from holocart.firmware.driver.node import MotorDriver

__all__ = ["HolocartDriverWire"]

_FB_SIGNALS = ("position", "speed", "current", "state", "error")
_HB_SIGNALS = ("state", "error", "counter", "rejected", "id_clashes")


def check_lifecycle_tables(proto: Protocol, message: str) -> None:
    """The state and error VAL_ tables of `message` name the lifecycle's states and flags."""
    if proto.names(message, "state") != {s.name: s.value for s in DriverState}:
        raise ProtocolError(f"{message}.state: the VAL_ table {proto.choices(message, 'state')} is not "
                            f"the driver lifecycle's {[(s.value, s.name) for s in DriverState]}")
    if proto.flags(message, "error") != {e.name: e.value for e in DriverError}:
        raise ProtocolError(f"{message}.error: the VAL_ table {proto.choices(message, 'error')} is not "
                            f"the driver's error flags {[(e.value, e.name) for e in DriverError]}")


class HolocartDriverWire:
    """Binds a MotorDriver to holocart.dbc (see the module docstring)."""

    @staticmethod
    def protocol(cfg: RobotConfig) -> Protocol:
        return holocart_protocol(cfg.host_id_base)

    def __init__(self, driver: MotorDriver, cfg: RobotConfig, slot: int):
        self.driver = driver
        proto = driver.proto
        node_id = driver.node_id
        fb = self._fb = proto.node("DriverFeedback", node_id)
        hb = self._hb = proto.node("DriverHeartbeat", node_id)
        for c in (fb, hb):
            check_lifecycle_tables(proto, c.name)
        if sorted(fb.signal_names) != sorted(_FB_SIGNALS) or sorted(hb.signal_names) != sorted(_HB_SIGNALS):
            raise ProtocolError(f"unexpected signals: {fb.name} {fb.signal_names}, {hb.name} {hb.signal_names}")
        self._fb_order = itemgetter(*[_FB_SIGNALS.index(n) for n in fb.signal_names])
        self._hb_order = itemgetter(*[_HB_SIGNALS.index(n) for n in hb.signal_names])
        self._hb_modulus = 1 << hb.signal("counter").length
        self._hb_counter = 0
        self._rejected_base = 0         # the heartbeat's counters count since CLEAR_ERRORS
        self._clash_base = 0

        cmd = proto["DriverCommand"]
        self._cmd_node_i = cmd.signal_names.index("node")
        self._cmd_cmd_i = cmd.signal_names.index("command")
        codes = proto.names(cmd.name, "command")
        try:
            self._events = {codes["ENABLE"]: driver.enable, codes["DISABLE"]: driver.disable,
                            codes["CLEAR_ERRORS"]: driver.clear_errors, codes["QUICK_STOP"]: driver.quick_stop}
            self._all_nodes = proto.names(cmd.name, "node")["ALL"]
        except KeyError as exc:
            raise ProtocolError(f"{cmd.name}: the DBC's VAL_ tables lack {exc}") from None

        # setpoints: the packed group frame carrying speed_<slot> / torque_<slot>, or the
        # per-wheel frame of this node id, whichever bus.protocol.setpoints configures
        mode = cfg.bus.protocol.setpoints
        if mode == "packed":
            packed = [c for c in proto.kind("WheelSetpoints") if f"speed_{slot}" in c.signal_names]
            if len(packed) != 1:
                raise ProtocolError(f"wheel slot {slot}: no packed setpoint frame carries speed_{slot}")
            c = packed[0]
            speed, torque = f"speed_{slot}", f"torque_{slot}"
        else:
            name = f"WheelSetpoint_{node_id}"
            if name not in proto:
                raise ProtocolError(f"node {node_id}: the DBC has no {name} frame")
            c = proto[name]
            speed, torque = "speed", "torque"
        si, ti = c.signal_names.index(speed), c.signal_names.index(torque)
        limit = driver.max_speed_rad_s + 0.5 * c.signal(speed).scale   # half a wire LSB of tolerance
        driver.handlers[c.frame_id] = partial(self._setpoint, si, ti, limit)
        self.setpoint_frames: tuple[str, ...] = (c.name,)
        driver.handlers[cmd.frame_id] = self._on_command
        driver.handlers[proto["EStop"].frame_id] = self._on_estop
        driver.tx_ids = frozenset((fb.frame_id, hb.frame_id))
        d = cfg.drivers
        driver.periodic.append(Periodic(fb.name, 1.0 / d.feedback_rate_hz, self._send_feedback))
        driver.periodic.append(Periodic(hb.name, 1.0 / d.heartbeat_rate_hz, self._send_heartbeat))

    # --- in --------------------------------------------------------------------------------------
    def _setpoint(self, si: int, ti: int, limit: float, values: tuple, _t: float) -> None:
        drv = self.driver
        drv.feed_watchdog()
        drv.setpoint(values[si], values[ti], limit)

    def _on_command(self, values: tuple, _t: float) -> None:
        drv = self.driver
        node = values[self._cmd_node_i]
        if node != drv.node_id and node != self._all_nodes:
            drv.rx_ignored += 1          # a valid command for another driver
            return
        event = self._events.get(values[self._cmd_cmd_i])
        if event is None:
            drv.rejected["bad_command"] += 1
            return
        drv.feed_watchdog()
        event()

    def _on_estop(self, _values: tuple, _t: float) -> None:
        self.driver.estop()

    def on_clear_errors(self) -> None:
        """CLEAR_ERRORS restarts the heartbeat's counters."""
        drv = self.driver
        self._rejected_base = sum(drv.rejected.values())
        self._clash_base = drv.id_clashes

    # --- out -------------------------------------------------------------------------------------
    def _send_feedback(self, now: float) -> None:
        drv = self.driver
        est = drv.estimator
        drv.send(self._fb, self._fb_order((est.count, est.speed, drv.current_measured_a, drv.state, drv.error)), now)

    def _send_heartbeat(self, now: float) -> None:
        drv = self.driver
        drv.send(self._hb, self._hb_order((drv.state, drv.error, self._hb_counter,
                                           sum(drv.rejected.values()) - self._rejected_base,
                                           drv.id_clashes - self._clash_base)), now)
        self._hb_counter = (self._hb_counter + 1) % self._hb_modulus
