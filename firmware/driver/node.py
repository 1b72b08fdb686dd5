"""The motor driver node: one per wheel, its own CAN node id, a velocity loop around a current stage.

It sees the world only through its python-can bus and its `MotorPort` (power stage, current
sensor, encoder counter). Everything on the wire is in the *wheel convention* (positive = rolling
along the wheel's rolling direction); the config's `inverted` flag is applied only at the port.

State machine (values from the DBC VAL_ table of DriverFeedback.state; modelled on the ODrive
axis states IDLE / CLOSED_LOOP_CONTROL and the CiA 402 power states)::

              ENABLE (or a setpoint with drivers.auto_enable)
    DISABLED ──────────────────────────────────────────────▶ ENABLED   (velocity loop closed)
       ▲  ▲ ◀── DISABLE (current off at once) ───────────────┘   │
       │  └──── watchdog expired: ramp to 0, then disable ◀──────┤  (watchdog bit, not latched)
       │                                                         │
       │ CLEAR_ERRORS          over-current, encoder loss,       │
       └──────────────── FAULT ◀── command out of range, e-stop ─┘  (from any state; latched)

- FAULT is left only by CLEAR_ERRORS (→ DISABLED, every error bit cleared); ENABLE there is
  refused (counted in `refused_commands`). In DISABLED the commanded current is 0; in FAULT it
  is 0 once the wheel has stopped (below).
- How a fault stops the wheel depends on its class (`drivers.stop_mode`): `ramp` (a category-1
  stop: an ENABLED driver brakes along `stop_ramp_rad_s2`, still in FAULT and ignoring setpoints,
  and takes the torque off at zero speed) or `coast` (category 0: current 0 at once). Classes:
  estop (the EStop frame, latched inside the receive handler), command (a setpoint out of range,
  an id clash), loop (this driver's own loop stalled, below), hardware (over-current, encoder
  loss: always coast, the motor path can no longer brake under control). Defaults: every class
  but hardware ramps, so one bad or rogue frame brakes the robot instead of letting it roll.
- QUICK_STOP (DriverCommand): an ENABLED driver brakes along the stop ramp ignoring setpoints
  and then disables itself (as after a watchdog expiry, without the watchdog bit).
- Id clash: a frame with one of this driver's own transmit ids (feedback, heartbeat) comes from
  another node; counted, and latched as a command-class fault.
- Loop overrun: a tick interval in which the encoder counter could have moved half its range at
  GAP_SPEED_MARGIN × the top speed cannot be unwrapped by differencing alone: the count is
  re-synchronised on the best guess (the speed estimate × the interval, among the counts the
  hardware counter allows), never integrated silently modulo the counter. A driver that was
  driving its wheel (ENABLED, or braking) latches FAULT (loop class): its loop was absent for that
  long. A driver without torque only counts it (`loop_overruns`): an unpowered wheel cannot
  change its speed enough during the gap to defeat the guess.
- The watchdog is fed by every frame addressed to this node: its packed setpoint group frame,
  its per-wheel setpoint frame, a DriverCommand for its node id or for all nodes. When it
  expires in ENABLED (watchdog bit set at once; `stop_mode.watchdog`) the velocity target ramps from the estimated
  speed to zero at `stop_ramp_rad_s2`: the setpoint's feed-forward is dropped and the
  ramp's own is applied (wheel + reflected rotor inertia × ramp, like ODrive's
  `inertia * input_vel_accel`). Once the target is zero and the estimate within two counts per
  tick of zero for STOP_SETTLE_S (or after STOP_HOLD_MAX_S), the driver disables itself, keeping the watchdog bit
  until the next ENABLE / CLEAR_ERRORS. Frames arriving during the ramp do not
  cancel it (only ENABLE does): a link that dropped out once is not trusted mid-stop.
- `drivers.auto_enable`: a valid setpoint arriving while DISABLED closes the loop. An explicit
  DISABLE disarms this until the next ENABLE (so DISABLE always wins over a setpoint stream).

Speed estimator: modular differencing of the counter (the 16-bit hardware counter extended in
software, as a timer in encoder mode is), counts over the last M ticks divided by their interval
(an "M/T" counts-per-interval estimator; M = `speed_window_s` in whole ticks, at least one, so the
lag stays the same in seconds at any loop rate), then a first-order low-pass at
`speed_filter_hz` (exact discretisation, α = 1 − exp(−2π·f·dt)). Its error bound is simple and
testable: at a constant speed every windowed sample is within one count per window,
2π/(N·M·dt), of the truth, and a first-order filter is a convex average, so the estimate is too;
under a constant acceleration the windowed sample is exactly the speed at the window's middle,
(M·dt)/2 ago. The window divides the quantization ripple by M where a lower filter corner (or a
PLL at the same bandwidth) would divide it far less for the same lag, and it has no second state
to wind up when the counter dies.

Velocity PI against a matched reference: the PI does not compare the lagging estimate with the
target itself (during a ramp that difference is lag × acceleration, which Kp turns into torque on
top of the feed-forward, enough to break traction) but with the same estimator applied to the
motion the feed-forward produces. A new target is reached by the time the next setpoint is due:
the reference speed moves to it linearly over the measured setpoint interval (one tick for the
driver's own stop ramp; at once for a lone setpoint), as the setpoint's torque, sized by the
controller for its period, takes the wheel there (setpoint interpolation, as in CiA 402's
interpolated modes). The error is the estimator applied to the reference position minus the
counted one: when the feed-forward carries a ramp, the PI sees only quantization and trims.
While the loop is open the reference follows the wheel, so closing it is bumpless.

Faults (bits from the DBC comment of DriverFeedback.error, matched by keyword):

- over-current: |measured current| ≥ OVERCURRENT_FRACTION · current_limit held for
  `overcurrent_time_s` (a stalled wheel with the loop saturated).
- encoder loss: no count change for `encoder_loss_time_s` while *driven hard* and *moving by the
  current sensor's evidence*: |commanded current| ≥ DRIVEN_HARD_FRACTION · limit, and the
  measured current falls short of the command by more than CURRENT_SHORTFALL_FRACTION (the power
  stage runs out of voltage against the back-EMF: the rotor is turning, yet the counter says it
  is not). A stalled rotor draws the full commanded current with a frozen counter, so it trips
  over-current, not encoder loss; this is the electrical-vs-mechanical evidence idea of ODrive's
  spin-out detection, with the only electrical signal the port gives (the current sensor).
- command out of range: |speed setpoint| > max_speed_rad_s (default: the controller's
  `max_wheel_speed_rad_s`, the fastest a healthy controller ever commands) plus half a wire LSB,
  or a non-finite speed or torque. The offending setpoint is discarded.
- Setpoints are accepted only on the frames `bus.protocol.setpoints` configures (packed group
  frame or per-wheel frame), never both.

Feedback (DriverFeedback at feedback_rate_hz) and DriverHeartbeat (heartbeat_rate_hz) are sent in
every state: position = low 24 bits of the wheel-convention count since boot (the codec wraps it),
speed = the estimate, current = the *measured* winding current in the wheel convention (0 in
DISABLED / FAULT, unless the wheel is driven beyond free speed and the bridge brakes), state, error
bits. After a reboot (a new MotorDriver on the same port) position starts again at 0.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from functools import partial
from operator import itemgetter
from typing import NamedTuple

import can

from holocart.bus.codec import broadcast_node, comment_bits
from holocart.firmware.runtime.node import Node, Periodic

log = logging.getLogger(__name__)

__all__ = ["MotorDriver", "DriverTelemetry", "ERROR_KEYWORDS", "parse_error_bits", "OVERCURRENT_FRACTION",
           "DRIVEN_HARD_FRACTION", "CURRENT_SHORTFALL_FRACTION", "STOP_HOLD_MAX_S", "STOP_SETTLE_S", "MAX_DT_PERIODS",
           "GAP_SPEED_MARGIN"]

#: |measured current| at or above this fraction of the limit counts as "at the limit"
#: (a current sensor and a current loop never sit exactly on the number).
OVERCURRENT_FRACTION = 0.98
#: |commanded current| at or above this fraction of the limit is "driven hard".
DRIVEN_HARD_FRACTION = 0.5
#: measured below (1 - this) × commanded = the supply cannot push the command: back-EMF, rotor turning.
CURRENT_SHORTFALL_FRACTION = 0.25
#: after a watchdog ramp reaches zero, wait at most this long for the wheel to stop before disabling.
STOP_HOLD_MAX_S = 1.0
#: ... and the wheel must have been within the zero band this long: the chassis may still carry
#: momentum that spins a wheel up again once its torque is off (a diagonal on Mecanum turns only
#: two of the four wheels), so every wheel holds zero until the robot is really at rest.
STOP_SETTLE_S = 0.1
#: once a stop ramp holds zero, the velocity integrator decays with this time constant
INTEGRATOR_BLEED_S = 0.02
#: a tick interval is a loop overrun when the wheel, at this multiple of the top speed (the larger
#: of the motor's free speed and max_speed_rad_s), could move the encoder counter half its range
GAP_SPEED_MARGIN = 1.5
#: the integrator and the stop ramp never take a step longer than this many nominal periods
#: (a real-time hiccup must not dump a large integral step into the motor); the speed estimate
#: and the fault timers use the true interval.
MAX_DT_PERIODS = 4.0

#: the reference's ramp while the loop is open: none (the next target starts a new one)
_NO_SEGMENT = (0.0, math.nan, 0.0, 1.0)

#: internal error names -> the keyword that finds their bit in the DBC comment of the error signal
ERROR_KEYWORDS = {
    "overcurrent": "over-current",
    "encoder_loss": "encoder loss",
    "command_range": "out of range",
    "watchdog": "watchdog",
    "estop": "e-stop",
    "id_clash": "id clash",
    "loop_overrun": "loop overrun",
}

def parse_error_bits(comment: str | None) -> dict[str, int]:
    """{error name: mask} from a comment like 'Error bits: 0 over-current (...), 1 encoder loss, ...'.

    Raises ValueError if a name in ERROR_KEYWORDS has no bit or more than one (the DBC and the
    firmware disagree: fail at construction, never at run time).
    """
    items = [(bit, text) for text, bit in comment_bits(comment).items()]
    out = {}
    for name, word in ERROR_KEYWORDS.items():
        hits = [bit for bit, text in items if word in text]
        if len(hits) != 1:
            raise ValueError(f"DBC error-bit comment {comment!r}: expected one bit for '{word}', "
                             f"found {len(hits)}")
        out[name] = 1 << hits[0]
    return out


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
    `port` the wheel's MotorPort. `tick(now)` is meant to run at `cfg.drivers.loop_rate_hz`,
    right after `poll(now)`; it uses the measured interval between ticks.
    """

    def __init__(self, cfg, slot: int, bus: can.BusABC, port):
        if not 0 <= slot < len(cfg.wheels):
            raise ValueError(f"wheel slot {slot} out of range: the robot has {len(cfg.wheels)} wheels")
        wheel = cfg.wheels[slot]
        motor = cfg.wheel_motor(slot)
        d = cfg.drivers
        self.slot = slot
        self.node_id = wheel.node_id
        self.wheel_name = wheel.name
        self.inverted = bool(wheel.inverted)
        super().__init__(f"driver{wheel.node_id}", bus)
        proto = self.proto
        self.port = port

        # --- frames and wire constants, all looked up in the DBC ----------------------------------
        fb = self._fb = proto.node("DriverFeedback", self.node_id)
        hb = self._hb = proto.node("DriverHeartbeat", self.node_id)
        states = {name: value for value, name in proto.choices(fb.name, "state").items()}
        if proto.choices(hb.name, "state") != proto.choices(fb.name, "state"):
            raise ValueError(f"{fb.name}.state and {hb.name}.state have different VAL_ tables")
        try:
            self.DISABLED = states["DISABLED"]
            self.ENABLED = states["ENABLED"]
            self.FAULT = states["FAULT"]
        except KeyError as exc:
            raise ValueError(f"{fb.name}.state VAL_ table lacks {exc}") from None
        self.state_names = {v: k for k, v in states.items()}
        bits = self.error_bits = parse_error_bits(fb.signal("error").comment)
        self._E_OC = bits["overcurrent"]
        self._E_ENC = bits["encoder_loss"]
        self._E_RANGE = bits["command_range"]
        self._E_WD = bits["watchdog"]
        self._E_ESTOP = bits["estop"]
        self._E_CLASH = bits["id_clash"]
        self._E_LOOP = bits["loop_overrun"]
        #: bits that latch FAULT (all but the watchdog)
        self.latched_mask = (self._E_OC | self._E_ENC | self._E_RANGE | self._E_ESTOP | self._E_CLASH
                             | self._E_LOOP)
        #: latched bits whose stop mode is `ramp` (the rest coast); hardware bits always coast
        modes = d.stop_mode
        self._ramp_mask = ((self._E_ESTOP if modes.estop == "ramp" else 0)
                           | (self._E_RANGE | self._E_CLASH if modes.command == "ramp" else 0)
                           | (self._E_LOOP if modes.loop == "ramp" else 0))
        self._wd_ramps = modes.watchdog == "ramp"
        fb_canon = ("position", "speed", "current", "state", "error")
        hb_canon = ("state", "error", "counter", "rejected", "id_clashes")
        if sorted(fb.signal_names) != sorted(fb_canon) or sorted(hb.signal_names) != sorted(hb_canon):
            raise ValueError(f"unexpected signals: {fb.name} {fb.signal_names}, {hb.name} {hb.signal_names}")
        self._fb_order = itemgetter(*[fb_canon.index(n) for n in fb.signal_names])
        self._hb_order = itemgetter(*[hb_canon.index(n) for n in hb.signal_names])
        self._hb_modulus = 1 << hb.signal("counter").length
        self._hb_counter = 0

        cmd = proto["DriverCommand"]
        self._cmd_node_i = cmd.signal_names.index("node")
        self._cmd_cmd_i = cmd.signal_names.index("command")
        self.CMD_ENABLE = proto.value(cmd.name, "command", "ENABLE")
        self.CMD_DISABLE = proto.value(cmd.name, "command", "DISABLE")
        self.CMD_CLEAR_ERRORS = proto.value(cmd.name, "command", "CLEAR_ERRORS")
        self.CMD_QUICK_STOP = proto.value(cmd.name, "command", "QUICK_STOP")
        self._all_nodes = broadcast_node(cmd.comment)

        # setpoints: the packed group frame carrying speed_<slot> / torque_<slot>, or the
        # per-wheel frame of this node id, whichever bus.protocol.setpoints configures
        packed = [c for c in proto.kind("WheelSetpoints") if f"speed_{slot}" in c.signal_names]
        per_wheel = f"WheelSetpoint_{self.node_id}"
        mode = cfg.bus.protocol.setpoints
        if mode == "packed" and len(packed) != 1:
            raise ValueError(f"wheel slot {slot}: no packed setpoint frame carries speed_{slot}")
        if mode == "per_wheel" and per_wheel not in proto:
            raise ValueError(f"node {self.node_id}: the DBC has no {per_wheel} frame")
        self.setpoint_frames: tuple[str, ...] = ()
        self.max_speed_rad_s = float(d.max_speed_rad_s if d.max_speed_rad_s is not None
                                     else cfg.controller.max_wheel_speed_rad_s)
        if mode == "packed":
            c = packed[0]
            si, ti = c.signal_names.index(f"speed_{slot}"), c.signal_names.index(f"torque_{slot}")
            lim = self.max_speed_rad_s + 0.5 * c.signal(f"speed_{slot}").scale
            self.handlers[c.frame_id] = partial(self._setpoint, si, ti, lim)
            self.setpoint_frames += (c.name,)
        else:
            c = proto[per_wheel]
            si, ti = c.signal_names.index("speed"), c.signal_names.index("torque")
            lim = self.max_speed_rad_s + 0.5 * c.signal("speed").scale
            self.handlers[c.frame_id] = partial(self._setpoint, si, ti, lim)
            self.setpoint_frames += (c.name,)
        self.handlers[cmd.frame_id] = self._on_command
        self.handlers[proto["EStop"].frame_id] = self._on_estop
        self.tx_ids = frozenset((fb.frame_id, hb.frame_id))

        # --- physics of this wheel ----------------------------------------------------------------
        self._sign = -1 if self.inverted else 1
        self.counts_per_rev = int(motor.counts_per_wheel_rev)
        self._rad_per_count = 2.0 * math.pi / self.counts_per_rev
        bits_ = int(port.counter_bits)
        self._cmod = 1 << bits_
        self._cmask = self._cmod - 1
        self._chalf = self._cmod >> 1
        self.current_limit_a = float(motor.current_limit_a)
        nm_per_a = motor.torque_constant_nm_per_a * motor.gear_ratio * motor.gear_efficiency
        self._a_per_nm = 1.0 / nm_per_a
        self.torque_limit_nm = self.current_limit_a * nm_per_a
        self._kp = float(d.velocity_kp_nm_s_per_rad)
        self._ki = float(d.velocity_ki_nm_per_rad)
        self._filter_hz = float(d.speed_filter_hz)
        self._window = max(1, round(float(d.speed_window_s) * float(d.loop_rate_hz)))
        self.period_s = 1.0 / d.loop_rate_hz
        self._max_dt = MAX_DT_PERIODS * self.period_s
        self._wd_timeout = float(d.watchdog_timeout_s)
        self._wd_ramp = float(d.stop_ramp_rad_s2)
        #: a tick interval longer than this cannot be unwrapped safely (see GAP_SPEED_MARGIN)
        top = GAP_SPEED_MARGIN * max(motor.free_speed_rad_s, self.max_speed_rad_s)
        self.max_gap_s = (self._cmod >> 1) * self._rad_per_count / top
        #: torque feed-forward of the stop ramp: the wheel's own inertia times the ramp (ODrive's
        #: `inertia * input_vel_accel`); the chassis' share is left to the PI
        self._ramp_ff = motor.inertia_at_wheel_kgm2 * self._wd_ramp
        self._oc_time = float(d.overcurrent_time_s)
        self._oc_thresh = OVERCURRENT_FRACTION * self.current_limit_a
        self._enc_time = float(d.encoder_loss_time_s)
        self._hard_a = DRIVEN_HARD_FRACTION * self.current_limit_a
        self._shortfall = 1.0 - CURRENT_SHORTFALL_FRACTION
        #: one count per tick, as a speed (the zero band of a stop is two of them)
        self.speed_resolution_rad_s = self._rad_per_count / self.period_s
        #: the estimator's window in ticks, and its bound at a constant speed: one count per window
        self.speed_window_ticks = self._window
        self.speed_error_bound_rad_s = self.speed_resolution_rad_s / self._window
        #: its lag behind the wheel under a constant acceleration: half the window, plus the
        #: filter's time constant (1 - α)/α periods
        self.speed_lag_s = 0.5 * self._window * self.period_s + self.period_s * (
            1.0 / (1.0 - math.exp(-2.0 * math.pi * self._filter_hz * self.period_s)) - 1.0)
        self._zero_band = max(2.0 * self.speed_resolution_rad_s, 0.05)
        self._auto_enable = bool(d.auto_enable)
        self._auto_armed = self._auto_enable

        # --- run-time state (plain floats and ints) ----------------------------------------------
        self._state = self.DISABLED
        self._error = 0
        self._now = 0.0
        self._last_tick: float | None = None
        self._raw = int(port.encoder_count()) & self._cmask
        self._count = 0                 # wheel-convention counts since boot, unbounded
        self._speed = 0.0               # estimate, wheel convention
        self._alpha = 0.0
        self._alpha_dt = -1.0
        #: (count, time, eps) of the last window + 1 ticks
        self._hist: deque[tuple[int, float, float]] = deque(maxlen=self._window + 1)
        self._eps = 0.0                 # reference position minus counted position, rad
        self._err = 0.0                 # the estimator applied to it: the PI's speed error
        self._closed = False            # the loop ran at the last tick
        self._ref_v0 = self._ref_v1 = 0.0   # the reference speed at the last tick and at this one
        self._seg = _NO_SEGMENT         # its ramp to the target: (from, to, start time, duration)
        self._sp_seen = -math.inf       # arrival of the last setpoint seen by a tick ...
        self._sp_dt = math.inf          # ... and the interval before it
        self._i_meas = 0.0              # wheel convention
        self._i_cmd = 0.0               # wheel convention
        self._integ = 0.0               # integrator, N·m at the wheel
        self._cmd_speed = 0.0           # last accepted setpoint, wheel convention
        self._cmd_torque = 0.0
        self._cmd_time = -math.inf
        self._target = 0.0              # what the loop follows (the ramp while stopping)
        self._wd_fed = -math.inf
        #: a controlled stop in progress: the target follows the stop ramp, setpoints are ignored.
        #: In ENABLED (watchdog, QUICK_STOP) the driver disables itself at standstill; in FAULT
        #: (a ramp-mode fault) it takes the torque off and stays in FAULT.
        self._braking = False
        self._bleed_dt = -1.0
        self._bleed_k = 1.0
        self._stop_zero_since = -1.0
        self._still_since = -1.0
        self._oc_since = -1.0           # -1: condition not present
        self._enc_since = -1.0
        self.refused_commands = 0
        self.range_faults = 0
        self.loop_overruns = 0
        self.max_tick_gap_s = 0.0
        self._rejected_base = 0         # the heartbeat's counters count since CLEAR_ERRORS
        self._clash_base = 0
        #: (time, error name) of the last latched bits, newest last
        self.fault_log: deque[tuple[float, str]] = deque(maxlen=64)

        self.periodic.append(Periodic(fb.name, 1.0 / d.feedback_rate_hz, self._send_feedback))
        self.periodic.append(Periodic(hb.name, 1.0 / d.heartbeat_rate_hz, self._send_heartbeat))
        port.set_current(0.0)

    # ============================================================================================
    # receive side: handlers run inside poll() / on_frame() ("the CAN interrupt"): store, no loop work
    def poll(self, now: float, limit: int = 256) -> int:
        """Drain the bus (Node.poll) with `now` as the receive time of what arrives."""
        self._now = now
        return Node.poll(self, now, limit)

    def _setpoint(self, si: int, ti: int, limit: float, values: tuple, _t: float) -> None:
        """Handler of a setpoint frame (bound to its signal indices and range limit)."""
        speed = values[si]
        torque = values[ti]
        now = self._now
        self._wd_fed = now
        # NaN fails every comparison, so "not (<=)" also catches it
        if not (-limit <= speed <= limit) or not math.isfinite(torque):
            self.range_faults += 1
            self._latch(self._E_RANGE, now)
            return
        self._cmd_speed = speed
        self._cmd_torque = torque
        self._cmd_time = now
        if self._state == self.DISABLED and self._auto_armed:
            self._enable(now)

    def _on_command(self, values: tuple, _t: float) -> None:
        node = values[self._cmd_node_i]
        if node != self.node_id and node != self._all_nodes:
            self.rx_ignored += 1          # a valid command for another driver
            return
        c = values[self._cmd_cmd_i]
        now = self._now
        if c == self.CMD_ENABLE:
            self._wd_fed = now
            self._auto_armed = self._auto_enable
            if not self._enable(now):
                self.refused_commands += 1
        elif c == self.CMD_DISABLE:
            self._wd_fed = now
            self._auto_armed = False
            if self._state == self.ENABLED:
                self._disable()
        elif c == self.CMD_CLEAR_ERRORS:
            self._wd_fed = now
            self._error = 0
            self._oc_since = self._enc_since = -1.0
            self._rejected_base = sum(self.rejected.values())
            self._clash_base = self.id_clashes
            if self._state == self.FAULT:
                self._state = self.DISABLED
                self._braking = False           # a fault's stop ramp in progress ends: torque off
                self._integ = self._i_cmd = 0.0
                self.port.set_current(0.0)
                log.info("%s: errors cleared, DISABLED", self.name)
        elif c == self.CMD_QUICK_STOP:
            self._wd_fed = now
            self._auto_armed = False            # setpoints must not re-enable it
            if self._state == self.ENABLED and not self._braking:
                self._start_braking()
                log.info("%s: quick stop at t=%.6f", self.name, now)
        else:
            self.rejected["bad_command"] += 1

    def _on_estop(self, _values: tuple, _t: float) -> None:
        self._latch(self._E_ESTOP, self._now)

    def on_id_clash(self, frame_id: int) -> None:
        """Another node sends this driver's own frames (e.g. a second driver with our node id)."""
        self._latch(self._E_CLASH, self._now)

    def _bleed(self, dt: float) -> float:
        """Integrator decay factor over dt once a stop ramp holds zero (INTEGRATOR_BLEED_S)."""
        if dt != self._bleed_dt:
            self._bleed_dt = dt
            self._bleed_k = math.exp(-dt / INTEGRATOR_BLEED_S)
        return self._bleed_k

    def _ramp(self, dt: float) -> tuple[float, float]:
        """One step of the stop ramp: the target moves to zero at the ramp rate; (target, ff)."""
        step = self._wd_ramp * dt
        t = self._target
        if t > step:
            t -= step
            ff = -self._ramp_ff
        elif t < -step:
            t += step
            ff = self._ramp_ff
        else:  # the last, partial step, with its share of the feed-forward (then 0)
            ff = -self._ramp_ff * t / step if step > 0.0 else 0.0
            t = 0.0
        self._target = t
        return t, ff

    # ============================================================================================
    # transitions
    def _start_braking(self) -> None:
        """Begin a controlled stop: the target ramps from the estimated speed to zero."""
        self._braking = True
        self._target = self._speed
        self._cmd_speed = self._cmd_torque = 0.0
        self._stop_zero_since = self._still_since = -1.0

    def _enable(self, now: float) -> bool:
        """DISABLED/ENABLED -> ENABLED (closed loop, bumpless from zero integral); False in FAULT."""
        if self._state == self.FAULT:
            return False
        if self._state != self.ENABLED or self._braking:
            self._integ = 0.0
            self._braking = False
            self._oc_since = self._enc_since = -1.0
            if now - self._cmd_time > self._wd_timeout:  # a stale setpoint is no setpoint
                self._cmd_speed = self._cmd_torque = 0.0
        self._error &= ~self._E_WD
        self._wd_fed = now
        if self._state != self.ENABLED:
            self._state = self.ENABLED
            log.info("%s: ENABLED", self.name)
        return True

    def _disable(self) -> None:
        self._state = self.DISABLED
        self._braking = False
        self._integ = 0.0
        self._i_cmd = 0.0
        self._cmd_speed = self._cmd_torque = 0.0
        self.port.set_current(0.0)
        log.info("%s: DISABLED", self.name)

    def _latch(self, mask: int, now: float) -> None:
        """Latch FAULT with `mask` and stop the wheel by the stop mode of its class: a driver that
        is driving the wheel brakes along the stop ramp (ramp) or lets go at once (coast); any
        hardware bit, or a driver that is not driving, means torque off at once."""
        new = mask & ~self._error
        driving = self._state == self.ENABLED or self._braking
        self._error |= mask
        self._state = self.FAULT
        self._cmd_speed = self._cmd_torque = 0.0
        if driving and new and not (new & ~self._ramp_mask):
            if not self._braking:   # (a ramp already running keeps its course)
                self._start_braking()
        elif new or not self._braking:
            self._braking = False
            self._integ = 0.0
            self._i_cmd = 0.0
            self.port.set_current(0.0)
        if new:
            for name, m in self.error_bits.items():
                if new & m:
                    self.fault_log.append((now, name))
                    log.warning("%s: FAULT %s at t=%.6f", self.name, name, now)

    def _overrun(self, dc: int, dt: float, now: float) -> int:
        """A tick gap the counter cannot bridge: re-synchronise the count on the best guess (the
        speed estimate times the gap, among the counts the hardware counter allows); latch FAULT
        if the driver was driving. The estimate restarts from the mean speed over the gap."""
        guess = self._speed * dt / self._rad_per_count
        dc += round((guess - dc) / self._cmod) * self._cmod
        self._speed = dc * self._rad_per_count / dt
        self.loop_overruns += 1
        if dt > self.max_tick_gap_s:
            self.max_tick_gap_s = dt
        log.warning("%s: loop overrun: %.1f ms between ticks (at most %.1f ms can be unwrapped)",
                    self.name, dt * 1e3, self.max_gap_s * 1e3)
        if self._state == self.ENABLED or self._braking:
            self._latch(self._E_LOOP, now)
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

        # 1. encoder: extend the hardware counter by modular differencing; speed estimate over
        #    the window, and the same estimator on (reference - counted) position: the PI's error
        raw = port.encoder_count()
        dc = (raw - self._raw) & self._cmask
        if dc >= self._chalf:
            dc -= self._cmod
        self._raw = raw
        if sign < 0:
            dc = -dc
        if dt > self.max_gap_s:
            dc = self._overrun(dc, dt, now)
        self._count += dc
        hist = self._hist
        if dt > 0.0:
            if abs(dt - self._alpha_dt) > 1e-9:
                self._alpha = 1.0 - math.exp(-2.0 * math.pi * self._filter_hz * dt)
                self._alpha_dt = dt
            a = self._alpha
            rpc = self._rad_per_count
            if self._closed:  # the reference minus the counted position (0 while the loop is open)
                eps = self._eps + (self._ref_v0 + self._ref_v1) * 0.5 * dt - dc * rpc
            else:
                eps = 0.0
            self._eps = eps
            hist.append((self._count, now, eps))
            c0, t0, e0 = hist[0]
            span = now - t0
            self._speed += a * ((self._count - c0) * rpc / span - self._speed)
            self._err += a * ((eps - e0) / span - self._err)
            if dt > self._max_dt:
                dt = self._max_dt
        elif not hist:
            hist.append((self._count, now, 0.0))

        # 2. current sensor and supervision (effects of the previous tick's command)
        i_meas = port.measured_current() * sign
        self._i_meas = i_meas
        state = self._state
        if (state != self.FAULT or self._braking) and dt > 0.0:
            if abs(i_meas) >= self._oc_thresh:
                if self._oc_since < 0.0:
                    self._oc_since = now
                elif now - self._oc_since >= self._oc_time - 1e-9:
                    self._latch(self._E_OC, now)
            else:
                self._oc_since = -1.0
            ic = abs(self._i_cmd)
            if dc == 0 and ic >= self._hard_a and abs(i_meas) < self._shortfall * ic:
                if self._enc_since < 0.0:
                    self._enc_since = now
                elif now - self._enc_since >= self._enc_time - 1e-9:
                    self._latch(self._E_ENC, now)
            else:
                self._enc_since = -1.0
            state = self._state

        # 3. watchdog and target; 4. velocity PI with feed-forward and anti-windup
        i_cmd = 0.0
        closed = False
        if state == self.ENABLED and not self._braking and now - self._wd_fed > self._wd_timeout:
            self._error |= self._E_WD
            log.warning("%s: watchdog expired at t=%.6f, %s", self.name, now,
                        "stopping" if self._wd_ramps else "coasting")
            if self._wd_ramps:
                self._start_braking()
            else:
                self._disable()
                state = self.DISABLED
        if state == self.ENABLED or self._braking:
            run_loop = True
            if self._braking:
                t, ff = self._ramp(dt)
                if t == 0.0:
                    # holding zero: let the integrator go (it wound up against the other wheels
                    # while each ramped from its own speed; kept, it would hold opposing torques
                    # that kick the robot when the drivers let go one by one)
                    self._integ *= self._bleed(dt)
                    if self._stop_zero_since < 0.0:
                        self._stop_zero_since = now
                    if abs(self._speed) > self._zero_band:
                        self._still_since = -1.0
                    elif self._still_since < 0.0:
                        self._still_since = now
                    if ((self._still_since >= 0.0 and now - self._still_since >= STOP_SETTLE_S - 1e-9)
                            or now - self._stop_zero_since >= STOP_HOLD_MAX_S):
                        run_loop = False
                        if state == self.FAULT:   # a fault's ramp done: torque off, stay in FAULT
                            self._braking = False
                            self._integ = 0.0
                        else:
                            self._disable()
                            state = self.DISABLED
            else:
                t = self._cmd_speed
                ff = self._cmd_torque
                self._target = t
            if run_loop:
                closed = True
                err = self._err
                integ = self._integ
                tmax = self.torque_limit_nm
                tq = ff + self._kp * err + integ
                if tq > tmax:
                    tq = tmax
                    hold = err > 0.0
                elif tq < -tmax:
                    tq = -tmax
                    hold = err < 0.0
                else:
                    hold = False
                if not hold:
                    integ += self._ki * err * dt
                    self._integ = tmax if integ > tmax else -tmax if integ < -tmax else integ
                i_cmd = tq * self._a_per_nm
        else:
            self._target = 0.0
        ct = self._cmd_time
        if ct != self._sp_seen:
            self._sp_dt = ct - self._sp_seen
            self._sp_seen = ct
        if closed:   # the matched reference: where the feed-forward takes the wheel by the next tick
            a, b, t0, span = self._seg
            if t != b:  # a new target: reached by the time the next setpoint is due (interpolated
                span = self.period_s    # over the setpoint interval; one tick for a stop ramp)
                sp_dt = self._sp_dt
                if span < sp_dt <= self._wd_timeout and not self._braking:
                    span = sp_dt
                a, b, t0 = self._ref_v1, t, now
                self._seg = (a, b, t0, span)
            f = (now + self.period_s - t0) / span
            self._ref_v0 = self._ref_v1
            self._ref_v1 = b if f >= 1.0 else a + (b - a) * f
        else:        # loop open: the reference follows the wheel (closing it again is bumpless)
            if self._closed:
                self._hist = deque([(c, t_, 0.0) for c, t_, _ in self._hist], maxlen=self._window + 1)
            self._ref_v1 = self._speed
            self._seg = _NO_SEGMENT
            self._err = 0.0
        self._closed = closed

        # 5. output
        self._i_cmd = i_cmd
        port.set_current(i_cmd * sign)

        # 6. periodic transmits
        due = now + 1e-12
        for row in self.periodic:
            if due >= row.next_s:
                row.service(now)

    # ============================================================================================
    # transmit side
    def _send_feedback(self, now: float) -> None:
        self.send(self._fb, self._fb_order((self._count, self._speed, self._i_meas, self._state, self._error)), now)

    def _send_heartbeat(self, now: float) -> None:
        self.send(self._hb, self._hb_order((self._state, self._error, self._hb_counter,
                                            sum(self.rejected.values()) - self._rejected_base,
                                            self.id_clashes - self._clash_base)), now)
        self._hb_counter = (self._hb_counter + 1) % self._hb_modulus

    # ============================================================================================
    # read-only telemetry (for the bench; wheel convention, SI)
    @property
    def state(self) -> int:
        """DriverFeedback.state value (compare with `.DISABLED` / `.ENABLED` / `.FAULT`)."""
        return self._state

    @property
    def state_name(self) -> str:
        return self.state_names[self._state]

    @property
    def error(self) -> int:
        """Error bits as sent on the wire (masks in `.error_bits`)."""
        return self._error

    @property
    def errors(self) -> tuple[str, ...]:
        """Names of the error bits set (keys of ERROR_KEYWORDS)."""
        return tuple(n for n, m in self.error_bits.items() if self._error & m)

    @property
    def enabled(self) -> bool:
        return self._state == self.ENABLED

    @property
    def faulted(self) -> bool:
        return self._state == self.FAULT

    @property
    def stopping(self) -> bool:
        """True during a controlled stop in ENABLED (watchdog expiry, QUICK_STOP)."""
        return self._braking and self._state == self.ENABLED

    @property
    def quick_stopping(self) -> bool:
        """True while braking after a ramp-mode fault (e-stop, range, ...): FAULT, torque still on."""
        return self._braking and self._state == self.FAULT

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
        """The velocity the loop follows this tick: the setpoint, or the watchdog ramp."""
        return self._target

    @property
    def speed_rad_s(self) -> float:
        """Estimated wheel speed (the value fed back)."""
        return self._speed

    @property
    def position_counts(self) -> int:
        """Wheel-convention encoder counts since boot (unwrapped; the wire carries the low 24 bits)."""
        return self._count

    @property
    def position_rad(self) -> float:
        return self._count * self._rad_per_count

    @property
    def current_command_a(self) -> float:
        """Commanded current this tick, wheel convention (the port receives it times ±1)."""
        return self._i_cmd

    @property
    def current_measured_a(self) -> float:
        """Current sensor reading at the last tick, wheel convention."""
        return self._i_meas

    def telemetry(self) -> DriverTelemetry:
        return DriverTelemetry(self._now, self._state, self.state_names[self._state], self._error,
                               self._cmd_speed, self._cmd_torque, self._target, self._speed,
                               self._count, self._count * self._rad_per_count, self._i_cmd, self._i_meas)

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
