"""DJI C620 / C610 for the motion controller's side: the wheel velocity loops run here.

A DJI ESC takes a current and has no velocity loop, so the controller closes each wheel's loop
itself, as DJI's chassis firmware does (a PID per wheel on the rotor speed, out: a current), with
the components the emulated drivers of the other profiles use: the driver's speed estimator and
matched reference (holocart.firmware.driver.estimator) on the unwrapped rotor angle, and its
velocity PI with feed-forward and anti-windup (holocart.firmware.driver.velocity_pi), gains
`drivers.dji.velocity_kp_nm_s_per_rad` / `velocity_ki_nm_per_rad`, window and filter
`drivers.speed_window_s` / `speed_filter_hz`.

- Out, every tick, in every state: ``Command_0`` (0x200) and, with an ESC id above 4,
  ``Command_1`` (0x1FF), each current in the ESC's motor direction, ids without a wheel 0.
  ENABLE closes the loops (bumpless: the integrators start at 0, the reference at the wheel's
  speed); DISABLE opens them: zero currents. E-stop (`drivers.dji.estop_ramp`, the default):
  every wheel brakes along `drivers.stop_ramp_rad_s2` from its speed, and once every wheel is at
  rest the currents are zero until RESET (CLEAR_ERRORS) or ENABLE; without it, zero currents at
  once (the wheels coast). QUICK_STOP (an id clash): the same ramp, then the loops hold the controller's
  setpoints (zero in FAULT): another node's command frames only reach an ESC until the next
  0x200 of the controller (a DJI ESC obeys every master), which the closed loops then oppose.
- In: ``Feedback_<id>``. Every frame's 13-bit angle is differenced against the last one into a
  multi-turn count (modulo 8192, i.e. a jump of more than half a turn is a wrap): that is the
  odometry's position. A gap between two frames longer than the unwrap can bridge at the top
  speed is re-synchronised on the speed estimate (counted in `resyncs`). The speed the odometry
  reports is the ESC's rpm; the torque current feeds the driver's fault monitors, run here
  (over-current, encoder loss: the error word of that wheel, i.e. DRIVER_ERROR).
- Supervision: an ESC whose feedback is older than `controller.feedback_timeout_s` is
  FEEDBACK_TIMEOUT; a wheel reports ENABLED while its loop is closed.
"""

from __future__ import annotations

import logging
import math
from functools import partial
from typing import TYPE_CHECKING

import can

from holocart.bus import djiesc
from holocart.bus.codec import MessageCodec, Protocol
from holocart.bus.hostframes import host_protocol
from holocart.firmware.config import RobotConfig, dji_top_rotor_rev_s
from holocart.firmware.controller.lifecycle import DriverCommand
from holocart.firmware.driver.estimator import SpeedEstimator
from holocart.firmware.driver.lifecycle import DriverState
from holocart.firmware.driver.monitors import FaultMonitors
from holocart.firmware.driver.stop_ramp import StopRamp
from holocart.firmware.driver.velocity_pi import VelocityPI
from holocart.firmware.model.dynamics import STANDARD_GRAVITY
from holocart.firmware.profiles.dji.units import RotorUnits

if TYPE_CHECKING:
    from holocart.firmware.controller.node import MotionController

log = logging.getLogger(__name__)

__all__ = ["DjiDriverClient", "MultiTurn", "GAP_SPEED_MARGIN", "STOP_ZERO_BAND_RAD_S", "MAX_DT_PERIODS"]

#: a gap between two feedback frames is re-synchronised when the rotor, at this multiple of the
#: top speed, could have turned half a turn in it
GAP_SPEED_MARGIN = 1.5
#: a wheel within this speed of zero is at rest (the end of the client's stop ramp)
STOP_ZERO_BAND_RAD_S = 0.05
#: the integrator and the stop ramp never take a step longer than this many controller periods
MAX_DT_PERIODS = 4.0
_ESTOP, _QUICK = "estop", "quick_stop"
_BITS = 13


