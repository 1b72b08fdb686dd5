"""The motor driver node: one per wheel, a velocity loop around the motor's current stage.

It sees the world only through its python-can bus and its `MotorPort` (power stage, current
sensor, encoder counter). Its behaviour is written against plain components and the lifecycle
of holocart.firmware.driver.lifecycle; a *wire profile* (holocart.firmware.profiles) binds it to
frames: it decodes frames into the events below, encodes feedback, owns the periodic-transmit
table, the acceptance filter and what feeds the watchdog. Speeds are in the *wheel convention*
(positive = rolling along the wheel's rolling direction); the config's `inverted` flag is applied
only at the port.

Events (called by the wire profile from the receive handler, "the CAN interrupt"):
`enable`, `disable`, `clear_errors`, `quick_stop`, `estop`, `setpoint(speed, torque, limit)`,
`feed_watchdog`, and `on_id_clash` (from the node base). Their effect follows the transition
table of the lifecycle module. Settings a profile may change at run time (protocol-free; what a
drive's own configuration commands do, e.g. ODrive's Set_Controller_Mode, Set_Limits,
Set_Vel_Gains):

- `set_control_mode(VELOCITY | TORQUE)`: the velocity PI (the default), or torque control: the
  commanded torque is the setpoint torque, limited so that the wheel does not pass the velocity
  limit (the torque the PI's Kp would apply at the limit, as ODrive's torque-mode velocity
  limit), and clamped to the torque limit. Switching restarts the PI's integrator.
- `set_input_ramp(rate)`: the velocity target moves towards each new setpoint at `rate` rad/s²
  (a velocity ramp input, ODrive's VEL_RAMP), from the speed the wheel had when the loop closed;
  None: the setpoint is the target at once (passthrough, the default).
- `setpoint_clamped(speed, torque)`: a setpoint whose speed is clamped to the velocity limit
  instead of faulting (ODrive's `enable_vel_limit`); `torque_setpoint(torque)` sets only the
  torque (the feed-forward in velocity control, the command in torque control).
- `set_limits(speed, current)`: the velocity limit (rad/s; clamped setpoints, torque control)
  and the current limit (A, at most the motor's `current_limit_a`: the PI's and torque control's
  clamp; the over-current monitor keeps the motor's limit).
- `set_gains(kp, ki)`: the velocity PI's gains (N·m·s/rad, N·m/rad at the wheel).
- `set_watchdog_timeout(s)`: 0 switches the watchdog off.
- `reboot()`: back to the state after power-up (DISABLED, no errors, the config's settings, the
  position counting from 0 again), as a drive that restarts.
- `clash_faults`: False makes an id clash a counted event only (a drive that does not check).

- FAULT is left only by CLEAR_ERRORS (→ DISABLED, every error flag cleared); ENABLE there is
  refused (counted in `refused_commands`). In DISABLED the commanded current is 0; in FAULT it
  is 0 once the wheel has stopped (below).
- How a fault stops the wheel depends on its class (`drivers.stop_mode`): `ramp` (a category-1
  stop: an ENABLED driver brakes along `stop_ramp_rad_s2`, still in FAULT and ignoring setpoints,
  and takes the torque off at zero speed) or `coast` (category 0: current 0 at once). Classes:
  estop (the EStop frame, latched inside the receive handler), command (a setpoint out of range,
  an id clash), loop (this driver's own loop stalled, below), hardware (over-current, encoder
  loss: always coast, the motor path can no longer brake under control). Defaults: every class
  but hardware ramps, so one bad or rogue frame brakes the robot instead of letting it roll.
- QUICK_STOP: an ENABLED driver brakes along the stop ramp ignoring setpoints and then disables
  itself (as after a watchdog expiry, without the watchdog flag).
- Id clash: a frame with one of this driver's own transmit ids comes from another node; counted,
  and latched as a command-class fault.
- Loop overrun: a tick interval in which the encoder counter could have moved half its range at
  GAP_SPEED_MARGIN × the top speed cannot be unwrapped by differencing alone: the count is
  re-synchronised on the best guess (the speed estimate × the interval, among the counts the
  hardware counter allows), never integrated silently modulo the counter. A driver that was
  driving its wheel (ENABLED, or braking) latches FAULT (loop class): its loop was absent for that
  long. A driver without torque only counts it (`loop_overruns`): an unpowered wheel cannot
  change its speed enough during the gap to defeat the guess.
- The watchdog is fed by what the wire profile says (holocart: every frame addressed to this
  node). When it expires in ENABLED (watchdog flag set at once; `stop_mode.watchdog`) the velocity
  target ramps from the estimated speed to zero at `stop_ramp_rad_s2`: the setpoint's
  feed-forward is dropped and the ramp's own is applied. Once the target is zero and the wheel has
  settled (holocart.firmware.driver.stop_ramp), the driver disables itself, keeping the watchdog
  flag until the next ENABLE / CLEAR_ERRORS. Frames arriving during the ramp do not cancel it
  (only ENABLE does): a link that dropped out once is not trusted mid-stop.
- `drivers.auto_enable`: a valid setpoint arriving while DISABLED closes the loop. An explicit
  DISABLE disarms this until the next ENABLE (so DISABLE always wins over a setpoint stream).
- command out of range: |speed setpoint| > max_speed_rad_s (default: the controller's
  `max_wheel_speed_rad_s`, the fastest a healthy controller ever commands) plus the profile's
  wire tolerance, or a non-finite speed or torque. The offending setpoint is discarded.

Tick stages: 1 sensors (counter → count, speed, the PI's matched error: estimator module),
2 supervision (fault monitors), 3 watchdog and target (setpoint or stop ramp), 4 velocity PI,
5 output to the port, 6 the profile's periodic transmits.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from typing import NamedTuple

import can

from holocart.firmware.config import RobotConfig
from holocart.firmware.driver.estimator import SpeedEstimator
from holocart.firmware.driver.lifecycle import HARDWARE, LATCHED, DriverError, DriverEvent, DriverState, next_state
from holocart.firmware.driver.monitors import (
    CURRENT_SHORTFALL_FRACTION,
    DRIVEN_HARD_FRACTION,
    OVERCURRENT_FRACTION,
    FaultMonitors,
)
from holocart.firmware.driver.stop_ramp import STOP_HOLD_MAX_S, STOP_SETTLE_S, StopRamp
from holocart.firmware.driver.velocity_pi import INTEGRATOR_BLEED_S, VelocityPI
from holocart.firmware.driver.watchdog import Watchdog
from holocart.firmware.profiles import DriverWire, driver_wire
from holocart.firmware.runtime.node import Node
from holocart.firmware.runtime.port import MotorPort

log = logging.getLogger(__name__)

__all__ = ["MotorDriver", "DriverTelemetry", "VELOCITY", "TORQUE", "GAP_SPEED_MARGIN", "MAX_DT_PERIODS", "OVERCURRENT_FRACTION",
           "DRIVEN_HARD_FRACTION", "CURRENT_SHORTFALL_FRACTION", "STOP_HOLD_MAX_S", "STOP_SETTLE_S",
           "INTEGRATOR_BLEED_S"]

#: a tick interval is a loop overrun when the wheel, at this multiple of the top speed (the larger
#: of the motor's free speed and max_speed_rad_s), could move the encoder counter half its range
GAP_SPEED_MARGIN = 1.5
#: the integrator and the stop ramp never take a step longer than this many nominal periods
#: (a real-time hiccup must not dump a large integral step into the motor); the speed estimate
#: and the fault timers use the true interval.
MAX_DT_PERIODS = 4.0
#: with the watchdog off, setpoints at most this far apart are a stream (a new one is reached by
#: the time the next is due); a lone setpoint is reached in one tick
STREAM_MAX_S = 0.1

_ENABLED, _DISABLED, _FAULT = DriverState.ENABLED, DriverState.DISABLED, DriverState.FAULT
#: control modes (set_control_mode)
VELOCITY, TORQUE = "velocity", "torque"
# the flags as plain ints: the error word is an int on the hot path
_WD = int(DriverError.WATCHDOG)
_NOT_WD = ~_WD


class DriverTelemetry(NamedTuple):
    """A snapshot of a driver for the bench (no CAN); wheel convention, SI units."""

    time_s: float
    state: int
    state_name: str
    error: int
    setpoint_speed_rad_s: float
    setpoint_torque_nm: float
    target_speed_rad_s: float
    speed_rad_s: float
    position_counts: int
    position_rad: float
    current_command_a: float
    current_measured_a: float


class MotorDriver(Node):
    """One wheel's motor driver: `MotorDriver(cfg, slot, bus, port)`, then `poll(now)`, `tick(now)`.

    `cfg` is the RobotConfig, `slot` the wheel's index in `cfg.wheels`, `bus` a python-can bus,
    `port` the wheel's MotorPort, `wire` the profile class (default: the one `drivers.protocol`
    names). `tick(now)` is meant to run at `cfg.drivers.loop_rate_hz`, right after `poll(now)`;
    it uses the measured interval between ticks.
    """

    DISABLED, ENABLED, FAULT = _DISABLED, _ENABLED, _FAULT
    state_names = {s.value: s.name for s in DriverState}
    #: {error name: flag}
    error_bits = {str(e.name).lower(): int(e) for e in DriverError}
    #: flags that latch FAULT (all but the watchdog)
    latched_mask = int(LATCHED)

    def __init__(self, cfg: RobotConfig, slot: int, bus: can.BusABC, port: MotorPort,
                 wire: type[DriverWire] | None = None):
        if not 0 <= slot < len(cfg.wheels):
            raise ValueError(f"wheel slot {slot} out of range: the robot has {len(cfg.wheels)} wheels")

        wheel = cfg.wheels[slot]
        motor = cfg.wheel_motor(slot)
        d = cfg.drivers
        self.slot = slot
        self.node_id = wheel.node_id
        self.wheel_name = wheel.name
        self.inverted = bool(wheel.inverted)
        wire_cls = wire if wire is not None else driver_wire(cfg)
        super().__init__(f"driver{wheel.node_id}", bus, wire_cls.protocol(cfg))
        self.port = port

        # --- the wheel, its motor and the loop ----------------------------------------------------
        self._sign = -1 if self.inverted else 1
        self.counts_per_rev = int(motor.counts_per_wheel_rev)
        self.current_limit_a = float(motor.current_limit_a)
        nm_per_a = motor.torque_constant_nm_per_a * motor.gear_ratio * motor.gear_efficiency
        self._nm_per_a = nm_per_a
        self._a_per_nm = 1.0 / nm_per_a
        self.motor_current_limit_a = self.current_limit_a      # the hardware's: set_limits stays below
        self.torque_limit_nm = self.current_limit_a * nm_per_a
        self.period_s = 1.0 / d.loop_rate_hz
        self._max_dt = MAX_DT_PERIODS * self.period_s
        self.max_speed_rad_s = float(d.max_speed_rad_s if d.max_speed_rad_s is not None
                                     else cfg.controller.max_wheel_speed_rad_s)
        #: the velocity limit of clamped setpoints and torque control (set_limits)
        self.vel_limit_rad_s = self.max_speed_rad_s
        window = max(1, round(float(d.speed_window_s) * float(d.loop_rate_hz)))
        self.estimator = SpeedEstimator(int(port.counter_bits), self.counts_per_rev, self._sign, window,
                                        float(d.speed_filter_hz), self.period_s, int(port.encoder_count()))
        self._rad_per_count = self.estimator.rad_per_count
        #: a tick interval longer than this cannot be unwrapped safely (see GAP_SPEED_MARGIN)
        top = GAP_SPEED_MARGIN * max(motor.free_speed_rad_s, self.max_speed_rad_s)
        self.max_gap_s = self.estimator.half_range_rad / top
        self.pi = VelocityPI(d.velocity_kp_nm_s_per_rad, d.velocity_ki_nm_per_rad, self.torque_limit_nm)
        self.monitors = FaultMonitors(self.current_limit_a, d.overcurrent_time_s, d.encoder_loss_time_s)
        self.watchdog = Watchdog(d.watchdog_timeout_s)
        #: one count per tick, as a speed (the zero band of a stop is two of them)
        self.speed_resolution_rad_s = self._rad_per_count / self.period_s
        self.ramp = StopRamp(d.stop_ramp_rad_s2, motor.inertia_at_wheel_kgm2 * d.stop_ramp_rad_s2,
                             max(2.0 * self.speed_resolution_rad_s, 0.05))
        #: the estimator's window in ticks, its bound at a constant speed (one count per window)
        #: and its lag under a constant acceleration
        self.speed_window_ticks = window
        self.speed_error_bound_rad_s = self.speed_resolution_rad_s / window
        self.speed_lag_s = self.estimator.lag_s()
        #: latched flags whose stop mode is `ramp` (the rest coast); hardware flags always coast
        modes = d.stop_mode
        self._ramp_mask = int((DriverError.ESTOP if modes.estop == "ramp" else 0)
                              | (DriverError.COMMAND_RANGE | DriverError.ID_CLASH if modes.command == "ramp" else 0)
                              | (DriverError.LOOP_OVERRUN if modes.loop == "ramp" else 0)) & ~int(HARDWARE)
        self._wd_ramps = modes.watchdog == "ramp"
        self._auto_enable = bool(d.auto_enable)
        self._auto_armed = self._auto_enable
        self._cfg_gains = (float(d.velocity_kp_nm_s_per_rad), float(d.velocity_ki_nm_per_rad))
        self._cfg_watchdog_s = float(d.watchdog_timeout_s)
        self.control_mode = VELOCITY
        self._torque_mode = False
        self._input_ramp: float | None = None   # rad/s², or None: passthrough
        self._ramp_t = 0.0                      # the ramped velocity target
        #: an id clash latches a command-class fault (False: only counted)
        self.clash_faults = True

        # --- run-time state (plain floats and ints) ----------------------------------------------
        self._state = _DISABLED
        self._error = 0
        self._now = 0.0
        self._last_tick: float | None = None
        self._sp_seen = -math.inf       # arrival of the last setpoint seen by a tick ...
        self._sp_dt = math.inf          # ... and the interval before it
        self._i_meas = 0.0              # wheel convention
        self._i_cmd = 0.0               # wheel convention
        self._cmd_speed = 0.0           # last accepted setpoint, wheel convention
        self._cmd_torque = 0.0
        self._cmd_time = -math.inf
        self._target = 0.0              # what the loop follows (the setpoint, or the stop ramp)
        #: a controlled stop in progress: the target follows the stop ramp, setpoints are ignored.
        #: In ENABLED (watchdog, QUICK_STOP) the driver disables itself at standstill; in FAULT
        #: (a ramp-mode fault) it takes the torque off and stays in FAULT.
        self._braking = False
        self.refused_commands = 0
        self.range_faults = 0
        self.loop_overruns = 0
        self.max_tick_gap_s = 0.0
        #: (time, error name) of the last latched flags, newest last
        self.fault_log: deque[tuple[float, str]] = deque(maxlen=64)

        self.wire = wire_cls(self, cfg, slot)   # handlers, periodic transmits, tx ids, filters
        port.set_current(0.0)

    # ============================================================================================
    # events: called by the wire profile inside poll() / on_frame() ("the CAN interrupt")
    def feed_watchdog(self) -> None:
        self.watchdog.feed(self._now)

    def setpoint(self, speed: float, torque: float, limit: float) -> None:
        """A speed (rad/s) and feed-forward torque (N·m) setpoint; `limit` is max_speed_rad_s plus
        the wire's tolerance (half an LSB). Out of range or not finite: a command fault."""
        now = self._now
        # NaN fails every comparison, so "not (<=)" also catches it
        if not (-limit <= speed <= limit) or not math.isfinite(torque):
            self.range_faults += 1
            self._latch(DriverError.COMMAND_RANGE, now)
            return
        self._cmd_speed = speed
        self._cmd_torque = torque
        self._cmd_time = now
        if self._state == _DISABLED and self._auto_armed:
            self._enable(now)

    def setpoint_clamped(self, speed: float, torque: float) -> None:
        """A setpoint whose speed beyond the velocity limit is clamped to it (not a fault); a
        non-finite speed or torque is a command fault (nothing to clamp it to)."""
        lim = self.vel_limit_rad_s
        if speed > lim:
            speed = lim
        elif speed < -lim:
            speed = -lim
        self.setpoint(speed, torque, math.inf)

    def torque_setpoint(self, torque: float) -> None:
        """Only the torque (N·m at the wheel): feed-forward in velocity control, the command in
        torque control. Not finite: a command fault."""
        if not math.isfinite(torque):
            self.range_faults += 1
            self._latch(DriverError.COMMAND_RANGE, self._now)
            return
        self._cmd_torque = torque

    def set_control_mode(self, mode: str) -> None:
        """VELOCITY (the PI) or TORQUE (the setpoint torque, velocity-limited); ValueError else."""
        if mode not in (VELOCITY, TORQUE):
            raise ValueError(f"control mode {mode!r}: {VELOCITY} or {TORQUE}")
        if mode != self.control_mode:
            self.control_mode = mode
            self._torque_mode = mode == TORQUE
            self.pi.reset()
            self._ramp_t = self.estimator.speed

    def set_input_ramp(self, rate_rad_s2: float | None) -> None:
        """Velocity ramp input at this rate (rad/s², > 0), or None for passthrough."""
        if rate_rad_s2 is not None and not (rate_rad_s2 > 0.0 and math.isfinite(rate_rad_s2)):
            raise ValueError(f"input ramp {rate_rad_s2!r}: must be a finite rate > 0, or None")
        if rate_rad_s2 is not None and self._input_ramp is None:
            self._ramp_t = self._target if self._state == _ENABLED else self.estimator.speed
        self._input_ramp = rate_rad_s2

    def set_limits(self, speed_rad_s: float, current_a: float) -> None:
        """The velocity limit (rad/s) and the current limit (A, clamped to the motor's); values
        that are not finite and > 0 are refused (ValueError), nothing changes."""
        if not (speed_rad_s > 0.0 and math.isfinite(speed_rad_s) and current_a > 0.0 and math.isfinite(current_a)):
            raise ValueError(f"limits {speed_rad_s!r} rad/s, {current_a!r} A: must be finite and > 0")
        self.vel_limit_rad_s = float(speed_rad_s)
        self.current_limit_a = min(float(current_a), self.motor_current_limit_a)
        self.torque_limit_nm = self.current_limit_a * self._nm_per_a
        self.pi.limit_nm = self.torque_limit_nm

    def set_gains(self, kp: float, ki: float) -> None:
        """The velocity PI's gains (wheel N·m·s/rad, N·m/rad); finite and >= 0, else ValueError."""
        if not (kp >= 0.0 and ki >= 0.0 and math.isfinite(kp) and math.isfinite(ki)):
            raise ValueError(f"gains {kp!r}, {ki!r}: must be finite and >= 0")
        self.pi.kp = float(kp)
        self.pi.ki = float(ki)

    def set_watchdog_timeout(self, timeout_s: float) -> None:
        """The watchdog's timeout (s); 0 switches it off."""
        self.watchdog.set_timeout(timeout_s)

    def reboot(self) -> None:
        """Back to the state after power-up: DISABLED without errors, the config's settings
        (velocity control, passthrough, limits, gains, watchdog), the position counting from 0."""
        self._disable()
        self._error = 0
        self.monitors.reset()
        self._auto_armed = self._auto_enable
        self.control_mode, self._torque_mode, self._input_ramp = VELOCITY, False, None
        self.vel_limit_rad_s = self.max_speed_rad_s
        self.current_limit_a = self.motor_current_limit_a
        self.torque_limit_nm = self.pi.limit_nm = self.current_limit_a * self._nm_per_a
        self.pi.kp, self.pi.ki = self._cfg_gains
        self.watchdog.set_timeout(self._cfg_watchdog_s)
        self.estimator.count = 0
        self._cmd_time = -math.inf
        log.info("%s: rebooted", self.name)

    def enable(self) -> bool:
        """ENABLE: close the loop; False (counted) in FAULT."""
        self._auto_armed = self._auto_enable
        ok = self._enable(self._now)
        if not ok:
            self.refused_commands += 1
        return ok

    def disable(self) -> None:
        self._auto_armed = False
        if self._state == _ENABLED:
            self._disable()

    def clear_errors(self) -> None:
        self._error = 0
        self.monitors.reset()
        self.wire.on_clear_errors()
        if self._state == _FAULT:
            self._state = next_state(self._state, DriverEvent.CLEAR_ERRORS)
            self._braking = False           # a fault's stop ramp in progress ends: torque off
            self.pi.reset()
            self._i_cmd = 0.0
            self.port.set_current(0.0)
            log.info("%s: errors cleared, DISABLED", self.name)

    def quick_stop(self) -> None:
        """QUICK_STOP: brake to a stop ignoring setpoints, then disable."""
        self._auto_armed = False            # setpoints must not re-enable it
        if self._state == _ENABLED and not self._braking:
            self._start_braking()
            log.info("%s: quick stop at t=%.6f", self.name, self._now)

    def estop(self) -> None:
        self._latch(DriverError.ESTOP, self._now)

    def on_id_clash(self, frame_id: int) -> None:
        """Another node sends this driver's own frames (e.g. a second driver with our node id)."""
        if self.clash_faults:
            self._latch(DriverError.ID_CLASH, self._now)

    # ============================================================================================
    # transitions
    def _start_braking(self) -> None:
        """Begin a controlled stop: the target ramps from the estimated speed to zero."""
        self._braking = True
        self._target = self.estimator.speed
        self.ramp.start(self.estimator.speed)
        self._cmd_speed = self._cmd_torque = 0.0

    def _enable(self, now: float) -> bool:
        """DISABLED/ENABLED -> ENABLED (closed loop, bumpless from zero integral); False in FAULT."""
        if self._state == _FAULT:
            return False
        if self._state != _ENABLED or self._braking:
            self.pi.reset()
            self._braking = False
            self.monitors.reset()
            self._ramp_t = self.estimator.speed
            if now - self._cmd_time > self.watchdog.timeout_s:  # a stale setpoint is no setpoint
                self._cmd_speed = self._cmd_torque = 0.0
        self._error &= _NOT_WD
        self.watchdog.feed(now)
        if self._state != _ENABLED:
            self._state = next_state(self._state, DriverEvent.ENABLE)
            log.info("%s: ENABLED", self.name)
        return True

    def _disable(self) -> None:
        self._state = _DISABLED
        self._braking = False
        self.pi.reset()
        self._i_cmd = 0.0
        self._cmd_speed = self._cmd_torque = 0.0
        self.port.set_current(0.0)
        log.info("%s: DISABLED", self.name)

    def _latch(self, mask: int, now: float) -> None:
        """Latch FAULT with `mask` and stop the wheel by the stop mode of its class: a driver that
        is driving the wheel brakes along the stop ramp (ramp) or lets go at once (coast); any
        hardware flag, or a driver that is not driving, means torque off at once."""
        mask = int(mask)
        new = mask & ~self._error
        driving = self._state == _ENABLED or self._braking
        self._error |= mask
        self._state = next_state(self._state, DriverEvent.FAULT)
        self._cmd_speed = self._cmd_torque = 0.0
        if driving and new and not (new & ~self._ramp_mask):
            if not self._braking:   # (a ramp already running keeps its course)
                self._start_braking()
        elif new or not self._braking:
            self._braking = False
            self.pi.reset()
            self._i_cmd = 0.0
            self.port.set_current(0.0)
        if new:
            for e in DriverError:
                if new & e:
                    self.fault_log.append((now, str(e.name).lower()))
                    log.warning("%s: FAULT %s at t=%.6f", self.name, str(e.name).lower(), now)

    def _overrun(self, dc: int, dt: float, now: float) -> int:
        """A tick gap the counter cannot bridge: re-synchronise (the estimator's best guess) and
        latch FAULT if the driver was driving."""
        dc = self.estimator.resync(dc, dt)
        self.loop_overruns += 1
        if dt > self.max_tick_gap_s:
            self.max_tick_gap_s = dt
        log.warning("%s: loop overrun: %.1f ms between ticks (at most %.1f ms can be unwrapped)",
                    self.name, dt * 1e3, self.max_gap_s * 1e3)
        if self._state == _ENABLED or self._braking:
            self._latch(DriverError.LOOP_OVERRUN, now)
        return dc

    # ============================================================================================
    # the control tick
    def tick(self, now: float) -> None:
        """One loop period: sensors -> supervision -> watchdog -> velocity PI -> port -> transmits."""
        last = self._last_tick
        dt = now - last if last is not None else 0.0
        self._last_tick = now
        self._now = now
        port = self.port
        sign = self._sign
        est = self.estimator

        # 1. sensors: counts moved, speed estimate, the PI's matched error
        dc = est.delta(port.encoder_count())
        if dt > self.max_gap_s:
            dc = self._overrun(dc, dt, now)
        est.update(dc, dt, now)
        if dt > self._max_dt:
            dt = self._max_dt

        # 2. current sensor and supervision (effects of the previous tick's command)
        i_meas = port.measured_current() * sign
        self._i_meas = i_meas
        if (self._state != _FAULT or self._braking) and dt > 0.0:
            bad = self.monitors.check(i_meas, self._i_cmd, dc, now)
            if bad:
                for flag in (DriverError.OVERCURRENT, DriverError.ENCODER_LOSS):
                    if bad & flag:
                        self._latch(flag, now)
        state = self._state

        # 3. watchdog and target; 4. velocity PI with feed-forward and anti-windup
        i_cmd = 0.0
        closed = False
        t = 0.0
        if state == _ENABLED and not self._braking and self.watchdog.expired(now):
            self._error |= _WD
            log.warning("%s: watchdog expired at t=%.6f, %s", self.name, now,
                        "stopping" if self._wd_ramps else "coasting")
            if self._wd_ramps:
                self._start_braking()
            else:
                self._disable()
                state = _DISABLED
        if state == _ENABLED or self._braking:
            run_loop = True
            if self._braking:
                t, ff = self.ramp.step(dt)
                self._target = t
                if t == 0.0:
                    self.pi.bleed(dt)   # holding zero: let the integrator go
                    if self.ramp.done(est.speed, now):
                        run_loop = False
                        if state == _FAULT:   # a fault's ramp done: torque off, stay in FAULT
                            self._braking = False
                            self.pi.reset()
                        else:
                            self._state = next_state(state, DriverEvent.STOPPED)
                            self._disable()
                            state = _DISABLED
            elif self._torque_mode:   # torque control: no PI; the velocity limit bounds the torque
                run_loop = False
                tq = self._cmd_torque
                kp = self.pi.kp
                lim = self.vel_limit_rad_s
                hi = (lim - est.speed) * kp
                lo = (-lim - est.speed) * kp
                tq = hi if tq > hi else lo if tq < lo else tq
                tl = self.torque_limit_nm
                tq = tl if tq > tl else -tl if tq < -tl else tq
                i_cmd = tq * self._a_per_nm
                self._target = t = est.speed
            else:
                t = self._cmd_speed
                rate = self._input_ramp
                if rate is not None:      # velocity ramp input: the target follows at `rate`
                    r = self._ramp_t
                    step = rate * dt
                    r = t if abs(t - r) <= step else r + (step if t > r else -step)
                    self._ramp_t = t = r
                ff = self._cmd_torque
                self._target = t
            if run_loop:
                closed = True
                i_cmd = self.pi.step(est.err, ff, dt) * self._a_per_nm
        else:
            self._target = 0.0
        ct = self._cmd_time
        if ct != self._sp_seen:
            self._sp_dt = ct - self._sp_seen
            self._sp_seen = ct
        # a new target is reached by the time the next setpoint is due (interpolated over the
        # setpoint interval; one tick for a stop ramp or a lone setpoint)
        span = self.period_s
        sp_dt = self._sp_dt
        # (a stream: setpoints within the watchdog's timeout, or STREAM_MAX_S with the watchdog off)
        stream = self.watchdog.timeout_s if self.watchdog.enabled else STREAM_MAX_S
        if span < sp_dt <= stream and not self._braking and self._input_ramp is None:
            span = sp_dt
        est.follow(closed, t, now, span)

        # 5. output
        self._i_cmd = i_cmd
        port.set_current(i_cmd * sign)

        # 6. periodic transmits
        due = now + 1e-12
        for row in self.periodic:
            if due >= row.next_s:
                row.service(now)

    # ============================================================================================
    # read-only telemetry (for the bench and the wire profile; wheel convention, SI)
    @property
    def state(self) -> DriverState:
        """The lifecycle state (compare with `.DISABLED` / `.ENABLED` / `.FAULT`)."""
        return self._state

    @property
    def state_name(self) -> str:
        return self._state.name

    @property
    def error(self) -> int:
        """Error flags (DriverError; masks in `.error_bits`)."""
        return self._error

    @property
    def errors(self) -> tuple[str, ...]:
        """Names of the error flags set (keys of `.error_bits`)."""
        return tuple(n for n, m in self.error_bits.items() if self._error & m)

    @property
    def enabled(self) -> bool:
        return self._state == _ENABLED

    @property
    def faulted(self) -> bool:
        return self._state == _FAULT

    @property
    def braking(self) -> bool:
        """A controlled stop in progress (in any state)."""
        return self._braking

    @property
    def stopping(self) -> bool:
        """True during a controlled stop in ENABLED (watchdog expiry, QUICK_STOP)."""
        return self._braking and self._state == _ENABLED

    @property
    def quick_stopping(self) -> bool:
        """True while braking after a ramp-mode fault (e-stop, range, ...): FAULT, torque still on."""
        return self._braking and self._state == _FAULT

    @property
    def setpoint_speed_rad_s(self) -> float:
        """Last accepted speed setpoint (0 after disable / fault)."""
        return self._cmd_speed

    @property
    def setpoint_torque_nm(self) -> float:
        """Last accepted feed-forward torque (0 after disable / fault)."""
        return self._cmd_torque

    @property
    def target_speed_rad_s(self) -> float:
        """The velocity the loop follows this tick: the setpoint, or the stop ramp."""
        return self._target

    @property
    def speed_rad_s(self) -> float:
        """Estimated wheel speed (the value fed back)."""
        return self.estimator.speed

    @property
    def position_counts(self) -> int:
        """Wheel-convention encoder counts since boot (unwrapped; the wire may carry fewer bits)."""
        return self.estimator.count

    @property
    def position_rad(self) -> float:
        return self.estimator.count * self._rad_per_count

    @property
    def current_command_a(self) -> float:
        """Commanded current this tick, wheel convention (the port receives it times ±1)."""
        return self._i_cmd

    @property
    def current_measured_a(self) -> float:
        """Current sensor reading at the last tick, wheel convention."""
        return self._i_meas

    @property
    def torque_command_nm(self) -> float:
        """The commanded current as a wheel torque (N·m)."""
        return self._i_cmd / self._a_per_nm

    @property
    def _integ(self) -> float:  # (tests read the integrator)
        return self.pi.integ

    def telemetry(self) -> DriverTelemetry:
        c = self.estimator.count
        return DriverTelemetry(self._now, self._state, self._state.name, self._error,
                               self._cmd_speed, self._cmd_torque, self._target, self.estimator.speed,
                               c, c * self._rad_per_count, self._i_cmd, self._i_meas)

    def counters(self) -> dict:
        out = super().counters()
        out["refused_commands"] = self.refused_commands
        out["range_faults"] = self.range_faults
        out["id_clashes"] = self.id_clashes
        out["loop_overruns"] = self.loop_overruns
        return out

    def __repr__(self) -> str:
        return (f"<MotorDriver {self.name} slot {self.slot} ({self.wheel_name}) {self.state_name} "
                f"error=0x{self._error:02x}>")
