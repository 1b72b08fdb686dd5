"""Shared test fakes: a recording python-can bus and a first-order motor behind a MotorPort.

Both are deliberately small and fully deterministic, so node tests can assert exact frames and
exact timings. Extend them here (other node tests use them too) rather than growing private
copies in test modules.

- `RecordingBus`: a real `can.BusABC` (so `recv`, filters and iteration are python-can's own).
  What a node sends is appended to `sent`; what a test `inject`s is returned by `recv`, in order.
- `FirstOrderMotor`: one rotating inertia (wheel + reflected rotor) behind a gearbox, driven
  through `set_current`, with viscous and Coulomb friction, the supply-voltage limit of the power
  stage (back-EMF), a quadrature counter of `counter_bits` bits and fault switches
  (`stalled`: the rotor is blocked; `dead_encoder`: the counter stops while the motor turns).
  Everything is in the motor's own frame: it knows nothing of a wheel's `inverted` flag.
- `ExactWheel`: a frictionless inertia behind an ideal current source, plus an optional prescribed
  acceleration, integrated exactly over each step (constant acceleration within a step, as a
  zero-order-held current gives): the truth for estimator tests has no integration error.
"""

from __future__ import annotations

import math
import random
from collections import deque
from typing import Iterable

import can

from holocart.firmware.runtime.clock import SimClock

__all__ = ["RecordingBus", "FirstOrderMotor", "ExactWheel", "frames"]


class RecordingBus(can.BusABC):
    """A python-can bus that records every sent frame and delivers injected frames to `recv`.

    `maxlen` bounds `sent` (a deque) for long runs; `fail_send = True` makes `send` raise
    `can.CanOperationError`, as a bus-off interface would.
    """

    def __init__(self, channel: str = "recording", *, maxlen: int | None = None, **kwargs):
        super().__init__(channel=channel, **kwargs)
        self.channel_info = f"RecordingBus({channel!r})"
        self.sent: deque[can.Message] = deque(maxlen=maxlen)
        self.inbox: deque[can.Message] = deque()
        self.fail_send = False
        self.send_calls = 0

    # -- python-can surface -------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.send_calls += 1
        if self.fail_send:
            raise can.CanOperationError("RecordingBus: send failure requested by the test")
        self.sent.append(msg)

    def _recv_internal(self, timeout: float | None):
        if self.inbox:
            return self.inbox.popleft(), False
        return None, False

    # -- test helpers --------------------------------------------------------------------------
    def inject(self, *msgs: can.Message) -> None:
        """Queue frames for the node's next `recv` / `poll`."""
        self.inbox.extend(msgs)

    def take(self) -> list[can.Message]:
        """Return and forget everything sent so far."""
        out = list(self.sent)
        self.sent.clear()
        return out

    def sent_with_id(self, arbitration_id: int) -> list[can.Message]:
        return [m for m in self.sent if m.arbitration_id == arbitration_id]

    def decoded(self, codec) -> list[dict]:
        """Every sent frame of `codec` (a bus.codec MessageCodec), decoded, with `_t` = timestamp."""
        out = []
        for m in self.sent:
            if m.arbitration_id == codec.frame_id:
                d = codec.decode(m.data)
                d["_t"] = m.timestamp
                out.append(d)
        return out


