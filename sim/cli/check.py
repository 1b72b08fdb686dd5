"""holocart check CONFIG: what a robot engineer wants to see before powering up.

Wheels table, the Jacobian J with its rank and condition number, top speeds along x, y and yaw
at the wheel-speed limit, the worst and best translation directions, the static bus budget of the
drivers' protocol and the CAN id map (host frames, the drivers' ids, reserved ranges).
Exit 0 when the config is valid, 2 with a one-line error otherwise.
"""

from __future__ import annotations

import dataclasses
import json
import math

from holocart.firmware.config import RobotConfig, load_robot

#: ODrive 0.5 firmware's default CAN bitrate (Firmware/communication/can/odrive_can.hpp)
ODRIVE_05_BITRATE = 250_000


def add_arguments(p) -> None:
    p.add_argument("config", help="robot YAML file, e.g. configs/mecanum4.yaml")
    p.add_argument("--json", action="store_true", help="print the same report as JSON")
    p.add_argument("--set", action="append", default=[], metavar="PATH=VALUE",
                   help="override a config field, e.g. --set controller.loop_rate_hz=500 (repeatable)")


def report(cfg: RobotConfig) -> dict:
    """Everything `check` prints, as plain data."""
    from holocart.bus.budget import static_budget
    from holocart.bus.idmap import id_map

    kin = cfg.kinematics()
    limit = cfg.controller.max_wheel_speed_rad_s
    top = kin.top_speeds(limit)
    dirs = kin.worst_direction(limit)
    budget = static_budget(cfg)
    wheels = []
    for i, w in enumerate(cfg.wheels):
        m = cfg.wheel_motor(i)
        wheels.append({
            "slot": i, "name": w.name, "node_id": w.node_id, "channel": w.channel, "x_m": w.position_m[0],
            "y_m": w.position_m[1], "rolling_direction_deg": w.rolling_direction_deg,
            "roller_angle_deg": w.roller_angle_deg, "radius_m": w.radius_m, "inverted": w.inverted,
            "counts_per_rev": m.counts_per_wheel_rev, "free_speed_rad_s": m.free_speed_rad_s,
            "peak_torque_nm": m.peak_torque_nm,
        })
    warnings = []
    slowest_motor = min(cfg.wheel_motor(i).free_speed_rad_s for i in range(len(cfg.wheels)))
    if limit > slowest_motor:
        warnings.append(f"controller.max_wheel_speed_rad_s {limit:g} exceeds the slowest motor's free "
                        f"speed {slowest_motor:.1f} rad/s: setpoints near the limit cannot be reached")
    if budget.warning:
        warnings.append(budget.warning)
    fits = None
    if cfg.drivers.protocol == "odrive":
        from holocart.bus.budget import WARN_PCT, fitting_rate_hz

        slow = cfg.model_copy(update={"bus": cfg.bus.model_copy(update={"bitrate": ODRIVE_05_BITRATE})})
        fits = {"pct": WARN_PCT, "bitrate": budget.bitrate,
                "loop_rate_hz": fitting_rate_hz(budget, "controller.loop_rate_hz", WARN_PCT),
                "odrive_05_bitrate": ODRIVE_05_BITRATE,
                "odrive_05_loop_rate_hz": fitting_rate_hz(static_budget(slow), "controller.loop_rate_hz", WARN_PCT)}
    high = [w.node_id for w in cfg.wheels if w.node_id > 7]
    if cfg.drivers.protocol == "odrive" and high:
        warnings.append(f"ODrive node ids {', '.join(map(str, high))} > 7: ODrive's DBC (and PyPI odrive-can's "
                        "ODriveCAN) enumerate axes 0..7 only; decode other ids with cantools' frame_id_mask=0x1F")
    dji = None
    if cfg.drivers.protocol == "dji":
        from holocart.firmware.config import dji_top_rotor_rev_s

        rotor = max(dji_top_rotor_rev_s(cfg, i) for i in range(len(cfg.wheels)))
        dji = {"top_rotor_rev_s": rotor, "feedback_hz": cfg.drivers.dji.feedback_hz,
               "turns_between_frames": rotor / cfg.drivers.dji.feedback_hz, "min_feedback_hz": 2.0 * rotor}
    return {
        "config": cfg.name,
        "description": cfg.description,
        "mass_kg": cfg.chassis.mass_kg,
        "yaw_inertia_kgm2": cfg.yaw_inertia_kgm2,
        "wheels": wheels,
        "jacobian": kin.jacobian.tolist(),
        "rank": kin.rank,
        "condition": kin.condition,
        "max_wheel_speed_rad_s": limit,
        "top_speed": {"vx_m_s": top["vx"], "vy_m_s": top["vy"], "wz_rad_s": top["wz"]},
        "worst_direction": {"angle_deg": math.degrees(dirs.worst_angle), "speed_m_s": dirs.worst_speed},
        "best_direction": {"angle_deg": math.degrees(dirs.best_angle), "speed_m_s": dirs.best_speed},
        "bus_budget": dataclasses.asdict(budget),
        "odrive_rate_fit": fits,
        "id_map": dataclasses.asdict(id_map(cfg)),
        "warnings": warnings,
        "dji_unwrap": dji,
    }


