"""The motion controller node: twist in, wheel setpoints out, odometry back from driver feedback.

It sees the world only through its python-can bus. Its behaviour (lifecycle, supervision, limits,
IK, odometry) knows nothing of frame layouts: two wire profiles bind it to frames, the *host wire*
(twist, lifecycle commands and e-stop in; state and odometry out) and the *driver client* (wheel
setpoints and driver commands out; driver feedback in), found in holocart.firmware.profiles by
`drivers.protocol`. The lifecycle is the table of holocart.firmware.controller.lifecycle.

In FAULT the drivers stay as they are (enabled drivers hold zero speed: a braking robot, not a
free-wheeling one); an e-stop also reaches the drivers directly and they stop their wheels
themselves. Driver supervision (holocart.firmware.controller.supervision) faults only in ACTIVE;
in the other states it is reported in `drivers_ok`. Twists received before the activation are
history: only a twist received at or after the activation moves the robot (auto_enable: the
twist that activates counts).

Command timeout: in ACTIVE a twist older than command_timeout_s is replaced by zero, reached at
stop_linear_decel_m_s2 / stop_angular_decel_rad_s2; once reached, every wheel is commanded
exactly 0.0 (and the feed-forward torque is 0.0 too).

Frame reception is interrupt-like: `poll(now)` drains the bus through `on_frame`, whose handlers
only decode, check and store (with `now` of the poll as the receive time, so frame timestamps of
whatever interface is used never mix time bases with the scheduler's clock); `tick(now)` does the
work. The exceptions are the e-stop and an id clash, which latch FAULT inside the handler.

Tick stages (each timed with the controller's `stage_timer`, perf_counter_ns unless told
otherwise, into `stage_stats()`; `stage_timer=None` leaves them untimed):
    rx_decode  poll(): frames -> stored inputs (timed in poll, before the tick)
    inputs     lifecycle commands, auto-enable, driver supervision
    odometry   wheel angle steps -> FK -> exact arc pose; feedback speeds -> twist estimate, slip
    limits     the twist limiter (holocart.firmware.controller.limiter)
    ik         body twist -> wheel speed setpoints
    setpoints  feed-forward torques from the controller's rigid-body model (controller.model)
    transmit   setpoints (every tick, every state: they also feed the drivers' watchdogs), the
               driver commands of transitions, the host wire's periodic frames
"""

from __future__ import annotations

import itertools
import logging
import time
from typing import Callable

import can

from holocart.firmware.config import RobotConfig
from holocart.firmware.controller.feedback import DriverFeedback
from holocart.firmware.controller.lifecycle import (
    TRANSITIONS,
    ControllerEvent,
    ControllerFault,
    ControllerState,
    DriverCommand,
)
from holocart.firmware.controller.limiter import TwistLimiter
from holocart.firmware.controller.odometry import Odometry
from holocart.firmware.controller.supervision import Supervision
from holocart.firmware.model.dynamics import Dynamics, inertial_accel
from holocart.firmware.profiles import DriverClient, HostWire, driver_client, host_wire
from holocart.firmware.runtime.node import Node

log = logging.getLogger(__name__)

__all__ = ["MotionController", "StageStats", "STAGES", "MAX_DT_PERIODS", "ROLLING_DEADBAND_RAD_S",
           "MAX_PENDING_COMMANDS"]

#: tick stages, in order
STAGES = ("rx_decode", "inputs", "odometry", "limits", "ik", "setpoints", "transmit")

#: the acceleration limiter and the feed-forward never use a step longer than this many loop periods
#: (a late tick must not turn into a velocity jump)
MAX_DT_PERIODS = 5.0
#: rolling-resistance feed-forward fades in linearly below this wheel speed (no sign chatter at 0)
ROLLING_DEADBAND_RAD_S = 0.1
#: pending lifecycle commands kept between two ticks; more are dropped and counted
MAX_PENDING_COMMANDS = 8

