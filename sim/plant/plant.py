"""The plant: a pymunk chassis on roller-friction wheels, with DC motors and encoders.

This is the hardware the firmware cannot see. Its physics is written from first principles
(shared/design/model.md, "Roller friction in a 2-D plant") and deliberately does NOT use
firmware.kinematics / firmware.dynamics, so that agreement between the two means something.

Model (body frame REP-103, SI units)
------------------------------------
* Chassis: one dynamic pymunk body (mass M, yaw inertia Iz, footprint polygon) in a space with
  no gravity (top-down); walls and obstacles of the arena collide with it (sim/arena.py).
  pymunk integrates the pose and solves the collisions; the ground forces are applied by hand.
* Wheel i: a spin state w_i (rad/s, positive = rolling along tau_i) with the inertia seen at the
  wheel, J_i = wheel + rotor * gear^2, and its accumulated angle (for the encoder).
* Contact of wheel i at p_i, roller axis l_i, n_i = z x l_i. Slip along the roller axis
      s_i = v_p . l_i - r_i cos(delta_i) w_i,   v_p = (vx - wz y_i, vy + wz x_i).
  The ground removes s_i with a Coulomb friction impulse P_i along l_i, |P_i| <= mu_i N_i dt,
  applied to the chassis at p_i and, with the opposite sign and the r cos(delta) lever, to the
  wheel (dw_i = -P_i r cos(delta) / J_i). All N contacts are solved together as the
  box-constrained problem  min 1/2 P'KP + s'P, |P_i| <= mu_i N_i dt  (K = the contacts'
  Delassus matrix, constant in the body frame): an exact block solve with an active set of
  saturated contacts (the sub-block inverses are cached), which is the fixed point the
  sequential-impulse iteration of rigid-body engines converges to; when the active set does not
  settle in a few passes, `friction_iterations` sweeps of projected Gauss-Seidel (sequential
  impulses on accumulated, clamped impulses) are used instead. Both only ever remove kinetic
  energy, at any step size; there is no spring "force = -k slip" anywhere.
* Perpendicular to l_i the rollers roll: no friction. An optional roller rolling resistance
  (`roller_resistance`, force = coefficient * N_i against the roller's rolling speed
  u_i = v_p . n_i + r sin(delta) w_i) can be switched on; it is 0 by default because the thesis
  and the firmware's model have no such term (config has no field for it).
* On the wheel: motor torque (sim/motor.py), rolling resistance N_i * eta (thesis eq. 3.14:
  the torque N_i eta, i.e. a force N_i eta / r at the rim) and bearing friction, both Coulomb
  torques against w_i, applied as impulses clamped so they never reverse the wheel.
* Normal loads: the static share that balances the weight with no pitch/roll moment about the
  centre of mass (body origin): least-norm N with sum N_i = M g, sum N_i p_i = 0 (= M g / N for
  symmetric layouts). With `plant.load_transfer`, the ground forces of the previous substep at
  centre-of-mass height `com_height_m` shift load: sum dN_i = 0, sum dN_i x_i = -h Fx,
  sum dN_i y_i = -h Fy.
* Start pose: cfg.plant.initial_pose = (x m, y m, heading in degrees).
* Floor friction: cfg.plant.friction_mu, arena patches evaluated at each wheel's contact point,
  or a whole-floor override (set_friction_override).
* One substep: motors -> wheel losses -> contact impulses (chassis velocity read once from
  pymunk, solved on local floats, written back once) -> pymunk integrates and collides.
  `step()` runs `substeps` substeps of cfg.plant.step_s / substeps. Deterministic for a seed.

Ground truth (`truth()`) is for reports and tests only; firmware sees only `ports`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pymunk

from holocart.sim.plant.arena import FrictionMap, build_arena
from holocart.sim.plant.contact import ContactSolver
from holocart.sim.plant.encoder import Encoder
from holocart.sim.plant.motor import DCMotor

__all__ = ["Plant", "Truth", "WheelPort", "GRAVITY", "COUNTER_BITS", "with_plant"]

GRAVITY = 9.80665
COUNTER_BITS = 16
MIN_WHEEL_INERTIA = 1e-6     # kg m^2: a configured 0 is treated as this (a massless wheel)
_DRIVE_SWEEPS = 8            # extra Gauss-Seidel sweeps when wheel speeds are prescribed
_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class Truth:
    """A frozen snapshot of the plant's state. Never visible to firmware.

    Pose in the world frame (heading wrapped to (-pi, pi]); twist (vx, vy, wz) in the BODY frame.
    Per wheel, config order: wheel_speeds (rad/s, wheel convention), wheel_angles (rad, wheel
    convention, unwrapped), slip (m/s along the roller axis, after the contact solve),
    currents (A, motor frame, as the current sensor sees them), wheel_torques (motor torque at
    the wheel, N m, wheel convention), normal_loads (N), friction_forces (ground force along
    the roller axis on the chassis, N), mu (floor friction under the wheel).
    """

    time: float
    x: float
    y: float
    heading: float
    vx: float
    vy: float
    wz: float
    wheel_speeds: tuple[float, ...]
    wheel_angles: tuple[float, ...]
    slip: tuple[float, ...]
    currents: tuple[float, ...]
    wheel_torques: tuple[float, ...]
    normal_loads: tuple[float, ...]
    friction_forces: tuple[float, ...]
    mu: tuple[float, ...]


class WheelPort:
    """firmware.port.MotorPort of one wheel: power stage and encoder, in the motor frame."""

    counter_bits: int = COUNTER_BITS

    def __init__(self, plant: "Plant", index: int):
        self._plant = plant
        self._i = index
        self._motor = plant.motors[index]
        self._encoder = plant.encoders[index]
        # a driver reads the counter every tick: the encoder's read and the plant's wheel
        # angles (a list the plant updates in place) are bound once
        self._read = self._encoder.read
        self._theta = plant._theta

    def set_current(self, amps: float, _isfinite=math.isfinite) -> None:
        amps = float(amps)
        if not _isfinite(amps):
            raise ValueError(f"wheel {self._i}: commanded current must be finite, got {amps}")
        self._motor.i_cmd = amps

    def encoder_count(self) -> int:
        return self._read(self._theta[self._i])

    def measured_current(self) -> float:
        return self._motor.current


def with_plant(cfg, **changes):
    """A copy of a RobotConfig with some `plant` fields changed (configs are frozen), e.g.
    with_plant(cfg, rolling_resistance_m=0.0, step_s=0.00025). `arena=` takes an ArenaConfig or
    a dict of its fields."""
    arena = changes.pop("arena", None)
    plant = cfg.plant.model_copy(update=changes)
    if arena is not None:
        if isinstance(arena, dict):
            arena = type(cfg.plant.arena).model_validate(arena)
        plant = plant.model_copy(update={"arena": arena})
    return type(cfg).model_validate({**cfg.model_dump(), "plant": plant.model_dump()})


def _body_io(body: pymunk.Body) -> tuple:
    """(handle, get_velocity, get_angular_velocity, get_angle, set_velocity, set_angular_velocity,
    get_position).

    The hot path reads the chassis state once and writes it once per substep. pymunk's public
    properties cost ~1 us each (Python property + Vec2d); its cffi functions on the body handle
    cost ~0.1-0.2 us. Use those when this pymunk has them and they agree with the properties,
    else the public properties.
    """
    def public() -> tuple:
        def set_v(b, v):
            b.velocity = v

        def set_w(b, w):
            b.angular_velocity = w

        return (body, lambda b: b.velocity, lambda b: b.angular_velocity, lambda b: b.angle,
                set_v, set_w, lambda b: b.position)

    try:
        from pymunk._chipmunk_cffi import lib

        h = body._body
        io = (h, lib.cpBodyGetVelocity, lib.cpBodyGetAngularVelocity, lib.cpBodyGetAngle,
              lib.cpBodySetVelocity, lib.cpBodySetAngularVelocity, lib.cpBodyGetPosition)
        v0, w0 = body.velocity, body.angular_velocity
        p = io[6](h)
        io[4](h, (0.25, -0.5))
        io[5](h, 0.75)
        v = io[1](h)
        ok = (body.velocity == (0.25, -0.5) and body.angular_velocity == 0.75
              and (v.x, v.y) == (0.25, -0.5) and io[2](h) == 0.75 and io[3](h) == body.angle
              and (p.x, p.y) == tuple(body.position))
        body.velocity, body.angular_velocity = v0, w0
        return io if ok else public()
    except Exception:  # pragma: no cover - another pymunk build: the public API is enough
        return public()


def _static_loads(weight: float, pos: np.ndarray) -> np.ndarray:
    """Least-norm normal loads with sum = weight and no moment about the origin, clipped at 0."""
    a = np.vstack([np.ones(len(pos)), pos[:, 0], pos[:, 1]])
    loads = np.linalg.pinv(a) @ np.array([weight, 0.0, 0.0])
    if np.any(loads < 0.0):  # centre of mass outside the support polygon: keep what can stand
        loads = np.clip(loads, 0.0, None)
        loads *= weight / loads.sum()
    return loads


class Plant:
    """The simulated robot. See the module docstring for the physics."""

    def __init__(self, cfg, seed: int = 0, substeps: int = 1, *,
                 roller_resistance: float = 0.0, com_height_m: float = 0.1,
                 gravity: float = GRAVITY):
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        if roller_resistance < 0.0:
            raise ValueError(f"roller_resistance must be >= 0, got {roller_resistance}")
        self.cfg = cfg
        self.seed = int(seed)
        pc = cfg.plant
        self.n = n = len(cfg.wheels)
        self.step_s = float(pc.step_s)
        self.substeps = int(substeps)
        self.dt = self.step_s / self.substeps
        self.mass = float(cfg.chassis.mass_kg)
        self.inertia = float(cfg.yaw_inertia_kgm2)
        self.gravity = float(gravity)
        self.eta = float(pc.rolling_resistance_m)
        self.bearing = float(pc.bearing_friction_nm)
        self.friction_iterations = int(pc.friction_iterations)
        self.roller_resistance = float(roller_resistance)
        self.com_height_m = float(com_height_m)
        self.load_transfer = bool(pc.load_transfer)

        # --- per-wheel geometry, motors, encoders
        self.motors: list[DCMotor] = []
        self.encoders: list[Encoder] = []
        geo = []
        jw = []
        for i, w in enumerate(cfg.wheels):
            m = cfg.wheel_motor(i)
            self.motors.append(DCMotor.from_config(m, w.inverted))
            self.encoders.append(Encoder.from_config(m, w.inverted, COUNTER_BITS,
                                                     pc.encoder_noise_counts,
                                                     seed=self.seed * 1009 + i))
            x, y = float(w.position_m[0]), float(w.position_m[1])
            ang = w.beta_rad + w.delta_rad
            lx, ly = math.cos(ang), math.sin(ang)
            r = float(w.radius_m)
            geo.append((x, y, lx, ly, x * ly - y * lx, r * math.cos(w.delta_rad),
                        r * math.sin(w.delta_rad)))
            jw.append(max(float(m.inertia_at_wheel_kgm2), MIN_WHEEL_INERTIA))
        self._geo = tuple(geo)
        self.wheel_inertia = tuple(jw)
        self._inv_j = tuple(1.0 / j for j in jw)
        # chassis response to a unit impulse along l_i at p_i: (lx/M, ly/M, a/Iz); wheel's: -c/J
        im, ii = 1.0 / self.mass, 1.0 / self.inertia
        self._resp = tuple((lx * im, ly * im, a * ii) for (_, _, lx, ly, a, _, _) in geo)
        self._wresp = tuple(-c * ij for (*_, c, _), ij in zip(geo, self._inv_j))

        # Delassus matrices: with wheel inertia (normal) and with prescribed wheel speeds (drive)
        gm = np.array([[lx, ly, a] for (_, _, lx, ly, a, _, _) in geo])
        kc = gm @ np.diag([im, im, ii]) @ gm.T
        self.solver = ContactSolver(kc + np.diag([c * c * ij for (*_, c, _), ij in zip(geo, self._inv_j)]))
        self.drive_solver = ContactSolver(kc, singular=True)

        # --- normal loads
        pos = np.array([[g[0], g[1]] for g in geo])
        self.static_loads = tuple(float(v) for v in _static_loads(self.mass * self.gravity, pos))
        self._loads = list(self.static_loads)
        a = np.vstack([np.ones(n), pos[:, 0], pos[:, 1]])
        lt = np.linalg.pinv(a) @ np.array([[0.0, 0.0], [-self.com_height_m, 0.0],
                                           [0.0, -self.com_height_m]])
        self._lt = tuple((float(p), float(q)) for p, q in lt)   # dN_i = p Fx + q Fy

        # --- floor friction
        self._floor = FrictionMap(pc.friction_mu, pc.arena.patches)
        self._patches = bool(self._floor)   # the floor never changes; asked every substep
        self._override: float | None = None
        self._mu = [float(pc.friction_mu)] * n

        # --- pymunk world
        self.space = space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.collision_slop = 0.001
        self.body = body = pymunk.Body(self.mass, self.inertia)
        fp = cfg.chassis.footprint_m
        if fp is None:
            rmax = max(w.radius_m for w in cfg.wheels)
            xs = [g[0] for g in geo]
            ys = [g[1] for g in geo]
            fp = [(max(xs) + rmax, max(ys) + rmax), (min(xs) - rmax, max(ys) + rmax),
                  (min(xs) - rmax, min(ys) - rmax), (max(xs) + rmax, min(ys) - rmax)]
        self.chassis_shape = pymunk.Poly(body, [tuple(p) for p in fp])
        self.chassis_shape.friction = 0.4
        self.chassis_shape.elasticity = 0.0
        # initial_pose is (x m, y m, heading DEGREES): "configs say degrees where a person writes
        # them" (model.md); sim/bench.py reads it the same way for the odometry start pose
        x0, y0, h0 = pc.initial_pose
        body.position = (float(x0), float(y0))
        body.angle = math.radians(float(h0))
        space.add(body, self.chassis_shape)
        self.arena_shapes = build_arena(space, pc.arena)
        self._io = _body_io(body)

        # --- state
        self._omega = [0.0] * n
        self._theta = [0.0] * n
        self._impulse = [0.0] * n       # contact impulses of the last substep (N s)
        self._vb = (0.0, 0.0, 0.0)      # post-solve body twist of the last substep
        self._drive: list[float] | None = None
        self._steps = 0
        self.ports: list[WheelPort] = [WheelPort(self, i) for i in range(n)]
        self._update_mu()

    # ------------------------------------------------------------------ public API
    @property
    def time(self) -> float:
        return self._steps * self.step_s

    def step(self) -> None:
        """Advance one plant step (cfg.plant.step_s), as `substeps` fixed substeps."""
        for _ in range(self.substeps):
            self._substep(self.dt)
        self._steps += 1

    def advance(self, t: float) -> None:
        """Step until time >= t - 1e-12 (fixed steps; never a partial step)."""
        step_s, dt, substeps, substep = self.step_s, self.dt, self.substeps, self._substep
        while self._steps * step_s < t - 1e-12:
            for _ in range(substeps):  # = self.step(), one call less per step
                substep(dt)
            self._steps += 1

    def truth(self) -> Truth:
        x, y, heading, vx, vy, wz, speeds, slip, currents = self.sample()
        dt = self.dt
        return Truth(
            time=self.time, x=x, y=y, heading=heading, vx=vx, vy=vy, wz=wz,
            wheel_speeds=speeds, wheel_angles=tuple(self._theta), slip=slip, currents=currents,
            wheel_torques=tuple(m.torque for m in self.motors),
            normal_loads=tuple(self._loads),
            friction_forces=tuple(p / dt for p in self._impulse),
            mu=tuple(self._mu))

    def sample(self) -> tuple:
        """The part of truth() the bench logs every controller tick, without building a Truth:
        (x, y, heading, vx, vy, wz, wheel_speeds, slip, currents), values identical to truth()'s.
        Reads the chassis through the cheap body accessors (see _body_io)."""
        h, get_v, get_w, get_a, _, _, get_p = self._io
        pos = get_p(h)
        vel = get_v(h)
        vxw, vyw = vel.x, vel.y
        ang = get_a(h)
        c, s = math.cos(ang), math.sin(ang)
        om = self._omega
        bvx, bvy, bw = self._vb
        slip = tuple([lx * bvx + ly * bvy + a * bw - cd * o
                      for (_, _, lx, ly, a, cd, _), o in zip(self._geo, om)])
        heading = math.remainder(ang, _TWO_PI)
        return (pos.x, pos.y, math.pi if heading <= -math.pi else heading,
                c * vxw + s * vyw, -s * vxw + c * vyw, get_w(h),
                tuple(om), slip, tuple([m.current for m in self.motors]))

    @property
    def raw_width(self) -> int:
        """How many values raw_sample() returns: 9 + 2N."""
        return 9 + 2 * self.n

    def raw_sample(self) -> tuple:
        """The state sample() derives its values from, as read, in one flat tuple: (x, y, angle,
        world vx, vy, wz, the last substep's body twist (3), wheel speeds (N), currents (N)).
        The bench logs this every controller tick and derives the values once, in bulk, at the
        end (derive_samples)."""
        h, get_v, get_w, get_a, _, _, get_p = self._io
        pos = get_p(h)
        vel = get_v(h)
        return (pos.x, pos.y, get_a(h), vel.x, vel.y, get_w(h), *self._vb, *self._omega,
                *[m.current for m in self.motors])

    def derive_samples(self, raw: np.ndarray) -> tuple:
        """Rows of raw_sample() (T, 9 + 2N) -> sample()'s values as columns: x, y, heading, vx,
        vy, wz (T,) and wheel_speeds, slip, currents (T, N), element for element what sample()
        gives (the same operations in the same order; cos, sin and the heading's remainder by
        math, as sample() takes them)."""
        n = self.n
        ang = raw[:, 2]
        vxw, vyw = raw[:, 3], raw[:, 4]
        t = len(raw)
        c = np.fromiter(map(math.cos, ang), float, t)
        s = np.fromiter(map(math.sin, ang), float, t)
        heading = np.fromiter((math.remainder(a, _TWO_PI) for a in ang), float, t)
        heading[heading <= -math.pi] = math.pi
        bvx, bvy, bw = raw[:, 6:7], raw[:, 7:8], raw[:, 8:9]
        om = raw[:, 9:9 + n]
        geo = np.asarray(self._geo, dtype=float)          # (N, 7): x, y, lx, ly, a, cd, sd
        slip = geo[:, 2] * bvx + geo[:, 3] * bvy + geo[:, 4] * bw - geo[:, 5] * om
        return (raw[:, 0], raw[:, 1], heading, c * vxw + s * vyw, -s * vxw + c * vyw, raw[:, 5],
                om, slip, raw[:, 9 + n:9 + 2 * n])

    def set_encoder_fault(self, i: int, mode: str | None, level: float | None = None) -> None:
        """Encoder fault of wheel i: None | 'dead' | 'noise' (level: sigma in counts, default 3)
        | 'missed' (level: probability per count of losing it, default 0.2)."""
        self.encoders[i].set_fault(mode, self._theta[i], level)

    def set_friction_override(self, mu: float | None) -> None:
        """Whole-floor friction coefficient, or None for the config's floor and patches."""
        if mu is not None and not (math.isfinite(mu) and mu >= 0.0):
            raise ValueError(f"friction mu must be finite and >= 0, got {mu}")
        self._override = None if mu is None else float(mu)
        self._update_mu()

    def set_motor_power(self, i: int, on: bool) -> None:
        """Power stage of wheel i on or off (off: no current flows, the wheel coasts)."""
        self.motors[i].powered = bool(on)

    # ------------------------------------------------------------------ test / scenario helpers
    def drive_wheel_speeds(self, speeds: Sequence[float] | None) -> None:
        """TEST ONLY: hold every wheel at a prescribed speed (rad/s, wheel convention).

        An infinitely stiff speed source: each wheel's spin is set, the motors, wheel losses and
        the wheel side of the contact impulses are bypassed, and the chassis is moved only by the
        roller friction impulses (still clamped to mu N dt). None releases the wheels.
        """
        if speeds is None:
            self._drive = None
            return
        speeds = [float(v) for v in speeds]
        if len(speeds) != self.n:
            raise ValueError(f"{len(speeds)} wheel speeds for {self.n} wheels")
        self._drive = speeds

    def set_body_twist(self, vx: float, vy: float, wz: float, roll_wheels: bool = True) -> None:
        """Set the chassis body twist (and, by default, the wheel speeds that roll without slip)."""
        ang = self.body.angle
        c, s = math.cos(ang), math.sin(ang)
        self.body.velocity = (c * vx - s * vy, s * vx + c * vy)
        self.body.angular_velocity = float(wz)
        self._vb = (float(vx), float(vy), float(wz))
        if roll_wheels:
            for i, (_, _, lx, ly, a, cd, _) in enumerate(self._geo):
                self._omega[i] = (lx * vx + ly * vy + a * wz) / cd

    def set_wheel_speeds(self, speeds: Sequence[float]) -> None:
        """Set the wheels' spin (rad/s, wheel convention) once, e.g. for an initial condition."""
        if len(speeds) != self.n:
            raise ValueError(f"{len(speeds)} wheel speeds for {self.n} wheels")
        self._omega[:] = [float(v) for v in speeds]

    def kinetic_energy(self) -> float:
        """Chassis (translation + yaw) plus wheel spin kinetic energy, J."""
        vx, vy = self.body.velocity
        w = self.body.angular_velocity
        e = 0.5 * self.mass * (vx * vx + vy * vy) + 0.5 * self.inertia * w * w
        for j, o in zip(self.wheel_inertia, self._omega):
            e += 0.5 * j * o * o
        return e

    def contact_points_world(self) -> list[tuple[float, float]]:
        """World position of every wheel's contact point."""
        body = self.body
        px, py = body.position
        ang = body.angle
        c, s = math.cos(ang), math.sin(ang)
        return [(px + c * g[0] - s * g[1], py + s * g[0] + c * g[1]) for g in self._geo]

    # ------------------------------------------------------------------ internals
    def _update_mu(self) -> None:
        if self._override is not None:
            mu = self._override
            for i in range(self.n):
                self._mu[i] = mu
        elif self._floor:
            for i, (x, y) in enumerate(self.contact_points_world()):
                self._mu[i] = self._floor.mu_at(x, y)
        else:
            d = self._floor.default_mu
            for i in range(self.n):
                self._mu[i] = d

    def _substep(self, dt: float) -> None:
        h, get_v, get_w, get_a, set_v, set_w, get_p = self._io
        v = get_v(h)
        vxw = v.x
        vyw = v.y
        w = get_w(h)
        ang = get_a(h)
        cs = math.cos(ang)
        sn = math.sin(ang)
        vx = cs * vxw + sn * vyw
        vy = cs * vyw - sn * vxw
        om = self._omega
        geo = self._geo
        loads = self._loads
        n = self.n
        drive = self._drive

        mu = self._mu
        if self._override is None and self._patches:  # patches: mu under each wheel, every substep
            pos = get_p(h)
            px, py = pos.x, pos.y
            mu_at = self._floor.mu_at
            for i, g in enumerate(geo):
                mu[i] = mu_at(px + cs * g[0] - sn * g[1], py + sn * g[0] + cs * g[1])

        if drive is None:
            # motors, then rolling resistance + bearing friction (Coulomb, never reversing)
            roll = self.eta
            bear = self.bearing
            inv_j = self._inv_j
            for i, m in enumerate(self.motors):
                # DCMotor.drive(om[i]), inline (the substep's hottest call): the current the
                # supply and the back-EMF let through, and its torque
                o = om[i]
                if m.powered:
                    cur = m.i_cmd
                    lim = m.i_limit
                    if cur > lim:
                        cur = lim
                    elif cur < -lim:
                        cur = -lim
                    emf = m.k_emf * o
                    r = m.r_ohm
                    hi = (m.v_supply - emf) / r
                    if cur > hi:
                        cur = hi
                    else:
                        lo = (-m.v_supply - emf) / r
                        if cur < lo:
                            cur = lo
                    m.current = cur
                    tq = m.torque = m.k_torque * cur
                    o += tq * dt * inv_j[i]
                else:
                    m.current = m.torque = 0.0
                    o += 0.0            # (as drive()'s zero torque would: -0.0 becomes 0.0)
                stop = (loads[i] * roll + bear) * dt * inv_j[i]
                if o > stop:
                    o -= stop
                elif o < -stop:
                    o += stop
                else:
                    o = 0.0
                om[i] = o
            if self.roller_resistance > 0.0:
                vx, vy, w = self._roller_resistance(vx, vy, w, dt)
        else:
            om[:] = drive

        # contact impulses along the roller axes
        s = [lx * vx + ly * vy + a * w - cd * o for (_, _, lx, ly, a, cd, _), o in zip(geo, om)]
        bounds = [m_ * l_ * dt for m_, l_ in zip(mu, loads)]
        if drive is None:
            lam = self.solver.solve(s, bounds, self.friction_iterations)
        else:
            lam = self.drive_solver.solve(s, bounds, self.friction_iterations + _DRIVE_SWEEPS)

        # apply the impulses to the chassis and (unless prescribed) the wheels, then the angles
        resp = self._resp
        th = self._theta
        transfer = self.load_transfer
        fx = fy = 0.0  # the ground force on the chassis, for the load transfer
        wresp = self._wresp if drive is None else None
        for i in range(n):
            p = lam[i]
            rx, ry, rw = resp[i]
            vx += rx * p
            vy += ry * p
            w += rw * p
            if transfer:
                fx += geo[i][2] * p
                fy += geo[i][3] * p
            if wresp is not None:
                om[i] += wresp[i] * p
            th[i] += om[i] * dt
        self._impulse = lam
        self._vb = (vx, vy, w)
        if transfer:
            st = self.static_loads
            for i, (p, q) in enumerate(self._lt):
                v = st[i] + (p * fx + q * fy) / dt
                loads[i] = v if v > 0.0 else 0.0

        set_v(h, (cs * vx - sn * vy, sn * vx + cs * vy))
        set_w(h, w)
        self.space.step(dt)

    def _roller_resistance(self, vx: float, vy: float, w: float, dt: float):
        """Rolling resistance of the rollers: a force c N_i against the rollers' rolling speed."""
        im, ii = 1.0 / self.mass, 1.0 / self.inertia
        coef = self.roller_resistance
        om = self._omega
        for i, (x, y, lx, ly, _, _, sd) in enumerate(self._geo):
            nx, ny = -ly, lx
            an = x * ny - y * nx
            u = nx * vx + ny * vy + an * w + sd * om[i]
            k = im + an * an * ii + sd * sd * self._inv_j[i]
            p = -u / k
            b = coef * self._loads[i] * dt
            if p > b:
                p = b
            elif p < -b:
                p = -b
            vx += nx * im * p
            vy += ny * im * p
            w += an * ii * p
            om[i] += sd * self._inv_j[i] * p
        return vx, vy, w
