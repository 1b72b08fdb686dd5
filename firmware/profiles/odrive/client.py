"""ODrive CAN Simple for the motion controller's side of the drivers: real or emulated ODrive axes.

Nothing here waits: every step is a frame sent in the controller's tick, every answer a frame the
receive handler stores.

- ENABLE: to every axis Clear_Errors, Set_Controller_Mode(VELOCITY_CONTROL, PASSTHROUGH),
  Set_Axis_State(CLOSED_LOOP_CONTROL), as odrive_ros2_control activates an axis, one step per
  tick (frames queued together go out lowest id first on a bus that arbitrates, and
  Set_Axis_State's id is below Clear_Errors'); the heartbeat's state then says when it is armed
  (supervision gives it `drivers.odrive.arm_timeout_s`, below). DISABLE: Set_Axis_State(IDLE).
  CLEAR_ERRORS (the controller's RESET): Clear_Errors. Lifecycle commands keep their order, one
  step a tick.
- Every tick, one Set_Input_Vel per axis (velocity in the axis' turns/s, the feed-forward torque
  at the motor shaft, the wheel's `inverted` flag applied): it also feeds the axis' watchdog.
- E-stop: an ODrive's Estop disarms at once and the wheel coasts, so with
  `drivers.odrive.estop_ramp` (the default) the client first brakes every wheel itself, along
  `drivers.stop_ramp_rad_s2` from its measured speed (the axes stay in closed loop), and sends
  Estop to every axis once every wheel is at rest (or STOP_HOLD_MAX_S after the ramp ended): a
  category-1 stop, the axes then latched (ESTOP_REQUESTED) until RESET. Without it, Estop at
  once (category 0). QUICK_STOP (an id clash: another node sends the client's frames): the same
  ramp, then Set_Axis_State(IDLE) to every axis once the wheels are at rest. An axis the other
  node goes on commanding after the stop began cannot be held by Set_Input_Vel (an armed ODrive
  obeys any master): it is switched to torque control at zero torque with its velocity limit at
  the zero band (Set_Controller_Mode, Set_Limits, Set_Input_Torque every tick), which ODrive's
  torque-mode velocity limiter turns into a brake the other sender's velocities do not steer;
  the next ENABLE restores velocity control and the velocity limit (RESTORE_VEL_LIMIT). A
  disarmed axis ignores every setpoint until ENABLE.
- In: Heartbeat (state, Axis_Error), Get_Encoder_Estimates (positions as float32 turns,
  differenced in float64 by the odometry: the error stays within one float32 step of the last
  value instead of growing), Get_Iq (current, when the axes send it). Supervision: a heartbeat
  older than 3 heartbeat periods or encoder estimates older than `controller.feedback_timeout_s`
  is FEEDBACK_TIMEOUT; Axis_Error != 0 is DRIVER_ERROR (its names are logged); a state other
  than CLOSED_LOOP_CONTROL in ACTIVE is DRIVER_DISABLED.

Everything sent is 8 bytes long (Clear_Errors and Estop padded with zeros, as
odrive_ros2_control sends them) and decodes strictly with ODrive's DBC.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from functools import partial
from typing import TYPE_CHECKING

import can

from holocart.bus import cansimple
from holocart.bus.codec import MessageCodec, Protocol
from holocart.bus.hostframes import host_protocol
from holocart.firmware.config import RobotConfig
from holocart.firmware.controller.lifecycle import DriverCommand
from holocart.firmware.driver.lifecycle import DriverState
from holocart.firmware.driver.stop_ramp import StopRamp
from holocart.firmware.errors import ProtocolError
from holocart.firmware.profiles.odrive.driver import CLOSED_LOOP, IDLE, PASSTHROUGH, TORQUE_CONTROL, VELOCITY_CONTROL
from holocart.firmware.profiles.odrive.units import AxisUnits

if TYPE_CHECKING:
    from holocart.firmware.controller.node import MotionController

log = logging.getLogger(__name__)

__all__ = ["OdriveDriverClient", "HEARTBEAT_PERIODS", "STOP_ZERO_BAND_RAD_S", "RESTORE_VEL_LIMIT"]

#: a heartbeat older than this many heartbeat periods means the axis is silent
HEARTBEAT_PERIODS = 3.0
#: a wheel within this speed of zero is at rest (the end of the client's stop ramp)
STOP_ZERO_BAND_RAD_S = 0.05
#: after an axis was braked in torque control, ENABLE sets its velocity limit to this multiple of
#: the wheel speed limit (drivers.max_speed_rad_s, or controller.max_wheel_speed_rad_s)
RESTORE_VEL_LIMIT = 1.25
_ESTOP, _QUICK = "estop", "quick_stop"


class OdriveDriverClient:
    """Binds a MotionController's driver side to ODrive axes (see the module docstring)."""

    @staticmethod
    def protocol(cfg: RobotConfig) -> Protocol:
        """Every configured axis' frames and the (relocated) host frames."""
        nodes = tuple(sorted(w.node_id for w in cfg.wheels))
        return cansimple.axis_protocol(cfg.drivers.odrive.firmware, nodes, host_protocol(cfg.host_id_base))

    @staticmethod
    def frame_ids(cfg: RobotConfig, what: str, slot: int) -> tuple[int, ...]:
        """setpoint: Set_Input_Vel; feedback: Get_Encoder_Estimates; heartbeat: Heartbeat."""
        cmd = {"setpoint": "Set_Input_Vel", "feedback": "Get_Encoder_Estimates", "heartbeat": "Heartbeat"}[what]
        return (cansimple.node_codecs(cfg.drivers.odrive.firmware, cfg.wheels[slot].node_id)[cmd].frame_id,)

    @staticmethod
    def setpoint_messages(cfg: RobotConfig, slots: list[int], speed_rad_s: float) -> list[can.Message]:
        """One Set_Input_Vel per wheel: the speed in the axis' unit and direction, no torque."""
        out = []
        for slot in sorted(set(slots), key=lambda s: cfg.wheels[s].node_id):
            c = cansimple.node_codecs(cfg.drivers.odrive.firmware, cfg.wheels[slot].node_id)["Set_Input_Vel"]
            vals = {"Input_Vel": AxisUnits(cfg, slot).turns(speed_rad_s), "Input_Torque_FF": 0.0}
            out.append(c.message_seq([vals[n] for n in c.signal_names]))
        return out

    def __init__(self, ctl: MotionController, cfg: RobotConfig):
        self.ctl = ctl
        o = cfg.drivers.odrive
        if o.heartbeat_ms <= 0 or o.encoder_ms <= 0:
            raise ProtocolError("drivers.odrive: the controller needs the axes' cyclic heartbeat and encoder "
                                "estimates (heartbeat_ms and encoder_ms > 0)")
        if o.encoder_ms / 1000.0 >= cfg.controller.feedback_timeout_s:
            raise ProtocolError(f"controller.feedback_timeout_s {cfg.controller.feedback_timeout_s:g} s: must be "
                                f"longer than the axes' encoder period (drivers.odrive.encoder_ms {o.encoder_ms})")
        fw = o.firmware
        n = ctl.n
        fb = ctl.feedback
        self.units = [AxisUnits(cfg, i) for i in range(n)]
        self.nodes = [w.node_id for w in cfg.wheels]
        codecs = [cansimple.node_codecs(fw, node) for node in self.nodes]
        self._vel = [c["Set_Input_Vel"] for c in codecs]
        self._vel_i = tuple(self._vel[0].signal_names.index(s) for s in ("Input_Vel", "Input_Torque_FF"))
        self._vel_vals = [[0.0, 0.0] for _ in range(n)]

        def command(c: MessageCodec, **values: float) -> tuple[MessageCodec, list[float]]:
            return c, [values.get(s, 0) for s in c.signal_names]

        # every frame at 8 bytes, as odrive_ros2_control sends them (Clear_Errors and Estop too)
        cl = [command(cansimple.padded(c["Clear_Errors"])) for c in codecs]
        mode = [command(c["Set_Controller_Mode"], Control_Mode=VELOCITY_CONTROL, Input_Mode=PASSTHROUGH)
                for c in codecs]
        arm = [command(c["Set_Axis_State"], Axis_Requested_State=CLOSED_LOOP) for c in codecs]
        idle = [command(c["Set_Axis_State"], Axis_Requested_State=IDLE) for c in codecs]
        self._estop_frames = [command(cansimple.padded(c["Estop"])) for c in codecs]
        self._idle_frames = idle
        # the brake for an axis another master goes on commanding (see send_setpoints): torque
        # control at zero torque under a velocity limit of the zero band, which ODrive's torque
        # mode enforces with vel_gain (a viscous brake that Set_Input_Vel cannot steer); ENABLE
        # afterwards restores velocity control and the limits of RESTORE_VEL_LIMIT
        self._torque0 = [command(c["Set_Input_Torque"], Input_Torque=0.0) for c in codecs]
        self._brake = [[command(c["Set_Controller_Mode"], Control_Mode=TORQUE_CONTROL, Input_Mode=PASSTHROUGH),
                        command(c["Set_Limits"], Velocity_Limit=u.turns_per_rad * STOP_ZERO_BAND_RAD_S,
                                Current_Limit=float(cfg.wheel_motor(i).current_limit_a)),
                        self._torque0[i]]
                       for i, (c, u) in enumerate(zip(codecs, self.units))]
        top = cfg.drivers.max_speed_rad_s or cfg.controller.max_wheel_speed_rad_s
        self._restore = [command(c["Set_Limits"], Velocity_Limit=RESTORE_VEL_LIMIT * top * u.turns_per_rad,
                                 Current_Limit=float(cfg.wheel_motor(i).current_limit_a))
                         for i, (c, u) in enumerate(zip(codecs, self.units))]
        self._braked: set[int] = set()         # axes braked so, until the next ENABLE
        #: what each lifecycle command sends: steps, one per tick, each to every axis
        self._steps: dict[DriverCommand, tuple[list[tuple[MessageCodec, list[float]]], ...]] = {
            DriverCommand.ENABLE: (cl, mode, arm),
            DriverCommand.DISABLE: (idle,),
            DriverCommand.CLEAR_ERRORS: (cl,),
        }
        self._queue: deque[list[tuple[MessageCodec, list[float]]]] = deque()
        self._step_sent_at: float | None = None
        hb0 = codecs[0]["Heartbeat"]
        self._hb_i = (hb0.signal_names.index("Axis_State"), hb0.signal_names.index("Axis_Error"))
        self._err_names = dict(hb0.signal("Axis_Error").choices or {})
        enc0 = codecs[0]["Get_Encoder_Estimates"]
        self._enc_i = (enc0.signal_names.index("Pos_Estimate"), enc0.signal_names.index("Vel_Estimate"))
        iq0 = codecs[0]["Get_Iq"]
        self._iq_i = iq0.signal_names.index("Iq_Measured")
        self._last_error = [0] * n
        for slot, c in enumerate(codecs):
            ctl.handlers[c["Heartbeat"].frame_id] = partial(self._on_heartbeat, slot)
            ctl.handlers[c["Get_Encoder_Estimates"].frame_id] = partial(self._on_encoder, slot)
            ctl.handlers[c["Get_Iq"].frame_id] = partial(self._on_iq, slot)
            fb.rad_per_unit[slot] = self.units[slot].rad_per_turn
        ctl.tx_ids = ctl.tx_ids | {cod.frame_id for c in codecs for cod in c.values() if not cansimple.from_odrive(cod)}
        ctl.supervision.track_status(HEARTBEAT_PERIODS * o.heartbeat_ms / 1000.0, o.arm_timeout_s)

        # the client's own controlled stop (e-stop, quick stop)
        d = cfg.drivers
        self._estop_ramp = bool(o.estop_ramp)
        self._ramps = [StopRamp(d.stop_ramp_rad_s2, cfg.wheel_motor(i).inertia_at_wheel_kgm2 * d.stop_ramp_rad_s2,
                                STOP_ZERO_BAND_RAD_S) for i in range(n)]
        self._stop: str | None = None          # _ESTOP / _QUICK while braking
        self._estop_due = False                # send Estop at the next transmit
        #: per axis: when another node last sent one of the client's frames to it (-inf: never)
        self._clash_at = [-math.inf] * n
        self._stop_at = -math.inf              # when the stop in progress began
        self._slot_of = {cod.frame_id: slot for slot, c in enumerate(codecs) for cod in c.values()
                         if not cansimple.from_odrive(cod)}
        self._last_tx: float | None = None
        #: the stops the client performed: (time the wheels were released, "estop" / "quick_stop")
        self.stops: list[tuple[float, str]] = []

    # --- in --------------------------------------------------------------------------------------
    def _on_heartbeat(self, slot: int, v: tuple, _t: float) -> None:
        ctl = self.ctl
        fb = ctl.feedback
        state, err = v[self._hb_i[0]], v[self._hb_i[1]]
        fb.hb_state[slot] = state
        fb.hb_error[slot] = err
        fb.status_time[slot] = ctl.rx_now
        fb.state[slot] = DriverState.ENABLED if state == CLOSED_LOOP else DriverState.FAULT if err else DriverState.DISABLED
        fb.error[slot] = err
        if err != self._last_error[slot]:
            self._last_error[slot] = err
            if err:
                names = [name for bit, name in self._err_names.items() if bit and err & bit] or [f"0x{err:08X}"]
                log.warning("%s: ODrive node %d Axis_Error %s", ctl.name, self.nodes[slot], ", ".join(names))

    def _on_encoder(self, slot: int, v: tuple, _t: float) -> None:
        ctl = self.ctl
        pos, vel = v[self._enc_i[0]], v[self._enc_i[1]]
        if not (math.isfinite(pos) and math.isfinite(vel)):
            ctl.rejected["bad_value"] += 1
            return
        fb = ctl.feedback
        u = self.units[slot]
        fb.pos[slot] = u.sign * pos       # turns (float32 values, exact in float64)
        fb.speed[slot] = u.wheel_rad(vel)
        fb.speed_new = True
        fb.time[slot] = ctl.rx_now
        fb.count[slot] += 1

    def _on_iq(self, slot: int, v: tuple, _t: float) -> None:
        iq = v[self._iq_i]
        if math.isfinite(iq):
            self.ctl.feedback.current[slot] = self.units[slot].sign * iq

    # --- out -------------------------------------------------------------------------------------
    def on_estop(self, now: float) -> None:
        """Brake every wheel, then Estop (estop_ramp), or Estop at the next transmit."""
        if self._estop_ramp:
            self._start_stop(_ESTOP)
        else:
            self._stop = None
            self._estop_due = True

    def on_id_clash(self, frame_id: int, now: float) -> None:
        """Another node sent `frame_id`, one of the client's frames (the controller latches FAULT
        and asks for QUICK_STOP): remember which axis it commands."""
        slot = self._slot_of.get(frame_id)
        if slot is not None:
            self._clash_at[slot] = now

    def _start_stop(self, kind: str) -> None:
        if self._stop is None:
            self._stop_at = self.ctl.rx_now
            fb = self.ctl.feedback
            for slot, ramp in enumerate(self._ramps):
                ramp.start(fb.speed[slot])
        self._stop = kind if self._stop != _ESTOP else _ESTOP   # an e-stop outranks a quick stop

    def _send_all(self, frames: list[tuple[MessageCodec, list[float]]], now: float) -> None:
        send = self.ctl.send
        for c, vals in frames:
            send(c, vals, now)

    def _next_step(self, now: float) -> None:
        """Send the next queued lifecycle step, at most one per tick."""
        if self._queue and self._step_sent_at != now:
            self._step_sent_at = now
            self._send_all(self._queue.popleft(), now)

    def send_setpoints(self, speeds: list[float], torques: list[float], now: float) -> bool:
        """One Set_Input_Vel per axis: the controller's setpoints, or the client's stop ramp."""
        self._next_step(now)
        last = self._last_tx
        dt = 0.0 if last is None else max(0.0, min(now - last, 5.0 * self.ctl.period_s))
        self._last_tx = now
        if self._estop_due:
            self._estop_due = False
            self._send_all(self._estop_frames, now)
            self.stops.append((now, _ESTOP))
        stop = self._stop
        done = stop is not None
        ok = True
        send = self.ctl.send
        iv, it = self._vel_i
        fb = self.ctl.feedback
        for slot, c in enumerate(self._vel):
            u = self.units[slot]
            if stop is not None:
                ramp = self._ramps[slot]
                t, ff = ramp.step(dt)
                if stop == _QUICK and self._clash_at[slot] > self._stop_at + self.ctl.period_s:
                    # another node goes on commanding this axis: an armed ODrive obeys any
                    # master's Set_Input_Vel, so the axis is braked in torque control instead
                    if slot not in self._braked:
                        self._braked.add(slot)
                        self._send_all(self._brake[slot], now)
                        log.info("%s: ODrive node %d goes on hearing another master: braked in torque control",
                                 self.ctl.name, self.nodes[slot])
                    else:
                        cod, vals0 = self._torque0[slot]
                        send(cod, vals0, now)
                    if not ramp.done(fb.speed[slot], now):
                        done = False
                    continue
                if t != 0.0 or not ramp.done(fb.speed[slot], now):
                    done = False
            else:
                t, ff = speeds[slot], torques[slot]
            vals = self._vel_vals[slot]
            vals[iv] = u.turns(t)
            vals[it] = u.motor_nm(ff)
            if not send(c, vals, now):
                ok = False
        if done:
            self._stop = None
            self._send_all(self._estop_frames if stop == _ESTOP else self._idle_frames, now)
            self.stops.append((now, stop or ""))
            log.info("%s: wheels at rest, %s sent to every axis", self.ctl.name,
                     "Estop" if stop == _ESTOP else "IDLE")
        return ok

    def send_commands(self, commands: list[DriverCommand], now: float) -> None:
        """Queue each command's steps (one per tick, in order); the first goes out now."""
        for cmd in commands:
            if cmd == DriverCommand.QUICK_STOP:
                self._start_stop(_QUICK)
                continue
            if cmd in (DriverCommand.ENABLE, DriverCommand.DISABLE) or (
                    cmd == DriverCommand.CLEAR_ERRORS and self._stop == _ESTOP):
                self._stop = None     # a new lifecycle command ends a stop in progress
            if cmd == DriverCommand.ENABLE and self._braked:
                self._queue.append([self._restore[i] for i in sorted(self._braked)])
                self._braked.clear()
            self._queue.extend(self._steps[cmd])
        self._next_step(now)
