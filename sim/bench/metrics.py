"""Per-phase figures and scenario expectations, computed from a run's telemetry arrays.

Telemetry is a dict of equal-length numpy columns sampled every controller tick by default (see
sim/bench.py `TELEMETRY_COLUMNS`). Definitions, stated once:
- twist error: mean norm of (commanded twist - true twist) over the phase after `settle_s`, in the
  command's frame (body twist for body phases; world velocity and yaw rate for field phases);
- pose error: distance at the phase end between the true pose and the pose the controller's own
  limited twist command would have reached from the true pose at the phase start (tracking);
- odometry error: distance at the phase end between odometry and the true pose, both relative to
  the start pose.
"""

from __future__ import annotations

import math

import numpy as np

from holocart.sim.bench.scenario import Expectation, Scenario


def _rot(vx, vy, psi):
    c, s = np.cos(psi), np.sin(psi)
    return c * vx - s * vy, s * vx + c * vy


def truth_in_odom_frame(tel: dict, start_pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """True pose expressed in the odometry frame (the start pose is the odometry origin)."""
    x0, y0, p0 = start_pose
    dx, dy = tel["true_x"] - x0, tel["true_y"] - y0
    c, s = math.cos(-p0), math.sin(-p0)
    return c * dx - s * dy, s * dx + c * dy, np.angle(np.exp(1j * (tel["true_heading"] - p0)))


def odometry_error(tel: dict, start_pose) -> np.ndarray:
    tx, ty, _ = truth_in_odom_frame(tel, start_pose)
    return np.hypot(tel["odom_x"] - tx, tel["odom_y"] - ty)


def _integrate(x, y, psi, vx, vy, wz, dt):
    """Pose after dt of a constant body twist (exact arc)."""
    a = wz * dt
    if abs(a) < 1e-9:
        dxb, dyb = vx * dt, vy * dt
    else:
        s, c = math.sin(a) / wz, (1 - math.cos(a)) / wz
        dxb, dyb = s * vx - c * vy, c * vx + s * vy
    cp, sp = math.cos(psi), math.sin(psi)
    return x + cp * dxb - sp * dyb, y + sp * dxb + cp * dyb, psi + a


def phase_table(tel: dict, scenario: Scenario, start_pose, settle_s: float = 0.5) -> list[dict]:
    """The per-phase rows of the run report."""
    t = tel["t"]
    odo_err = odometry_error(tel, start_pose)
    rows = []
    for phase, start, end in scenario.phase_times():
        sel = (t >= start) & (t < end)
        idx = np.nonzero(sel)[0]
        if idx.size == 0:
            continue
        cmd = np.array(phase.twist, dtype=float)
        if phase.frame == "field":
            vxw, vyw = _rot(tel["true_vx"], tel["true_vy"], tel["true_heading"])
            achieved = np.stack([vxw, vyw, tel["true_wz"]], axis=1)
        else:
            achieved = np.stack([tel["true_vx"], tel["true_vy"], tel["true_wz"]], axis=1)
        settled = idx[t[idx] >= start + min(settle_s, 0.5 * phase.for_s)]
        complete = settled.size > 0   # False: the run ended before the phase settled (--duration)
        if not complete:
            settled = idx[-1:]
        if not phase.stream:
            cmd = np.zeros(3)
        err = np.linalg.norm(achieved[settled] - cmd, axis=1)
        # tracking: integrate the controller's limited command from the true start pose
        i0, i1 = idx[0], idx[-1]
        x, y, psi = tel["true_x"][i0], tel["true_y"][i0], tel["true_heading"][i0]
        for k in range(i0, i1):
            dt = t[k + 1] - t[k]
            x, y, psi = _integrate(x, y, psi, tel["cmd_vx"][k], tel["cmd_vy"][k], tel["cmd_wz"][k], dt)
        pose_err = math.hypot(tel["true_x"][i1] - x, tel["true_y"][i1] - y)
        rows.append({
            "phase": phase.name,
            "start_s": round(start, 6),
            "end_s": round(end, 6),
            "frame": phase.frame,
            "commanded": [float(v) for v in cmd],
            "achieved": [float(v) for v in achieved[settled].mean(axis=0)],
            "twist_error": float(err.mean()),
            "twist_error_max": float(err.max()),
            "pose_error_m": float(pose_err),
            "odometry_error_m": float(odo_err[i1]),
            "saturation_events": int(tel["saturations"][i1] - tel["saturations"][max(i0 - 1, 0)]),
            "settled": bool(complete),
        })
    return rows


def _at_index(t: np.ndarray, at_s: float | None) -> int:
    if at_s is None:
        return len(t) - 1
    return min(int(np.searchsorted(t, at_s - 1e-9)), len(t) - 1)


def check(exp: Expectation, tel: dict, scenario: Scenario, event_times: list[float],
          start_pose, state_names: dict[int, str], event_slots: list[int | None] | None = None) -> dict:
    """Evaluate one expectation: {'name', 'kind', 'passed', 'detail'}; with 'judged': False and
    'passed': None when the end of the run left nothing to judge (a tracking check whose phases
    it cut short before they settled).

    event_slots: the wheel slot each event acts on (None: no wheel), for `wheels: others`."""
    t = tel["t"]
    k = _at_index(t, exp.at_s)
    kind = exp.kind
    name = exp.name or kind
    if kind == "pose":
        assert exp.pose is not None
        x, y, hdeg = exp.pose
        dx = float(tel["true_x"][k] - x)
        dy = float(tel["true_y"][k] - y)
        dpsi = math.degrees(math.atan2(math.sin(tel["true_heading"][k] - math.radians(hdeg)),
                                       math.cos(tel["true_heading"][k] - math.radians(hdeg))))
        dist = math.hypot(dx, dy)
        passed = dist <= exp.tolerance_m and abs(dpsi) <= exp.tolerance_deg
        detail = (f"pose at {t[k]:.3f} s is ({tel['true_x'][k]:.3f}, {tel['true_y'][k]:.3f}, "
                  f"{math.degrees(tel['true_heading'][k]):.1f}°): off by {dist:.3f} m, {dpsi:+.1f}°")
    elif kind == "controller_state":
        got = state_names.get(int(tel["state"][k]), str(int(tel["state"][k])))
        passed = got == exp.controller_state
        detail = f"controller state at {t[k]:.3f} s is {got}"
    elif kind == "wheels_stopped_within_ms":
        assert exp.after is not None and exp.wheels_stopped_within_ms is not None   # (the validator's)
        t0 = event_times[exp.after]
        limit = t0 + exp.wheels_stopped_within_ms / 1000.0
        speeds = np.abs(tel["true_wheel_speeds"])  # (T, N)
        which = "every wheel"
        if exp.wheels == "others":
            slot = event_slots[exp.after] if event_slots else None
            if slot is None:
                raise ValueError("wheels: others needs the slot of the wheel event `after` acts on")
            speeds = np.delete(speeds, slot, axis=1)
            which = f"every wheel but slot {slot}"
        moving = np.any(speeds > exp.stop_tolerance_rad_s, axis=1)
        after = t >= limit
        late = np.nonzero(moving & after)[0]
        # stopped for good: the first sample after the last one (from t0) with a wheel moving
        moving_idx = np.nonzero((t >= t0) & moving)[0]
        first = np.nonzero(t >= t0)[0]
        stop_k = moving_idx[-1] + 1 if moving_idx.size else (first[0] if first.size else t.size)
        stopped_at = float(t[stop_k] - t0) * 1000.0 if stop_k < t.size else float("inf")
        passed = late.size == 0 and after.any()
        one = "a wheel" if exp.wheels == "all" else f"a wheel other than slot {slot}"
        detail = (f"{which} below {exp.stop_tolerance_rad_s} rad/s {stopped_at:.0f} ms after event "
                  f"{exp.after} at {t0:.3f} s" if passed else
                  f"{one} still turns at {t[late[0]]:.3f} s, {1000 * (t[late[0]] - t0):.0f} ms after event "
                  f"{exp.after}" if late.size else "the run ended before the deadline")
    elif kind == "max_twist_error":
        rows = [r for r in phase_table(tel, scenario, start_pose, exp.settle_s)
                if exp.phase is None or r["phase"] == exp.phase]
        cut = [r["phase"] for r in rows if not r["settled"]]   # the run ended before they settled
        rows = [r for r in rows if r["settled"]]
        # the phase named begins after the end of the run: nothing of it to judge
        unborn = [p.name for p, start, _ in scenario.phase_times()
                  if exp.phase == p.name and len(t) and start > t[-1]]
        if rows:
            assert exp.max_twist_error is not None
            bound = exp.max_twist_error
            worst_row = max(rows, key=lambda r: r["twist_error"])
            passed = all(r["twist_error"] <= bound for r in rows)
            detail = f"worst phase {worst_row['phase']}: twist error {worst_row['twist_error']:.3f}"
        elif cut or unborn:   # the run's end, not the robot, left nothing to judge: not judged, not failed
            detail = "no phase ran long enough to settle before the end of the run" + (
                f" (cut short: {', '.join(cut)})" if cut else f" (begins after it: {', '.join(unborn)})")
            return {"name": name, "kind": kind, "passed": None, "judged": False, "detail": detail}
        else:
            passed, detail = False, "no phase ran long enough to settle"
        if cut:
            detail += f" (not judged, cut short by the end of the run: {', '.join(cut)})"
    else:  # max_odometry_error_m
        err = odometry_error(tel, start_pose)
        upto = err[: k + 1]
        worst = float(upto.max())
        assert exp.max_odometry_error_m is not None
        passed = worst <= exp.max_odometry_error_m
        detail = f"odometry error up to {t[k]:.3f} s at most {worst:.3f} m"
    return {"name": name, "kind": kind, "passed": bool(passed), "detail": detail}
