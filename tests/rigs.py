"""The rigs the node tests share: the nodes (or the whole firmware) on a bus, in process under a
simulated clock or as `holocart` processes on a real bus.

In process (exact timings, a SimClock and the real Scheduler):
- `ControllerRig`: the motion controller, `FakeDrivers` for every wheel and a host, on one
  RecordingBus.
- `DriverRig`: one motor driver on a RecordingBus with a FirstOrderMotor behind its port, stepped
  by hand at drivers.loop_rate_hz as the scheduler would.
- `LockstepRobot`: the controller and one MotorDriver per wheel on one lockstep (or `virtual`) bus,
  first-order motors as the plant.
- config helpers (`with_controller`, `with_drivers`, `with_setpoints`) on the reference robot `CFG`,
  and the DBC names the tests read frames with (`PROTO`, `ST`, `FAULT_BIT`, ...).

As processes (the `holocart drivers` / `holocart controller` commands, unchanged):
- `NodeProcesses`: spawns them with their logs in the test's folder, stops them by signal, fails
  the test when one dies unasked, runs host tools (`cli("twist", ...)`), closes what still runs.
- `VcanRig`: those on a SocketCAN channel, read back from `candump -L` (`Capture`, with the
  kernel timestamps); `RemoteRig`: those through a python-can-remote server on 127.0.0.1, read
  back by a python-can client of the test. Both robots are `PROC_CFG`: the reference robot with
  the `PROC_OVERRIDES` for a slow shared machine (User-Mode Linux; websockets through Python
  threads), which every node process gets as `PROC_NODE_ARGS`. No fixed sleeps: every wait polls
  what was read against a deadline.

Every RecordingBus an in-process rig opens comes from `recording_bus()`; `close_buses()` shuts them
down (tests/conftest.py does after every test). The fixtures are in tests/conftest.py: `make_rig`
and `rig` (driver rigs), `vcan_rig` (a VcanRig on vcan0), `remote_rig` (a RemoteRig).
"""

from __future__ import annotations

import bisect
import itertools
import math
import signal
import subprocess
import struct
import sys
import time
from collections.abc import Callable
from pathlib import Path

import can
import canopen
import pytest
from fakes import FirstOrderMotor, RecordingBus
from vcan_tools import CANDUMP_LINE, can_utils, holocart_cmd

from holocart.bus import djiesc
from holocart.bus.codec import protocol
from holocart.firmware.config import load_robot
from holocart.firmware.controller.node import MotionController
from holocart.firmware.driver.node import MotorDriver
from holocart.firmware.model.kinematics import integrate_pose
from holocart.firmware.runtime.clock import SimClock
from holocart.firmware.runtime.scheduler import Scheduler
from holocart.sim.bench.host import TwistSender

__all__ = ["PROTO", "ROOT", "CONFIGS", "CONFIG", "CFG", "D", "DT", "BROADCAST", "FEEDBACK", "ST", "ST_STATE",
           "FAULT_BIT", "FB_STATE", "DRV_ERR", "SETPOINT_FRAMES",
           "with_controller", "with_drivers", "with_setpoints", "recording_bus", "close_buses",
           "FakeDrivers", "ControllerRig", "packed_codec", "DriverRig", "LockstepRobot",
           "UML_OVERRIDES", "UML_CFG", "UML_NODE_ARGS", "UML_REPORT_TICKS", "REMOTE_OVERRIDES", "REMOTE_CFG",
           "node_args", "holocart_cmd", "NodeProcesses", "Capture", "VcanRig", "first_state", "last_frame_time",
           "controller_ticks", "RemoteRig"]

PROTO = protocol()
ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
CONFIG = CONFIGS / "mecanum4.yaml"   # the reference robot
CFG = load_robot(CONFIG)             # slot 0: node 1; slot 1: node 2, inverted
D = CFG.drivers
DT = 1.0 / D.loop_rate_hz
#: DriverCommand.node value addressing every driver (VAL_ table of DriverCommand.node)
BROADCAST = PROTO.names("DriverCommand", "node")["ALL"]

# ---------------------------------------------------------------------- DBC names the tests read
#: DriverFeedback frame names of the reference robot's wheels, in slot order
FEEDBACK = [PROTO.node("DriverFeedback", w.node_id).name for w in CFG.wheels]
ST = PROTO["ControllerState"]
ST_STATE = {name: v for v, name in PROTO.choices(ST.name, "state").items()}
FAULT_BIT = PROTO.flags(ST.name, "fault")
FB_STATE = {name: v for v, name in PROTO.choices(FEEDBACK[0], "state").items()}
DRV_ERR = PROTO.flags(FEEDBACK[0], "error")
#: the packed setpoint frames the reference robot's controller sends, and the wheel slots in each
SETPOINT_FRAMES = {
    c.name: sorted(int(s.rpartition("_")[2]) for s in c.signal_names if s.startswith("speed_"))
    for c in PROTO.kind("WheelSetpoints")
    if any(int(s.rpartition("_")[2]) < len(CFG.wheels) for s in c.signal_names if s.startswith("speed_"))
}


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

    def __init__(self, cfg=CFG, tau_s: float = 0.0, drivers: bool = True, first=(), **ctl):
        """first: (name, period_s, fn(rig, now)) tasks registered before everything else; ctl:
        MotionController keyword arguments."""
        self.cfg = cfg
        self.bus = recording_bus()
        self.ctl = MotionController(cfg, self.bus, **ctl)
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


