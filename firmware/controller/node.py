"""The motion controller node: twist in, wheel setpoints out, odometry back from driver feedback.

It sees the world only through its python-can bus. Every id, enum value, bit position and range
comes from bus/holocart.dbc through `bus.codec.protocol()` at construction.

Lifecycle (values from the DBC VAL_ table of ControllerState.state)::

    state     meaning                                         outputs
    INACTIVE  idle, drivers disabled                          every wheel setpoint exactly 0
    ACTIVE    following twist commands                        limited twist through IK (+ feed-forward)
    FAULT     something failed; latched until RESET           every wheel setpoint exactly 0

    from      event                                     to        side effect
    INACTIVE  ENABLE (or first twist, auto_enable)      ACTIVE    DriverCommand(all, ENABLE)
    ACTIVE    ENABLE                                    ACTIVE    DriverCommand(all, ENABLE) again
    ACTIVE    DISABLE                                   INACTIVE  DriverCommand(all, DISABLE)
    INACTIVE  DISABLE                                   INACTIVE  DriverCommand(all, DISABLE) again
    FAULT     DISABLE                                   FAULT     DriverCommand(all, DISABLE)
    FAULT     RESET                                     INACTIVE  DriverCommand(all, CLEAR_ERRORS), then
                                                                  (all, DISABLE); fault bits cleared
    INACTIVE  RESET                                     INACTIVE  DriverCommand(all, CLEAR_ERRORS)
    FAULT     ENABLE, twist                             FAULT     refused (counted in `refused_commands`)
    ACTIVE    RESET                                     ACTIVE    refused (counted)
    any       EStop frame                               FAULT     fault bit e-stop, latched inside on_frame;
                                                                  commands received before it in the
                                                                  same poll are dropped (it wins)
    any       a frame with one of our own transmit ids  FAULT     fault bit id clash (another node
              (another node sends as the controller)              sends as us); DriverCommand(all,
                                                                  QUICK_STOP): our setpoints can no
                                                                  longer be told from theirs
    ACTIVE    a driver silent > feedback_timeout_s      FAULT     fault bit feedback timeout
    ACTIVE    a driver reports error bits or FAULT      FAULT     fault bit driver error (after the
              once seen ENABLED, or still feedback_timeout_s       activation: feedback sent before
              after the activation                                 the drivers saw CLEAR/ENABLE is stale)
    ACTIVE    a driver reports DISABLED after it was     FAULT     fault bit driver disabled
              seen ENABLED, or not ENABLED within
              feedback_timeout_s of the activation
    ACTIVE    setpoints cannot be sent for longer        FAULT     fault bit bus error
              than feedback_timeout_s

In FAULT the drivers stay as they are (enabled drivers hold zero speed: a braking robot, not a
free-wheeling one); an e-stop also reaches the drivers directly and they cut torque themselves.
Driver supervision faults only in ACTIVE; in the other states it is reported in `drivers_ok`.
Twists received before the activation are history: only a twist received at or after the
activation moves the robot (auto_enable: the twist that activates counts).

Command timeout: in ACTIVE a twist older than command_timeout_s is replaced by zero, reached at
stop_linear_decel_m_s2 / stop_angular_decel_rad_s2; once reached, every wheel is commanded
exactly 0.0 (and the feed-forward torque is 0.0 too).

Frame reception is interrupt-like: `poll(now)` drains the bus through `on_frame`, whose handlers
only decode, check and store (with `now` of the poll as the receive time, so frame timestamps of
whatever interface is used never mix time bases with the scheduler's clock); `tick(now)` does
the work. The only exception is the e-stop, which latches FAULT inside the handler.

Tick stages (each timed with perf_counter_ns into `stage_stats()`):
    rx_decode  poll(): frames -> stored inputs (timed in poll, before the tick)
    inputs     lifecycle commands, auto-enable, driver supervision
    odometry   unwrap 24-bit position counters -> wheel angle deltas -> FK -> exact arc pose;
               feedback speeds -> FK twist estimate and slip residual
    limits     select twist (or zero on timeout), field -> body, clamp to max linear/angular speed
               and to the wheel-speed limit (one scale factor each: direction kept), then the
               acceleration limit (direction kept; stop deceleration after a timeout)
    ik         body twist -> wheel speed setpoints
    setpoints  feed-forward torques from the rigid-body model; frame values
    transmit   setpoint frames (every tick, every state: they also feed the drivers' watchdogs),
               DriverCommand frames of transitions, periodic ControllerState / OdomPose / OdomTwist
"""

