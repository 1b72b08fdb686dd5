"""ODrive CAN Simple for one emulated motor driver: the axis of an ODrive board, as its peers see it.

In: every frame of its node's 32-id block (``node_id << 5 | cmd``), read here whole (Node's raw
handlers), plus address discovery on the broadcast node 0x3F (firmware 0.6). Every one of them
feeds the watchdog first, whatever it carries (ODrive 0.5's ``do_command`` feeds before it looks
at the command: unknown commands and requests included); the watchdog is
`drivers.odrive.watchdog_timeout_s`, 0 = off (ODrive's default).

- Requests: a remote frame, or a data frame without payload, on the id of a frame the axis sends
  (every ``Get_*``, the heartbeat, Address) is answered with that frame. A data frame with
  payload on one of those ids comes from another node with this node id: an id clash, counted
  (an ODrive does not check, so it is not a fault: `MotorDriver.clash_faults` is off).
- Commands are accepted with the length their payload needs (the bytes of their first signal;
  ODrive's own example sends a 4-byte Set_Axis_State, Clear_Errors comes with 0 or 1 byte); what
  a shorter payload leaves out reads as 0. Shorter than that: counted `bad_dlc`. Non-finite
  float inputs are dropped and counted `bad_value` (what the firmware does: not verified).
- Set_Axis_State: IDLE disarms; CLOSED_LOOP_CONTROL arms only without errors (0.6: procedure
  result DISARMED otherwise, not verified); FULL_CALIBRATION_SEQUENCE, MOTOR_CALIBRATION,
  ENCODER_OFFSET_CALIBRATION and ENCODER_INDEX_SEARCH run a timed procedure
  (`drivers.odrive.calibration_s`: the heartbeat shows that state and procedure result BUSY,
  then IDLE and SUCCESS; the motor is unpowered meanwhile); STARTUP_SEQUENCE arms when
  `startup_closed_loop` is set. Other states are refused (0.6: INVALID_STATE result; 0.5: the
  INVALID_STATE axis error). A new request cancels a running procedure (CANCELLED).
- Set_Controller_Mode: VELOCITY_CONTROL with PASSTHROUGH or VEL_RAMP (`vel_ramp_rate`), and
  TORQUE_CONTROL with PASSTHROUGH; other combinations are refused and counted.
- Set_Input_Vel (velocity clamped to the velocity limit, as `enable_vel_limit`), Set_Input_Torque,
  Set_Limits, Set_Vel_Gains, Clear_Errors (errors cleared, the state kept), Estop
  (ESTOP_REQUESTED), Reboot, Set_Absolute_Position / Set_Linear_Count (the position estimate),
  Address / Set_Axis_Node_ID (a new node id). Position control, trajectories, anticogging and
  DFU are not emulated: accepted, counted in `unsupported`, no effect. RxSdo is not read.

Out, always at the DBC length (8): the cyclic messages at the `drivers.odrive.*_ms` periods
(0 = off) and the answers to requests. States: CLOSED_LOOP_CONTROL while the driver is ENABLED,
a calibration state during a procedure, IDLE otherwise. Any error disarms (the driver's errors
map onto the firmware's error bits; with `drivers.stop_mode` coast, every protocol default, the
motor coasts at once); Axis_Error = the active errors | disarm_reason, which Clear_Errors clears.
Encoder estimates are the plant's encoder counted by the driver (turns, float32), the velocity
its speed estimate.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from functools import partial
from typing import TYPE_CHECKING, Any, Callable

import can

from holocart.bus import cansimple
from holocart.bus.codec import MessageCodec, Protocol
from holocart.bus.hostframes import host_protocol
from holocart.firmware.config import RobotConfig
from holocart.firmware.driver.lifecycle import DriverError, DriverState
from holocart.firmware.errors import ProtocolError
from holocart.firmware.profiles.odrive.units import AxisUnits
from holocart.firmware.runtime.node import Periodic

if TYPE_CHECKING:
    from holocart.firmware.driver.node import MotorDriver

log = logging.getLogger(__name__)

__all__ = ["OdriveDriverWire", "AXIS_ERRORS", "AXIS_STATES"]

#: ODrive axis states holocart uses (the DBC's Axis_State VAL_ table has them all)
IDLE, STARTUP, FULL_CAL, MOTOR_CAL, INDEX_SEARCH, OFFSET_CAL, CLOSED_LOOP = 1, 2, 3, 4, 6, 7, 8
AXIS_STATES = {"IDLE": IDLE, "STARTUP_SEQUENCE": STARTUP, "FULL_CALIBRATION_SEQUENCE": FULL_CAL,
               "MOTOR_CALIBRATION": MOTOR_CAL, "ENCODER_INDEX_SEARCH": INDEX_SEARCH,
               "ENCODER_OFFSET_CALIBRATION": OFFSET_CAL, "CLOSED_LOOP_CONTROL": CLOSED_LOOP}
_PROCEDURES = (FULL_CAL, MOTOR_CAL, INDEX_SEARCH, OFFSET_CAL)
#: Procedure_Result values (0.6)
SUCCESS, BUSY, CANCELLED, DISARMED, INVALID_STATE = 0, 1, 2, 3, 13
#: control / input modes (both firmware lines)
TORQUE_CONTROL, VELOCITY_CONTROL = 1, 2
PASSTHROUGH, VEL_RAMP = 1, 2

#: the driver's error flags as each firmware line's axis error names (the DBC's VAL_ tables);
#: 0.5 also reports the motor / encoder / controller sub-errors in their own frames
AXIS_ERRORS: dict[str, dict[DriverError, str]] = {
    "0.6": {DriverError.OVERCURRENT: "CURRENT_LIMIT_VIOLATION", DriverError.ENCODER_LOSS: "SPINOUT_DETECTED",
            DriverError.COMMAND_RANGE: "MISSING_INPUT", DriverError.WATCHDOG: "WATCHDOG_TIMER_EXPIRED",
            DriverError.ESTOP: "ESTOP_REQUESTED", DriverError.ID_CLASH: "SYSTEM_LEVEL",
            DriverError.LOOP_OVERRUN: "TIMING_ERROR"},
    "0.5": {DriverError.OVERCURRENT: "MOTOR_FAILED", DriverError.ENCODER_LOSS: "ENCODER_FAILED",
            DriverError.COMMAND_RANGE: "CONTROLLER_FAILED", DriverError.WATCHDOG: "WATCHDOG_TIMER_EXPIRED",
            DriverError.ESTOP: "ESTOP_REQUESTED", DriverError.ID_CLASH: "CONTROLLER_FAILED",
            DriverError.LOOP_OVERRUN: "MOTOR_FAILED"},
}
#: 0.5's sub-errors: (frame, signal) -> {flag: name}
_SUB_ERRORS_05 = {
    ("Get_Motor_Error", "Motor_Error"): {DriverError.OVERCURRENT: "CURRENT_LIMIT_VIOLATION",
                                         DriverError.LOOP_OVERRUN: "CONTROL_DEADLINE_MISSED"},
    ("Get_Encoder_Error", "Encoder_Error"): {DriverError.ENCODER_LOSS: "NO_RESPONSE"},
    ("Get_Controller_Error", "Controller_Error"): {DriverError.COMMAND_RANGE: "INVALID_INPUT_MODE"},
}
#: commands accepted without payload whatever their DBC length (what is left out reads as 0)
_OPTIONAL_PAYLOAD = frozenset({"Clear_Errors", "Reboot"})
#: a temperature the emulated board reports (no thermal model), °C
AMBIENT_C = 25.0
#: an unaddressed axis answers discovery after this delay, spread by its serial number (s)
DISCOVERY_DELAY_S = (0.005, 0.05)


def _bits(table: dict[DriverError, str], names: dict[str, int], where: str) -> dict[int, int]:
    out = {}
    for flag, name in table.items():
        if name not in names:
            raise ProtocolError(f"{where}: the DBC's VAL_ table has no {name}")
        out[int(flag)] = names[name]
    return out


def _need(codec: MessageCodec) -> int:
    """Bytes a command's payload needs: those of its first signal (0 without signals)."""
    if not codec.signals:
        return 0
    first = min(codec.signals, key=lambda s: s.start if s.byte_order == "little_endian" else -s.start)
    return (first.start + first.length + 7) // 8 if first.byte_order == "little_endian" else first.start // 8 + 1