# ================================================================================ the nodes as processes
#: config overrides for the node processes on a slow shared machine (User-Mode Linux: ~270 us per
#: python-can frame syscall, one CPU for every process): 100 Hz loops with plain sleeps
#: (``--spin-us 0``), a plant step to match, and supervision timeouts that a scheduling hiccup of a
#: starting process cannot trip (the feedback-timeout test checks the FAULT against the value)
UML_OVERRIDES = {
    "controller.loop_rate_hz": 100,
    "drivers.loop_rate_hz": 100,
    "drivers.feedback_rate_hz": 100,
    "controller.odometry_rate_hz": 50,
    "controller.state_rate_hz": 50,
    "plant.step_s": 0.005,
    "controller.feedback_timeout_s": 0.2,
    "drivers.watchdog_timeout_s": 0.3,
    # a coarser encoder: a driver's 16-bit counter then bridges the 50-200 ms stalls a loaded UML
    # makes (drivers.py loop overrun: at 4096 counts per motor turn only 54 ms can be unwrapped)
    "motor.encoder_cpr": 512,
}
#: the same through a python-can-remote server (every frame crosses a websocket to the server and
#: back out to each other client, in Python threads) on a busy host: the supervision timeouts
#: (0.5 s, 0.6 s) longer still, since that test needs the fault when the drivers die only
REMOTE_OVERRIDES = {**UML_OVERRIDES, "controller.feedback_timeout_s": 0.5, "drivers.watchdog_timeout_s": 0.6}


def node_args(overrides: dict) -> list[str]:
    """The arguments every node process gets: the `--set` overrides, plain sleeps, and a pause over
    host stalls longer than 2 loop periods (`--max-gap-ms`; the drivers' default): a loaded host
    stalls every process at once, and a world that runs its physics through the stall on stale
    currents (or a controller that sees its feedback stop) is the host's doing."""
    return [a for k, v in overrides.items() for a in ("--set", f"{k}={v}")] + ["--spin-us", "0", "--max-gap-ms", "20"]


UML_CFG = load_robot(CONFIG, [f"{k}={v}" for k, v in UML_OVERRIDES.items()])
UML_NODE_ARGS = node_args(UML_OVERRIDES)
REMOTE_CFG = load_robot(CONFIG, [f"{k}={v}" for k, v in REMOTE_OVERRIDES.items()])
#: how many controller ticks (counted on the wire, see controller_ticks) may pass from the tick
#: that detects a fault to the ControllerState frame that shows it, on UML_CFG: one state period
#: in ticks, plus one for the order of the frames within a tick
UML_REPORT_TICKS = round(UML_CFG.controller.loop_rate_hz / UML_CFG.controller.state_rate_hz) + 1

DEADLINE_S = 30.0           # any single wait (node start-up inside UML takes a few seconds)
POLL_S = 0.05               # polling interval of the waits


def poll_until(what: str, read: Callable[[], None], pred: Callable[[], object], alive: Callable[[], None],
               timeout: float, count: Callable[[], int], pause_s: float = POLL_S):
    """read(), then pred(), until pred() is truthy; return its value. Fails the test (one line) when
    a process died (alive()) or after `timeout` s. pause_s: between two reads (0 for a read that
    itself waits for frames)."""
    deadline = time.monotonic() + timeout
    while True:
        read()
        got = pred()
        if got:
            return got
        alive()
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout} s waiting for {what} ({count()} frames read)", pytrace=False)
        if pause_s:
            time.sleep(pause_s)