from __future__ import annotations

import logging
import math
import time
from functools import partial

import can

from holocart.bus.codec import broadcast_node, comment_bits
from holocart.firmware.model.dynamics import Dynamics, inertial_accel
from holocart.firmware.model.kinematics import integrate_pose, limit_acceleration
from holocart.firmware.runtime.node import Node, Periodic

log = logging.getLogger(__name__)

__all__ = ["MotionController", "StageStats", "STAGES", "FAULT_KEYWORDS"]

#: tick stages, in order
STAGES = ("rx_decode", "inputs", "odometry", "limits", "ik", "setpoints", "transmit")

#: internal fault names -> the phrase that finds their bit in the DBC comment of ControllerState.fault
FAULT_KEYWORDS = {
    "estop": "e-stop",
    "feedback_timeout": "feedback timeout",
    "driver_error": "driver error",
    "driver_disabled": "driver disabled",
    "bus_error": "bus error",
    "id_clash": "id clash",
}

#: the acceleration limiter and the feed-forward never use a step longer than this many loop periods
#: (a late tick must not turn into a velocity jump)
MAX_DT_PERIODS = 5.0
#: rolling-resistance feed-forward fades in linearly below this wheel speed (no sign chatter at 0)
ROLLING_DEADBAND_RAD_S = 0.1
#: pending lifecycle commands kept between two ticks; more are dropped and counted
MAX_PENDING_COMMANDS = 8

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

    def __init__(self, cfg, bus: can.BusABC, name: str = "controller"):
        super().__init__(name, bus)
        proto = self.proto
        cc = cfg.controller
        self.cfg = cfg
        self.kin = cfg.kinematics()
        n = self.n = self.kin.n
        self.period_s = 1.0 / cc.loop_rate_hz
        self._max_dt = MAX_DT_PERIODS * self.period_s

        # --- lifecycle values, from the DBC -------------------------------------------------------
        st = proto["ControllerState"]
        self._st = st
        states = {v: k for k, v in proto.choices(st.name, "state").items()}
        try:
            self.INACTIVE, self.ACTIVE, self.FAULT = states["INACTIVE"], states["ACTIVE"], states["FAULT"]
        except KeyError as exc:
            raise ValueError(f"{st.name}.state VAL_ table lacks {exc}") from None
        self.state_names = {v: k for k, v in states.items()}
        bits = comment_bits(st.signal("fault").comment)
        self.fault_masks: dict[str, int] = {}
        for key, phrase in FAULT_KEYWORDS.items():
            if phrase not in bits:
                raise ValueError(f"{st.name}.fault: the DBC comment has no bit for {phrase!r}")
            self.fault_masks[key] = 1 << bits[phrase]
        self._F_ESTOP = self.fault_masks["estop"]
        self._F_FB = self.fault_masks["feedback_timeout"]
        self._F_DRV = self.fault_masks["driver_error"]
        self._F_DIS = self.fault_masks["driver_disabled"]
        self._F_BUS = self.fault_masks["bus_error"]
        self._F_CLASH = self.fault_masks["id_clash"]
        self._st_index = {s: st.signal_names.index(s) for s in
                          ("state", "saturated", "cmd_timeout", "fault", "drivers_ok", "last_seq",
                           "overruns", "id_clashes", "rejected")}
        self._st_vals = [0] * len(st.signal_names)
        # the wire counters count since the last RESET (they wrap: HcWrap in the DBC)
        self._rejected_base = 0
        self._clash_base = 0

        cmd = proto["ControllerCommand"]
        self._cmd_i = cmd.signal_names.index("command")
        self.CMD_ENABLE = proto.value(cmd.name, "command", "ENABLE")
        self.CMD_DISABLE = proto.value(cmd.name, "command", "DISABLE")
        self.CMD_RESET = proto.value(cmd.name, "command", "RESET")

        dcmd = self._dcmd = proto["DriverCommand"]
        self._dcmd_node_i = dcmd.signal_names.index("node")
        self._dcmd_cmd_i = dcmd.signal_names.index("command")
        self.DRV_ENABLE = proto.value(dcmd.name, "command", "ENABLE")
        self.DRV_DISABLE = proto.value(dcmd.name, "command", "DISABLE")
        self.DRV_CLEAR = proto.value(dcmd.name, "command", "CLEAR_ERRORS")
        self.DRV_QUICK_STOP = proto.value(dcmd.name, "command", "QUICK_STOP")
        self._all_nodes = broadcast_node(dcmd.comment)

        tw = proto["TwistCommand"]
        self._tw_i = tuple(tw.signal_names.index(s) for s in ("vx", "vy", "wz", "frame", "seq"))
        self.FRAME_BODY = proto.value(tw.name, "frame", "BODY")
        self.FRAME_FIELD = proto.value(tw.name, "frame", "FIELD")
        self._frames_known = frozenset(proto.choices(tw.name, "frame"))

        # --- driver feedback, per wheel slot ------------------------------------------------------
        fb0 = proto.node("DriverFeedback", cfg.wheels[0].node_id)
        fstates = {v: k for k, v in proto.choices(fb0.name, "state").items()}
        try:
            self.DRV_DISABLED, self.DRV_ENABLED, self.DRV_FAULT = (
                fstates["DISABLED"], fstates["ENABLED"], fstates["FAULT"])
        except KeyError as exc:
            raise ValueError(f"{fb0.name}.state VAL_ table lacks {exc}") from None
        self._fb_states_known = frozenset(fstates.values())
        self._fb_i = tuple(fb0.signal_names.index(s) for s in ("position", "speed", "current", "state", "error"))
        pos = fb0.signal("position")
        self._pos_mod = 1 << pos.length
        self._pos_half = self._pos_mod >> 1
        self._rad_per_count = []
        for slot, w in enumerate(cfg.wheels):
            fb = proto.node("DriverFeedback", w.node_id)
            if fb.signal_names != fb0.signal_names:
                raise ValueError(f"{fb.name} and {fb0.name} have different signals")
            self.handlers[fb.frame_id] = partial(self._on_feedback, slot)
            hb_name = f"DriverHeartbeat_{w.node_id}"
            if hb_name in proto:
                hb = proto[hb_name]
                hbi = (hb.signal_names.index("state"), hb.signal_names.index("error"))
                self.handlers[hb.frame_id] = (lambda v, _t, s=slot, i=hbi: self._on_heartbeat(s, v, i))
            self._rad_per_count.append(2.0 * math.pi / cfg.wheel_motor(slot).counts_per_wheel_rev)

        self.handlers[tw.frame_id] = self._on_twist
        self.handlers[cmd.frame_id] = self._on_command
        self.handlers[proto["EStop"].frame_id] = self._on_estop

        # --- setpoint frames ----------------------------------------------------------------------
        # rows: (codec, values list, ((value index, slot, is_torque), ...))
        self.setpoint_mode = cfg.bus.protocol.setpoints
        rows = []
        if self.setpoint_mode == "packed":
            covered = set()
            for c in proto.kind("WheelSetpoints"):
                fill = []
                for i, sname in enumerate(c.signal_names):
                    kind, _, idx = sname.rpartition("_")
                    if kind not in ("speed", "torque") or not idx.isdigit():
                        raise ValueError(f"{c.name}: unexpected signal {sname}")
                    fill.append((i, int(idx), kind == "torque"))
                slots = {s for _, s, _ in fill}
                if not any(s < n for s in slots):
                    continue  # a group whose wheels this robot does not have
                covered |= slots
                rows.append((c, [0.0] * len(c.signal_names), tuple(fill)))
            missing = [s for s in range(n) if s not in covered]
            if missing:
                raise ValueError(f"packed setpoints: no WheelSetpoints frame carries wheel slots {missing}")
        else:
            for slot, w in enumerate(cfg.wheels):
                c = proto.node("WheelSetpoint", w.node_id)
                fill = ((c.signal_names.index("speed"), slot, False),
                        (c.signal_names.index("torque"), slot, True))
                rows.append((c, [0.0] * len(c.signal_names), fill))
        self._sp_rows = tuple(rows)

        # --- models and limits --------------------------------------------------------------------
        self.max_wheel_speed = float(cc.max_wheel_speed_rad_s)
        self.max_lin = float(cc.max_linear_speed_m_s)
        self.max_ang = float(cc.max_angular_speed_rad_s)
        self.acc_lin = float(cc.max_linear_accel_m_s2)
        self.acc_ang = float(cc.max_angular_accel_rad_s2)
        self.stop_lin = float(cc.stop_linear_decel_m_s2)
        self.stop_ang = float(cc.stop_angular_decel_rad_s2)
        self.cmd_timeout_s = float(cc.command_timeout_s)
        self.fb_timeout_s = float(cc.feedback_timeout_s)
        self.feedforward_enabled = bool(cc.feedforward)
        self.auto_enable = bool(cc.auto_enable)
        self.dyn = Dynamics(self.kin, cfg.chassis.mass_kg, cfg.yaw_inertia_kgm2,
                            cfg.plant.rolling_resistance_m,
                            [cfg.wheel_motor(i).inertia_at_wheel_kgm2 for i in range(n)],
                            rolling_deadband_rad_s=ROLLING_DEADBAND_RAD_S)

        # --- run-time state (plain floats / preallocated lists) -----------------------------------
        self._state = self.INACTIVE
        self._fault = 0
        self._rx_now = 0.0
        self._last_now: float | None = None
        self._t_active = 0.0
        # twist input (stored by the handler)
        self._tw_vx = self._tw_vy = self._tw_wz = 0.0
        self._tw_field = False
        self._tw_time: float | None = None
        self._tw_new = False
        self.last_seq = 0
        self.twists_received = 0
        self._pending: list[int] = []
        self._drv_tx: list[int] = []          # DriverCommand values to send at transmit
        # feedback input, per slot
        self._fb_pos = [0] * n
        self._fb_speed = [0.0] * n
        self._fb_speed_new = True             # feedback speeds changed since the twist estimate
        self._fb_current = [0.0] * n
        self._fb_state = [self.DRV_DISABLED] * n
        self._fb_error = [0] * n
        self._fb_time: list[float | None] = [None] * n
        self._fb_count = [0] * n
        self._hb_state = [None] * n
        self._hb_error = [0] * n
        self._seen_enabled = [False] * n
        # odometry
        self._odo_used = [0] * n              # feedback count used at the last integration
        self._odo_ref: list[int | None] = [None] * n
        self._dphi = [0.0] * n
        self._wheel_pos = [0.0] * n           # unwrapped wheel angle since the first sample, rad
        self._x = self._y = self._psi = 0.0
        self._ovx = self._ovy = self._owz = 0.0
        self._slip = 0.0
        self.odom_updates = 0
        self.odom_discontinuities = 0
        self._odo_time: float | None = None
        # plausibility bound of a wheel's angle step between two integrations: twice the fastest
        # the wheel can turn (commanded limit or the motor's free speed) over the time since the
        # last integration plus a margin. The margin is the feedback timeout (at least 5 loop
        # periods): samples of different wheels can be that far apart in the drivers' own time
        # (a stalled host catching up) without the controller noticing, and only a step larger
        # than any real motion, a rebooted driver counting from zero, is a discontinuity.
        top = max([self.max_wheel_speed] + [cfg.wheel_motor(i).free_speed_rad_s for i in range(n)])
        self._odo_jump_rad_s = 2.0 * top
        self._odo_jump_rad = 2.0 * top * max(MAX_DT_PERIODS * self.period_s, cc.feedback_timeout_s)
        # command path
        self._tgt = (0.0, 0.0, 0.0)           # target twist after speed and wheel limits
        self._cvx = self._cvy = self._cwz = 0.0  # commanded twist after the acceleration limit
        self._sp = [0.0] * n
        self._tq = [0.0] * n
        # what the setpoints stage copies into the frame values each tick: (values, ((value
        # index, source list, slot), ...)) per frame; signals of slots this robot lacks stay 0.0
        self._sp_copy = tuple(
            (vals, tuple((vi, self._tq if is_tq else self._sp, slot)
                         for vi, slot, is_tq in fill if slot < n))
            for _c, vals, fill in self._sp_rows)
        self._saturated = False
        self.saturation_events = 0
        self.saturated_ticks = 0
        self._cmd_timeout = False
        self._drivers_ok = 0
        self._tx_fail_since: float | None = None
        # counters
        self.overruns = 0
        self.ticks = 0
        self.refused_commands = 0
        self.commands_dropped = 0
        self.commands_overridden = 0          # dropped because an e-stop followed them in one poll
        self.estops = 0
        self.command_timeouts = 0
        self.fault_log: list[tuple[float, str]] = []
        self._stages = StageStats()

        self.periodic.append(Periodic(st.name, 1.0 / cc.state_rate_hz, self._send_state))
        self._pose_c = proto["OdomPose"]
        self._pose_i = tuple(self._pose_c.signal_names.index(s) for s in ("x", "y", "heading"))
        self._pose_vals = [0.0] * len(self._pose_c.signal_names)
        self._otw_c = proto["OdomTwist"]
        self._otw_i = tuple(self._otw_c.signal_names.index(s) for s in ("vx", "vy", "wz", "slip"))
        self._otw_vals = [0.0] * len(self._otw_c.signal_names)
        self.periodic.append(Periodic(self._pose_c.name, 1.0 / cc.odometry_rate_hz, self._send_odom))
        self.tx_ids = frozenset([c.frame_id for c, _v, _f in self._sp_rows]
                                + [dcmd.frame_id, st.frame_id, self._pose_c.frame_id, self._otw_c.frame_id])

    # ============================================================================================
    # receive side ("interrupt"): decode, check, store
    def poll(self, now: float, limit: int = 256) -> int:
        """Drain the bus; `now` is the receive time of every frame in this batch."""
        t0 = time.perf_counter_ns()
        self._rx_now = now
        k = Node.poll(self, now, limit)
        self._stages.add(0, time.perf_counter_ns() - t0)
        return k

    def _on_twist(self, v: tuple, _t: float) -> None:
        vx, vy, wz, frame, seq = (v[i] for i in self._tw_i)
        if frame not in self._frames_known:
            self.rejected["bad_value"] += 1
            return
        self._tw_vx = vx
        self._tw_vy = vy
        self._tw_wz = wz
        self._tw_field = frame == self.FRAME_FIELD
        self._tw_time = self._rx_now
        self._tw_new = True
        self.last_seq = seq
        self.twists_received += 1

    def _on_command(self, v: tuple, _t: float) -> None:
        c = v[self._cmd_i]
        if c != self.CMD_ENABLE and c != self.CMD_DISABLE and c != self.CMD_RESET:
            self.rejected["bad_command"] += 1
            return
        if len(self._pending) >= MAX_PENDING_COMMANDS:
            self.commands_dropped += 1
            return
        self._pending.append(c)

    def _on_estop(self, _v: tuple, _t: float) -> None:
        """Latch FAULT now; whatever arrived before the e-stop in this poll is void (it must not
        clear the latch when the tick applies it, nor reach the drivers)."""
        self.estops += 1
        if self._pending:
            self.commands_overridden += len(self._pending)
            self._pending.clear()
        self._tw_new = False
        self._enter_fault(self._F_ESTOP, self._rx_now)

    def on_id_clash(self, frame_id: int) -> None:
        """Another node sends one of our frames: FAULT, and stop the drivers, whose setpoints can
        no longer be told apart from the other sender's (they brake and ignore setpoints)."""
        if not self._fault & self._F_CLASH:
            log.warning("%s: id clash: another node sends 0x%03x", self.name, frame_id)
            self._drv_tx.append(self.DRV_QUICK_STOP)
        self._enter_fault(self._F_CLASH, self._rx_now)

    def _on_feedback(self, slot: int, v: tuple, _t: float = 0.0) -> None:
        i = self._fb_i
        state = v[i[3]]
        if state not in self._fb_states_known:
            self.rejected["bad_value"] += 1
            return
        self._fb_pos[slot] = v[i[0]]
        self._fb_speed[slot] = v[i[1]]
        self._fb_speed_new = True
        self._fb_current[slot] = v[i[2]]
        self._fb_state[slot] = state
        self._fb_error[slot] = v[i[4]]
        self._fb_time[slot] = self._rx_now
        self._fb_count[slot] += 1

    def _on_heartbeat(self, slot: int, v: tuple, idx: tuple[int, int]) -> None:
        # recorded for people and the bench; supervision uses the 500 Hz feedback frames
        self._hb_state[slot] = v[idx[0]]
        self._hb_error[slot] = v[idx[1]]

    # ============================================================================================
    # transitions
    def _enter_fault(self, mask: int, now: float) -> None:
        new = mask & ~self._fault
        self._fault |= mask
        self._state = self.FAULT
        self._zero_outputs()
        if new:
            names = [key for key, m in self.fault_masks.items() if new & m]
            for key in names:
                self.fault_log.append((now, key))
            log.warning("%s: FAULT (%s) at t=%.6f", self.name, ", ".join(names), now)

    def _zero_outputs(self) -> None:
        self._cvx = self._cvy = self._cwz = 0.0
        self._tgt = (0.0, 0.0, 0.0)
        sp = self._sp
        tq = self._tq
        for i in range(self.n):
            sp[i] = 0.0
            tq[i] = 0.0

    def _activate(self, t_active: float) -> None:
        self._state = self.ACTIVE
        self._t_active = t_active
        self._zero_outputs()
        for i in range(self.n):
            self._seen_enabled[i] = False
        self._drv_tx.append(self.DRV_ENABLE)
        log.info("%s: ACTIVE at t=%.6f", self.name, t_active)

    def _apply_command(self, c: int, now: float) -> None:
        s = self._state
        if c == self.CMD_ENABLE:
            if s == self.INACTIVE:
                self._activate(now)
            elif s == self.ACTIVE:
                self._drv_tx.append(self.DRV_ENABLE)
            else:
                self.refused_commands += 1
        elif c == self.CMD_DISABLE:
            self._drv_tx.append(self.DRV_DISABLE)
            if s == self.ACTIVE:
                self._state = self.INACTIVE
                self._zero_outputs()
                log.info("%s: INACTIVE at t=%.6f", self.name, now)
        else:  # RESET
            if s == self.FAULT:
                self._state = self.INACTIVE
                self._fault = 0
                self._rejected_base = self.rejected_total
                self._clash_base = self.id_clashes
                self._zero_outputs()
                self._drv_tx.append(self.DRV_CLEAR)    # FAULT drivers -> DISABLED
                self._drv_tx.append(self.DRV_DISABLE)  # drivers still ENABLED -> DISABLED
                log.info("%s: reset, INACTIVE at t=%.6f", self.name, now)
            elif s == self.INACTIVE:
                self._drv_tx.append(self.DRV_CLEAR)
            else:
                self.refused_commands += 1

    # ============================================================================================
    # the control tick
    def tick(self, now: float) -> None:
        perf = time.perf_counter_ns
        t0 = perf()
        last = self._last_now
        dt = self.period_s if last is None else now - last
        if dt < 0.0:
            dt = 0.0
        elif dt > self._max_dt:
            dt = self._max_dt  # a late tick is limited as if it were MAX_DT_PERIODS long
        self._last_now = now
        self._rx_now = now
        self.ticks += 1
        n = self.n

        # 1. inputs: lifecycle commands in arrival order, auto-enable, driver supervision
        if self._pending:
            for c in self._pending:
                self._apply_command(c, now)
            self._pending.clear()
        if self._tw_new:
            self._tw_new = False
            if self._state == self.INACTIVE and self.auto_enable:
                self._activate(min(self._tw_time, now))
            elif self._state == self.FAULT:
                self.refused_commands += 1
        self._supervise(now)
        t1 = perf()

        # 2. odometry
        self._odometry(now)
        t2 = perf()

        # 3. limits
        active = self._state == self.ACTIVE
        pvx, pvy, pwz = self._cvx, self._cvy, self._cwz
        if active:
            self._limits(now, dt)
        else:
            self._cvx = self._cvy = self._cwz = 0.0
            self._tgt = (0.0, 0.0, 0.0)
            self._cmd_timeout = False
            self._saturated = False
        t3 = perf()

        # 4. inverse kinematics
        vx, vy, wz = self._cvx, self._cvy, self._cwz
        sp = self._sp
        tq = self._tq
        zero = vx == 0.0 and vy == 0.0 and wz == 0.0
        if zero:
            for i in range(n):
                sp[i] = 0.0
        else:
            self.kin.ik(vx, vy, wz, out=sp)
        t4 = perf()

        # 5. setpoints: feed-forward torques, frame values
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
        for vals, copy in self._sp_copy:
            for vi, src, slot in copy:
                vals[vi] = src[slot]
        t5 = perf()

        # 6. transmit
        ok = True
        for c, vals, _fill in self._sp_rows:
            if not self.send(c, vals, now):
                ok = False
        if ok:
            self._tx_fail_since = None
        elif self._tx_fail_since is None:
            self._tx_fail_since = now
        elif self._state == self.ACTIVE and now - self._tx_fail_since > self.fb_timeout_s:
            self._enter_fault(self._F_BUS, now)
        if self._drv_tx:
            dv = [0] * len(self._dcmd.signal_names)
            dv[self._dcmd_node_i] = self._all_nodes
            for c in self._drv_tx:
                dv[self._dcmd_cmd_i] = c
                self.send(self._dcmd, dv, now)
            self._drv_tx.clear()
        for row in self.periodic:
            if now + 1e-12 >= row.next_s:
                row.service(now)
        self._stages.add_marks(1, (t0, t1, t2, t3, t4, t5, perf()))

    def _supervise(self, now: float) -> None:
        """drivers_ok mask; in ACTIVE, feedback timeout / driver error / driver disabled faults."""
        to = self.fb_timeout_s
        active = self._state == self.ACTIVE
        t_act = self._t_active
        ok_mask = 0
        fault = 0
        fb_time, fb_error, fb_state = self._fb_time, self._fb_error, self._fb_state
        drv_fault = self.DRV_FAULT
        for i in range(self.n):
            t = fb_time[i]
            fresh = t is not None and now - t <= to
            st = fb_state[i]
            err = fb_error[i] != 0 or st == drv_fault
            if fresh and not err:
                ok_mask |= 1 << i
            if not active:
                continue
            since = t_act if t is None or t < t_act else t
            if now - since > to:
                fault |= self._F_FB
            if t is None or t < t_act:
                if now - t_act > to:
                    fault |= self._F_DIS
                continue
            if st == self.DRV_ENABLED:
                self._seen_enabled[i] = True
            # until a driver confirms ENABLED, its error may predate our CLEAR_ERRORS / ENABLE
            # (reset and enable sent together): judged once it is seen enabled, or after `to`
            settled = self._seen_enabled[i] or now - t_act > to
            if err and settled:
                fault |= self._F_DRV
            if st == self.DRV_DISABLED and settled:
                fault |= self._F_DIS
        self._drivers_ok = ok_mask
        if fault:
            self._enter_fault(fault, now)

    def _odometry(self, now: float) -> None:
        """Integrate the pose once every wheel has a new position sample; twist from speeds.

        A position step no wheel could make in the time since the last integration (a driver
        that rebooted and counts from 0 again) re-references every wheel without moving the pose,
        counted in `odom_discontinuities`.
        """
        n = self.n
        cnt = self._fb_count
        used = self._odo_used
        ready = True
        for i in range(n):
            if cnt[i] == used[i]:
                ready = False
                break
        if ready:
            ref = self._odo_ref
            pos = self._fb_pos
            dphi = self._dphi
            mod = self._pos_mod
            half = self._pos_half
            first = False
            jump = False
            last = self._odo_time
            lim = self._odo_jump_rad_s * ((now - last) if last is not None else 0.0) + self._odo_jump_rad
            for i in range(n):
                used[i] = cnt[i]
                p = pos[i]
                r = ref[i]
                ref[i] = p
                if r is None:
                    first = True
                    dphi[i] = 0.0
                    continue
                a = ((p - r + half) % mod - half) * self._rad_per_count[i]
                dphi[i] = a
                if a > lim or a < -lim:
                    jump = True
            self._odo_time = now
            if jump:
                self.odom_discontinuities += 1
                log.warning("%s: wheel position jump at t=%.6f, odometry re-referenced", self.name, now)
            elif not first:
                for i in range(n):
                    self._wheel_pos[i] += dphi[i]
                dx, dy, dpsi = self.kin.fk(dphi)
                if dx != 0.0 or dy != 0.0 or dpsi != 0.0:
                    self._x, self._y, self._psi = integrate_pose(self._x, self._y, self._psi,
                                                                 dx, dy, dpsi, 1.0)
                self.odom_updates += 1
        if self._fb_speed_new:  # the twist estimate is a function of the feedback speeds only
            self._fb_speed_new = False
            self._ovx, self._ovy, self._owz = self.kin.fk(self._fb_speed)
            self._slip = self.kin.slip_residual(self._fb_speed)

    def _limits(self, now: float, dt: float) -> None:
        """Target twist -> speed clamp -> wheel saturation -> acceleration limit (direction kept)."""
        t = self._tw_time
        fresh = False
        if t is not None and t >= self._t_active:
            age = now - t
            fresh = -self.cmd_timeout_s <= age <= self.cmd_timeout_s  # far future = other time base
        if fresh:
            vx, vy, wz = self._tw_vx, self._tw_vy, self._tw_wz
            if self._tw_field:
                c = math.cos(self._psi)
                s = math.sin(self._psi)
                vx, vy = c * vx + s * vy, -s * vx + c * vy
            scale = 1.0
            lin = math.hypot(vx, vy)
            if lin > self.max_lin:
                scale = self.max_lin / lin
            if abs(wz) * scale > self.max_ang:
                scale = self.max_ang / abs(wz)
            if scale < 1.0:
                vx *= scale
                vy *= scale
                wz *= scale
            vx, vy, wz, ws = self.kin.saturate(vx, vy, wz, self.max_wheel_speed)
            sat = scale < 1.0 or ws < 1.0
            if sat:
                self.saturated_ticks += 1
                if not self._saturated:
                    self.saturation_events += 1
            self._saturated = sat
            if self._cmd_timeout:
                self._cmd_timeout = False
            self._tgt = (vx, vy, wz)
            self._cvx, self._cvy, self._cwz = limit_acceleration(
                (self._cvx, self._cvy, self._cwz), self._tgt, dt, self.acc_lin, self.acc_ang)
        else:
            if not self._cmd_timeout:
                self._cmd_timeout = True
                self.command_timeouts += 1
            self._saturated = False
            self._tgt = (0.0, 0.0, 0.0)
            self._cvx, self._cvy, self._cwz = limit_acceleration(
                (self._cvx, self._cvy, self._cwz), self._tgt, dt, self.stop_lin, self.stop_ang)

    # ============================================================================================
    # transmit side
    def _send_state(self, now: float) -> None:
        v = self._st_vals
        i = self._st_index
        v[i["state"]] = self._state
        v[i["saturated"]] = 1 if self._saturated else 0
        v[i["cmd_timeout"]] = 1 if self._cmd_timeout else 0
        v[i["fault"]] = self._fault
        v[i["drivers_ok"]] = self._drivers_ok
        v[i["last_seq"]] = self.last_seq
        v[i["overruns"]] = self.overruns                           # wrap modulo 256 (HcWrap)
        v[i["id_clashes"]] = self.id_clashes - self._clash_base
        v[i["rejected"]] = self.rejected_total - self._rejected_base
        self.send(self._st, v, now)

    def _send_odom(self, now: float) -> None:
        v = self._pose_vals
        i = self._pose_i
        v[i[0]] = self._x
        v[i[1]] = self._y
        v[i[2]] = self._psi
        self.send(self._pose_c, v, now)
        v = self._otw_vals
        i = self._otw_i
        v[i[0]] = self._ovx
        v[i[1]] = self._ovy
        v[i[2]] = self._owz
        v[i[3]] = self._slip
        self.send(self._otw_c, v, now)

    def note_overrun(self, n: int = 1) -> None:
        """Called by the scheduler after a tick that overran its next deadline."""
        self.overruns += n

    # ============================================================================================
    # read-only telemetry for the bench (no CAN)
    @property
    def state(self) -> int:
        """ControllerState.state value (compare with .INACTIVE / .ACTIVE / .FAULT)."""
        return self._state

    @property
    def state_name(self) -> str:
        return self.state_names[self._state]

    @property
    def fault_bits(self) -> int:
        """ControllerState.fault as sent (masks in .fault_masks)."""
        return self._fault

    @property
    def faults(self) -> tuple[str, ...]:
        """Names of the fault bits set (keys of FAULT_KEYWORDS)."""
        return tuple(k for k, m in self.fault_masks.items() if self._fault & m)

    @property
    def cmd_twist(self) -> tuple[float, float, float]:
        """Commanded body twist after every limit (what the IK turns into setpoints)."""
        return (self._cvx, self._cvy, self._cwz)

    @property
    def target_twist(self) -> tuple[float, float, float]:
        """Body twist after the speed and wheel-speed limits, before the acceleration limit."""
        return self._tgt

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
        return tuple(self._fb_speed)

    #: the bench's name for wheel_speeds
    measured_wheel_speeds = wheel_speeds

    @property
    def wheel_positions_rad(self) -> tuple[float, ...]:
        """Unwrapped wheel angles accumulated by odometry since each wheel's first sample."""
        return tuple(self._wheel_pos)

    @property
    def driver_states(self) -> tuple[int, ...]:
        return tuple(self._fb_state)

    @property
    def driver_errors(self) -> tuple[int, ...]:
        return tuple(self._fb_error)

    @property
    def odom_pose(self) -> tuple[float, float, float]:
        """(x m, y m, heading rad in (-pi, pi]) in the odometry frame."""
        return (self._x, self._y, self._psi)

    @property
    def odom_twist(self) -> tuple[float, float, float]:
        """Body twist estimated from feedback speeds by forward kinematics."""
        return (self._ovx, self._ovy, self._owz)

    @property
    def slip_residual(self) -> float:
        return self._slip

    @property
    def saturated(self) -> bool:
        return self._saturated

    @property
    def cmd_timeout(self) -> bool:
        return self._cmd_timeout

    @property
    def last_twist_time(self) -> float | None:
        """Receive time of the last accepted twist (None before the first)."""
        return self._tw_time

    @property
    def drivers_ok(self) -> int:
        """Bit k: the driver of slot k sent fresh, error-free feedback."""
        return self._drivers_ok

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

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
                   command_timeouts=self.command_timeouts, twists=self.twists_received,
                   saturation_events=self.saturation_events, odom_updates=self.odom_updates,
                   odom_discontinuities=self.odom_discontinuities,
                   rejected_total=self.rejected_total)
        return out

    def __repr__(self) -> str:
        return f"<MotionController {self.name} {self.state_name} fault=0x{self._fault:04x}>"


#: short alias
Controller = MotionController