class FirstOrderMotor:
    """A MotorPort fake: J·dω/dt = Kt·N·η·i − b·ω − c·sign(ω) − load, at the wheel.

    `speed_rad_s` and `angle_rad` are the wheel's, in the motor frame (positive = the way the
    motor turns for positive current). The delivered current is the command clipped to what the
    supply allows against the back-EMF: |i| ≤ (V ∓ Kt·N·ω)/R (set `supply_voltage_v=None` for an
    ideal current source). `step(dt)` integrates with semi-implicit Euler sub-steps of at most
    `max_substep_s`; the counter is floor(angle · counts_per_rev / 2π) + `count_offset`, modulo
    2**counter_bits.
    """

    def __init__(self, *, torque_constant_nm_per_a: float = 0.0385, gear_ratio: float = 19.0,
                 gear_efficiency: float = 1.0, inertia_kgm2: float = 5.332e-3,
                 viscous_nm_s_per_rad: float = 5e-4, coulomb_nm: float = 2e-3,
                 counts_per_rev: int = 77824, counter_bits: int = 16,
                 supply_voltage_v: float | None = 24.0, resistance_ohm: float = 0.6,
                 count_offset: int = 0, speed_rad_s: float = 0.0, max_substep_s: float = 1e-4):
        self.kt = torque_constant_nm_per_a
        self.gear = gear_ratio
        self.eff = gear_efficiency
        self.inertia_kgm2 = inertia_kgm2
        self.viscous = viscous_nm_s_per_rad
        self.coulomb = coulomb_nm
        self.counts_per_rev = counts_per_rev
        self.counter_bits = counter_bits
        self.supply_voltage_v = supply_voltage_v
        self.resistance_ohm = resistance_ohm
        self.count_offset = count_offset
        self.max_substep_s = max_substep_s
        self.speed_rad_s = float(speed_rad_s)
        self.angle_rad = 0.0
        self.load_nm = 0.0          # external torque opposing positive rotation
        self.stalled = False        # blocked rotor: speed forced to 0, current flows
        self.dead_encoder = False   # counter frozen at its value when set
        self.commanded_a = 0.0
        self.set_calls = 0
        self.time_s = 0.0
        self._frozen_count: int | None = None

    @classmethod
    def from_motor(cls, motor, **over) -> "FirstOrderMotor":
        """Built from a firmware.config.MotorConfig (e.g. `cfg.wheel_motor(slot)`)."""
        kw = dict(torque_constant_nm_per_a=motor.torque_constant_nm_per_a, gear_ratio=motor.gear_ratio,
                  gear_efficiency=motor.gear_efficiency, inertia_kgm2=motor.inertia_at_wheel_kgm2,
                  counts_per_rev=motor.counts_per_wheel_rev, supply_voltage_v=motor.supply_voltage_v,
                  resistance_ohm=motor.resistance_ohm)
        kw.update(over)
        return cls(**kw)

    # -- MotorPort -----------------------------------------------------------------------------
    def set_current(self, amps: float) -> None:
        self.commanded_a = float(amps)
        self.set_calls += 1

    def encoder_count(self) -> int:
        if self.dead_encoder:
            if self._frozen_count is None:
                self._frozen_count = self._count_now()
            return self._frozen_count
        self._frozen_count = None
        return self._count_now()

    def measured_current(self) -> float:
        return self.delivered_current(self.speed_rad_s)

    # -- model ---------------------------------------------------------------------------------
    @property
    def true_count(self) -> int:
        """The unwrapped count (what an infinitely wide counter would read)."""
        return math.floor(self.angle_rad * self.counts_per_rev / (2.0 * math.pi)) + self.count_offset

    def _count_now(self) -> int:
        return self.true_count % (1 << self.counter_bits)

    def delivered_current(self, speed_rad_s: float) -> float:
        i = self.commanded_a
        if self.supply_voltage_v is None:
            return i
        emf = self.kt * self.gear * speed_rad_s
        hi = (self.supply_voltage_v - emf) / self.resistance_ohm
        lo = (-self.supply_voltage_v - emf) / self.resistance_ohm
        return hi if i > hi else lo if i < lo else i

    def torque_nm(self, speed_rad_s: float) -> float:
        """Motor torque at the wheel for the present command at this speed."""
        return self.kt * self.gear * self.eff * self.delivered_current(speed_rad_s)

    def step(self, dt: float) -> None:
        n = max(1, math.ceil(dt / self.max_substep_s - 1e-9))
        h = dt / n
        for _ in range(n):
            self._substep(h)
        self.time_s += dt

    def _substep(self, h: float) -> None:
        if self.stalled:
            self.speed_rad_s = 0.0
            return
        w = self.speed_rad_s
        drive = self.torque_nm(w) - self.load_nm - self.viscous * w
        if w == 0.0:
            if abs(drive) <= self.coulomb:
                return  # static friction holds
            drive -= math.copysign(self.coulomb, drive)
        else:
            drive -= math.copysign(self.coulomb, w)
        w_new = w + drive / self.inertia_kgm2 * h
        if w != 0.0 and (w_new > 0.0) != (w > 0.0) and abs(self.torque_nm(0.0) - self.load_nm) <= self.coulomb:
            w_new = 0.0  # friction stops the wheel; it does not reverse it
        self.speed_rad_s = w_new
        self.angle_rad += w_new * h

    def spin(self, speed_rad_s: float) -> None:
        """Set the speed directly (e.g. a frictionless wheel coasting at a known speed)."""
        self.speed_rad_s = float(speed_rad_s)


