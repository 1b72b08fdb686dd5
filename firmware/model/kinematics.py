"""Kinematics of a holonomic cart on omni / Mecanum wheels (notation: shared/design/model.md).

Body frame REP-103 (x forward, y left, z up, CCW positive), SI units. Runs on the
"microcontroller": numpy only at construction and in analysis helpers; the per-tick methods
(`ik`, `ik_field`, `fk`, `slip_residual`, `saturate`, `limit_acceleration`, `integrate_pose`)
use plain float arithmetic on rows precomputed as tuples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np

__all__ = [
    "WheelGeometry",
    "Kinematics",
    "DirectionSpeeds",
    "limit_acceleration",
    "integrate_pose",
    "rotate_to_body",
    "rotate_to_world",
    "wrap_angle",
]

_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class WheelGeometry:
    """One wheel: contact point (x_m, y_m) in the body frame, rolling direction beta_rad,
    roller angle delta_rad (from tau to the roller axis l; 0 = omni, ±pi/4 = Mecanum), radius_m."""

    x_m: float
    y_m: float
    beta_rad: float
    delta_rad: float
    radius_m: float


class DirectionSpeeds(NamedTuple):
    """Worst and best planar translation directions (body frame, rad in (-pi/2, pi/2]; u and -u
    are equivalent) with the top speed (m/s) reachable along each."""

    worst_angle: float
    worst_speed: float
    best_angle: float
    best_speed: float


def wrap_angle(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    a = math.remainder(a, _TWO_PI)
    return math.pi if a <= -math.pi else a


def rotate_to_body(vx_w: float, vy_w: float, heading: float) -> tuple[float, float]:
    """World-frame vector -> body frame: R(-heading) (vx_w, vy_w)."""
    c = math.cos(heading)
    s = math.sin(heading)
    return c * vx_w + s * vy_w, -s * vx_w + c * vy_w


def rotate_to_world(vx_b: float, vy_b: float, heading: float) -> tuple[float, float]:
    """Body-frame vector -> world frame: R(heading) (vx_b, vy_b)."""
    c = math.cos(heading)
    s = math.sin(heading)
    return c * vx_b - s * vy_b, s * vx_b + c * vy_b


def _limits(max_wheel_speed, n: int) -> tuple[float, ...]:
    if np.ndim(max_wheel_speed) == 0:
        return (float(max_wheel_speed),) * n
    lim = tuple(float(v) for v in max_wheel_speed)
    if len(lim) != n:
        raise ValueError(f"max_wheel_speed has {len(lim)} entries for {n} wheels")
    return lim


class Kinematics:
    """Jacobian phi_dot = J xi of N roller-carrying wheels, built once; cheap per-tick IK/FK."""

    def __init__(self, wheels: Sequence[WheelGeometry]):
        wheels = tuple(wheels)
        if not wheels:
            raise ValueError("Kinematics needs at least one wheel")
        rows = []
        for i, w in enumerate(wheels):
            vals = (w.x_m, w.y_m, w.beta_rad, w.delta_rad, w.radius_m)
            if not all(math.isfinite(v) for v in vals):
                raise ValueError(f"wheel {i}: non-finite geometry {w}")
            if w.radius_m <= 0.0:
                raise ValueError(f"wheel {i}: radius_m must be > 0, got {w.radius_m}")
            cd = math.cos(w.delta_rad)
            if cd < 1e-6:  # |delta| >= 90 deg: an ordinary wheel, no drive along l
                raise ValueError(
                    f"wheel {i}: |delta_rad| must be < pi/2, got {w.delta_rad} "
                    f"({math.degrees(w.delta_rad):.1f} deg)"
                )
            lx = math.cos(w.beta_rad + w.delta_rad)
            ly = math.sin(w.beta_rad + w.delta_rad)
            k = 1.0 / (w.radius_m * cd)
            rows.append((lx * k, ly * k, (w.x_m * ly - w.y_m * lx) * k))
        self.wheels: tuple[WheelGeometry, ...] = wheels
        self.n: int = len(wheels)
        self.jacobian: np.ndarray = np.array(rows, dtype=float)
        self.jacobian.setflags(write=False)
        self.pinv: np.ndarray = np.linalg.pinv(self.jacobian)
        self.pinv.setflags(write=False)
        self.rank: int = int(np.linalg.matrix_rank(self.jacobian))
        if self.rank < 3:
            self.condition: float = math.inf
        else:
            sv = np.linalg.svd(self.jacobian, compute_uv=False)
            self.condition = float(sv[0] / sv[-1])
        # Hot-path data as plain floats; `rows` = J as tuples (read-only, shared with Dynamics).
        self._rows: tuple[tuple[float, float, float], ...] = tuple(
            (float(a), float(b), float(c)) for a, b, c in self.jacobian
        )
        self.rows = self._rows
        self._pinv_cols: tuple[tuple[float, float, float], ...] = tuple(
            (float(a), float(b), float(c)) for a, b, c in self.pinv.T
        )
        proj = np.eye(self.n) - self.jacobian @ self.pinv  # I - J J+, projector onto slip
        self._exact = self.rank == self.n  # N = 3 and full rank: every phi_dot is consistent
        self._slip_rows = tuple(tuple(float(v) for v in row) for row in proj)

    # ------------------------------------------------------------------ per tick
    def ik(self, vx: float, vy: float, wz: float, out: list | None = None) -> list[float]:
        """Body twist (m/s, m/s, rad/s) -> wheel speeds phi_dot = J xi (rad/s)."""
        if out is None:
            return [a * vx + b * vy + c * wz for a, b, c in self._rows]
        i = 0
        for a, b, c in self._rows:
            out[i] = a * vx + b * vy + c * wz
            i += 1
        return out

    def ik_field(self, vx_w: float, vy_w: float, wz: float, heading: float,
                 out: list | None = None) -> list[float]:
        """World-frame (field-centric) twist -> wheel speeds: rotate by R(-heading), then ik."""
        c = math.cos(heading)
        s = math.sin(heading)
        return self.ik(c * vx_w + s * vy_w, -s * vx_w + c * vy_w, wz, out)

    def fk(self, speeds: Sequence[float]) -> tuple[float, float, float]:
        """Wheel speeds (rad/s) -> body twist xi = J+ phi_dot (least squares; exact for N = 3)."""
        vx = vy = wz = 0.0
        for (a, b, c), s in zip(self._pinv_cols, speeds):
            vx += a * s
            vy += b * s
            wz += c * s
        return vx, vy, wz

    def slip_residual(self, speeds: Sequence[float]) -> float:
        """|phi_dot - J J+ phi_dot| (rad/s): how much the wheels disagree (0 for N = 3)."""
        if self._exact:
            return 0.0
        acc = 0.0
        for row in self._slip_rows:
            e = 0.0
            for q, s in zip(row, speeds):
                e += q * s
            acc += e * e
        return math.sqrt(acc)

    def saturate(self, vx: float, vy: float, wz: float,
                 max_wheel_speed) -> tuple[float, float, float, float]:
        """Scale the whole twist by one factor <= 1 so every |phi_dot_i| <= its limit.

        Direction is kept exactly (no per-wheel or per-axis clipping). max_wheel_speed is a
        scalar or a per-wheel sequence (rad/s). Returns (vx, vy, wz, scale); scale = 1.0 when
        nothing saturates.
        """
        scale = 1.0
        if not hasattr(max_wheel_speed, "__len__"):  # scalar limit (incl. numpy scalars)
            lim = float(max_wheel_speed)
            peak = 0.0
            for a, b, c in self._rows:
                w = abs(a * vx + b * vy + c * wz)
                if w > peak:
                    peak = w
            if peak > lim:
                scale = lim / peak if lim > 0.0 else 0.0
        else:
            for (a, b, c), lim in zip(self._rows, max_wheel_speed):
                w = abs(a * vx + b * vy + c * wz)
                if w * scale > lim:
                    scale = lim / w if lim > 0.0 else 0.0
        if scale >= 1.0:
            return vx, vy, wz, 1.0
        return vx * scale, vy * scale, wz * scale, scale

    # ------------------------------------------------------------------ analysis (numpy)
    def top_speeds(self, max_wheel_speed) -> dict[str, float]:
        """Largest |vx| (pure x, m/s), |vy| (pure y, m/s), |wz| (pure yaw, rad/s) reachable."""
        lim = np.array(_limits(max_wheel_speed, self.n))
        tiny = 1e-12 * float(np.max(np.abs(self.jacobian)))  # rounding, e.g. cos(pi/2)
        out = {}
        for key, col in (("vx", 0), ("vy", 1), ("wz", 2)):
            gain = np.abs(self.jacobian[:, col])
            ok = gain > tiny
            out[key] = float(np.min(lim[ok] / gain[ok])) if ok.any() else math.inf
        return out

    def _dir_speed(self, c: np.ndarray, angles: np.ndarray) -> np.ndarray:
        u = np.stack([np.cos(angles), np.sin(angles)])  # 2 x K
        h = np.max(np.abs(c @ u), axis=0)  # worst wheel load per unit speed
        with np.errstate(divide="ignore"):
            return np.where(h > 0.0, 1.0 / h, np.inf)

    def worst_direction(self, max_wheel_speed) -> DirectionSpeeds:
        """Planar translation direction with the lowest top speed, and the best one.

        Exact: with c_i = J_i,xy / limit_i the top speed along u is 1 / max_i |c_i . u|; its
        minimum lies along the longest c_i and its maximum where two wheels tie (normals of
        c_i +- c_j). A 3600-direction grid is evaluated as well, as a cross-check.
        """
        lim = np.array(_limits(max_wheel_speed, self.n))
        c = self.jacobian[:, :2] / lim[:, None]
        cand = [np.arctan2(c[:, 1], c[:, 0])]
        for i in range(self.n):
            for j in range(i + 1, self.n):
                for d in (c[i] - c[j], c[i] + c[j]):
                    cand.append(np.array([math.atan2(d[1], d[0]) + math.pi / 2]))
        cand.append(np.linspace(0.0, math.pi, 3600, endpoint=False))
        ang = np.concatenate(cand)
        ang = math.pi / 2 - np.mod(math.pi / 2 - ang, math.pi)  # into (-pi/2, pi/2]
        spd = self._dir_speed(c, ang)
        iw = int(np.argmin(spd))
        ib = int(np.argmax(spd))
        return DirectionSpeeds(float(ang[iw]), float(spd[iw]), float(ang[ib]), float(spd[ib]))

    def controllability_problem(self, max_condition: float | None = None) -> str | None:
        """None if rank J = 3 (and cond(J) <= max_condition if given), else the reason."""
        if self.n < 3:
            return f"{self.n} wheels: at least 3 are needed for 3 degrees of freedom"
        if self.rank < 3:
            return (f"rank of the wheel Jacobian is {self.rank} < 3: roller axes all parallel "
                    f"or contact points on one line, some twist cannot be produced")
        if max_condition is not None and self.condition > max_condition:
            return (f"wheel Jacobian condition number {self.condition:.3g} exceeds "
                    f"{max_condition:.3g}: some direction needs huge wheel speeds")
        return None


# ---------------------------------------------------------------------- free per-tick helpers
def limit_acceleration(prev: Sequence[float], target: Sequence[float], dt: float,
                       max_lin_acc: float, max_ang_acc: float,
                       max_lin_dec: float | None = None,
                       max_ang_dec: float | None = None) -> tuple[float, float, float]:
    """Move from prev toward target twist by at most the allowed change, keeping its direction.

    The change (dvx, dvy, dwz) = target - prev is scaled by one factor <= 1 so that
    |(dvx, dvy)|/dt <= linear limit and |dwz|/dt <= angular limit. Rule for the optional
    deceleration limits: the linear (angular) part counts as decelerating when the change
    points against the current velocity, prev_lin . d_lin < 0 (prev_wz * dwz < 0), i.e. the
    speed magnitude is decreasing at the start of the step; then max_lin_dec (max_ang_dec)
    applies instead of the acceleration limit. None means "same as the acceleration limit".
    """
    pvx, pvy, pwz = prev
    dvx = target[0] - pvx
    dvy = target[1] - pvy
    dwz = target[2] - pwz
    if dt <= 0.0:
        return float(pvx), float(pvy), float(pwz)
    lin_lim = max_lin_acc
    if max_lin_dec is not None and pvx * dvx + pvy * dvy < 0.0:
        lin_lim = max_lin_dec
    ang_lim = max_ang_acc
    if max_ang_dec is not None and pwz * dwz < 0.0:
        ang_lim = max_ang_dec
    k = 1.0
    dl = math.hypot(dvx, dvy)
    if dl > lin_lim * dt:
        k = lin_lim * dt / dl
    da = abs(dwz)
    if da * k > ang_lim * dt:
        k = ang_lim * dt / da
    if k < 0.0:
        k = 0.0
    return pvx + k * dvx, pvy + k * dvy, pwz + k * dwz


def integrate_pose(x: float, y: float, psi: float, vx: float, vy: float, wz: float,
                   dt: float) -> tuple[float, float, float]:
    """Exact world pose after a body twist held constant for dt (an arc, not an Euler step).

    Displacement in the start body frame is [[S, -C], [C, S]] (vx, vy) with S = sin(th)/wz,
    C = (1 - cos th)/wz, th = wz dt; a Taylor series is used for |th| < 1e-2. psi in (-pi, pi].
    """
    th = wz * dt
    if abs(th) < 1e-2:
        t2 = th * th
        s = dt * (1.0 - t2 / 6.0 * (1.0 - t2 / 20.0 * (1.0 - t2 / 42.0)))
        c = dt * th * (0.5 - t2 / 24.0 * (1.0 - t2 / 30.0 * (1.0 - t2 / 56.0)))
    else:
        s = math.sin(th) / wz
        h = math.sin(0.5 * th)
        c = 2.0 * h * h / wz  # = (1 - cos th)/wz without the cancellation
    dxb = s * vx - c * vy
    dyb = c * vx + s * vy
    cp = math.cos(psi)
    sp = math.sin(psi)
    return x + cp * dxb - sp * dyb, y + sp * dxb + cp * dyb, wrap_angle(psi + th)
