"""Odometry from driver feedback: wheel angle steps -> forward kinematics -> the exact arc pose.

The pose is integrated once every wheel has a new position sample. A position step no wheel could
make in the time since the last integration (a driver that rebooted and counts from 0 again)
re-references every wheel without moving the pose, counted in `discontinuities`. The twist
estimate and the slip residual come from the feedback speeds.
"""

from __future__ import annotations

import logging

from holocart.firmware.controller.feedback import DriverFeedback
from holocart.firmware.model.kinematics import Kinematics, integrate_pose

__all__ = ["Odometry"]

log = logging.getLogger(__name__)


class Odometry:
    """`update(now)` once per tick; read `pose`, `twist`, `slip`, `wheel_pos`."""

    def __init__(self, kin: Kinematics, fb: DriverFeedback, jump_rad_s: float, jump_rad: float,
                 name: str = "controller"):
        """jump_rad_s, jump_rad: the plausibility bound of a wheel's angle step between two
        integrations is jump_rad_s × the time since the last one, plus jump_rad."""
        n = kin.n
        self.kin = kin
        self.fb = fb
        self.name = name
        self._jump_rad_s = jump_rad_s
        self._jump_rad = jump_rad
        self._used = [0] * n                  # feedback count used at the last integration
        self._ref: list[float | None] = [None] * n
        self._dphi = [0.0] * n
        self.wheel_pos = [0.0] * n            # wheel angle since the first sample, rad
        self.x = self.y = self.psi = 0.0
        self.vx = self.vy = self.wz = 0.0
        self.slip = 0.0
        self.updates = 0
        self.discontinuities = 0
        self._time: float | None = None

    def update(self, now: float) -> None:
        fb = self.fb
        n = fb.n
        cnt = fb.count
        used = self._used
        ready = True
        for i in range(n):
            if cnt[i] == used[i]:
                ready = False
                break
        if ready:
            ref = self._ref
            pos = fb.pos
            rpu = fb.rad_per_unit
            dphi = self._dphi
            first = False
            jump = False
            last = self._time
            lim = self._jump_rad_s * ((now - last) if last is not None else 0.0) + self._jump_rad
            for i in range(n):
                used[i] = cnt[i]
                p = pos[i]
                r = ref[i]
                ref[i] = p
                if r is None:
                    first = True
                    dphi[i] = 0.0
                    continue
                a = (p - r) * rpu[i]
                dphi[i] = a
                if a > lim or a < -lim:
                    jump = True
            self._time = now
            if jump:
                self.discontinuities += 1
                log.warning("%s: wheel position jump at t=%.6f, odometry re-referenced", self.name, now)
            elif not first:
                wp = self.wheel_pos
                for i in range(n):
                    wp[i] += dphi[i]
                dx, dy, dpsi = self.kin.fk(dphi)
                if dx != 0.0 or dy != 0.0 or dpsi != 0.0:
                    self.x, self.y, self.psi = integrate_pose(self.x, self.y, self.psi, dx, dy, dpsi, 1.0)
                self.updates += 1
        if fb.speed_new:  # the twist estimate is a function of the feedback speeds only
            fb.speed_new = False
            self.vx, self.vy, self.wz = self.kin.fk(fb.speed)
            self.slip = self.kin.slip_residual(fb.speed)