class ExactWheel:
    """A MotorPort fake: J·dω/dt = Kt·N·η·i + J·accel_rad_s2, integrated exactly per step.

    `speed_rad_s` and `angle_rad` in the motor frame; the counter is
    floor(angle · counts_per_rev / 2π) modulo 2**counter_bits; the current sensor reads the command.
    `accel_rad_s2` is an acceleration imposed from outside (a scripted motion, whatever the current).
    """

    def __init__(self, *, counts_per_rev: int, inertia_kgm2: float, nm_per_a: float,
                 counter_bits: int = 16, speed_rad_s: float = 0.0, accel_rad_s2: float = 0.0):
        self.counts_per_rev = counts_per_rev
        self.counter_bits = counter_bits
        self.inertia_kgm2 = inertia_kgm2
        self.nm_per_a = nm_per_a
        self.speed_rad_s = float(speed_rad_s)
        self.accel_rad_s2 = float(accel_rad_s2)
        self.angle_rad = 0.0
        self.commanded_a = 0.0

    @classmethod
    def from_motor(cls, motor, **over) -> "ExactWheel":
        """Built from a firmware.config.MotorConfig (e.g. `cfg.wheel_motor(slot)`)."""
        kw = dict(counts_per_rev=motor.counts_per_wheel_rev, inertia_kgm2=motor.inertia_at_wheel_kgm2,
                  nm_per_a=motor.torque_constant_nm_per_a * motor.gear_ratio * motor.gear_efficiency)
        kw.update(over)
        return cls(**kw)

    def set_current(self, amps: float) -> None:
        self.commanded_a = float(amps)

    def measured_current(self) -> float:
        return self.commanded_a

    def encoder_count(self) -> int:
        return self.true_count % (1 << self.counter_bits)

    @property
    def true_count(self) -> int:
        return math.floor(self.angle_rad * self.counts_per_rev / (2.0 * math.pi))

    def step(self, dt: float) -> None:
        acc = self.nm_per_a * self.commanded_a / self.inertia_kgm2 + self.accel_rad_s2
        self.angle_rad += self.speed_rad_s * dt + 0.5 * acc * dt * dt
        self.speed_rad_s += acc * dt


def frames(codec, rows: Iterable[tuple], timestamp: float = 0.0) -> list[can.Message]:
    """Messages of `codec` for value rows in signal order (a convenience for injecting)."""
    return [codec.message_seq(r, timestamp=timestamp) for r in rows]


class StallClock(SimClock):
    """Simulated time whose wake-ups are late: with probability `p` by up to `max_s` (uniform,
    seeded). A loaded host, deterministically and whatever this machine's speed."""

    def __init__(self, seed: int, p: float, max_s: float):
        super().__init__()
        self._rng = random.Random(seed)
        self.p, self.max_s = p, max_s
        self.stalls = 0

    def wait_ns(self, t_ns: int) -> int:
        super().wait_ns(t_ns)
        if self._rng.random() < self.p:
            self.stalls += 1
            self.advance(self._rng.uniform(0.0, self.max_s))
        return self.now_ns()

    def sleep_until_ns(self, t_ns: int) -> None:
        self.wait_ns(t_ns)
