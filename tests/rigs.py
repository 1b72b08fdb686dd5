"""The in-process rigs the node tests share: a node (or the whole firmware) on a bus under a clock.

- `ControllerRig`: the motion controller, `FakeDrivers` for every wheel and a host, on one
  RecordingBus under a SimClock and the real Scheduler (exact timings).
- `DriverRig`: one motor driver on a RecordingBus with a FirstOrderMotor behind its port, stepped
  by hand at drivers.loop_rate_hz as the scheduler would.
- `LockstepRobot`: the controller and one MotorDriver per wheel on one lockstep (or `virtual`) bus,
  first-order motors as the plant.
- config helpers (`with_controller`, `with_drivers`, `with_setpoints`) on the reference robot `CFG`.

Every RecordingBus a rig opens comes from `recording_bus()`; `close_buses()` shuts them down
(tests/conftest.py does after every test). The fixtures `make_rig` and `rig` (driver rigs) are in
tests/conftest.py; the SocketCAN process rig is tests/vcan_rig.py.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import can

from holocart.bus.codec import protocol
from holocart.firmware.config import load_robot
from holocart.firmware.controller.node import MotionController
from holocart.firmware.driver.node import MotorDriver
from holocart.firmware.model.kinematics import integrate_pose
from holocart.firmware.runtime.clock import SimClock
from holocart.firmware.runtime.scheduler import Scheduler
from fakes import FirstOrderMotor, RecordingBus

__all__ = ["PROTO", "ROOT", "CONFIGS", "CFG", "D", "DT", "BROADCAST", "with_controller", "with_drivers",
           "with_setpoints", "recording_bus", "close_buses", "FakeDrivers", "ControllerRig", "packed_codec",
           "DriverRig", "LockstepRobot"]

PROTO = protocol()
ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
CFG = load_robot(CONFIGS / "mecanum4.yaml")   # slot 0: node 1; slot 1: node 2, inverted
D = CFG.drivers
DT = 1.0 / D.loop_rate_hz
BROADCAST = 0   # DriverCommand node value for "all drivers" (DBC comment of DriverCommand)


# ================================================================================= config helpers
def with_controller(cfg, **over):
    """`cfg` with controller.* fields replaced."""
    return cfg.model_copy(update={"controller": cfg.controller.model_copy(update=over)})


def with_drivers(cfg, **over):
    """`cfg` with drivers.* fields replaced."""
    return cfg.model_copy(update={"drivers": cfg.drivers.model_copy(update=over)})


def with_setpoints(cfg, mode):
    """`cfg` with bus.protocol.setpoints = mode ("packed" or "per_wheel")."""
    proto = cfg.bus.protocol.model_copy(update={"setpoints": mode})
    return cfg.model_copy(update={"bus": cfg.bus.model_copy(update={"protocol": proto})})


# ===================================================================================== recording buses
_open_buses: list[RecordingBus] = []


def recording_bus(**kw) -> RecordingBus:
    """A RecordingBus that the next `close_buses()` shuts down."""
    b = RecordingBus(**kw)
    _open_buses.append(b)
    return b


def close_buses() -> None:
    """Shut down every bus `recording_bus()` made since the last call."""
    while _open_buses:
        _open_buses.pop().shutdown()


# ==================================================================================== the controller
class FakeDrivers:
    """Every driver of the robot, trivially: speed follows the setpoint, position integrates it."""

    def __init__(self, cfg, bus: RecordingBus, tau_s: float = 0.0):
        self.cfg = cfg
        self.bus = bus
        self.n = len(cfg.wheels)
        self.tau_s = tau_s
        fb = [PROTO.node("DriverFeedback", w.node_id) for w in cfg.wheels]
        self.fb = fb
        self.states = {v: k for k, v in PROTO.choices(fb[0].name, "state").items()}
        self.state = [self.states["DISABLED"]] * self.n
        self.error = [0] * self.n
        self.speed = [0.0] * self.n
        self.target = [0.0] * self.n
        self.pos = [0.0] * self.n  # counts, unbounded
        self.pushed = [0.0] * self.n  # wheel speed from outside (a robot pushed by hand), rad/s
        self.cpr = [cfg.wheel_motor(i).counts_per_wheel_rev for i in range(self.n)]
        self.silent: set[int] = set()
        self.frames: list[can.Message] = []  # everything the controller sent, in order
        self.last = None
        self.node_of = {w.node_id: i for i, w in enumerate(cfg.wheels)}
        self.sp_codecs = {}
        for c in PROTO.kind("WheelSetpoints"):
            self.sp_codecs[c.frame_id] = (c, [(j, int(s.split("_")[1]), s.startswith("torque"))
                                              for j, s in enumerate(c.signal_names)])
        for w in cfg.wheels:
            c = PROTO.node("WheelSetpoint", w.node_id)
            self.sp_codecs[c.frame_id] = (c, [(c.signal_names.index("speed"), self.node_of[w.node_id], False),
                                              (c.signal_names.index("torque"), self.node_of[w.node_id], True)])
        self.dcmd = PROTO["DriverCommand"]

    def step(self, now: float) -> None:
        dt = 0.0 if self.last is None else now - self.last
        self.last = now
        self._consume()
        for i in range(self.n):
            tgt = self.target[i] if self.state[i] == self.states["ENABLED"] else 0.0
            if self.tau_s <= 0.0 or dt <= 0.0:
                self.speed[i] = tgt
            else:
                self.speed[i] += (tgt - self.speed[i]) * (1.0 - math.exp(-dt / self.tau_s))
            if self.pushed[i]:
                self.speed[i] = self.pushed[i]
            self.pos[i] += self.speed[i] * dt * self.cpr[i] / (2.0 * math.pi)
            if i in self.silent:
                continue
            self.bus.inject(self.fb[i].message({"position": int(math.floor(self.pos[i])),
                                                "speed": self.speed[i], "current": 0.0,
                                                "state": self.state[i], "error": self.error[i]},
                                               timestamp=now))

    def _consume(self) -> None:
        """Take what the controller sent since the last call: record it, apply it."""
        for m in self.bus.take():
            self.frames.append(m)
            if m.arbitration_id in self.sp_codecs:
                c, fill = self.sp_codecs[m.arbitration_id]
                vals = c.decode_seq(m.data)
                for j, slot, is_tq in fill:
                    if slot < self.n and not is_tq:
                        self.target[slot] = vals[j]
            elif m.arbitration_id == self.dcmd.frame_id:
                d = self.dcmd.decode(m.data)
                name = PROTO.choices("DriverCommand", "command")[d["command"]]
                for i in range(self.n):
                    if self.state[i] == self.states["FAULT"] and name != "CLEAR_ERRORS":
                        continue
                    if name == "ENABLE":
                        self.state[i] = self.states["ENABLED"]
                    elif name == "DISABLE":
                        self.state[i] = self.states["DISABLED"]
                    elif name == "CLEAR_ERRORS":
                        self.state[i] = self.states["DISABLED"]
                        self.error[i] = 0

    # --- reading what the controller sent ---------------------------------------------------------
    def setpoints(self):
        """[(t, [speed per slot], [torque per slot])] per controller tick (from its setpoint frames)."""
        self._consume()
        out = {}
        for m in self.frames:
            if m.arbitration_id in self.sp_codecs:
                c, fill = self.sp_codecs[m.arbitration_id]
                vals = c.decode_seq(m.data)
                row = out.setdefault(m.timestamp, ([None] * self.n, [None] * self.n))
                for j, slot, is_tq in fill:
                    if slot < self.n:
                        row[1 if is_tq else 0][slot] = vals[j]
        return [(t, sp, tq) for t, (sp, tq) in sorted(out.items())]

    def decoded(self, name: str):
        self._consume()
        c = PROTO[name]
        return [dict(c.decode(m.data), _t=m.timestamp) for m in self.frames if m.arbitration_id == c.frame_id]


class ControllerRig:
    """Controller + FakeDrivers + a host, on one RecordingBus under a SimClock scheduler."""

    def __init__(self, cfg=CFG, tau_s: float = 0.0, drivers: bool = True, first=()):
        """first: (name, period_s, fn(rig, now)) tasks registered before everything else."""
        self.cfg = cfg
        self.bus = recording_bus()
        self.ctl = MotionController(cfg, self.bus)
        self.clock = SimClock()
        self.sched = Scheduler(self.clock)
        self.drv = FakeDrivers(cfg, self.bus, tau_s)
        self._twist = None
        for name, period, fn in first:
            self.sched.add(name, period, lambda now, fn=fn: fn(self, now))
        self.sched.add("host", 1.0 / cfg.bus.protocol.command_rate_hz, self._host_tick)
        if drivers:
            self.sched.add("drivers", 1.0 / cfg.drivers.feedback_rate_hz, self.drv.step)
        self.sched.add_node(self.ctl, 1.0 / cfg.controller.loop_rate_hz)
        self.last_twist_sent = None
        self.seq = 0

    def _host_tick(self, now):
        if self._twist is not None:
            self.send_twist(*self._twist)

    def send(self, name: str, **values):
        c = PROTO[name]
        self.bus.inject(c.message({k: v for k, v in values.items()}, timestamp=self.clock.now()))

    def send_twist(self, vx, vy, wz, frame="BODY"):
        self.seq = (self.seq + 1) % 256
        self.send("TwistCommand", vx=vx, vy=vy, wz=wz, frame=frame, seq=self.seq)
        self.last_twist_sent = self.clock.now()

    def stream(self, vx, vy, wz, frame="BODY"):
        self._twist = (vx, vy, wz, frame)

    def stop_stream(self):
        self._twist = None

    def command(self, name):
        self.send("ControllerCommand", command=name)

    def estop(self):
        self.send("EStop", source=0)

    def run(self, dt):
        self.sched.run_for(dt)

    @property
    def state(self):
        return self.ctl.state_name


# ======================================================================================== a driver
def packed_codec(slot: int):
    """The packed WheelSetpoints codec that carries wheel `slot`."""
    (c,) = [c for c in PROTO.kind("WheelSetpoints") if f"speed_{slot}" in c.signal_names]
    return c


class DriverRig:
    """One driver, its fake bus and its fake motor, stepped in lockstep."""

    def __init__(self, cfg=CFG, slot: int = 0, motor: FirstOrderMotor | None = None, **motor_kw):
        self.cfg = cfg
        self.slot = slot
        self.node_id = cfg.wheels[slot].node_id
        self.bus = recording_bus()
        self.motor = motor or FirstOrderMotor.from_motor(cfg.wheel_motor(slot), **motor_kw)
        self.drv = MotorDriver(cfg, slot, self.bus, self.motor)
        self.dt = 1.0 / cfg.drivers.loop_rate_hz
        self.k = 0
        self.fb = PROTO.node("DriverFeedback", self.node_id)
        self.hb = PROTO.node("DriverHeartbeat", self.node_id)
        self.sp_packed = packed_codec(slot)
        self.sp_wheel = PROTO.node("WheelSetpoint", self.node_id)

    @property
    def t(self) -> float:
        return self.k * self.dt

    # -- frames --------------------------------------------------------------------------------
    def setpoint(self, speed: float, torque: float = 0.0, mode: str | None = None) -> None:
        mode = mode or self.cfg.bus.protocol.setpoints
        if mode == "packed":
            c = self.sp_packed
            vals = {n: 0.0 for n in c.signal_names}
            vals[f"speed_{self.slot}"] = speed
            vals[f"torque_{self.slot}"] = torque
            self.bus.inject(c.message(vals, timestamp=self.t))
        else:
            self.bus.inject(self.sp_wheel.message({"speed": speed, "torque": torque}, timestamp=self.t))

    def command(self, name: str | int, node: int | None = None) -> None:
        value = PROTO.value("DriverCommand", "command", name) if isinstance(name, str) else name
        self.bus.inject(PROTO["DriverCommand"].message(
            {"node": self.node_id if node is None else node, "command": value}, timestamp=self.t))

    def estop(self) -> None:
        self.bus.inject(PROTO["EStop"].message({"source": 0}, timestamp=self.t))

    # -- time ----------------------------------------------------------------------------------
    def step(self, n: int = 1, speed: float | None = None, torque: float = 0.0, each=None) -> None:
        for _ in range(n):
            self.motor.step(self.dt)
            self.k += 1
            if speed is not None:
                self.setpoint(speed, torque)
            t = self.t
            self.drv.poll(t)
            self.drv.tick(t)
            if each is not None:
                each(self)

    def run(self, seconds: float, **kw) -> None:
        self.step(round(seconds / self.dt), **kw)

    def run_until(self, cond, max_s: float, **kw) -> float:
        """Step until cond(rig) holds; return the time it first held (fail after max_s)."""
        for _ in range(round(max_s / self.dt)):
            self.step(**kw)
            if cond(self):
                return self.t
        raise AssertionError(f"condition not met within {max_s} s (state {self.drv.state_name}, "
                             f"errors {self.drv.errors})")

    def enable(self, speed: float = 0.0, settle_s: float = 0.0) -> None:
        self.command("ENABLE")
        self.step(speed=speed)
        assert self.drv.enabled
        if settle_s:
            self.run(settle_s, speed=speed)

    # -- observations --------------------------------------------------------------------------
    def feedback(self) -> list[dict]:
        return self.bus.decoded(self.fb)

    def heartbeats(self) -> list[dict]:
        return self.bus.decoded(self.hb)

    def bit(self, name: str) -> int:
        return self.drv.error_bits[name]


# ================================================================================ the whole firmware
_ids = itertools.count()


class LockstepRobot:
    """The firmware of one robot on one bus, with first-order motors as the plant."""

    def __init__(self, backend: str, cfg=CFG):
        self.cfg = cfg
        self.clock = SimClock()
        self.channel = f"fw-e2e-{next(_ids)}"
        self.backend = backend
        self.buses: list[can.BusABC] = []
        n = len(cfg.wheels)
        self.motors = [FirstOrderMotor.from_motor(cfg.wheel_motor(i)) for i in range(n)]
        self.drivers = [MotorDriver(cfg, i, self._bus(), self.motors[i]) for i in range(n)]
        self.ctl = MotionController(cfg, self._bus())
        self.host = self._bus()
        self.sched = Scheduler(self.clock)
        self._last_plant = 0.0
        self.sched.add("plant", cfg.plant.step_s, self._plant)
        for i, d in enumerate(self.drivers):
            self.sched.add_node(d, 1.0 / cfg.drivers.loop_rate_hz, name=f"driver{i}")
        self.sched.add_node(self.ctl, 1.0 / cfg.controller.loop_rate_hz)
        self.sched.add("host", 1.0 / cfg.bus.protocol.command_rate_hz, self._host)
        self.sched.add("truth", 1.0 / cfg.controller.loop_rate_hz, self._truth)
        self.twist = None
        self.seq = 0
        # "truth": the pose the wheels' true angles give, integrated every ms
        self.true_pose = (0.0, 0.0, 0.0)
        self._true_angles = None
        self.cmd_pose = (0.0, 0.0, 0.0)
        self.kin = cfg.kinematics()

    def _bus(self) -> can.BusABC:
        if self.backend == "lockstep":
            b = can.Bus(interface="lockstep", channel=self.channel, clock=self.clock.now,
                        bitrate=self.cfg.bus.bitrate)
        else:
            b = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        self.buses.append(b)
        return b

    def shutdown(self):
        for b in self.buses:
            b.shutdown()

    def _plant(self, now):
        dt = now - self._last_plant
        self._last_plant = now
        if dt > 0.0:
            for m in self.motors:
                m.step(dt)

    def wheel_angles(self):
        """True wheel angles in the wheel convention (the driver applies `inverted` at the port)."""
        return [m.angle_rad * (-1.0 if w.inverted else 1.0) for m, w in zip(self.motors, self.cfg.wheels)]

    def _truth(self, now):
        a = self.wheel_angles()
        if self._true_angles is not None:
            d = [x - y for x, y in zip(a, self._true_angles)]
            self.true_pose = integrate_pose(*self.true_pose, *self.kin.fk(d), 1.0)
        self._true_angles = a
        self.cmd_pose = integrate_pose(*self.cmd_pose, *self.ctl.cmd_twist, 1.0 / self.cfg.controller.loop_rate_hz)

    def _host(self, now):
        if self.twist is not None:
            self.seq = (self.seq + 1) % 256
            vx, vy, wz = self.twist
            self.host.send(PROTO["TwistCommand"].message({"vx": vx, "vy": vy, "wz": wz, "seq": self.seq}))

    def command(self, name):
        self.host.send(PROTO["ControllerCommand"].message({"command": name}))

    def estop(self):
        self.host.send(PROTO["EStop"].message({"source": 0}))

    def run(self, dt):
        self.sched.run_for(dt)