_INACTIVE, _ACTIVE, _FAULT = ControllerState.INACTIVE, ControllerState.ACTIVE, ControllerState.FAULT
_F_ESTOP = int(ControllerFault.ESTOP)
_F_BUS = int(ControllerFault.BUS_ERROR)
_F_CLASH = int(ControllerFault.ID_CLASH)


#: a nanosecond counter that always reads 0, at the cost of a C call (an untimed tick's marks)
_ZERO = itertools.repeat(0).__next__


class StageStats:
    """Per-stage tick timing: count, total and max in ns; read with as_dict() (microseconds)."""

    __slots__ = ("names", "count", "total_ns", "max_ns")

    def __init__(self, names=STAGES):
        self.names = tuple(names)
        self.count = [0] * len(self.names)
        self.total_ns = [0] * len(self.names)
        self.max_ns = [0] * len(self.names)

    def add(self, i: int, ns: int) -> None:
        self.count[i] += 1
        self.total_ns[i] += ns
        if ns > self.max_ns[i]:
            self.max_ns[i] = ns

    def add_marks(self, first: int, marks: tuple[int, ...]) -> None:
        """Stages first, first + 1, ... took the intervals between consecutive `marks` (ns):
        one call per tick for the stages that follow each other."""
        count, total, mx = self.count, self.total_ns, self.max_ns
        i = first
        prev = marks[0]
        for t in marks[1:]:
            ns = t - prev
            prev = t
            count[i] += 1
            total[i] += ns
            if ns > mx[i]:
                mx[i] = ns
            i += 1

    def reset(self) -> None:
        n = len(self.names)
        self.count = [0] * n
        self.total_ns = [0] * n
        self.max_ns = [0] * n

    def as_dict(self) -> dict:
        out = {}
        for i, name in enumerate(self.names):
            c = self.count[i]
            out[name] = {"count": c, "total_us": self.total_ns[i] / 1000.0,
                         "mean_us": self.total_ns[i] / c / 1000.0 if c else 0.0,
                         "max_us": self.max_ns[i] / 1000.0}
        return out