class MultiTurn:
    """One ESC's rotor angle unwrapped into a count since the first frame, and the speed estimate
    and matched reference of the wheel's velocity loop (a SpeedEstimator on the angle counter)."""

    __slots__ = ("est", "pending", "count", "last_rx", "max_gap_s", "resyncs", "updated", "_args")

    def __init__(self, counts_per_wheel_rev: float, sign: int, window: int, filter_hz: float, period_s: float,
                 max_gap_s: float):
        self.est: SpeedEstimator | None = None
        self._args = (counts_per_wheel_rev, sign, window, filter_hz, period_s)
        self.pending = 0          # counts since the last tick (the estimator takes them at the tick)
        self.count = 0            # counts since the first frame, wheel convention
        self.last_rx: float | None = None
        self.max_gap_s = max_gap_s
        self.resyncs = 0
        self.updated: float | None = None   # when the estimator last took the pending counts

    def tick(self, now: float) -> tuple[int, float]:
        """The controller's tick: the counts since the last one into the estimator; (counts, dt)."""
        est = self.est
        if est is None:
            return 0, 0.0
        last = self.updated
        dt = 0.0 if last is None else max(0.0, now - last)
        self.updated = now
        dc = self.pending
        self.pending = 0
        est.update(dc, dt, now)
        return dc, dt

    def frame(self, angle: int, now: float) -> int:
        """One feedback frame's angle (0..8191) at `now`: the counts moved since the last one."""
        est = self.est
        if est is None:
            cpr, sign, window, f, p = self._args
            self.est = SpeedEstimator(_BITS, cpr, sign, window, f, p, angle)
            self.last_rx = now
            return 0
        dc = est.delta(angle)
        last = self.last_rx
        self.last_rx = now
        if last is not None and now - last > self.max_gap_s:
            fixed = est.resync(dc, now - last)
            if fixed != dc:
                self.resyncs += 1
                log.warning("rotor angle re-synchronised after a %.1f ms feedback gap (%+d turns)",
                            (now - last) * 1e3, (fixed - dc) // djiesc.ANGLE_COUNTS)
            dc = fixed
        self.pending += dc
        self.count += dc
        return dc


class DjiDriverClient:
    """Binds a MotionController's driver side to DJI ESCs (see the module docstring)."""

    @staticmethod
    def protocol(cfg: RobotConfig) -> Protocol:
        return djiesc.robot_protocol(cfg.drivers.dji.esc, host_protocol(cfg.host_id_base))

    @staticmethod
    def frame_ids(cfg: RobotConfig, what: str, slot: int) -> tuple[int, ...]:
        """setpoint: the command frame carrying the wheel's current; feedback: Feedback_<id>;
        heartbeat: none (a DJI ESC has none)."""
        esc, esc_id = cfg.drivers.dji.esc, cfg.wheels[slot].node_id
        if what == "setpoint":
            return (djiesc.command_codec(esc, esc_id).frame_id,)
        if what == "feedback":
            return (djiesc.feedback_codec(esc, esc_id).frame_id,)
        if what == "heartbeat":
            return ()
        raise KeyError(what)

    @staticmethod
    def setpoint_messages(cfg: RobotConfig, slots: list[int], speed_rad_s: float) -> list[can.Message]:
        """A rogue node's command frames for these wheels (other ESCs of a frame get 0). A DJI
        frame carries no speed, only a current: here the one a node without a velocity loop
        sends to keep a wheel rolling at `speed_rad_s`, the controller model's rolling-resistance
        torque of the wheel (M·g/N·η, signed), clamped to the motor's current limit."""
        esc = cfg.drivers.dji.esc
        m = cfg.controller.model
        mass = cfg.chassis.mass_kg if m.mass_kg is None else m.mass_kg
        eta = cfg.plant.rolling_resistance_m if m.rolling_resistance_m is None else m.rolling_resistance_m
        roll_nm = mass * STANDARD_GRAVITY / len(cfg.wheels) * eta
        frames: dict[int, tuple[MessageCodec, list[float]]] = {}
        for slot in slots:
            esc_id = cfg.wheels[slot].node_id
            c = djiesc.command_codec(esc, esc_id)
            _c, vals = frames.setdefault(c.frame_id, (c, [0.0] * len(c.signal_names)))
            u = RotorUnits(cfg, slot, controller=True)
            amps = u.motor_a(math.copysign(roll_nm, speed_rad_s) if speed_rad_s else 0.0)
            vals[djiesc.command_slot(esc, esc_id)] = max(-u.current_limit_a, min(u.current_limit_a, amps))
        return [c.message_seq(vals) for _fid, (c, vals) in sorted(frames.items())]

    def __init__(self, ctl: MotionController, cfg: RobotConfig):
        self.ctl = ctl
        d = cfg.drivers
        dj = d.dji
        n = ctl.n
        fb = ctl.feedback
        esc = dj.esc
        self.units = [RotorUnits(cfg, i, controller=True) for i in range(n)]
        self.esc_ids = [w.node_id for w in cfg.wheels]
        period = ctl.period_s
        self._max_dt = MAX_DT_PERIODS * period
        window = max(1, round(float(d.speed_window_s) * float(cfg.controller.loop_rate_hz)))
        self.turns: list[MultiTurn] = []
        self.pis: list[VelocityPI] = []
        self.monitors: list[FaultMonitors] = []
        self._ramps: list[StopRamp] = []
        for i, u in enumerate(self.units):
            top = GAP_SPEED_MARGIN * dji_top_rotor_rev_s(cfg, i)
            self.turns.append(MultiTurn(u.counts_per_wheel_rev, int(u.sign), window, float(d.speed_filter_hz),
                                        period, 0.5 / top))
            limit_nm = u.current_limit_a * u.wheel_nm_per_a
            self.pis.append(VelocityPI(dj.velocity_kp_nm_s_per_rad, dj.velocity_ki_nm_per_rad, limit_nm))
            self.monitors.append(FaultMonitors(u.current_limit_a, d.overcurrent_time_s, d.encoder_loss_time_s))
            m = cfg.wheel_motor(i)
            self._ramps.append(StopRamp(d.stop_ramp_rad_s2, m.inertia_at_wheel_kgm2 * d.stop_ramp_rad_s2,
                                        STOP_ZERO_BAND_RAD_S))
            fb.rad_per_unit[i] = 2.0 * math.pi / u.counts_per_wheel_rev
            fb.pos[i] = 0

        # command frames: only the groups this robot's ESC ids are in, each ESC's current at its slot
        rows: dict[int, tuple[MessageCodec, list[float], list[tuple[int, int]]]] = {}
        for slot, esc_id in enumerate(self.esc_ids):
            c = djiesc.command_codec(esc, esc_id)
            row = rows.setdefault(c.frame_id, (c, [0.0] * len(c.signal_names), []))
            row[2].append((djiesc.command_slot(esc, esc_id), slot))
        # 0x1FF before 0x200 would win arbitration anyway; send in the order the ids say
        self._rows = tuple(rows[k] for k in sorted(rows))
        ctl.tx_ids = ctl.tx_ids | frozenset(rows)

        fb0 = djiesc.feedback_codec(esc, self.esc_ids[0])
        self._fb_i = tuple(fb0.signal_names.index(s) for s in ("angle", "speed", "current", "temperature"))
        for slot, esc_id in enumerate(self.esc_ids):
            ctl.handlers[djiesc.feedback_codec(esc, esc_id).frame_id] = partial(self._on_feedback, slot)

        self._closed = False                  # ENABLE .. DISABLE: the loops are closed
        self._stop: str | None = None         # _ESTOP / _QUICK while braking
        self._latched = False                 # after an e-stop: zero currents until RESET / ENABLE
        self._estop_ramp = bool(dj.estop_ramp)
        self._err = [0] * n                   # the monitors' flags per wheel (DriverError)
        self._i_cmd = [0.0] * n               # last commanded current, wheel convention
        self.currents = [0.0] * n             # last current sent, motor direction (telemetry)
        self.temperatures = [0] * n
        #: the stops the client performed: (time the currents went to zero, "estop" / "quick_stop")
        self.stops: list[tuple[float, str]] = []

    # --- in --------------------------------------------------------------------------------------
    def _on_feedback(self, slot: int, v: tuple, _t: float) -> None:
        ctl = self.ctl
        now = ctl.rx_now
        i = self._fb_i
        mt = self.turns[slot]
        mt.frame(v[i[0]], now)
        fb = ctl.feedback
        u = self.units[slot]
        fb.pos[slot] = mt.count
        fb.speed[slot] = u.wheel_rad_s(v[i[1]])
        fb.speed_new = True
        fb.current[slot] = u.sign * v[i[2]]
        self.temperatures[slot] = v[i[3]]
        fb.state[slot] = DriverState.ENABLED if self._closed and self._stop is None else DriverState.DISABLED
        fb.error[slot] = self._err[slot]
        fb.time[slot] = now
        fb.count[slot] += 1

    # --- out -------------------------------------------------------------------------------------
    def on_estop(self, now: float) -> None:
        """Brake every wheel, then zero currents (estop_ramp); or zero currents now."""
        self._latched = True
        if self._estop_ramp and self._closed:
            self._start_stop(_ESTOP)
        else:
            self._stop = None
            self._open()
            self.stops.append((now, _ESTOP))

    def _start_stop(self, kind: str) -> None:
        if self._stop is None:
            fb = self.ctl.feedback
            for slot, ramp in enumerate(self._ramps):
                ramp.start(fb.speed[slot])
        self._stop = kind if self._stop != _ESTOP else _ESTOP   # an e-stop outranks a quick stop

    def _open(self) -> None:
        self._closed = False
        for pi in self.pis:
            pi.reset()

    def _close(self) -> None:
        if not self._closed:
            for pi in self.pis:
                pi.reset()
        self._closed = True

    def send_commands(self, commands: list[DriverCommand], now: float) -> None:
        for cmd in commands:
            if cmd == DriverCommand.ENABLE:
                self._stop = None
                self._latched = False
                self._close()
            elif cmd == DriverCommand.DISABLE:
                self._stop = None
                self._open()
            elif cmd == DriverCommand.CLEAR_ERRORS:
                self._err = [0] * self.ctl.n
                for m in self.monitors:
                    m.reset()
                if self._latched:
                    self._latched = False
                    self._stop = None
                    self._open()
            elif cmd == DriverCommand.QUICK_STOP:
                if self._closed:
                    self._start_stop(_QUICK)

    def send_setpoints(self, speeds: list[float], torques: list[float], now: float) -> bool:
        """Every wheel's loop for this tick, then the command frames."""
        stop = self._stop
        closed = self._closed and not (self._latched and stop is None)
        done = stop is not None
        fb = self.ctl.feedback
        i_cmd = self._i_cmd
        for slot, mt in enumerate(self.turns):
            est = mt.est
            u = self.units[slot]
            amps = 0.0
            if est is not None:
                dc, dt = mt.tick(now)
                dt = min(dt, self._max_dt)
                if closed and dt > 0.0 and not self._err[slot]:
                    bad = self.monitors[slot].check(fb.current[slot], i_cmd[slot], dc, now)
                    if bad:
                        self._err[slot] |= int(bad)
                        fb.error[slot] = self._err[slot]
                        log.warning("%s: ESC %d: %s at t=%.6f", self.ctl.name, self.esc_ids[slot],
                                    "over-current" if bad & 1 else "encoder loss", now)
                t = 0.0
                if closed:
                    if stop is not None:
                        ramp = self._ramps[slot]
                        t, ff = ramp.step(dt)
                        if t != 0.0 or not ramp.done(fb.speed[slot], now):
                            done = False
                    else:
                        t, ff = speeds[slot], torques[slot]
                    amps = self.pis[slot].step(est.err, ff, dt) / u.wheel_nm_per_a
                est.follow(closed, t, now, self.ctl.period_s)
            i_cmd[slot] = amps
            self.currents[slot] = u.sign * amps
        if done and closed:
            self._stop = None
            self.stops.append((now, stop or ""))
            if stop == _ESTOP:
                self._open()
                log.info("%s: wheels at rest after the e-stop: zero currents", self.ctl.name)
                for slot in range(len(self.turns)):
                    i_cmd[slot] = 0.0
                    self.currents[slot] = 0.0
            else:   # a quick stop: the loops hold the wheels at the controller's (zero) setpoints
                log.info("%s: wheels at rest after the quick stop: holding them", self.ctl.name)
        ok = True
        send = self.ctl.send
        cur = self.currents
        for c, vals, fill in self._rows:
            for vi, slot in fill:
                vals[vi] = cur[slot]
            if not send(c, vals, now):
                ok = False
        return ok
