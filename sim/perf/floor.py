"""The floor of a lockstep run: the same robot's work written as the plainest loop CPython allows.

One function, no nodes, no scheduler, no components, no telemetry. At every instant of the run,
in the bench's order: the plant steps to now (motors, wheel losses, the roller-contact impulses,
pymunk's integration and collisions); each driver drains its bus (setpoints and commands), reads
its encoder, runs its windowed speed estimator, fault monitors, watchdog and velocity PI against
the matched reference, commands its current and sends feedback and heartbeats at their rates;
the controller drains its bus (feedback, heartbeats, twists, commands), supervises the drivers,
integrates odometry (exact arc) and the twist estimate, limits the twist (speed, wheel speed,
acceleration), inverts it, computes the feed-forward and sends the setpoints and, at their rates,
its state and odometry; a host plays the scenario's twist stream. Every frame is encoded by the
same DBC codecs (`encode_seq_checked`), sent and received through a python-can `BusABC` (the
lockstep bus, one bus object per node with the bench's acceptance filters) by the calls the
bench's nodes use on it (`send_data`, `recv_frames`: frame tuples, no can.Message) and recorded
by a wire monitor, as the bench's log is.

What the floor leaves out is what the robot does not need in a fault-free run: lifecycle tables
(a state variable each), fault handling beyond the checks themselves, counters, stage timing,
telemetry. Its plant is written plainly too (the substep inline on local floats, the Delassus
inverse as tuples, the encoders read inline); it takes its set-up (geometry, the pymunk world,
the contact solver for the rare saturated solve) from a `Plant`, so the physics is the bench's,
step for step. So it holds no cost the bench could avoid: what `holocart run` spends beyond it
is the price of its architecture (nodes, components, wire profiles, scheduler, telemetry), and
`holocart perf` reports both and their ratio (the goal: at most 1.3). The floor follows the
config's rates (controller, drivers, plant step, feedback, heartbeats, odometry, state, command
rate); its frames are the bench's, id for id (tests/test_perf.py checks the counts).
"""

from __future__ import annotations

import math
import time
from collections import deque
from operator import mul

import can

from holocart.bus.codec import protocol
from holocart.bus.lockstep import ManualClock
from holocart.firmware.config import RobotConfig
from holocart.firmware.model.dynamics import Dynamics, inertial_accel
from holocart.firmware.model.kinematics import integrate_pose, limit_acceleration
from holocart.firmware.runtime.realtime import policy
from holocart.sim.bench.bench import LOCKSTEP_GC
from holocart.sim.bench.scenario import Scenario, demo
from holocart.sim.plant.plant import Plant

__all__ = ["run_floor"]

_RAMP_DEADBAND = 0.1   # rad/s: the controller's rolling-resistance feed-forward fade (ROLLING_DEADBAND_RAD_S)


def _filters(ids) -> list:
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(set(ids))]


def run_floor(cfg: RobotConfig, seconds: float, scenario: Scenario | None = None) -> dict:
    """Run the floor for `seconds` of simulated time on the scenario's twist phases (default: the
    demo); returns {'sim_s', 'wall_s', 'cpu_s' (this thread's, over the loop), 'real_time_factor',
    'frames', 'per_id', 'pose'}."""
    plant = Plant(cfg)
    clock = ManualClock()
    chan = f"floor-{id(plant)}"
    buses: list[can.BusABC] = []

    def bus(ids=None) -> can.BusABC:
        b = can.Bus(interface="lockstep", channel=chan, clock=clock, bitrate=cfg.bus.bitrate,
                    can_filters=None if ids is None else _filters(ids))
        buses.append(b)
        return b

    try:
        with policy(LOCKSTEP_GC):   # the bench's lockstep host policy: the collector off for the run
            return _loop(cfg, seconds, scenario or demo(), plant, clock, bus)
    finally:
        for b in buses:
            b.shutdown()


