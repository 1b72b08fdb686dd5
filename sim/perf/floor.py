"""The floor of a lockstep run: the same robot's work written as the plainest loop CPython allows.

One function, no nodes, no scheduler, no telemetry: per simulated millisecond the plant steps, each
wheel's velocity loop runs on its encoder, the drivers send their feedback at its rate, the
controller decodes it, integrates odometry, limits and inverts the twist, computes the
feed-forward and sends the setpoints, and a host sends twists, every frame encoded by the same
DBC codecs and carried by the same python-can lockstep bus as a `holocart run`. What holocart's
bench costs beyond this is the price of its architecture; `holocart perf` reports both and their
ratio (the goal: at most 1.3).
"""

from __future__ import annotations

import math
import time

import can

from holocart.bus.codec import protocol
from holocart.bus.lockstep import ManualClock
from holocart.firmware.config import RobotConfig
from holocart.firmware.model.dynamics import Dynamics, inertial_accel
from holocart.firmware.model.kinematics import integrate_pose, limit_acceleration
from holocart.sim.plant.plant import Plant

__all__ = ["run_floor"]


def run_floor(cfg: RobotConfig, seconds: float, twist: tuple[float, float, float] = (0.4, 0.2, 0.3)) -> dict:
    """Run the floor loop for `seconds` of simulated time; {'sim_s', 'wall_s', 'real_time_factor',
    'frames'}. Same rates as the robot's config (controller, drivers, feedback, odometry, state,
    heartbeats, command rate, plant step); holocart's protocol and packed setpoints."""
    proto = protocol()
    kin = cfg.kinematics()
    n = kin.n
    cc, dc = cfg.controller, cfg.drivers
    plant = Plant(cfg)
    ports = plant.ports
    clock = ManualClock()
    chan = f"floor-{id(plant)}"
    ctl_bus = can.Bus(interface="lockstep", channel=chan, clock=clock, bitrate=cfg.bus.bitrate)
    drv_bus = can.Bus(interface="lockstep", channel=chan, clock=clock, bitrate=cfg.bus.bitrate)
    host_bus = can.Bus(interface="lockstep", channel=chan, clock=clock, bitrate=cfg.bus.bitrate)
    try:
        return _loop(cfg, seconds, twist, proto, kin, n, cc, dc, plant, ports, clock, ctl_bus, drv_bus, host_bus)
    finally:
        for b in (ctl_bus, drv_bus, host_bus):
            b.shutdown()