class MotionController(Node):
    """`MotionController(cfg, bus)`, then `poll(now)`, `tick(now)` at cfg.controller.loop_rate_hz.

    Telemetry for the bench (read-only, no CAN): state, state_name, fault_bits, faults,
    cmd_twist, target_twist, wheel_setpoints, wheel_torques, wheel_speeds (alias
    measured_wheel_speeds), wheel_positions_rad, driver_states, driver_errors,
    odom_pose, odom_twist, slip_residual, saturated, saturation_events, cmd_timeout,
    last_twist_time, last_seq, drivers_ok, overruns, rejected_total, stage_stats().
    """

    INACTIVE, ACTIVE, FAULT = _INACTIVE, _ACTIVE, _FAULT
    state_names = {s.value: s.name for s in ControllerState}
    #: {fault name: flag}
    fault_masks = {str(f.name).lower(): int(f) for f in ControllerFault}

    def __init__(self, cfg: RobotConfig, bus: can.BusABC, name: str = "controller",
                 host: type[HostWire] | None = None, client: type[DriverClient] | None = None,
                 stage_timer: Callable[[], int] | None = time.perf_counter_ns):
        """stage_timer: the nanosecond counter the tick's stages are timed with (an MCU's cycle
        counter); None: untimed, stage_stats() counts nothing (the lockstep bench: in simulated
        time the host's wall time per stage measures no deadline, and costs ~2 µs a tick)."""

        host_cls = host if host is not None else host_wire(cfg)
        client_cls = client if client is not None else driver_client(cfg)
        super().__init__(name, bus, client_cls.protocol(cfg))
        cc = cfg.controller
        self.cfg = cfg
        self.kin = cfg.kinematics()
        n = self.n = self.kin.n
        self.period_s = 1.0 / cc.loop_rate_hz
        self._max_dt = MAX_DT_PERIODS * self.period_s
        self.fb_timeout_s = float(cc.feedback_timeout_s)
        self.feedforward_enabled = bool(cc.feedforward)
        self.auto_enable = bool(cc.auto_enable)
        self.max_wheel_speed = float(cc.max_wheel_speed_rad_s)
        m = cc.model
        self.dyn = Dynamics(
            self.kin,
            cfg.chassis.mass_kg if m.mass_kg is None else m.mass_kg,
            cfg.yaw_inertia_kgm2 if m.yaw_inertia_kgm2 is None else m.yaw_inertia_kgm2,
            cfg.plant.rolling_resistance_m if m.rolling_resistance_m is None else m.rolling_resistance_m,
            [cfg.wheel_motor(i).inertia_at_wheel_kgm2 if m.wheel_inertia_kgm2 is None else m.wheel_inertia_kgm2
             for i in range(n)],
            rolling_deadband_rad_s=ROLLING_DEADBAND_RAD_S)

        # --- components ---------------------------------------------------------------------------
        self.limiter = TwistLimiter(self.kin, cc)
        self.feedback = DriverFeedback(n, [0.0] * n)  # the client sets the position units
        self.supervision = Supervision(self.feedback, self.fb_timeout_s)
        # plausibility bound of a wheel's angle step between two integrations: twice the fastest
        # the wheel can turn (commanded limit or the motor's free speed) over the time since the
        # last integration plus a margin. The margin is the feedback timeout (at least 5 loop
        # periods): samples of different wheels can be that far apart in the drivers' own time
        # (a stalled host catching up) without the controller noticing, and only a step larger
        # than any real motion, a rebooted driver counting from zero, is a discontinuity.
        top = max([self.max_wheel_speed] + [cfg.wheel_motor(i).free_speed_rad_s for i in range(n)])
        self.odometry = Odometry(self.kin, self.feedback, 2.0 * top,
                                 2.0 * top * max(MAX_DT_PERIODS * self.period_s, cc.feedback_timeout_s), name)

        # --- run-time state (plain floats / preallocated lists) -----------------------------------
        self._state = _INACTIVE
        self._fault = 0
        self._now = 0.0
        self._last_now: float | None = None
        # twist input (stored by the handler)
        self._tw = (0.0, 0.0, 0.0)
        self._tw_field = False
        self._tw_time: float | None = None
        self._tw_new = False
        self._tw_at = 0
        self.last_seq = 0
        self.twists_received = 0
        self._pending: list[ControllerEvent] = []
        self._drv_tx: list[DriverCommand] = []   # what the driver client says at transmit
        self._sp = [0.0] * n
        self._tq = [0.0] * n
        self._tx_fail_since: float | None = None
        # counters
        self.overruns = 0
        self.ticks = 0
        self.refused_commands = 0
        self.commands_dropped = 0
        self.commands_overridden = 0          # dropped because an e-stop followed them in one poll
        self.estops = 0
        self.fault_log: list[tuple[float, str]] = []
        self._stages = StageStats()
        self._timer = stage_timer
        #: what the tick reads its stage marks from: the timer, or a counter that reads 0 (as
        #: cheap to call; the marks are then not booked)
        self._marks = stage_timer if stage_timer is not None else _ZERO

        # --- the wire: the driver client first, then the host frames (the order of periodic rows)
        self.client = client_cls(self, cfg)
        self.host = host_cls(self, cfg)

    # ============================================================================================
    # receive side ("interrupt"): the wires call these; they store, the tick acts
    def poll(self, now: float, limit: int = 256) -> int:
        """Drain the bus; `now` is the receive time of every frame in this batch."""
        timer = self._timer
        if timer is None:
            return Node.poll(self, now, limit)
        t0 = timer()
        k = Node.poll(self, now, limit)
        self._stages.add(0, timer() - t0)
        return k

    @property
    def rx_now(self) -> float:
        """The receive time of the frames being handled (the time of the poll)."""
        return self._now

    def on_twist(self, vx: float, vy: float, wz: float, field: bool, seq: int) -> None:
        self._tw = (vx, vy, wz)
        self._tw_field = field
        self._tw_time = self._now
        self._tw_new = True
        self._tw_at = len(self._pending)   # where it falls among this poll's commands
        self.last_seq = seq
        self.twists_received += 1

    def on_command(self, event: ControllerEvent) -> None:
        """ENABLE / DISABLE / RESET: applied at the next tick, in arrival order."""
        if len(self._pending) >= MAX_PENDING_COMMANDS:
            self.commands_dropped += 1
            return
        self._pending.append(event)

    def on_estop(self) -> None:
        """Latch FAULT now; whatever arrived before the e-stop in this poll is void (it must not
        clear the latch when the tick applies it, nor reach the drivers)."""
        self.estops += 1
        self._void_pending()
        self._enter_fault(_F_ESTOP, self._now)
        self.client.on_estop(self._now)

    def _void_pending(self) -> None:
        """A latch inside the handler: the commands and the twist received before it are void."""
        if self._pending:
            self.commands_overridden += len(self._pending)
            self._pending.clear()
        self._tw_new = False

    def on_id_clash(self, frame_id: int) -> None:
        """Another node sends one of our frames: FAULT, and stop the drivers, whose setpoints can
        no longer be told apart from the other sender's (they brake and ignore setpoints)."""
        if not self._fault & _F_CLASH:
            log.warning("%s: id clash: another node sends 0x%03x", self.name, frame_id)
            self._drv_tx.extend(TRANSITIONS[(self._state, ControllerEvent.ID_CLASH)].drivers)
        self._void_pending()      # a RESET before it in this poll must not clear the latch
        self._enter_fault(_F_CLASH, self._now)
        hook = getattr(self.client, "on_id_clash", None)   # (optional: a client that wants to know whom)
        if hook is not None:
            hook(frame_id, self._now)

    # ============================================================================================
    # transitions
    def _enter_fault(self, mask: int, now: float) -> None:
        new = mask & ~self._fault
        self._fault |= mask
        self._state = TRANSITIONS[(self._state, ControllerEvent.FAULT)].to
        self._zero_outputs()
        if new:
            names = [key for key, m in self.fault_masks.items() if new & m]
            for key in names:
                self.fault_log.append((now, key))
            log.warning("%s: FAULT (%s) at t=%.6f", self.name, ", ".join(names), now)

    def _zero_outputs(self) -> None:
        self.limiter.reset()
        sp = self._sp
        tq = self._tq
        for i in range(self.n):
            sp[i] = 0.0
            tq[i] = 0.0

    def _apply(self, event: ControllerEvent, now: float) -> None:
        """One lifecycle event through the transition table."""
        s = self._state
        tr = TRANSITIONS.get((s, event))
        if tr is None:       # (a twist in ACTIVE: nothing to do)
            return
        if tr.refused:
            self.refused_commands += 1
            return
        if tr.to == _ACTIVE and s != _ACTIVE:           # activation
            self._state = _ACTIVE
            t_tw = self._tw_time
            t_active = min(t_tw, now) if event == ControllerEvent.TWIST and t_tw is not None else now
            self.supervision.activated(t_active)
            self._zero_outputs()
            self._drv_tx.extend(tr.drivers)
            log.info("%s: ACTIVE at t=%.6f", self.name, t_active)
            return
        self._drv_tx.extend(tr.drivers)
        if tr.to != s:
            self._state = tr.to
            if event == ControllerEvent.RESET:
                self._fault = 0
                self.host.on_reset()
            self._zero_outputs()
            log.info("%s: %s, %s at t=%.6f", self.name, event.value.lower(), tr.to.name, now)

    # ============================================================================================
    # the control tick
    def tick(self, now: float) -> None:
        perf = self._marks
        t0 = perf()
        last = self._last_now
        dt = self.period_s if last is None else now - last
        if dt < 0.0:
            dt = 0.0
        elif dt > self._max_dt:
            dt = self._max_dt  # a late tick is limited as if it were MAX_DT_PERIODS long
        self._last_now = now
        self._now = now
        self.ticks += 1
        n = self.n
        lim = self.limiter

        # 1. inputs: lifecycle commands and the twist (auto-enable; refused in FAULT) in arrival
        # order, driver supervision
        pending = self._pending
        if self._tw_new:
            self._tw_new = False
            k = self._tw_at          # the last twist of the poll came after k commands
            for c in pending[:k]:
                self._apply(c, now)
            if self._state != _INACTIVE or self.auto_enable:
                self._apply(ControllerEvent.TWIST, now)
            for c in pending[k:]:
                self._apply(c, now)
            pending.clear()
        elif pending:
            for c in pending:
                self._apply(c, now)
            pending.clear()
        fault = self.supervision.check(now, self._state == _ACTIVE)
        if fault:
            self._enter_fault(fault, now)
        t1 = perf()

        # 2. odometry
        self.odometry.update(now)
        t2 = perf()

        # 3. limits
        active = self._state == _ACTIVE
        pvx, pvy, pwz = lim.vx, lim.vy, lim.wz
        if active:
            lim.update(self._tw, self._tw_field, self._tw_time, self.supervision.t_active,
                       self.odometry.psi, now, dt)
        else:
            lim.idle()
        t3 = perf()

        # 4. inverse kinematics
        vx, vy, wz = lim.vx, lim.vy, lim.wz
        sp = self._sp
        tq = self._tq
        zero = vx == 0.0 and vy == 0.0 and wz == 0.0
        if zero:
            for i in range(n):
                sp[i] = 0.0
        else:
            self.kin.ik(vx, vy, wz, out=sp)
        t4 = perf()

        # 5. setpoints: feed-forward torques
        if active and self.feedforward_enabled and dt > 0.0 and not (zero and pvx == 0.0
                                                                     and pvy == 0.0 and pwz == 0.0):
            dvx = (vx - pvx) / dt
            dvy = (vy - pvy) / dt
            dwz = (wz - pwz) / dt
            ax, ay, alpha = inertial_accel(vx, vy, wz, dvx, dvy, dwz)
            self.dyn.feedforward(ax, ay, alpha, sp, kin_accel=(dvx, dvy, dwz), out=tq)
        else:
            for i in range(n):
                tq[i] = 0.0
        t5 = perf()

        # 6. transmit: setpoints, the driver commands of this tick's transitions, periodic frames
        if self.client.send_setpoints(sp, tq, now):
            self._tx_fail_since = None
        elif self._tx_fail_since is None:
            self._tx_fail_since = now
        elif self._state == _ACTIVE and now - self._tx_fail_since > self.fb_timeout_s:
            self._enter_fault(_F_BUS, now)
        if self._drv_tx:
            self.client.send_commands(self._drv_tx, now)
            self._drv_tx.clear()
        for row in self.periodic:
            if now + 1e-12 >= row.next_s:
                row.service(now)
        if self._timer is not None:
            self._stages.add_marks(1, (t0, t1, t2, t3, t4, t5, perf()))

    def note_overrun(self, n: int = 1) -> None:
        """Called by the scheduler after a tick that overran its next deadline."""
        self.overruns += n

    # ============================================================================================
    # read-only telemetry for the bench and the wires (no CAN)
    @property
    def state(self) -> ControllerState:
        """The lifecycle state (compare with .INACTIVE / .ACTIVE / .FAULT)."""
        return self._state

    @property
    def state_name(self) -> str:
        return self._state.name

    @property
    def fault_bits(self) -> int:
        """The fault flags (ControllerFault; masks in .fault_masks)."""
        return self._fault

    @property
    def faults(self) -> tuple[str, ...]:
        """Names of the fault flags set (keys of .fault_masks)."""
        return tuple(k for k, m in self.fault_masks.items() if self._fault & m)

    @property
    def cmd_twist(self) -> tuple[float, float, float]:
        """Commanded body twist after every limit (what the IK turns into setpoints)."""
        lim = self.limiter
        return (lim.vx, lim.vy, lim.wz)

    @property
    def target_twist(self) -> tuple[float, float, float]:
        """Body twist after the speed and wheel-speed limits, before the acceleration limit."""
        return self.limiter.target

    @property
    def wheel_setpoints(self) -> tuple[float, ...]:
        """Wheel speed setpoints of the last tick (rad/s, slot order)."""
        return tuple(self._sp)

    @property
    def wheel_torques(self) -> tuple[float, ...]:
        """Feed-forward torques of the last tick (N m, slot order)."""
        return tuple(self._tq)

    @property
    def wheel_speeds(self) -> tuple[float, ...]:
        """Latest measured wheel speeds from driver feedback (rad/s, slot order)."""
        return tuple(self.feedback.speed)

    #: the bench's name for wheel_speeds
    measured_wheel_speeds = wheel_speeds

    @property
    def wheel_positions_rad(self) -> tuple[float, ...]:
        """Unwrapped wheel angles accumulated by odometry since each wheel's first sample."""
        return tuple(self.odometry.wheel_pos)

    @property
    def driver_states(self) -> tuple[int, ...]:
        return tuple(self.feedback.state)

    @property
    def driver_errors(self) -> tuple[int, ...]:
        return tuple(self.feedback.error)

    @property
    def odom_pose(self) -> tuple[float, float, float]:
        """(x m, y m, heading rad in (-pi, pi]) in the odometry frame."""
        o = self.odometry
        return (o.x, o.y, o.psi)

    @property
    def odom_twist(self) -> tuple[float, float, float]:
        """Body twist estimated from feedback speeds by forward kinematics."""
        o = self.odometry
        return (o.vx, o.vy, o.wz)

    @property
    def slip_residual(self) -> float:
        return self.odometry.slip

    @property
    def saturated(self) -> bool:
        return self.limiter.saturated

    @property
    def saturation_events(self) -> int:
        return self.limiter.saturation_events

    @property
    def cmd_timeout(self) -> bool:
        return self.limiter.cmd_timeout

    @property
    def last_twist_time(self) -> float | None:
        """Receive time of the last accepted twist (None before the first)."""
        return self._tw_time

    @property
    def drivers_ok(self) -> int:
        """Bit k: the driver of slot k sent fresh, error-free feedback."""
        return self.supervision.drivers_ok

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    @property
    def odom_updates(self) -> int:
        return self.odometry.updates

    @property
    def odom_discontinuities(self) -> int:
        return self.odometry.discontinuities

    def stage_stats(self) -> dict:
        """{stage: {count, total_us, mean_us, max_us}} in STAGES order."""
        return self._stages.as_dict()

    def reset_stage_stats(self) -> None:
        self._stages.reset()

    def counters(self) -> dict:
        out = super().counters()
        out.update(ticks=self.ticks, overruns=self.overruns, refused_commands=self.refused_commands,
                   commands_dropped=self.commands_dropped,
                   commands_overridden=self.commands_overridden, estops=self.estops,
                   id_clashes=self.id_clashes,
                   command_timeouts=self.limiter.command_timeouts, twists=self.twists_received,
                   saturation_events=self.limiter.saturation_events, odom_updates=self.odometry.updates,
                   odom_discontinuities=self.odometry.discontinuities,
                   rejected_total=self.rejected_total)
        return out

    def __repr__(self) -> str:
        return f"<MotionController {self.name} {self.state_name} fault=0x{self._fault:04x}>"


#: short alias
Controller = MotionController