def _loop(cfg, seconds, scenario, plant, clock, bus) -> dict:  # noqa: C901 - one plain loop, on purpose
    proto = protocol()
    kin = cfg.kinematics()
    n = kin.n
    cc, dc = cfg.controller, cfg.drivers
    if cfg.bus.protocol.setpoints != "packed":
        raise ValueError("the floor sends packed setpoints")

    # --- frames ----------------------------------------------------------------------------------
    groups = [c for c in proto.kind("WheelSetpoints") if any(int(s.rsplit("_", 1)[1]) < n for s in c.signal_names)]
    fill = {c.frame_id: [(j, int(s.rsplit("_", 1)[1]), s.startswith("torque")) for j, s in enumerate(c.signal_names)
                         if int(s.rsplit("_", 1)[1]) < n] for c in groups}
    group_of = [next(c for c in groups if f"speed_{i}" in c.signal_names) for i in range(n)]
    fb = [proto.node("DriverFeedback", w.node_id) for w in cfg.wheels]
    hb = [proto.node("DriverHeartbeat", w.node_id) for w in cfg.wheels]
    fb_slot = {c.frame_id: i for i, c in enumerate(fb)}
    hb_slot = {c.frame_id: i for i, c in enumerate(hb)}
    tw_c, cmd_c, st_c = proto["TwistCommand"], proto["ControllerCommand"], proto["ControllerState"]
    pose_c, otw_c, dcmd_c, estop_c = proto["OdomPose"], proto["OdomTwist"], proto["DriverCommand"], proto["EStop"]
    enable_code = proto.value("ControllerCommand", "command", "ENABLE")
    drv_enable = proto.value("DriverCommand", "command", "ENABLE")
    all_nodes = proto.names("DriverCommand", "node")["ALL"]
    field_code = proto.value("TwistCommand", "frame", "FIELD")
    # one bus object per node, with the acceptance filters the bench programs, and the wire monitor
    ctl_bus = bus([*fb_slot, *hb_slot, tw_c.frame_id, cmd_c.frame_id, estop_c.frame_id, st_c.frame_id,
                   pose_c.frame_id, otw_c.frame_id, dcmd_c.frame_id, *(c.frame_id for c in groups)])
    drv_bus = [bus([group_of[i].frame_id, dcmd_c.frame_id, estop_c.frame_id, fb[i].frame_id, hb[i].frame_id])
               for i in range(n)]
    host_bus = bus([st_c.frame_id])
    log: list = []   # frame tuples, as the bench's tap keeps them
    bus().set_monitor(log.append)

    # --- rates: everything on the grid of the fastest loop -------------------------------------
    c_hz, d_hz = cc.loop_rate_hz, dc.loop_rate_hz
    base_hz = max(c_hz, d_hz)

    def every(hz: float) -> int:
        k = base_hz / hz
        if abs(k - round(k)) > 1e-9:
            raise ValueError(f"the floor needs rates that divide {base_hz:g} Hz, got {hz:g} Hz")
        return int(round(k))

    base = 1.0 / base_hz
    div_c, div_d = every(c_hz), every(d_hz)
    period_c, period_d = 1.0 / c_hz, 1.0 / d_hz
    host_period = 1.0 / cfg.bus.protocol.command_rate_hz
    div_host = max(1, int(round(host_period / 4 / base)))   # the bench's host ticks 4x per twist
    fb_period, hb_period = 1.0 / dc.feedback_rate_hz, 1.0 / dc.heartbeat_rate_hz
    odo_period, st_period = 1.0 / cc.odometry_rate_hz, 1.0 / cc.state_rate_hz

    # --- the plant, written out: its geometry and pymunk world come from `plant` -----------------
    h, get_v, get_w, get_a, set_v, set_w, _get_p = plant._io
    space_step = plant.space.step
    p_dt = plant.dt
    p_steps = plant.substeps
    p_step_s = plant.step_s
    geo = plant._geo
    resp = plant._resp
    wresp = plant._wresp
    inv_j = plant._inv_j
    kinv = plant.solver.inverse_rows
    solver = plant.solver
    iters = plant.friction_iterations
    loads = plant._loads
    mu = plant._mu
    stops = [(loads[i] * plant.eta + plant.bearing) * p_dt * inv_j[i] for i in range(n)]
    om, th = plant._omega, plant._theta
    motors = [(m.i_limit, m.k_emf, m.v_supply, m.r_ohm, m.k_torque) for m in plant.motors]
    i_cmd_m = [0.0] * n                       # the power stages' commanded current (motor frame)
    i_out = [0.0] * n                         # the delivered current (the current sensor)
    enc_k = [e._k for e in plant.encoders]
    enc_mask = [e.mask for e in plant.encoders]
    p_done = 0                                # plant steps taken

    # --- drivers ---------------------------------------------------------------------------------
    mcfg = [cfg.wheel_motor(i) for i in range(n)]
    sign = [-1 if w.inverted else 1 for w in cfg.wheels]
    cpr = [int(m.counts_per_wheel_rev) for m in mcfg]
    rpc = [2.0 * math.pi / c for c in cpr]
    a_per_nm = [1.0 / (m.torque_constant_nm_per_a * m.gear_ratio * m.gear_efficiency) for m in mcfg]
    tmax = [m.current_limit_a / a for m, a in zip(mcfg, a_per_nm)]
    oc_thresh = [0.98 * m.current_limit_a for m in mcfg]
    hard_a = [0.5 * m.current_limit_a for m in mcfg]
    max_speed = dc.max_speed_rad_s if dc.max_speed_rad_s is not None else cc.max_wheel_speed_rad_s
    sp_idx = [(group_of[i].signal_names.index(f"speed_{i}"), group_of[i].signal_names.index(f"torque_{i}"))
              for i in range(n)]
    sp_limit = [max_speed + 0.5 * group_of[i].signal(f"speed_{i}").scale for i in range(n)]
    kp, ki = dc.velocity_kp_nm_s_per_rad, dc.velocity_ki_nm_per_rad
    alpha = 1.0 - math.exp(-2.0 * math.pi * dc.speed_filter_hz * period_d)
    window = max(1, round(dc.speed_window_s * d_hz))
    wd_timeout = dc.watchdog_timeout_s
    oc_time, enc_time = dc.overcurrent_time_s, dc.encoder_loss_time_s
    d_enabled = [False] * n
    raw = [plant.encoders[i].read(th[i]) for i in range(n)]
    count = [0] * n
    speed = [0.0] * n
    err = [0.0] * n
    eps = [0.0] * n
    hist = [deque([(0, 0.0, 0.0)], maxlen=window + 1) for _ in range(n)]
    closed = [False] * n
    ref0 = [0.0] * n
    ref1 = [0.0] * n
    seg = [(0.0, math.nan, 0.0, 1.0)] * n
    integ = [0.0] * n
    cmd_speed = [0.0] * n
    cmd_torque = [0.0] * n
    cmd_time = [-math.inf] * n
    sp_seen = [-math.inf] * n
    sp_dt = [math.inf] * n
    fed = [-math.inf] * n
    i_cmd = [0.0] * n
    oc_since = [-1.0] * n
    enc_since = [-1.0] * n
    fb_next = [0.0] * n
    hb_next = [0.0] * n
    hb_counter = [0] * n
    last_tick = [None] * n

    # --- controller ------------------------------------------------------------------------------
    max_lin, max_ang, max_ws = cc.max_linear_speed_m_s, cc.max_angular_speed_rad_s, cc.max_wheel_speed_rad_s
    dyn = Dynamics(kin, cfg.chassis.mass_kg, cfg.yaw_inertia_kgm2, cfg.plant.rolling_resistance_m,
                   [m.inertia_at_wheel_kgm2 for m in mcfg], rolling_deadband_rad_s=_RAMP_DEADBAND)
    acc_lin, acc_ang = cc.max_linear_accel_m_s2, cc.max_angular_accel_rad_s2
    tw_timeout, fb_timeout = cc.command_timeout_s, cc.feedback_timeout_s
    active = False
    t_active = 0.0
    fb_pos = [0] * n
    fb_raw: list[int | None] = [None] * n
    fb_speed = [0.0] * n
    fb_state = [0] * n
    fb_err = [0] * n
    fb_time: list[float | None] = [None] * n
    fb_count = [0] * n
    speed_new = True
    used = [0] * n
    odo_ref: list[int | None] = [None] * n
    dphi = [0.0] * n
    top = max([max_ws] + [m.free_speed_rad_s for m in mcfg])
    jump_rad_s, jump_rad = 2.0 * top, 2.0 * top * max(5.0 / c_hz, cc.feedback_timeout_s)
    odo_time: float | None = None
    x = y = psi = 0.0
    ovx = ovy = owz = slip = 0.0
    tw = (0.0, 0.0, 0.0)
    tw_field = False
    tw_time: float | None = None
    tw_seq = 0
    cv = (0.0, 0.0, 0.0)
    sp = [0.0] * n
    tq = [0.0] * n
    sp_vals = {c.frame_id: [0.0] * len(c.signal_names) for c in groups}
    drivers_ok = 0
    saturated = False
    odo_next = st_next = 0.0
    st_counter = 0
    last_c: float | None = None
    send_enable = False

    # --- host ------------------------------------------------------------------------------------
    phases = scenario.phase_times()
    ph = 0
    next_twist = 0.0
    seq = 0
    host_started = False

    ticks = int(round(seconds * base_hz))
    t0 = time.perf_counter()
    cpu0 = time.thread_time()
    for k in range(ticks + 1):
        now = k * base
        clock.t = now
        # ---- plant: fixed steps up to now
        while p_done * p_step_s < now - 1e-12:
            for _ in range(p_steps):
                v = get_v(h)
                vxw, vyw = v.x, v.y
                w = get_w(h)
                ang = get_a(h)
                cs, sn = math.cos(ang), math.sin(ang)
                vx, vy = cs * vxw + sn * vyw, cs * vyw - sn * vxw
                s = [0.0] * n
                for i in range(n):
                    lim, kemf, vs, r, kt = motors[i]
                    o = om[i]
                    cur = i_cmd_m[i]
                    if cur > lim:
                        cur = lim
                    elif cur < -lim:
                        cur = -lim
                    emf = kemf * o
                    hi = (vs - emf) / r
                    if cur > hi:
                        cur = hi
                    else:
                        lo = (-vs - emf) / r
                        if cur < lo:
                            cur = lo
                    i_out[i] = cur
                    o += kt * cur * p_dt * inv_j[i]
                    stop = stops[i]
                    o = o - stop if o > stop else o + stop if o < -stop else 0.0
                    om[i] = o
                    g = geo[i]
                    s[i] = g[2] * vx + g[3] * vy + g[4] * w - g[5] * o
                lam = [-sum(map(mul, row, s)) for row in kinv]
                for i in range(n):
                    b = mu[i] * loads[i] * p_dt
                    if lam[i] > b or lam[i] < -b:   # a wheel slips: the exact box solve
                        lam = solver.solve(s, [mu[j] * loads[j] * p_dt for j in range(n)], iters)
                        break
                for i in range(n):
                    p = lam[i]
                    rx, ry, rw = resp[i]
                    vx += rx * p
                    vy += ry * p
                    w += rw * p
                    om[i] += wresp[i] * p
                    th[i] += om[i] * p_dt
                set_v(h, (cs * vx - sn * vy, sn * vx + cs * vy))
                set_w(h, w)
                space_step(p_dt)
            p_done += 1

        # ---- drivers
        if k % div_d == 0:
            for i in range(n):
                rx_bus = drv_bus[i]
                for _ts, aid, data, *_ in rx_bus.recv_frames(256):
                    if aid == group_of[i].frame_id and len(data) == 8:
                        vals = group_of[i].decode_seq(data)
                        spv, tqv = vals[sp_idx[i][0]], vals[sp_idx[i][1]]
                        fed[i] = now
                        if -sp_limit[i] <= spv <= sp_limit[i] and math.isfinite(tqv):
                            cmd_speed[i], cmd_torque[i], cmd_time[i] = spv, tqv, now
                    elif aid == dcmd_c.frame_id and len(data) == dcmd_c.length:
                        node, command = dcmd_c.decode_seq(data)
                        if node in (all_nodes, cfg.wheels[i].node_id) and command == drv_enable:
                            fed[i] = now
                            if not d_enabled[i]:
                                d_enabled[i] = True
                                integ[i] = 0.0
                                if now - cmd_time[i] > wd_timeout:
                                    cmd_speed[i] = cmd_torque[i] = 0.0
                last = last_tick[i]
                dt = now - last if last is not None else 0.0
                last_tick[i] = now
                r = (math.floor(enc_k[i] * th[i]) & enc_mask[i])
                d = (r - raw[i]) & 0xFFFF
                if d >= 0x8000:
                    d -= 0x10000
                raw[i] = r
                if sign[i] < 0:
                    d = -d
                count[i] += d
                if dt > 0.0:
                    e = eps[i] + (ref0[i] + ref1[i]) * 0.5 * dt - d * rpc[i] if closed[i] else 0.0
                    eps[i] = e
                    hq = hist[i]
                    hq.append((count[i], now, e))
                    c0, tt0, e0 = hq[0]
                    span = now - tt0
                    speed[i] += alpha * ((count[i] - c0) * rpc[i] / span - speed[i])
                    err[i] += alpha * ((e - e0) / span - err[i])
                i_meas = i_out[i] * sign[i]
                if dt > 0.0:    # fault monitors: over-current and encoder loss
                    if abs(i_meas) >= oc_thresh[i]:
                        if oc_since[i] < 0.0:
                            oc_since[i] = now
                        elif now - oc_since[i] >= oc_time - 1e-9:
                            raise RuntimeError("the floor runs fault-free: over-current")
                    else:
                        oc_since[i] = -1.0
                    ic = abs(i_cmd[i])
                    if d == 0 and ic >= hard_a[i] and abs(i_meas) < 0.75 * ic:
                        if enc_since[i] < 0.0:
                            enc_since[i] = now
                        elif now - enc_since[i] >= enc_time - 1e-9:
                            raise RuntimeError("the floor runs fault-free: encoder loss")
                    else:
                        enc_since[i] = -1.0
                if d_enabled[i] and now - fed[i] > wd_timeout:
                    raise RuntimeError("the floor runs fault-free: watchdog")
                ct = cmd_time[i]
                if ct != sp_seen[i]:
                    sp_dt[i], sp_seen[i] = ct - sp_seen[i], ct
                cur = 0.0
                if d_enabled[i]:
                    target = cmd_speed[i]
                    e = err[i]
                    ig = integ[i]
                    lim = tmax[i]
                    torque = cmd_torque[i] + kp * e + ig
                    hold = False
                    if torque > lim:
                        torque, hold = lim, e > 0.0
                    elif torque < -lim:
                        torque, hold = -lim, e < 0.0
                    if not hold:
                        ig += ki * e * (dt if dt < 4 * period_d else 4 * period_d)
                        integ[i] = lim if ig > lim else -lim if ig < -lim else ig
                    cur = torque * a_per_nm[i]
                    # the matched reference: where the feed-forward takes the wheel by the next tick
                    stretch = sp_dt[i] if period_d < sp_dt[i] <= wd_timeout else period_d
                    a0, b1, ts, sl = seg[i]
                    if target != b1:
                        a0, b1, ts, sl = ref1[i], target, now, stretch
                        seg[i] = (a0, b1, ts, sl)
                    f = (now + period_d - ts) / sl
                    ref0[i] = ref1[i]
                    ref1[i] = b1 if f >= 1.0 else a0 + (b1 - a0) * f
                    closed[i] = True
                else:
                    ref1[i] = speed[i]
                    seg[i] = (0.0, math.nan, 0.0, 1.0)
                    err[i] = 0.0
                    closed[i] = False
                i_cmd[i] = cur
                i_cmd_m[i] = cur * sign[i]
                due = now + 1e-12
                if due >= fb_next[i]:
                    rx_bus = drv_bus[i]
                    rx_bus.send_data(fb[i].frame_id, fb[i].encode_seq_checked(
                        (count[i], speed[i], i_meas, 1 if d_enabled[i] else 0, 0))[0])
                    fb_next[i] += fb_period
                if due >= hb_next[i]:
                    drv_bus[i].send_data(hb[i].frame_id, hb[i].encode_seq_checked(
                        (1 if d_enabled[i] else 0, 0, hb_counter[i], 0, 0))[0])
                    hb_counter[i] = (hb_counter[i] + 1) % 256
                    hb_next[i] += hb_period

        # ---- controller
        if k % div_c == 0:
            for _ts, aid, data, *_ in ctl_bus.recv_frames(256):
                slot = fb_slot.get(aid)
                if slot is not None and len(data) == 8:
                    pos, spd, _cur, st, er = fb[slot].decode_seq(data)
                    last_raw = fb_raw[slot]
                    fb_pos[slot] = pos if last_raw is None else fb_pos[slot] + (pos - last_raw + 0x800000) % 0x1000000 - 0x800000
                    fb_raw[slot] = pos
                    fb_speed[slot] = spd
                    speed_new = True
                    fb_state[slot], fb_err[slot], fb_time[slot] = st, er, now
                    fb_count[slot] += 1
                elif aid in hb_slot:
                    hb[hb_slot[aid]].decode_seq(data)
                elif aid == tw_c.frame_id and len(data) == tw_c.length:
                    vx, vy, wz, fr, tw_seq = tw_c.decode_seq(data)
                    tw, tw_field, tw_time = (vx, vy, wz), fr == field_code, now
                elif aid == cmd_c.frame_id and len(data) == cmd_c.length:
                    if cmd_c.decode_seq(data)[0] == enable_code and not active:
                        active, t_active, send_enable = True, now, True
                        cv = (0.0, 0.0, 0.0)
            dt = period_c if last_c is None else now - last_c
            last_c = now
            # supervision
            drivers_ok = 0
            for i in range(n):
                t = fb_time[i]
                if t is not None and now - t <= fb_timeout and fb_err[i] == 0 and fb_state[i] != 2:
                    drivers_ok |= 1 << i
                if active and now - (t if t is not None and t >= t_active else t_active) > fb_timeout:
                    raise RuntimeError("the floor runs fault-free: feedback timeout")
            # odometry
            if all(fb_count[i] != used[i] for i in range(n)):
                first = False
                jump = jump_rad_s * (now - odo_time if odo_time is not None else 0.0) + jump_rad
                odo_time = now
                for i in range(n):
                    used[i] = fb_count[i]
                    p = fb_pos[i]
                    r0 = odo_ref[i]
                    odo_ref[i] = p
                    if r0 is None:
                        first = True
                        dphi[i] = 0.0
                    else:
                        dphi[i] = a = (p - r0) * rpc[i]
                        if a > jump or a < -jump:
                            raise RuntimeError("the floor runs fault-free: a wheel position jump")
                if not first:
                    dx, dy, dpsi = kin.fk(dphi)
                    if dx != 0.0 or dy != 0.0 or dpsi != 0.0:
                        x, y, psi = integrate_pose(x, y, psi, dx, dy, dpsi, 1.0)
            if speed_new:
                speed_new = False
                ovx, ovy, owz = kin.fk(fb_speed)
                slip = kin.slip_residual(fb_speed)
            # limits, IK, feed-forward
            prev = cv
            if active and tw_time is not None and tw_time >= t_active and now - tw_time <= tw_timeout:
                vx, vy, wz = tw
                if tw_field:
                    c, s_ = math.cos(psi), math.sin(psi)
                    vx, vy = c * vx + s_ * vy, -s_ * vx + c * vy
                scale = 1.0
                lin = math.hypot(vx, vy)
                if lin > max_lin:
                    scale = max_lin / lin
                if abs(wz) * scale > max_ang:
                    scale = max_ang / abs(wz)
                if scale < 1.0:
                    vx, vy, wz = vx * scale, vy * scale, wz * scale
                vx, vy, wz, ws = kin.saturate(vx, vy, wz, max_ws)
                saturated = scale < 1.0 or ws < 1.0
                cv = limit_acceleration(cv, (vx, vy, wz), dt, acc_lin, acc_ang)
            elif active:
                cv = limit_acceleration(cv, (0.0, 0.0, 0.0), dt, cc.stop_linear_decel_m_s2,
                                        cc.stop_angular_decel_rad_s2)
            vx, vy, wz = cv
            kin.ik(vx, vy, wz, out=sp)
            if active and cc.feedforward and not (cv == (0.0, 0.0, 0.0) and prev == cv):
                dv = ((vx - prev[0]) / dt, (vy - prev[1]) / dt, (wz - prev[2]) / dt)
                ax, ay, al = inertial_accel(vx, vy, wz, *dv)
                dyn.feedforward(ax, ay, al, sp, kin_accel=dv, out=tq)
            else:
                for i in range(n):
                    tq[i] = 0.0
            for grp in groups:
                row = sp_vals[grp.frame_id]
                for j, slot, is_tq in fill[grp.frame_id]:
                    row[j] = tq[slot] if is_tq else sp[slot]
                ctl_bus.send_data(grp.frame_id, grp.encode_seq_checked(row)[0])
            if send_enable:
                send_enable = False
                ctl_bus.send_data(dcmd_c.frame_id, dcmd_c.encode_seq_checked((all_nodes, drv_enable))[0])
            due = now + 1e-12
            if due >= st_next:
                ctl_bus.send_data(st_c.frame_id, st_c.encode_seq_checked((1 if active else 0, 1 if saturated else 0, 0, 0, drivers_ok,
                                                       tw_seq, 0, 0, 0))[0])
                st_next += st_period
                st_counter += 1
            if due >= odo_next:
                ctl_bus.send_data(pose_c.frame_id, pose_c.encode_seq_checked((x, y, psi))[0])
                ctl_bus.send_data(otw_c.frame_id, otw_c.encode_seq_checked((ovx, ovy, owz, slip))[0])
                odo_next += odo_period

        # ---- host: ENABLE, then the twist stream
        if k % div_host == 0:
            host_bus.recv_frames(1024)
            if not host_started:
                host_started = True
                host_bus.send_data(cmd_c.frame_id, cmd_c.encode_seq_checked((enable_code,))[0])
            if now + 1e-12 >= next_twist:
                next_twist += host_period
                while ph < len(phases) - 1 and now >= phases[ph][2] - 1e-12:
                    ph += 1
                phase, _, end = phases[ph]
                if now < end - 1e-12 and phase.stream:
                    seq = (seq + 1) & 0xFF
                    fr = field_code if phase.frame == "field" else 1 - field_code
                    host_bus.send_data(tw_c.frame_id, tw_c.encode_seq_checked((*phase.twist, fr, seq))[0])
    wall = time.perf_counter() - t0
    cpu = time.thread_time() - cpu0
    per_id: dict[int, int] = {}
    for frame in log:
        per_id[frame[1]] = per_id.get(frame[1], 0) + 1
    pos = plant.body.position
    return {"sim_s": ticks * base, "wall_s": wall, "cpu_s": cpu, "real_time_factor": ticks * base / wall if wall > 0 else math.inf,
            "frames": len(log), "per_id": per_id, "pose": (pos.x, pos.y, plant.body.angle)}