def _loop(cfg, seconds, twist, proto, kin, n, cc, dc, plant, ports, clock, ctl_bus, drv_bus, host_bus) -> dict:
    groups = [c for c in proto.kind("WheelSetpoints") if any(int(s.rsplit("_", 1)[1]) < n for s in c.signal_names)]
    fb = [proto.node("DriverFeedback", w.node_id) for w in cfg.wheels]
    hb = [proto.node("DriverHeartbeat", w.node_id) for w in cfg.wheels]
    fb_slot = {c.frame_id: i for i, c in enumerate(fb)}
    sp_slot = {}      # frame id -> [(value index, slot, is torque)]
    for c in groups:
        sp_slot[c.frame_id] = [(j, int(s.rsplit("_", 1)[1]), s.startswith("torque")) for j, s in enumerate(c.signal_names)]
    tw_c, st_c, pose_c, otw_c = proto["TwistCommand"], proto["ControllerState"], proto["OdomPose"], proto["OdomTwist"]
    dyn = Dynamics(kin, cfg.chassis.mass_kg, cfg.yaw_inertia_kgm2, cfg.plant.rolling_resistance_m,
                   [cfg.wheel_motor(i).inertia_at_wheel_kgm2 for i in range(n)], rolling_deadband_rad_s=0.1)
    motors = [cfg.wheel_motor(i) for i in range(n)]
    sign = [-1 if w.inverted else 1 for w in cfg.wheels]
    rpc = [2.0 * math.pi / m.counts_per_wheel_rev for m in motors]
    a_per_nm = [1.0 / (m.torque_constant_nm_per_a * m.gear_ratio * m.gear_efficiency) for m in motors]
    tmax = [m.current_limit_a / a for m, a in zip(motors, a_per_nm)]
    kp, ki = dc.velocity_kp_nm_s_per_rad, dc.velocity_ki_nm_per_rad
    period = 1.0 / cc.loop_rate_hz
    ratio_fb = round(cc.loop_rate_hz / dc.feedback_rate_hz)
    ratio_odo = round(cc.loop_rate_hz / cc.odometry_rate_hz)
    ratio_st = round(cc.loop_rate_hz / cc.state_rate_hz)
    ratio_hb = round(cc.loop_rate_hz / dc.heartbeat_rate_hz)
    ratio_tw = round(cc.loop_rate_hz / cfg.bus.protocol.command_rate_hz)
    alpha = 1.0 - math.exp(-2.0 * math.pi * dc.speed_filter_hz * period)
    raw = [p.encoder_count() for p in ports]
    count = [0] * n
    speed = [0.0] * n
    integ = [0.0] * n
    sp_speed = [0.0] * n
    sp_torque = [0.0] * n
    sp = [0.0] * n
    tq = [0.0] * n
    fb_pos: list[int | None] = [None] * n
    fb_speed = [0.0] * n
    x = y = psi = 0.0
    cv = (0.0, 0.0, 0.0)
    tw = (0.0, 0.0, 0.0)
    sp_vals = {c.frame_id: [0.0] * len(c.signal_names) for c in groups}
    ticks = int(round(seconds / period))
    frames = 0
    t0 = time.perf_counter()
    for k in range(1, ticks + 1):
        now = k * period
        clock.set(now)
        plant.advance(now)
        # drivers: setpoints in, encoder, speed, PI, current; feedback and heartbeats out
        while (m := drv_bus.recv(0.0)) is not None:
            fill = sp_slot.get(m.arbitration_id)
            if fill is not None:
                vals = proto.by_id(m.arbitration_id).decode_seq(m.data)
                for j, slot, is_tq in fill:
                    if slot < n:
                        if is_tq:
                            sp_torque[slot] = vals[j]
                        else:
                            sp_speed[slot] = vals[j]
        for i in range(n):
            p = ports[i]
            r = p.encoder_count()
            d = (r - raw[i]) & 0xFFFF
            if d >= 0x8000:
                d -= 0x10000
            raw[i] = r
            d *= sign[i]
            count[i] += d
            speed[i] += alpha * (d * rpc[i] / period - speed[i])
            err = sp_speed[i] - speed[i]
            torque = sp_torque[i] + kp * err + integ[i]
            if -tmax[i] < torque < tmax[i]:
                integ[i] += ki * err * period
            else:
                torque = tmax[i] if torque > 0 else -tmax[i]
            p.set_current(torque * a_per_nm[i] * sign[i])
            if k % ratio_fb == 0:
                drv_bus.send(fb[i].message_seq((count[i], speed[i], p.measured_current() * sign[i], 1, 0), now))
                frames += 1
            if k % ratio_hb == 0:
                drv_bus.send(hb[i].message_seq((1, 0, k % 256, 0, 0), now))
                frames += 1
        # host: a twist stream
        if k % ratio_tw == 0:
            host_bus.send(tw_c.message_seq((twist[0], twist[1], twist[2], 0, k % 256), now))
            frames += 1
        while host_bus.recv(0.0) is not None:
            pass
        # controller: feedback and twists in, odometry, limits, IK, feed-forward, setpoints out
        moved = False
        dphi = [0.0] * n
        while (m := ctl_bus.recv(0.0)) is not None:
            aid = m.arbitration_id
            fslot = fb_slot.get(aid)
            if fslot is not None:
                slot = fslot
                pos, spd, _cur, _st, _er = fb[slot].decode_seq(m.data)
                last = fb_pos[slot]
                if last is not None:
                    dphi[slot] = ((pos - last + 0x800000) % 0x1000000 - 0x800000) * rpc[slot]
                    moved = True
                fb_pos[slot] = pos
                fb_speed[slot] = spd
            elif aid == tw_c.frame_id:
                vx, vy, wz, _f, _s = tw_c.decode_seq(m.data)
                tw = (vx, vy, wz)
        if moved:
            dx, dy, dpsi = kin.fk(dphi)
            x, y, psi = integrate_pose(x, y, psi, dx, dy, dpsi, 1.0)
        ovx, ovy, owz = kin.fk(fb_speed)
        vx, vy, wz, _ws = kin.saturate(tw[0], tw[1], tw[2], cc.max_wheel_speed_rad_s)
        prev = cv
        cv = limit_acceleration(cv, (vx, vy, wz), period, cc.max_linear_accel_m_s2, cc.max_angular_accel_rad_s2)
        kin.ik(cv[0], cv[1], cv[2], out=sp)
        dv = ((cv[0] - prev[0]) / period, (cv[1] - prev[1]) / period, (cv[2] - prev[2]) / period)
        ax, ay, al = inertial_accel(cv[0], cv[1], cv[2], *dv)
        dyn.feedforward(ax, ay, al, sp, kin_accel=dv, out=tq)
        for c in groups:
            vals = sp_vals[c.frame_id]
            for j, slot, is_tq in sp_slot[c.frame_id]:
                if slot < n:
                    vals[j] = tq[slot] if is_tq else sp[slot]
            ctl_bus.send(c.message_seq(vals, now))
            frames += 1
        if k % ratio_odo == 0:
            ctl_bus.send(pose_c.message_seq((x, y, psi), now))
            ctl_bus.send(otw_c.message_seq((ovx, ovy, owz, 0.0), now))
            frames += 2
        if k % ratio_st == 0:
            ctl_bus.send(st_c.message_seq((1, 0, 0, 0, 15, k % 256, 0, 0, 0), now))
            frames += 1
    wall = time.perf_counter() - t0
    sim = ticks * period
    return {"sim_s": sim, "wall_s": wall, "real_time_factor": sim / wall if wall > 0 else math.inf,
            "frames": frames}