class OdriveDriverWire:
    """Binds a MotorDriver to ODrive CAN Simple as one ODrive axis (see the module docstring)."""

    @staticmethod
    def protocol(cfg: RobotConfig) -> Protocol:
        """The robot's ODrive frames (every configured node and the broadcast node) and its host
        frames: what the axis classifies a frame that is not for it against."""
        fw = cfg.drivers.odrive.firmware
        nodes = tuple(sorted({w.node_id for w in cfg.wheels} | {cansimple.BROADCAST_NODE}))
        return cansimple.axis_protocol(fw, nodes, host_protocol(cfg.host_id_base))

    def __init__(self, driver: MotorDriver, cfg: RobotConfig, slot: int):
        self.driver = driver
        o = self.ocfg = cfg.drivers.odrive
        self.cfg = cfg
        self.fw = o.firmware
        self.units = AxisUnits(cfg, slot)
        motor = cfg.wheel_motor(slot)
        self._kt = float(motor.torque_constant_nm_per_a)
        self._r_ohm = float(motor.resistance_ohm)
        self._vbus = float(motor.supply_voltage_v)
        self._cpr_motor = int(motor.encoder_cpr)
        self.serial = int(o.serial_base) + driver.node_id
        lo, hi = DISCOVERY_DELAY_S
        self._discovery_delay = lo + (self.serial * 2654435761 % 1000) / 1000.0 * (hi - lo)
        t = cansimple.templates(self.fw)
        self._templates = t
        hb = t["Heartbeat"]
        err_names = {v: k for k, v in (hb.signal("Axis_Error").choices or {}).items()}
        self._err_bits = _bits(AXIS_ERRORS[self.fw], err_names, f"{self.fw} Heartbeat.Axis_Error")
        self._sub_bits: dict[str, dict[int, int]] = {}
        if self.fw == "0.5":
            for (frame, sig), table in _SUB_ERRORS_05.items():
                names = {v: k for k, v in (t[frame].signal(sig).choices or {}).items()}
                self._sub_bits[frame] = _bits(table, names, f"0.5 {frame}.{sig}")
        states = {v: k for k, v in (hb.signal("Axis_State").choices or {}).items()}
        if any(states.get(n) != v for n, v in AXIS_STATES.items()):
            raise ProtocolError(f"{self.fw} Heartbeat.Axis_State: the VAL_ table is not ODrive's axis states")
        # Clear_Errors' Identify and Reboot's Action are optional (0.5 sends both with no payload)
        self._need = {cmd: 0 if cmd in _OPTIONAL_PAYLOAD else _need(c) for cmd, c in t.items()}
        self._commands: dict[str, Callable[[dict[str, Any]], None]] = {
            "Estop": self._estop, "Set_Axis_State": self._set_axis_state,
            "Set_Controller_Mode": self._set_controller_mode, "Set_Input_Vel": self._set_input_vel,
            "Set_Input_Torque": self._set_input_torque, "Set_Limits": self._set_limits,
            "Set_Vel_Gains": self._set_vel_gains, "Clear_Errors": self._clear_errors, "Reboot": self._reboot_cmd,
            "Set_Absolute_Position": self._set_position, "Set_Linear_Count": self._set_linear_count,
            "Address": self._address, "Set_Axis_Node_ID": self._set_node_id_cmd}
        self._answers: dict[str, Callable[[], dict[str, Any]]] = {
            "Get_Version": self._version, "Heartbeat": self._heartbeat, "Get_Error": self._get_error,
            "Get_Encoder_Estimates": self._encoder, "Get_Iq": self._iq, "Get_Torques": self._torques,
            "Get_Temperature": lambda: {"FET_Temperature": AMBIENT_C, "Motor_Temperature": AMBIENT_C},
            "Get_Bus_Voltage_Current": self._bus_vi, "Get_Powers": self._powers, "Address": self._address_answer,
            "Get_Motor_Error": partial(self._sub_error, "Get_Motor_Error", "Motor_Error"),
            "Get_Encoder_Error": partial(self._sub_error, "Get_Encoder_Error", "Encoder_Error"),
            "Get_Controller_Error": partial(self._sub_error, "Get_Controller_Error", "Controller_Error"),
            "Get_Sensorless_Error": lambda: {"Sensorless_Error": 0},
            "Get_Encoder_Count": self._encoder_count,
            "Get_Sensorless_Estimates": lambda: {"Sensorless_Pos_Estimate": 0.0, "Sensorless_Vel_Estimate": 0.0},
            "Get_ADC_Voltage": lambda: {"ADC_Voltage": 0.0}}
        #: commands received that the emulation does not act on, by name
        self.unsupported: Counter[str] = Counter()
        self._proc: int | None = None       # a running procedure's axis state ...
        self._proc_end = 0.0                # ... and when it ends
        self._result = SUCCESS              # Procedure_Result
        self._extra_error = 0               # axis error bits of the wire's own (0.5 INVALID_STATE)
        self._pos_offset = 0.0              # Set_Absolute_Position: turns added to the estimate
        self._pending: list[tuple[float, str]] = []   # delayed answers (discovery when unaddressed)
        self.setpoint_frames: tuple[str, ...] = ()
        self._robot_nodes = frozenset({w.node_id for w in cfg.wheels} | {cansimple.BROADCAST_NODE})
        self._name_by_cmd = {c.frame_id & cansimple.CMD_MASK: name for name, c in t.items()}
        driver.classify = self._classify
        driver.clash_faults = False
        self._defaults()
        self._bind(driver.node_id)
        self._cyclic = [(cmd, getattr(o, field)) for cmd, field in cansimple.CYCLIC[self.fw].items()
                        if cmd in t and getattr(o, field) > 0]
        for cmd, ms in self._cyclic:
            driver.periodic.append(Periodic(f"odrive {cmd}", ms / 1000.0, partial(self._cyclic_send, cmd)))
        driver.periodic.append(Periodic("odrive axis", driver.period_s, self._service))
        if o.startup_closed_loop:
            driver.enable()

    # --- binding to a node id --------------------------------------------------------------------
    def _defaults(self) -> None:
        """The settings of an axis after power-up (ODrive's defaults, the config's watchdog)."""
        drv = self.driver
        drv.set_watchdog_timeout(self.ocfg.watchdog_timeout_s)
        drv.set_control_mode("velocity")
        drv.set_input_ramp(None)
        self.control_mode, self.input_mode = VELOCITY_CONTROL, PASSTHROUGH

    def _bind(self, node: int) -> None:
        """Listen to `node`'s block (and discovery on the broadcast node) and send as `node`."""
        drv = self.driver
        self.node = node
        self._codecs = cansimple.node_codecs(self.fw, node)
        self._by_cmd = {c.frame_id & cansimple.CMD_MASK: (name, c) for name, c in self._codecs.items()}
        drv.raw_handlers.clear()
        lo, hi = cansimple.block(node)
        for fid in range(lo, hi + 1):
            drv.raw_handlers[fid] = self._on_frame
        if "Address" in self._templates and node != cansimple.BROADCAST_NODE:
            drv.raw_handlers[cansimple.node_codecs(self.fw, cansimple.BROADCAST_NODE)["Address"].frame_id] = \
                self._on_frame
        drv.tx_ids = frozenset(c.frame_id for c in self._codecs.values() if cansimple.from_odrive(c))
        self.setpoint_frames = (self._codecs["Set_Input_Vel"].name,)
        if node != drv.node_id:
            drv.node_id = node
            drv.name = f"driver{node}"
        refilter = getattr(drv, "refilter", None)
        if refilter is not None:
            refilter()

    @property
    def addressed(self) -> bool:
        return self.node != cansimple.BROADCAST_NODE

    # --- in --------------------------------------------------------------------------------------
    def _on_frame(self, msg: can.Message) -> None:
        drv = self.driver
        drv.feed_watchdog()   # every frame addressed to the node, before anything else
        node, cmd = cansimple.split_id(msg.arbitration_id)
        entry = self._by_cmd.get(cmd)
        if entry is None:
            drv.rejected["unknown_id"] += 1
            return
        name, codec = entry
        if node != self.node and name != "Address":
            drv.rx_ignored += 1
            return
        data = bytes(msg.data)
        request = msg.is_remote_frame or not data
        if cansimple.from_odrive(codec) and request:
            self._request(name, node)
            return
        if msg.is_remote_frame:
            drv.rejected["remote"] += 1
            return
        handler = self._commands.get(name)
        if cansimple.from_odrive(codec) and handler is None:
            drv.id_clashes += 1      # another node sends this node's frames
            drv.on_id_clash(msg.arbitration_id)
            return
        if len(data) < self._need[name]:
            drv.rejected["bad_dlc"] += 1
            return
        if handler is None:
            self.unsupported[name] += 1
            log.debug("%s: %s is not emulated", drv.name, name)
            return
        L = codec.length
        values = dict(zip(codec.signal_names, codec.decode_seq(data[:L].ljust(L, b"\0"))))
        handler(values)

    def _classify(self, msg: can.Message) -> str | None:
        """The verdict on a frame that is not this axis's: another axis's command is valid at any
        length its payload allows, and a request (remote frame or no payload) is valid, as that
        axis takes them; anything else by the strict DBC check."""
        if not (msg.is_extended_id or msg.is_error_frame or msg.is_fd):
            node, cmd = cansimple.split_id(msg.arbitration_id)
            name = self._name_by_cmd.get(cmd)
            if name is not None and node in self._robot_nodes:
                if msg.is_remote_frame or not msg.data or len(msg.data) >= self._need[name]:
                    return None
                return "bad_dlc"
        return self.driver.proto.classify(msg)

    def _request(self, name: str, node: int) -> None:
        if name == "Address" and not self.addressed:
            self._pending.append((self.driver._now + self._discovery_delay, name))
            return
        if node == cansimple.BROADCAST_NODE and name != "Address":
            return
        self._send(name, self.driver._now)

    def _finite(self, *values: float) -> bool:
        if all(math.isfinite(v) for v in values):
            return True
        self.driver.rejected["bad_value"] += 1
        return False

    # --- commands ----------------------------------------------------------------------------------
    def _estop(self, _v: dict[str, Any]) -> None:
        self.driver.estop()

    def _cancel_procedure(self) -> None:
        if self._proc is not None:
            self._proc = None
            self._result = CANCELLED

    def _set_axis_state(self, v: dict[str, Any]) -> None:
        drv = self.driver
        req = int(v["Axis_Requested_State"])
        self._cancel_procedure()
        if req in (0, IDLE):      # UNDEFINED falls through to IDLE
            drv.disable()
            return
        if req == STARTUP:
            if self.ocfg.startup_closed_loop:
                req = CLOSED_LOOP
            else:
                return
        if req not in _PROCEDURES and req != CLOSED_LOOP:
            if self.fw == "0.6":
                self._result = INVALID_STATE
            else:
                self._extra_error |= self._err_names()["INVALID_STATE"]
            log.info("%s: axis state %d is not emulated", drv.name, req)
            return
        if drv.error:
            self._result = DISARMED
            log.info("%s: axis state %d refused: errors 0x%08X", drv.name, req, self.axis_error())
            return
        if req == CLOSED_LOOP:
            drv.enable()
            self._result = SUCCESS
            return
        drv.disable()
        self._proc = req
        self._proc_end = drv._now + self.ocfg.calibration_s
        self._result = BUSY

    def _err_names(self) -> dict[str, int]:
        return {v: k for k, v in (self._templates["Heartbeat"].signal("Axis_Error").choices or {}).items()}

    def _set_controller_mode(self, v: dict[str, Any]) -> None:
        drv = self.driver
        cm, im = int(v["Control_Mode"]), int(v["Input_Mode"])
        if cm == VELOCITY_CONTROL and im in (PASSTHROUGH, VEL_RAMP):
            drv.set_control_mode("velocity")
            drv.set_input_ramp(self.ocfg.vel_ramp_rate / self.units.turns_per_rad if im == VEL_RAMP else None)
        elif cm == TORQUE_CONTROL and im == PASSTHROUGH:
            drv.set_control_mode("torque")
            drv.set_input_ramp(None)
        else:
            drv.rejected["unsupported_mode"] += 1
            log.warning("%s: control mode %d with input mode %d is not emulated (velocity: passthrough or "
                        "vel_ramp; torque: passthrough)", drv.name, cm, im)
            return
        self.control_mode, self.input_mode = cm, im

    def _set_input_vel(self, v: dict[str, Any]) -> None:
        vel, tq = v["Input_Vel"], v["Input_Torque_FF"]
        if self._finite(vel, tq):
            u = self.units
            self.driver.setpoint_clamped(u.wheel_rad(vel), u.wheel_nm(tq))

    def _set_input_torque(self, v: dict[str, Any]) -> None:
        tq = v["Input_Torque"]
        if self._finite(tq):
            self.driver.torque_setpoint(self.units.wheel_nm(tq))

    def _set_limits(self, v: dict[str, Any]) -> None:
        vel, cur = v["Velocity_Limit"], v["Current_Limit"]
        try:
            self.driver.set_limits(abs(vel) * self.units.rad_per_turn, cur)
        except ValueError:
            self.driver.rejected["bad_value"] += 1

    def _set_vel_gains(self, v: dict[str, Any]) -> None:
        u = self.units
        try:
            self.driver.set_gains(u.wheel_gain(v["Vel_Gain"]), u.wheel_gain(v["Vel_Integrator_Gain"]))
        except ValueError:
            self.driver.rejected["bad_value"] += 1

    def _clear_errors(self, _v: dict[str, Any]) -> None:
        self.driver.clear_errors()       # (the state stays: FAULT -> DISABLED is IDLE -> IDLE)

    def on_clear_errors(self) -> None:
        """The driver cleared its errors: so are disarm_reason and the procedure result."""
        self._extra_error = 0
        if self._proc is None:
            self._result = SUCCESS

    def _reboot_cmd(self, v: dict[str, Any]) -> None:
        action = int(v.get("Action", 0))
        if action == 3:                  # enter_dfu_mode
            self.unsupported["Reboot"] += 1
            return
        if action != 0 and self.driver.state == DriverState.ENABLED:
            self.driver.rejected["refused"] += 1   # save / erase need IDLE
            return
        self.reboot()

    def reboot(self) -> None:
        """The board restarts: the driver's power-up state, ODrive's defaults, the same node id."""
        self.driver.reboot()
        self.driver.clash_faults = False
        self._defaults()
        self._proc = None
        self._result = SUCCESS
        self._extra_error = 0
        self._pos_offset = 0.0
        if self.ocfg.startup_closed_loop:
            self.driver.enable()

    def _raw_turns(self) -> float:
        return self.units.sign * self.driver.estimator.count / self.units.counts_per_turn

    def _set_position(self, v: dict[str, Any]) -> None:
        pos = v["Position"]
        if self._finite(pos):
            self._pos_offset = pos - self._raw_turns()

    def _set_linear_count(self, v: dict[str, Any]) -> None:
        self._pos_offset = int(v["Position"]) / self.units.counts_per_turn - self._raw_turns()

    def _address(self, v: dict[str, Any]) -> None:
        new, serial = int(v["Node_ID"]), int(v["Serial_Number"])
        if serial in (0, self.serial):
            if new <= cansimple.BROADCAST_NODE and new != self.node:
                log.info("%s: node id %d -> %d (address)", self.driver.name, self.node, new)
                self._bind(new)
        elif new == self.node:
            log.info("%s: another serial took node id %d: unaddressed", self.driver.name, new)
            self._bind(cansimple.BROADCAST_NODE)

    def _set_node_id_cmd(self, v: dict[str, Any]) -> None:
        new = int(v["Axis_Node_ID"])
        if 0 <= new <= cansimple.MAX_NODE_ID:
            self._bind(new)
        else:
            self.driver.rejected["bad_value"] += 1

    # --- what the axis reports -----------------------------------------------------------------------
    def axis_state(self) -> int:
        if self._proc is not None and self.driver._now + 1e-12 >= self._proc_end:
            self._proc = None
            self._result = SUCCESS
        if self._proc is not None:
            return self._proc
        return CLOSED_LOOP if self.driver.state == DriverState.ENABLED else IDLE

    def axis_error(self) -> int:
        """The driver's error flags as this firmware's axis error bits."""
        e = self.driver.error
        out = self._extra_error
        if e:
            for flag, bit in self._err_bits.items():
                if e & flag:
                    out |= bit
        return out

    def _heartbeat(self) -> dict[str, Any]:
        state = self.axis_state()
        v: dict[str, Any] = {"Axis_Error": self.axis_error(), "Axis_State": state, "Trajectory_Done_Flag": 1}
        if self.fw == "0.6":
            v["Procedure_Result"] = self._result
        else:
            v.update({f"{k}_Error_Flag": 1 if self._sub_error(f, s)[s] else 0 for k, (f, s) in
                      (("Motor", ("Get_Motor_Error", "Motor_Error")), ("Encoder", ("Get_Encoder_Error", "Encoder_Error")),
                       ("Controller", ("Get_Controller_Error", "Controller_Error")))})
        return v

    def _get_error(self) -> dict[str, Any]:
        e = self.axis_error()
        return {"Active_Errors": e, "Disarm_Reason": e}

    def _sub_error(self, frame: str, signal: str) -> dict[str, Any]:
        e = self.driver.error
        out = 0
        for flag, bit in self._sub_bits.get(frame, {}).items():
            if e & flag:
                out |= bit
        return {signal: out}

    def _version(self) -> dict[str, Any]:
        hw = self.ocfg.hw_version
        fw = cansimple.FIRMWARE_VERSION[self.fw]
        return {"Protocol_Version": 2, "Hw_Version_Major": hw[0], "Hw_Version_Minor": hw[1],
                "Hw_Version_Variant": hw[2], "Fw_Version_Major": fw[0], "Fw_Version_Minor": fw[1],
                "Fw_Version_Revision": fw[2], "Fw_Version_Unreleased": 0}

    def _encoder(self) -> dict[str, Any]:
        return {"Pos_Estimate": self._raw_turns() + self._pos_offset,
                "Vel_Estimate": self.units.turns(self.driver.speed_rad_s)}

    def _encoder_count(self) -> dict[str, Any]:
        u = self.units
        shadow = int(round(self._raw_turns() * u.counts_per_turn + self._pos_offset * u.counts_per_turn))
        return {"Shadow_Count": shadow & 0xFFFFFFFF, "Count_in_CPR": shadow % self._cpr_motor}

    def _iq(self) -> dict[str, Any]:
        s = self.units.sign
        return {"Iq_Setpoint": s * self.driver.current_command_a, "Iq_Measured": s * self.driver.current_measured_a}

    def _torques(self) -> dict[str, Any]:
        s = self.units.sign * self._kt
        return {"Torque_Target": s * self.driver.current_command_a, "Torque_Estimate": s * self.driver.current_measured_a}

    def _powers_w(self) -> tuple[float, float]:
        i = self.driver.current_measured_a
        w_motor = self.driver.speed_rad_s * self.units.gear_ratio
        mech = self._kt * i * w_motor
        return i * i * self._r_ohm + mech, mech

    def _bus_vi(self) -> dict[str, Any]:
        return {"Bus_Voltage": self._vbus, "Bus_Current": self._powers_w()[0] / self._vbus}

    def _powers(self) -> dict[str, Any]:
        el, mech = self._powers_w()
        return {"Electrical_Power": el, "Mechanical_Power": mech}

    def _address_answer(self) -> dict[str, Any]:
        return {"Node_ID": self.node, "Serial_Number": self.serial}

    # --- out -----------------------------------------------------------------------------------------
    def _send(self, name: str, now: float) -> None:
        answer = self._answers.get(name)
        if answer is None:
            return
        c = self._codecs[name]
        values = answer()
        self.driver.send(c, [values.get(s, 0) for s in c.signal_names], now)

    def _cyclic_send(self, name: str, now: float) -> None:
        if self.addressed:
            self._send(name, now)

    def _service(self, now: float) -> None:
        """Once per driver tick: delayed answers."""
        if self._pending:
            due = [p for p in self._pending if p[0] <= now + 1e-12]
            if due:
                self._pending = [p for p in self._pending if p[0] > now + 1e-12]
                for _t, name in due:
                    self._send(name, now)