def format_report(r: dict, budget_text: str) -> str:
    lines = [f"robot {r['config']}: {r['description']}".rstrip(": "),
             f"mass {r['mass_kg']:g} kg, yaw inertia {r['yaw_inertia_kgm2']:.4g} kg·m²", ""]
    hdr = (f"{'slot':>4} {'name':<12} {'node':>4} {'x m':>7} {'y m':>7} {'roll°':>6} {'roller°':>7} "
           f"{'r m':>6} {'inv':>3} {'counts/rev':>10} {'free rad/s':>10} {'peak N·m':>8}")
    lines.append(hdr)
    for w in r["wheels"]:
        node = f"{w['node_id']}.{w['channel']}" if w.get("channel", 1) != 1 or any(
            x.get("channel", 1) != 1 for x in r["wheels"]) else str(w["node_id"])   # node.channel (dual-axis)
        lines.append(f"{w['slot']:>4} {w['name']:<12} {node:>4} {w['x_m']:>7.3f} {w['y_m']:>7.3f} "
                     f"{w['rolling_direction_deg']:>6.1f} {w['roller_angle_deg']:>7.1f} {w['radius_m']:>6.3f} "
                     f"{'yes' if w['inverted'] else 'no':>3} {w['counts_per_rev']:>10} "
                     f"{w['free_speed_rad_s']:>10.1f} {w['peak_torque_nm']:>8.2f}")
    lines += ["", "J (rad/s per [m/s, m/s, rad/s]), wheel speeds = J · (vx, vy, wz):"]
    for w, row in zip(r["wheels"], r["jacobian"]):
        lines.append(f"  {w['name']:<12} [" + "  ".join(f"{v:>9.4f}" for v in row) + " ]")
    lines.append(f"rank {r['rank']}, condition number {r['condition']:.3f}")
    t = r["top_speed"]
    lines += ["", f"top speeds at {r['max_wheel_speed_rad_s']:g} rad/s per wheel: "
                  f"vx {t['vx_m_s']:.3f} m/s, vy {t['vy_m_s']:.3f} m/s, wz {t['wz_rad_s']:.3f} rad/s",
              f"worst direction {r['worst_direction']['angle_deg']:+.1f}° at "
              f"{r['worst_direction']['speed_m_s']:.3f} m/s; best {r['best_direction']['angle_deg']:+.1f}° at "
              f"{r['best_direction']['speed_m_s']:.3f} m/s", "", budget_text.rstrip("\n")]
    f = r.get("odrive_rate_fit")
    if f:
        lines.append(f"controller.loop_rate_hz up to {int(f['loop_rate_hz'])} Hz keeps the worst case within "
                     f"{f['pct']:.0f} % at {f['bitrate']} bit/s; at ODrive 0.5's default {f['odrive_05_bitrate']} "
                     f"bit/s, up to {int(f['odrive_05_loop_rate_hz'])} Hz")
    u = r.get("dji_unwrap")
    if u:
        lines.append(f"DJI rotor angle: {u['turns_between_frames']:.3f} rotor turns between feedback frames at the top "
                     f"speed ({u['top_rotor_rev_s']:.1f} rev/s, {u['feedback_hz']:g} Hz); unwrapping needs < 0.5, "
                     f"i.e. feedback above {u['min_feedback_hz']:.0f} Hz")
    for w in r["warnings"]:
        if f"warning: {w}" not in budget_text:  # the budget table prints its own
            lines.append(f"warning: {w}")
    return "\n".join(lines)


def run(args) -> int:
    from holocart.bus.budget import format_budget, static_budget
    from holocart.bus.idmap import format_id_map, id_map

    cfg = load_robot(args.config, args.set)
    r = report(cfg)
    if args.json:
        print(json.dumps(r, indent=2, default=float))
    else:
        print(format_report(r, format_budget(static_budget(cfg))))
        print()
        print(format_id_map(id_map(cfg)))
    return 0