class NodeProcesses:
    """Node processes and host tools of one test, each with its log in `tmp`; `close()` ends
    whatever still runs. A process that exits without `stop()` fails the test at the next wait."""

    #: the robot config overrides every node process gets
    overrides: dict = UML_OVERRIDES

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}
        self.stopped: set[str] = set()   # processes the test ended on purpose

    def spawn(self, name: str, argv: list[str], stdout: Path | int | None = None) -> subprocess.Popen:
        """Start `argv` as `name`: stdout and stderr to its log, or stdout to a file (`Path`) or a
        pipe (subprocess.PIPE) and stderr to the log."""
        log = self.tmp / f"{name}.log"
        self.logs[name] = log
        with open(log, "ab") as err:
            if isinstance(stdout, Path):
                with open(stdout, "wb") as out:
                    p = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out, stderr=err, cwd=ROOT)
            elif stdout is None:
                p = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=err, stderr=subprocess.STDOUT, cwd=ROOT)
            else:
                p = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=stdout, stderr=err, cwd=ROOT)
        self.procs[name] = p
        return p

    def spawn_nodes(self, bus: str, drivers: bool = True, controller_sets: tuple[str, ...] = ()) -> None:
        """`holocart drivers` (unless drivers=False) and `holocart controller` on `bus`.
        controller_sets: more `--set` overrides for the controller alone."""
        args = node_args(self.overrides)
        if drivers:
            self.spawn("drivers", holocart_cmd() + ["drivers", str(CONFIG), "--bus", bus] + args)
        extra = [a for s in controller_sets for a in ("--set", s)]
        self.spawn("controller", holocart_cmd() + ["controller", str(CONFIG), "--bus", bus] + args + extra)

    def output(self, name: str) -> str:
        try:
            return self.logs[name].read_text(errors="replace")
        except (KeyError, OSError):
            return ""

    def check_alive(self) -> None:
        for name, p in self.procs.items():
            if p.poll() is not None and name not in self.stopped:
                pytest.fail(f"{name} exited with {p.returncode}:\n{self.output(name)[-3000:]}", pytrace=False)

    def cli(self, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
        """Run `holocart ARGS` to its end; it must succeed without a traceback."""
        r = subprocess.run(holocart_cmd() + list(args), stdin=subprocess.DEVNULL, capture_output=True,
                           text=True, timeout=timeout, cwd=ROOT)
        assert r.returncode == 0, f"holocart {' '.join(args)} -> {r.returncode}:\n{r.stdout}\n{r.stderr}"
        assert "Traceback" not in r.stderr, r.stderr
        return r

    def stop(self, name: str, sig: int = signal.SIGTERM, timeout: float = 20.0) -> int:
        """Signal one process and wait for it; returns its exit code."""
        p = self.procs[name]
        self.stopped.add(name)
        if p.poll() is None:
            p.send_signal(sig)
            try:
                p.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
                pytest.fail(f"{name} did not stop within {timeout} s of signal {sig}", pytrace=False)
        return p.returncode

    def close(self) -> None:
        """End every process that still runs (SIGINT for candump, which flushes on it; SIGTERM else)."""
        for name, p in self.procs.items():
            if p.poll() is None:
                p.send_signal(signal.SIGINT if name == "candump" else signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            if p.stdout is not None:
                p.stdout.close()


# --------------------------------------------------------------------------- on SocketCAN (vcan0)
class Capture:
    """`candump -L` output (a file, read incrementally): frames as (kernel timestamp, id, data)."""

    def __init__(self, path: Path, alive: Callable[[], None]):
        self.path = path
        self.alive = alive          # raises (pytest.fail) if a process of the rig died
        self.count = 0
        self.by_id: dict[int, tuple[list[float], list[bytes]]] = {}   # id -> (timestamps, data)
        self.bad_lines: list[str] = []
        self._f = None
        self._buf = b""

    def update(self) -> None:
        if self._f is None:
            if not self.path.exists():
                return
            self._f = open(self.path, "rb")
        chunk = self._f.read()
        if not chunk:
            return
        lines = (self._buf + chunk).split(b"\n")
        self._buf = lines.pop()
        for raw in lines:
            line = raw.decode(errors="replace")
            m = CANDUMP_LINE.match(line)
            if m is None:
                if line.strip():
                    self.bad_lines.append(line)
                continue
            ts, data = self.by_id.setdefault(int(m.group(3), 16), ([], []))
            ts.append(float(m.group(1)))
            data.append(bytes.fromhex(m.group(4)))
            self.count += 1

    def close(self) -> None:
        if self._f is not None:
            self.update()
            self._f.close()
            self._f = None

    def decoded(self, name: str, after: float = -1.0, before: float = math.inf) -> list[tuple[float, dict]]:
        """(timestamp, {signal: value}) of every `name` frame with after < timestamp < before."""
        c = PROTO[name]
        ts, data = self.by_id.get(c.frame_id, ((), ()))
        out = []
        for i in range(bisect.bisect_right(ts, after), bisect.bisect_left(ts, before)):
            assert len(data[i]) == c.length, f"{name} frame with {len(data[i])} bytes at {ts[i]}"
            out.append((ts[i], c.decode(data[i])))
        return out

    def wait_for(self, what: str, pred: Callable[[], object], timeout: float = DEADLINE_S):
        """Poll the capture until pred() is truthy; return its value; fail after timeout."""
        return poll_until(what, self.update, pred, self.alive, timeout, lambda: self.count)


def first_state(cap: Capture, after: float, pred: Callable[[dict], bool]):
    """First ControllerState frame after `after` that satisfies pred, or None."""
    return next(((t, v) for t, v in cap.decoded(ST.name, after=after) if pred(v)), None)


def last_frame_time(cap: Capture, name: str) -> float | None:
    got = cap.decoded(name)
    return got[-1][0] if got else None


def controller_ticks(cap: Capture, t0: float, t1: float) -> int:
    """Controller ticks in (t0, t1), counted on the wire: every tick sends one frame of each
    setpoint group. A late or stalled controller skips slots and sends fewer, so a bound on this
    count is a bound on the controller's own ticks, not on this machine's speed."""
    return len(cap.decoded(next(iter(SETPOINT_FRAMES)), t0, t1))


class VcanRig(NodeProcesses):
    """candump, the node processes (UML_CFG) and the host tools on one SocketCAN channel; the
    capture is `cap`."""

    overrides = UML_OVERRIDES

    def __init__(self, channel: str, tmp: Path):
        super().__init__(tmp)
        self.channel = channel
        self.bus = f"socketcan:{channel}"
        self.cap = Capture(tmp / "capture.log", self.check_alive)

    def start(self, drivers: bool = True, controller_sets: tuple[str, ...] = ()) -> None:
        """candump, then the nodes; returns once the capture shows each node's periodic frames.
        controller_sets: more `--set` overrides for the controller alone."""
        self.spawn("candump", [can_utils("candump"), "-L", self.channel], stdout=self.cap.path)
        self.spawn_nodes(self.bus, drivers, controller_sets)
        need = [ST.name, *SETPOINT_FRAMES] + (FEEDBACK if drivers else [])
        ids = {PROTO[n].frame_id for n in need}
        self.cap.wait_for(f"the nodes' frames {need}", lambda: ids <= self.cap.by_id.keys())

    def stop_capture(self) -> None:
        if "candump" in self.procs:
            rc = self.stop("candump", signal.SIGINT)  # candump flushes its output on SIGINT
            assert rc == 0, f"candump exited with {rc}: {self.output('candump')}"
        self.cap.close()
        assert not self.cap.bad_lines, f"unparsed candump lines: {self.cap.bad_lines[:5]}"

    def close(self) -> None:
        super().close()
        self.cap.close()


# ------------------------------------------------------------------ through python-can-remote
#: a python-can-remote server on 127.0.0.1 (a free port, which it prints once it listens) in front
#: of a python-can virtual bus
REMOTE_SERVER = """\
from can_remote import RemoteServer
server = RemoteServer("127.0.0.1", 0, interface="virtual", channel="holocart-remote", ignore_config=True)
print(server.server_port, flush=True)
server.serve_forever()
"""


class RemoteRig(NodeProcesses):
    """A python-can-remote server standing for the machine that owns the bus, the node processes
    (REMOTE_CFG) as its clients, and this test's own client reading OdomPose and ControllerState."""

    overrides = REMOTE_OVERRIDES
    deadline_s = 60.0

    def __init__(self, tmp: Path):
        super().__init__(tmp)
        self.url = ""
        self.bus = ""
        self.client: can.BusABC | None = None
        self.odom: list[dict] = []
        self.states: list[dict] = []
        self.seen: set[int] = set()
        self.count = 0

    def start_server(self) -> str:
        """The server; returns its ws://127.0.0.1:PORT/ url (also in .url, and .bus as a --bus spec)."""
        p = self.spawn("server", [sys.executable, "-c", REMOTE_SERVER], stdout=subprocess.PIPE)
        line = p.stdout.readline().decode().strip()     # the server says its port once it listens
        assert line.isdigit(), f"server did not start: {line!r} {self.output('server')}"
        self.url = f"ws://127.0.0.1:{int(line)}/"
        self.bus = f"remote:{self.url}"
        return self.url

    def start(self) -> None:
        """The server, the nodes, then this test's client; returns once the client has read
        ControllerState and every driver's feedback."""
        self.start_server()
        self.spawn_nodes(self.bus)
        self.client = can.Bus(interface="remote", channel=self.url, ignore_config=True)
        fb = {PROTO[n].frame_id for n in FEEDBACK}
        self.wait_for("ControllerState and every driver's feedback", lambda: ST.frame_id in self.seen and fb <= self.seen)

    def pump(self, budget_s: float = 0.05) -> None:
        """Read what the bus carries, for at most `budget_s` (frames never stop coming)."""
        odom = PROTO["OdomPose"]
        end = time.monotonic() + budget_s
        while time.monotonic() < end:
            msg = self.client.recv(0.02)
            if msg is None:
                return
            self.count += 1
            self.seen.add(msg.arbitration_id)
            if msg.arbitration_id == odom.frame_id:
                self.odom.append(odom.decode(bytes(msg.data)))
            elif msg.arbitration_id == ST.frame_id:
                self.states.append(ST.decode(bytes(msg.data)))

    def wait_for(self, what: str, pred: Callable[[], object], timeout: float | None = None):
        """Read the bus until pred() is truthy; return its value; fail after timeout."""
        return poll_until(what, self.pump, pred, self.check_alive, timeout or self.deadline_s, lambda: self.count,
                          pause_s=0.0)

    def close(self) -> None:
        if self.client is not None:
            self.client.shutdown()
            self.client = None
        super().close()


# --- the emulated CiA 402 drive, frame by frame --------------------------------------------

#: the emulated CiA 402 drive of tests/test_cia402_drive.py: wheel 0 of mecanum4_cia402, node 1, and its COB-IDs
CIA402_CFG = ROOT / "configs" / "mecanum4_cia402.yaml"
CIA402_NODE = 1
(CIA402_HB, CIA402_SDO_RX, CIA402_SDO_TX, CIA402_TPDO1, CIA402_TPDO2, CIA402_RPDO1,
 CIA402_EMCY) = 0x701, 0x601, 0x581, 0x181, 0x281, 0x201, 0x081


def can_frame(can_id: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


class Cia402DriveRig:
    """One emulated drive (wheel 0, node 1) stepped at 1 kHz; `step(*frames)` delivers frames,
    polls and ticks; `sent(id)` lists what the drive sent with that id."""

    def __init__(self, *sets: str):
        self.cfg = load_robot(CIA402_CFG, list(sets))
        self.bus = RecordingBus()
        self.motor = FirstOrderMotor.from_motor(self.cfg.wheel_motor(0))
        self.drv = MotorDriver(self.cfg, 0, self.bus, self.motor)
        self.wire = self.drv.wire
        self.t = 0.0
        self.log: list[can.Message] = []

    def step(self, *frames: can.Message, n: int = 1) -> None:
        for k in range(n):
            self.bus.inject(*(frames if k == 0 else ()))
            self.motor.step(0.001)
            self.drv.poll(self.t)
            self.drv.tick(self.t)
            self.log += self.bus.take()
            self.t = round(self.t + 0.001, 9)

    def sent(self, can_id: int) -> list[can.Message]:
        return [m for m in self.log if m.arbitration_id == can_id]

    def sdo_write(self, index: int, sub: int, data: bytes) -> bytes:
        cmd = 0x23 | ((4 - len(data)) << 2)
        self.step(can_frame(CIA402_SDO_RX, struct.pack("<BHB", cmd, index, sub) + data.ljust(4, b"\0")))
        return bytes(self.sent(CIA402_SDO_TX)[-1].data)

    def sdo_read(self, index: int, sub: int = 0) -> int:
        self.step(can_frame(CIA402_SDO_RX, struct.pack("<BHB4x", 0x40, index, sub)))
        r = bytes(self.sent(CIA402_SDO_TX)[-1].data)
        assert r[0] & 0xE0 == 0x40, f"SDO upload 0x{index:04X}:{sub} answered {r.hex()}"
        return struct.unpack_from("<I", r, 4)[0]

    def start(self) -> None:
        self.step(can_frame(0, bytes((0x01, CIA402_NODE))))

    def rpdo(self, cw: int, velocity: int = 0) -> None:
        self.step(can_frame(CIA402_RPDO1, struct.pack("<Hi", cw, velocity)))

    def sync(self, n: int = 1) -> None:
        for _ in range(n):
            self.step(can_frame(0x080))

    def statusword(self) -> int:
        return struct.unpack_from("<H", self.sent(CIA402_TPDO1)[-1].data)[0]


# --- the DJI controller client against synthesized ESCs ------------------------------------------

DJI_CONFIG = ROOT / "configs" / "mecanum4_dji.yaml"
DJI_MS = 1e-3


class DjiControllerRig:
    """A MotionController on a RecordingBus (mecanum4_dji), a host that talks to it, and four
    synthesized ESCs whose rotors turn at given speeds (rev/s, motor direction), stepped at 1 kHz."""

    def __init__(self, *sets: str):
        self.cfg = load_robot(DJI_CONFIG, list(sets))
        self.bus = RecordingBus()
        self.ctl = MotionController(self.cfg, self.bus)
        rig = self

        class ToController(can.BusABC):
            def __init__(self):
                super().__init__(channel="host")

            def send(self, msg, timeout=None):
                rig.bus.inject(msg)

            def _recv_internal(self, timeout):
                return None, False

        self.host = TwistSender(ToController(), self.cfg)
        self.rev_s = [0.0] * 4
        self.turns = [0.1 * i for i in range(4)]
        self.silent: set[int] = set()
        self.t = 0.0

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            for i, w in enumerate(self.cfg.wheels):
                self.turns[i] += self.rev_s[i] * DJI_MS
                if i not in self.silent:
                    c = djiesc.feedback_codec("c620", w.node_id)
                    angle = math.floor(self.turns[i] * 8192) % 8192
                    self.bus.inject(c.message_seq([angle, self.rev_s[i] * 60, 0.0, 30]))
            self.ctl.poll(self.t)
            self.ctl.tick(self.t)
            self.t = round(self.t + DJI_MS, 9)

    def currents(self, fid: int = 0x200) -> list[tuple[float, ...]]:
        c = self.ctl.proto.by_id(fid)
        assert c is not None
        return [c.decode_seq(m.data) for m in self.bus.sent_with_id(fid)]


# --- a plain python `canopen` CiA 402 device, and holocart's master in front of it -------------

class PlainCia402Device:
    """A CiA 402 velocity drive as its application would be written on python `canopen` (2.4.1)
    alone: a `canopen.LocalNode` from the EDS, nothing of holocart's drive code. The library gives
    the object dictionary, the SDO server, NMT states and the EMCY producer; what it leaves to the
    application (design notes 2.5) is done here, from `poll(now)`, the device's own loop (no
    threads, no wall clock):

    - a boot-up at power-on and once per reset (communication: the 0x1000..0x1FFF objects back to
      the EDS; node: all of them and the power state machine), then PRE-OPERATIONAL; heartbeats
      at 0x1017 (restarted when it is written);
    - on NMT start the PDOs as the master configured them, read back through the library's own
      PDO maps (`rpdo.read()` / `tpdo.read()` upload from the node's data_store, EDS values
      underneath): a received RPDO is written into the object dictionary (synchronous ones,
      transmission type 0..240, at the next SYNC), TPDOs of types 1..240 go out every n-th SYNC;
    - the power state machine of CiA 402 (IEC 61800-7-201, its table of commands and transitions,
      `TABLE`) on every controlword write, the fault reset on the rising edge of bit 7; the quick
      stop finishes at the SYNC after a TPDO showed it, as 0x605A says (0..4: then SWITCH ON
      DISABLED; 5..8: it stays);
    - 0x606C echoes the target velocity 0x60FF while OPERATION ENABLED (else 0), 0x6061 echoes
      0x6060; `fault(code)` is a device fault: FAULT REACTION ACTIVE with an EMCY, FAULT one SYNC
      after a TPDO showed it; the fault reset sends the error reset EMCY.

    `controlwords` / `states` log what the device was told and where it went, with `poll`'s time."""

    #: statusword per state (CiA 402: the bits of mask 0x6F / 0x4F), remote (bit 9) set
    STATUSWORD = {"NOT READY TO SWITCH ON": 0x0000, "SWITCH ON DISABLED": 0x0040, "READY TO SWITCH ON": 0x0031,
                  "SWITCHED ON": 0x0033, "OPERATION ENABLED": 0x0037, "QUICK STOP ACTIVE": 0x0017,
                  "FAULT REACTION ACTIVE": 0x001F, "FAULT": 0x0008}
    REMOTE = 0x0200
    #: device control commands: (mask, value) of controlword bits 7, 3, 2, 1, 0 (CiA 402's table)
    COMMANDS = (("shutdown", 0x87, 0x06), ("switch on", 0x8F, 0x07), ("enable operation", 0x8F, 0x0F),
                ("disable voltage", 0x82, 0x00), ("quick stop", 0x86, 0x02))
    #: (state, command) -> state: CiA 402 transitions 2..12 and 16 ("switch on" in OPERATION
    #: ENABLED is "disable operation", 5; "enable operation" in READY TO SWITCH ON is 3 + 4)
    TABLE = {
        ("SWITCH ON DISABLED", "shutdown"): "READY TO SWITCH ON",                       # 2
        ("READY TO SWITCH ON", "switch on"): "SWITCHED ON",                             # 3
        ("READY TO SWITCH ON", "enable operation"): "OPERATION ENABLED",                # 3 + 4
        ("READY TO SWITCH ON", "disable voltage"): "SWITCH ON DISABLED",                # 7
        ("READY TO SWITCH ON", "quick stop"): "SWITCH ON DISABLED",                     # 7
        ("SWITCHED ON", "enable operation"): "OPERATION ENABLED",                       # 4
        ("SWITCHED ON", "shutdown"): "READY TO SWITCH ON",                              # 6
        ("SWITCHED ON", "disable voltage"): "SWITCH ON DISABLED",                       # 10
        ("SWITCHED ON", "quick stop"): "SWITCH ON DISABLED",                            # 10
        ("OPERATION ENABLED", "switch on"): "SWITCHED ON",                              # 5
        ("OPERATION ENABLED", "shutdown"): "READY TO SWITCH ON",                        # 8
        ("OPERATION ENABLED", "disable voltage"): "SWITCH ON DISABLED",                 # 9
        ("OPERATION ENABLED", "quick stop"): "QUICK STOP ACTIVE",                       # 11
        ("QUICK STOP ACTIVE", "disable voltage"): "SWITCH ON DISABLED",                 # 12
    }

    def __init__(self, channel: str, eds: str | Path, node_id: int = 1):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.net = canopen.Network(self.bus)
        self.node = canopen.LocalNode(node_id, str(eds))
        self.node._write_callbacks.remove(self.node.nmt.on_write)   # (no heartbeat thread)
        self.net.add_node(self.node)
        self.node.add_write_callback(self._on_write)
        self.net.subscribe(0x080, self._on_sync)
        self.id = node_id
        self.frames: list[can.Message] = []     # everything the device received
        self.controlwords: list[tuple[float, int]] = []
        self.states: list[tuple[float, str]] = []
        self.now = 0.0
        self._hb_next = math.inf
        self._booted = False
        self._shown = ""                                      # the state the last SYNC's TPDOs showed
        self._sync_count: dict[int, int] = {}
        self._pending: list[tuple[int, int, bytes]] = []      # synchronous RPDO data, for the next SYNC
        self._power_on()

    # --- the device's loop ---------------------------------------------------------------------
    def poll(self, now: float) -> None:
        self.now = now
        if not self._booted:                                           # power-on: boot-up, PRE-OPERATIONAL
            self._booted = True
            self._boot_up()
        while (m := self.bus.recv(0.0)) is not None:
            self.frames.append(m)
            self.net.notify(m.arbitration_id, m.data, m.timestamp)
            if m.arbitration_id == 0 and len(m.data) == 2 and m.data[1] in (0, self.id):
                self._on_nmt(m.data[0])
        if now + 1e-12 >= self._hb_next:
            self.net.send_message(0x700 + self.id, bytes((self.node.nmt._state,)))
            period = self._u(0x1017, 0) / 1000.0
            self._hb_next = self._hb_next + period if period > 0 else math.inf

    def fault(self, code: int, register: int = 0x01) -> None:
        """A fault of the device's own (transition 13), announced by EMCY."""
        self._go("FAULT REACTION ACTIVE")
        self.node.emcy.send(code, register)

    @property
    def state(self) -> str:
        return self.states[-1][1]

    def statusword(self) -> int:
        return struct.unpack("<H", self.node.get_data(0x6041, 0))[0]

    def value(self, index: int, sub: int = 0, fmt: str = "<i") -> int:
        return struct.unpack(fmt, self.node.get_data(index, sub))[0]

    # --- NMT -----------------------------------------------------------------------------------
    def _on_nmt(self, cs: int) -> None:
        store = self.node.data_store
        if cs in (0x81, 0x82):
            for index in [i for i in store if cs == 0x81 or 0x1000 <= i < 0x2000]:
                del store[index]
            if cs == 0x81:
                self._power_on()
            self._boot_up()
        elif cs == 0x01:                                               # start: the maps as configured
            self.node.rpdo.read()
            self.node.tpdo.read()
            for p in self.node.rpdo.map.values():
                if self._on_rpdo not in p.callbacks:
                    p.add_callback(self._on_rpdo)
            self._sync_count = {k: 0 for k in self.node.tpdo.map}
            self._pending.clear()

    def _boot_up(self) -> None:
        self.net.send_message(0x700 + self.id, b"\x00")
        self.node.nmt._state = 0x7F                                    # (the library stays in 0)
        period = self._u(0x1017, 0) / 1000.0
        self._hb_next = self.now + period if period > 0 else math.inf

    def _power_on(self) -> None:
        self.cw = 0
        self.target = 0
        store, d = self.node.data_store, self.node.object_dictionary
        for index, fmt in ((0x6064, "<i"), (0x6077, "<h")):            # no motor here: position, torque 0
            if index in d:
                store.setdefault(index, {})[0] = struct.pack(fmt, 0)
        if 0x6061 in d:
            store.setdefault(0x6061, {})[0] = self.node.get_data(0x6060, 0) if 0x6060 in d else b"\0"
        self.states.append((self.now, "SWITCH ON DISABLED"))           # transitions 0, 1
        self._publish()

    # --- PDOs ----------------------------------------------------------------------------------
    def _on_rpdo(self, pdo) -> None:
        if self.node.nmt.state != "OPERATIONAL" or len(pdo.data) * 8 < pdo.length:
            return
        values = [(v.index, v.subindex, bytes(v.get_data())) for v in pdo.map if v.length]
        if pdo.trans_type is not None and pdo.trans_type <= 240:
            self._pending += values
        else:
            for index, sub, data in values:
                self.node.set_data(index, sub, data)

    def _on_sync(self, _id, _data, _ts) -> None:
        if self.node.nmt.state != "OPERATIONAL":
            return
        # what finishes by itself, once a TPDO has shown the state: the fault reaction, the quick stop
        if self._shown == self.state == "FAULT REACTION ACTIVE":
            self._go("FAULT")                                          # 14
        elif self._shown == self.state == "QUICK STOP ACTIVE" and self._option() in range(0, 5):
            self._go("SWITCH ON DISABLED")                             # 12
        pending, self._pending = self._pending, []
        for index, sub, data in pending:
            self.node.set_data(index, sub, data)
        for k, p in self.node.tpdo.map.items():
            if not p.enabled or p.trans_type is None or not 1 <= p.trans_type <= 240:
                continue
            self._sync_count[k] = self._sync_count.get(k, 0) + 1
            if self._sync_count[k] % p.trans_type == 0:
                for v in p.map:
                    if v.length:
                        v.set_data(self.node.get_data(v.index, v.subindex)[:v.length // 8])
                p.transmit()
        self._shown = self.state

    # --- the power state machine -------------------------------------------------------------
    def _on_write(self, index: int, subindex: int, od, data: bytes) -> None:
        if index == 0x6040:
            self._controlword(struct.unpack("<H", data)[0])
        elif index == 0x60FF:
            self.target = struct.unpack("<i", data)[0]
            self._publish()
        elif index == 0x6060 and 0x6061 in self.node.object_dictionary:
            self.node.data_store.setdefault(0x6061, {})[0] = bytes(data)
        elif index == 0x1017:                                          # the heartbeat (re)starts
            period = int.from_bytes(data, "little") / 1000.0
            self._hb_next = self.now + period if period > 0 else math.inf

    def _controlword(self, cw: int) -> None:
        rising = bool(cw & 0x80) and not self.cw & 0x80
        self.cw = cw
        self.controlwords.append((self.now, cw))
        if self.state == "FAULT":
            if rising:                                                 # 15
                self._go("SWITCH ON DISABLED")
                self.node.emcy.reset()
            return
        cmd = next((name for name, mask, value in self.COMMANDS if cw & mask == value), None)
        nxt = self.TABLE.get((self.state, cmd))
        if self.state == "QUICK STOP ACTIVE" and cmd == "enable operation" and self._option() in range(5, 9):
            nxt = "OPERATION ENABLED"                                  # 16
        if nxt is not None:
            self._go(nxt)

    def _option(self) -> int:
        return self.value(0x605A, 0, "<h") if 0x605A in self.node.object_dictionary else 2

    def _go(self, state: str) -> None:
        if state != self.state:
            self.states.append((self.now, state))
        self._publish()

    def _publish(self) -> None:
        """The statusword and the velocity actual value from the state and the target."""
        store = self.node.data_store
        store.setdefault(0x6041, {})[0] = struct.pack("<H", self.STATUSWORD[self.state] | self.REMOTE)
        v = self.target if self.state == "OPERATION ENABLED" else 0
        store.setdefault(0x606C, {})[0] = struct.pack("<i", v)

    def _u(self, index: int, sub: int) -> int:
        return int.from_bytes(self.node.get_data(index, sub), "little")

    def close(self) -> None:
        self.bus.shutdown()


_CIA402_CHANNELS = itertools.count()


class Cia402MasterRig:
    """holocart's MotionController as the CANopen master of one `PlainCia402Device` per node of
    the robot (mecanum4_cia402 and `sets`; `nodes`: only these) and a host (`TwistSender`), on a
    python-can virtual channel of their own, stepped by hand at 1 kHz: the host's frames, the
    controller's poll and tick, then every device's poll. `wire` holds every frame on the channel
    with the step's time. Use it as a context manager (the buses are closed after)."""

    def __init__(self, *sets: str, eds: str | Path | None = None, nodes: tuple[int, ...] | None = None):
        self.cfg = load_robot(CIA402_CFG, list(sets))
        self.channel = f"cia402-master-{next(_CIA402_CHANNELS)}"
        eds = eds if eds is not None else self.cfg.drivers.cia402.eds_path()
        ids = sorted({w.node_id for w in self.cfg.wheels})
        self.devices = {n: PlainCia402Device(self.channel, eds, n) for n in ids if nodes is None or n in nodes}
        self.monitor = can.Bus(interface="virtual", channel=self.channel)
        self.bus = can.Bus(interface="virtual", channel=self.channel)
        self.ctl = MotionController(self.cfg, self.bus)
        self.host_bus = can.Bus(interface="virtual", channel=self.channel)
        self.host = TwistSender(self.host_bus, self.cfg)
        self.wire: list[tuple[float, can.Message]] = []
        self.t = 0.0
        self.k = 0
        self.twist: tuple[float, float, float] | None = None
        self._next_twist = 0.0

    def __enter__(self) -> Cia402MasterRig:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for d in self.devices.values():
            d.close()
        for b in (self.monitor, self.bus, self.host_bus):
            b.shutdown()

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            now = self.t
            if self.twist is not None and now + 1e-12 >= self._next_twist:
                self.host.send_twist(*self.twist, now=now)
                self._next_twist = now + 1.0 / self.cfg.bus.protocol.command_rate_hz
            self.ctl.poll(now)
            self.ctl.tick(now)
            for d in self.devices.values():
                d.poll(now)
            while (m := self.monitor.recv(0.0)) is not None:
                self.wire.append((now, m))
            while self.host_bus.recv(0.0) is not None:
                pass
            self.k += 1
            self.t = round(self.k * 0.001, 9)

    def run(self, seconds: float) -> None:
        self.step(round(seconds / 0.001))

    def run_until(self, what: str, pred: Callable[[], object], max_s: float) -> float:
        """Step until pred() holds (its time), or fail the test naming `what`."""
        end = self.t + max_s
        while not pred():
            if self.t > end:
                pytest.fail(f"{what}: not within {max_s} s (t={self.t:.3f}, controller {self.ctl.state_name}, "
                            f"devices {[d.state for d in self.devices.values()]})", pytrace=False)
            self.step()
        return self.t

    def command(self, name: str) -> None:
        self.host.command(name, now=self.t)

    def estop(self) -> None:
        self.host.estop(now=self.t)

    def stream(self, vx: float, vy: float, wz: float) -> None:
        self.twist = (vx, vy, wz)
        self._next_twist = self.t

    def stop_stream(self) -> None:
        self.twist = None

    def sent(self, can_id: int, after: float = -1.0) -> list[tuple[float, bytes]]:
        """(step time, data) of every frame with this id on the wire after `after`."""
        return [(t, bytes(m.data)) for t, m in self.wire if m.arbitration_id == can_id and t > after]

    def booted(self) -> bool:
        return all(p == "run" for p in self.ctl.client.counters()["phase"].values())
