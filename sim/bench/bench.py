"""The bench: one motion controller, one driver per wheel and the plant on one bus, running a scenario.

Lockstep (default): a simulated clock and the lockstep bus, deterministic and faster than real
time. Real time: the wall clock and a python-can bus from the config or `--bus` (virtual,
socketcan:vcan0, ...). Either way every frame goes through python-can bus objects; the bench
itself reads ground truth from the plant and firmware estimates from the nodes' telemetry
attributes for the report, never feeding anything back into the firmware.
"""

from __future__ import annotations

import itertools
import logging
import math
import struct
import time
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from holocart.bus.bits import frame_bits
from holocart.bus.factory import open_bus
from holocart.bus.faults import FaultInjector
from holocart.bus.lockstep import LockstepBus, get_channel, message, reset_channel
from holocart.firmware.config import ConfigError, RobotConfig
from holocart.firmware.controller.node import MotionController
from holocart.firmware.driver.node import MotorDriver
from holocart.firmware.runtime.clock import RealClock, SimClock
from holocart.firmware.runtime.realtime import RealtimeOptions, policy
from holocart.firmware.runtime.scheduler import Scheduler
from holocart.sim.bench.host import ScenarioHost
from holocart.firmware.profiles import driver_client
from holocart.sim.bench.scenario import Scenario, event_slots, fault_ids, wheel_slot
from holocart.sim.plant.plant import Plant

log = logging.getLogger(__name__)

_bench_ids = itertools.count(1)

LOAD_WINDOW_S = 0.1
#: the host policy of a lockstep run: only the cyclic collector, frozen after setup and off for the
#: run (it keeps every frame and sample it makes to the end anyway, and makes no cyclic garbage:
#: a collection would walk the growing log for nothing, ~5 % of a 6 s demo)
LOCKSTEP_GC = RealtimeOptions(collect=False)
BUS_FAULTS = ("drop", "delay", "duplicate", "corrupt", "bus_off")


def telemetry_every(controller_hz: float, telemetry_hz: float | None) -> int:
    """Controller ticks per telemetry sample for a telemetry rate (None: 1, every tick)."""
    if telemetry_hz is None:
        return 1
    k = controller_hz / telemetry_hz if telemetry_hz > 0 and math.isfinite(telemetry_hz) else 0.0
    if k < 1.0 - 1e-9 or abs(k - round(k)) > 1e-9:
        raise ValueError(f"{telemetry_hz:g} Hz is not the controller's {controller_hz:g} Hz divided "
                         f"by a whole number")
    return int(round(k))


def _plant_period(step_s: float, reader_period_s: float) -> float:
    """The plant task's period in lockstep: the period of its fastest reader when that is a whole
    number of plant steps (advance() then takes exactly the steps a task of step_s would have
    taken by each instant it is read), else the plant step itself."""
    k = round(reader_period_s / step_s)
    if k >= 1 and abs(k * step_s - reader_period_s) <= 1e-12:
        return reader_period_s
    return step_s


class WireTap:
    """Every frame on the bus, as seen by a passive listener: the log and the load figures.

    On the lockstep bus the tap is a wire monitor (`LockstepBus.set_monitor`): the channel hands
    it every frame as it completes (its frame tuple, kept as is: a can.Message is made only for
    whoever asks for `RunResult.frames`) and queues nothing for it, and the bits come from the
    channel's exact statistics. On any other bus (virtual, socketcan: real time, `sim_interface`)
    it receives frames like a node and works out each frame's length itself. Either way
    `drain(now)` books the frames that ended by `now` at `now` (the bits booked so far, kept per
    drain), and `loads(times)` works out, once, at the end, the load over the LOAD_WINDOW_S before
    each of those drain times (the frames booked at drains in (t - window, t]) and the peak: the
    same log and load figures.
    """

    def __init__(self, bus: can.BusABC, bitrate: int):
        self.bus = bus
        self.bitrate = bitrate
        self.frames: list = []   # frame tuples (lockstep) or can.Messages (any other bus)
        self.bits_total = 0      # bits booked so far
        self._booked: list[tuple[float, int]] = []   # (drain time, bits_total then), every drain
        self.peak_pct = 0.0
        self._lockstep = bus if isinstance(bus, LockstepBus) else None
        if isinstance(bus, LockstepBus):
            bus.set_monitor(self.frames.append)
            self._stats_base = bus.stats.bits   # the channel's bit count when booking started

    def restart(self) -> None:
        """The channel's statistics started over (a reset before the run): count from there."""
        if isinstance(self.bus, LockstepBus):
            self._stats_base = self.bus.stats.bits

    def drain(self, now: float) -> int:
        """Book the frames that ended by `now`; returns the bits booked so far."""
        ls = self._lockstep
        if ls is not None:
            total = ls.stats.bits - self._stats_base  # (runs the wire up to now: frames that ended)
        else:
            b = 0
            recv = self.bus.recv
            frames = self.frames
            while True:
                msg = recv(0.0)
                if msg is None:
                    break
                frames.append(msg)
                b += frame_bits(msg.arbitration_id, bytes(msg.data), msg.is_extended_id,
                                msg.is_remote_frame, msg.dlc)
            total = self.bits_total + b
        self.bits_total = total
        self._booked.append((now, total))
        return total

    def loads(self, times: np.ndarray, booked: np.ndarray) -> np.ndarray:
        """The load (%) over the LOAD_WINDOW_S before each drain time in `times`, whose bits
        booked were `booked` (drain()'s returns); sets `peak_pct`, the highest of those at or
        after the first full window (before it the load reads low)."""
        if not self._booked:
            return np.zeros(len(times))
        at = np.array(self._booked, dtype=float)
        # the bits booked by the last drain at or before t - window (none yet: 0)
        j = np.searchsorted(at[:, 0], times - LOAD_WINDOW_S, side="right") - 1
        before = np.where(j >= 0, at[np.maximum(j, 0), 1], 0.0)
        pct = 100.0 * (booked - before) / (self.bitrate * LOAD_WINDOW_S)
        full = pct[times >= LOAD_WINDOW_S - 1e-9]
        self.peak_pct = float(full.max()) if len(full) else 0.0
        return pct


@dataclass
class RunResult:
    """What a run produced: telemetry columns, frames on the wire, timings and counters.

    `wire` holds the frames as the tap kept them (lockstep frame tuples, see bus.lockstep, or
    can.Messages); `frames` is the same as can.Messages, made on first use."""

    telemetry: dict
    wire: list
    wall_s: float
    cpu_s: float                           # CPU time of this thread over the same span as wall_s
    sim_s: float
    event_times: list[float]
    bus_bits: int
    bus_load_peak_pct: float
    scheduler_stats: dict
    nodes: dict
    start_pose: tuple[float, float, float]
    overruns: int = 0
    realtime_policy: dict | None = None   # what the host granted a real-time run (firmware.realtime)
    event_slots: list | None = None       # the wheel slot each event acted on (None: no wheel)

    channel: str | None = None             # the lockstep channel the frames were heard on
    _messages: list | None = None

    @property
    def frames(self) -> list[can.Message]:
        """Every frame on the wire, in order, as can.Messages."""
        if self._messages is None:
            w = self.wire
            self._messages = [message(f, self.channel) for f in w] if w and isinstance(w[0], tuple) else list(w)
        return self._messages

    @property
    def real_time_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else math.inf


class Bench:
    """Wires controller, drivers, plant, host and a wire tap over one bus and runs a scenario."""

    def __init__(self, cfg: RobotConfig, scenario: Scenario, *, realtime: bool = False,
                 bus_spec: str | None = None, seed: int = 0, duration_s: float | None = None,
                 spin_s: float | None = None, sim_interface: str = "lockstep",
                 rt: RealtimeOptions | None = None, clock=None, telemetry_hz: float | None = None):
        """bus_spec: the bus of a real-time run (default: the lockstep bus on the wall clock, the
        wire modelled as in lockstep; a lockstep run always uses its own simulated bus).

        sim_interface: the python-can interface of a lockstep (simulated-time) run: the
        lockstep bus (default; wire time and arbitration modelled), or "virtual" to measure
        python-can's own in-process bus (frames arrive at once, no wire model).

        rt: what to ask of the host in real time (scheduling, CPU, memory, GC; see
        firmware.realtime). Default: only the GC, frozen after setup and off for the run, since
        the bench keeps every frame and sample it makes until the end of the run anyway.

        clock: the clock of a real-time run (default: a RealClock). A test gives a SimClock whose
        tasks advance it to play a machine of known speed: the real-time schedule's logic (order,
        every slot run or skipped) is then checked exactly, whatever this machine's speed.

        telemetry_hz: how often the telemetry is sampled (default: every controller tick, the full
        rate); a whole fraction of the controller's rate (1000 Hz: 500, 250, 100, ...). The bus,
        and so the bus log, does not depend on it."""
        self.cfg = cfg
        try:
            self.telemetry_every = telemetry_every(cfg.controller.loop_rate_hz, telemetry_hz)
        except ValueError as exc:
            raise ConfigError(f"telemetry rate: {exc}") from None
        self.scenario = scenario
        for ev in scenario.events:  # fail before opening anything, not at the event's time
            if ev.wheel is not None:
                self._wheel_slot(ev.wheel)
        self.realtime = realtime
        self.rt = rt if rt is not None else RealtimeOptions(collect=False)
        self.seed = seed
        self.duration_s = duration_s if duration_s is not None else scenario.duration_s
        if clock is not None:
            self.clock = clock
        elif realtime:
            self.clock = RealClock() if spin_s is None else RealClock(spin_s=spin_s)
        else:
            self.clock = SimClock()
        # the config's channel name (so logs read like the real bus), unless another bench holds it

        self.channel = cfg.bus.channel
        if (not realtime or bus_spec is None) and get_channel(self.channel) is not None:
            self.channel = f"{cfg.bus.channel}-{next(_bench_ids)}"
        self.bus_spec = bus_spec
        self.sim_interface = sim_interface
        # Bus faults act where a real one would: on each node's transceiver. Wrapping costs a
        # little per frame, so it is done only when the scenario schedules a bus fault.
        self._bus_faults = any(e.do in BUS_FAULTS for e in scenario.events)
        self.injectors: list[FaultInjector] = []
        self._buses: list[can.BusABC] = []
        self.plant = Plant(cfg, seed=seed)
        n = len(cfg.wheels)
        self.drivers = [MotorDriver(cfg, i, self._node_bus(f"driver{i}"), self.plant.ports[i]) for i in range(n)]
        # lockstep: the controller's stages untimed (wall time per stage measures no deadline in
        # simulated time); real time: timed, as `holocart controller` is
        self.controller = MotionController(cfg, self._node_bus("controller"),
                                           stage_timer=time.perf_counter_ns if realtime else None)
        self.host = ScenarioHost(scenario, self._node_bus("host"), cfg.bus.protocol.command_rate_hz, cfg)
        self.tap = WireTap(self._open("tap"), cfg.bus.bitrate)
        # a rogue node of its own (its own transceiver, no filters) for `inject` events
        self.rogue = self._open("rogue") if any(e.do == "inject" for e in scenario.events) else None
        self._rogue_drain = self.rogue is not None
        if self.rogue is not None and type(self.rogue).__name__ == "LockstepBus":
            # it listens to nothing (only a 29-bit id 0, which no one sends); filters on other
            # interfaces act inside recv(), so there the events task empties its queue instead
            self.rogue.set_filters([{"can_id": 0, "can_mask": 0x1FFFFFFF, "extended": True}])
            self._rogue_drain = False
        self._streams: list[list] = []    # [next_s, period_s, end_s, message] of periodic injects
        self.silent: set[int] = set()
        self._tel: dict[str, list] = {}
        self.event_times: list[float] = []

    # --- buses --------------------------------------------------------------------------------
    def _open(self, name: str) -> can.BusABC:
        if self.realtime and self.bus_spec is not None:  # (a lockstep spec runs on the wall clock)
            bus = open_bus(self.cfg.bus, spec=self.bus_spec, clock=self.clock.now)
        elif self.sim_interface != "lockstep":
            bus = can.Bus(interface=self.sim_interface, channel=self.channel)
        else:   # the lockstep bus, on the simulated clock, or on the wall clock in real time
            bus = can.Bus(interface="lockstep", channel=self.channel, clock=self.clock.now,
                          bitrate=self.cfg.bus.bitrate)
        self._buses.append(bus)
        return bus

    def _node_bus(self, name: str) -> can.BusABC:
        """A node's own transceiver; behind a fault injector when the scenario needs one."""
        bus = self._open(name)
        if not self._bus_faults:
            return bus
        inj = FaultInjector(bus, seed=self.seed * 1000 + len(self.injectors), clock=self.clock.now, own=False)
        self.injectors.append(inj)
        return inj

    def shutdown(self) -> None:
        for b in [*self.injectors, *self._buses]:  # injectors do not own their buses
            try:
                b.shutdown()
            except Exception:  # pragma: no cover - best effort on exit
                log.debug("bus shutdown failed", exc_info=True)

    # --- events --------------------------------------------------------------------------------
    def _wheel_slot(self, ref) -> int:
        slot = wheel_slot(ref, self.cfg)
        if slot is None:  # load_scenario(path, robot) reports this with the file and line
            raise ConfigError(f"scenario {self.scenario.name}: no wheel {ref!r} on {self.cfg.name}")
        return slot

    def _apply_event(self, ev, now: float) -> None:
        d = ev.do
        until = None if ev.for_s is None else now + ev.for_s
        if d in BUS_FAULTS:
            # the rule goes on every transceiver: each node's sends of the named ids are hit
            ids = self._event_ids(ev)
            for inj in self.injectors:
                inj.add(d, ids=ids, probability=ev.probability, delay_s=ev.delay_s, start=now, end=until)
        elif d == "driver_silent":
            self.silent.add(self._wheel_slot(ev.wheel))
            self.plant.set_motor_power(self._wheel_slot(ev.wheel), False)
        elif d == "driver_reset":
            i = self._wheel_slot(ev.wheel)
            self.drivers[i] = MotorDriver(self.cfg, i, self.drivers[i].bus, self.plant.ports[i])
            self._rebind_driver(i)
        elif d.startswith("encoder_"):
            self.plant.set_encoder_fault(self._wheel_slot(ev.wheel), d.split("_", 1)[1])
        elif d == "friction":
            self.plant.set_friction_override(ev.friction_mu)
        elif d == "estop":
            self.host.sender.estop(now)
        elif d in ("reset", "enable", "disable"):
            self.host.sender.command(d.upper(), now)
        elif d == "inject":
            if ev.setpoint_rad_s is not None:   # setpoint frames in the robot's protocol
                msgs = driver_client(self.cfg).setpoint_messages(self.cfg, event_slots(ev, self.cfg), ev.setpoint_rad_s)
            else:
                assert ev.frame_id is not None
                msgs = [can.Message(arbitration_id=ev.frame_id, data=ev.payload, is_extended_id=False)]
            for msg in msgs:
                self._inject(msg)
                if ev.period_s is not None:
                    end = math.inf if until is None else until
                    self._streams.append([now + ev.period_s, ev.period_s, end, msg])

    def _event_ids(self, ev) -> set[int] | None:
        """The ids a bus fault acts on (scenario.fault_ids)."""
        return fault_ids(ev, self.cfg)

    def _inject(self, msg: can.Message) -> None:
        assert self.rogue is not None   # (made when the scenario has inject events)
        try:
            self.rogue.send(msg)
        except (can.CanError, OSError, ValueError) as exc:  # a full queue: as on a real bus
            log.debug("inject 0x%03x failed: %s", msg.arbitration_id, exc)

    def _end_event(self, ev) -> None:
        d = ev.do
        if d == "driver_silent":
            i = self._wheel_slot(ev.wheel)
            self.silent.discard(i)
            self.plant.set_motor_power(i, True)
        elif d.startswith("encoder_"):
            self.plant.set_encoder_fault(self._wheel_slot(ev.wheel), None)
        elif d == "friction":
            self.plant.set_friction_override(None)

    # --- the run -------------------------------------------------------------------------------
    def _rebind_driver(self, i: int) -> None:
        self._driver_tasks[i] = self.drivers[i]

    def _restart_clock(self) -> None:
        """Real time starts at 0 when the tasks do; a lockstep channel on the wall clock starts
        over with it (nothing has been sent yet, only its clock read)."""

        restart = getattr(self.clock, "restart", None)
        if restart is not None:   # (a SimClock given for a test starts at 0 anyway)
            restart()
        for b in self._buses:
            if isinstance(b, LockstepBus):
                reset_channel(b.channel_name)
        self.tap.restart()

    def run(self, progress=None) -> RunResult:
        """Run the scenario to its end (or duration_s); returns telemetry and figures."""
        # in real time, first ask the host for what firmware.realtime lists; lockstep asks for
        # nothing but the collector off for the run (LOCKSTEP_GC)
        host = policy(self.rt if self.realtime else LOCKSTEP_GC)
        try:
            with host as granted:
                for w in granted.warnings if granted else ():
                    log.warning("real time: %s", w)
                sched = self._schedule(progress)
                t0 = time.perf_counter()   # (before the restart: in real time wall >= the clock's time)
                c0 = time.thread_time()
                if self.realtime:  # the scenario's t = 0 is now, not when the bench was built
                    self._restart_clock()
                    sched.start_over()   # every task from its first slot: setup is not run time
                try:
                    sched.run_until(self.duration_s)
                    tel = self._telemetry()   # (the samples' derived values: part of the run's time)
                finally:
                    wall = time.perf_counter() - t0
                    cpu = time.thread_time() - c0
        finally:
            self.shutdown()
        stats = sched.stats()
        overruns = int(sum(s.get("overruns", 0) for s in stats["tasks"].values())) if "tasks" in stats else 0
        nodes = {"controller": self.controller.counters(),
                 **{f"driver{i}": d.counters() for i, d in enumerate(self.drivers)}}
        cfg = self.cfg
        return RunResult(telemetry=tel, wire=self.tap.frames, wall_s=wall, cpu_s=cpu, sim_s=self.duration_s,
                         event_times=self.event_times, bus_bits=self.tap.bits_total,
                         bus_load_peak_pct=self.tap.peak_pct, scheduler_stats=stats, nodes=nodes,
                         start_pose=(cfg.plant.initial_pose[0], cfg.plant.initial_pose[1],
                                     math.radians(cfg.plant.initial_pose[2])),
                         overruns=overruns, realtime_policy=granted.as_dict() if self.realtime else None,
                         event_slots=[None if e.wheel is None else self._wheel_slot(e.wheel)
                                      for e in self.scenario.events],
                         channel=getattr(self.tap.bus, "channel_name", None))

    def _schedule(self, progress) -> Scheduler:
        """Every task of the run on one scheduler, in the order that makes an instant consistent."""
        cfg = self.cfg
        # On the lockstep bus each node's transceiver gets the acceptance filters of its CAN
        # controller, as on the robot: a driver sees its setpoints, commands and the e-stop, the
        # host the controller's state, not every frame (the channel applies them at delivery: a
        # filtered frame costs nothing).
        # Not on other interfaces: python-can's generic software filter drops a rejected frame
        # inside recv(timeout=0) and returns None, which would end a node's poll early.

        nodes: list[tuple[Any, can.BusABC]] = [(self.controller, self.controller.bus),
                                                *((d, d.bus) for d in self.drivers),
                                                (self.host, self.host.sender.bus)]
        for node, bus in nodes:
            inner = getattr(bus, "inner", bus)  # behind a fault injector, if any
            if isinstance(inner, LockstepBus):
                bus.set_filters(node.acceptance_filters())
        sched = Scheduler(self.clock)
        self.sched = sched
        # Tasks due at the same instant run in registration order: the plant first (physics up
        # to now), then the drivers (sample encoders, drive motors), then the controller, then
        # the host and the observers. In real time the controller goes first instead: it owns
        # the deadline, so its lateness measures the clock, not the work queued in front of it;
        # plant and drivers follow it in the same wake-up (every distinct instant costs a sleep
        # and a spin), the plant stepping up to the drivers' instant in its fixed steps.
        #
        # Lockstep runs the whole robot as one dispatch per slot where the rates allow (every
        # dispatch costs the scheduler a heap pop and push): the plant at the fastest rate that
        # reads it, stepping up to it in its fixed steps (the same steps at the same instants as
        # a task of its own step), the drivers as one row, the controller, the host, then the
        # events and the telemetry as one row, all as a cyclic task of the shortest period (each
        # row at its own rate, in this order). Same order, same frames, as tasks of their own.
        c_period = 1.0 / cfg.controller.loop_rate_hz
        d_period = 1.0 / cfg.drivers.loop_rate_hz
        rows: list[tuple[str, float, Any]] = []   # lockstep: the rows of the cyclic task
        self._driver_tasks = list(self.drivers)
        if self.realtime:
            # the drivers read the plant at the instant it was stepped to, all in one task: as
            # tasks of their own each would read a later time from the clock than the plant's
            # (see sim/bench/nodes.py DriversSide.schedule)
            sched.add_node(self.controller, c_period)
            sched.add("drivers", d_period, self._world_tick())
        else:
            ctl = self.controller
            poll, tick = ctl.poll, ctl.tick

            def controller(now: float) -> None:
                poll(now)
                tick(now)
            rows = [("plant", _plant_period(cfg.plant.step_s, min(c_period, d_period)), self.plant.advance),
                    ("drivers", d_period, self._drivers_tick()), ("controller", c_period, controller)]
        host_period = 1.0 / cfg.bus.protocol.command_rate_hz / 4
        if self.realtime:
            sched.add("host", host_period, self.host.tick)
        else:
            rows.append(("host", host_period, self.host.tick))
        pending = sorted(enumerate(self.scenario.events), key=lambda e: (e[1].at_s, e[0]))
        ends: list[tuple[float, int]] = []
        self.event_times = [e.at_s for e in self.scenario.events]
        state = {"next": 0}

        def events(now: float) -> None:
            due = now + 1e-12
            i = state["next"]
            while i < len(pending) and pending[i][1].at_s <= due:
                _, ev = pending[i]
                self._apply_event(ev, now)
                if ev.for_s is not None:
                    ends.append((ev.at_s + ev.for_s, i))
                i += 1
                state["next"] = i
            if ends:  # (most ticks: nothing started, nothing to end)
                for item in [e for e in ends if e[0] <= due]:
                    ends.remove(item)
                    self._end_event(pending[item[1]][1])
            if self._rogue_drain and self.rogue is not None:
                while self.rogue.recv(0.0) is not None:
                    pass
            if self._streams:
                for s in list(self._streams):
                    if s[2] <= due:
                        self._streams.remove(s)
                    elif s[0] <= due:
                        self._inject(s[3])
                        s[0] += s[1]

        self._init_telemetry()
        telemetry = self._telemetry_task()
        if self.realtime:
            sched.add("events", c_period, events)
            sched.add("telemetry", c_period, telemetry)
        else:
            def observers(now: float) -> None:
                events(now)
                telemetry(now)
            rows.append(("observers", c_period, observers))
            try:
                sched.add_cyclic("lockstep", rows, on_overrun=getattr(ctl, "note_overrun", None))
            except ValueError:   # rates that share no grid: a task each, in the same order
                for name, period, fn in rows:
                    on = getattr(ctl, "note_overrun", None) if name == "controller" else None
                    sched.add(name, period, fn, on_overrun=on)
        if progress is not None:
            sched.add("progress", 0.1, lambda now: progress(now, self.duration_s))
        return sched

    def _world_tick(self):
        """Real time: the plant up to now in its fixed steps, then every driver at the plant's time."""
        plant = self.plant
        drivers = self._drivers_tick()

        def tick(now: float) -> None:
            plant.advance(now)
            drivers(plant.time)
        return tick

    def _drivers_tick(self):
        """Every driver's poll and tick, in slot order, as one task (lockstep)."""
        silent = self.silent            # both mutated in place by the events
        tasks = self._driver_tasks
        slots = range(len(tasks))

        def tick(now: float) -> None:
            for i in slots:
                if i not in silent:
                    d = tasks[i]
                    d.poll(now)
                    d.tick(now)
        return tick

    # --- telemetry -----------------------------------------------------------------------------
    #: telemetry columns: one value per sample ...
    SCALAR_COLUMNS = ("t", "true_x", "true_y", "true_heading", "true_vx", "true_vy", "true_wz",
                      "odom_x", "odom_y", "odom_heading", "odom_vx", "odom_vy", "odom_wz",
                      "cmd_vx", "cmd_vy", "cmd_wz", "slip_residual", "state", "saturations",
                      "bus_load_pct")
    #: ... and one value per wheel per sample ((T, N) arrays)
    WHEEL_COLUMNS = ("setpoints", "measured_wheel_speeds", "true_wheel_speeds", "wheel_slip", "currents")

    def _init_telemetry(self) -> None:
        # one row of doubles per sample, packed as it is taken (a list of tuples would keep every
        # sample's objects alive and convert them at the end): t, the controller's scalars, its
        # setpoints and measured speeds (N each), then the plant's raw_sample(); numpy reads the
        # buffer at the end, where the columns are cut out and the plant's values derived
        n = self._n = len(self.cfg.wheels)
        self._width = 1 + len(self._ROW_SCALARS) + 2 * n + self.plant.raw_width
        self._pack = struct.Struct(f"={self._width}d").pack
        self._buf = bytearray()

    def _telemetry_task(self):
        """Every controller tick: the tap books the frames (the load figures do not depend on the
        telemetry rate), and every `telemetry_every`-th tick a sample is taken."""
        every = self.telemetry_every
        if every == 1:
            return self._sample
        sample, drain = self._sample, self.tap.drain
        ticks = itertools.count()

        def telemetry(now: float) -> None:
            if next(ticks) % every == 0:
                sample(now)
            else:
                drain(now)
        return telemetry

    #: a sample's scalars after t, in the order _sample() writes them (bus_load_pct holds the tap's
    #: bits booked by then until the end, when they become the load)
    _ROW_SCALARS = ("odom_x", "odom_y", "odom_heading", "odom_vx", "odom_vy", "odom_wz", "cmd_vx", "cmd_vy",
                    "cmd_wz", "slip_residual", "state", "saturations", "bus_load_pct")

    def _sample(self, now: float) -> None:
        booked = self.tap.drain(now)
        c = self.controller
        self._buf += self._pack(now, *c.odom_pose, *c.odom_twist, *c.cmd_twist, c.slip_residual, c.state,
                                c.saturation_events, booked, *c.wheel_setpoints, *c.wheel_speeds,
                                *self.plant.raw_sample())

    def _telemetry(self) -> dict[str, np.ndarray]:
        """The samples as columns: a float array per scalar column, (T, N) per wheel column."""
        if not self._buf:
            return {k: np.asarray([], dtype=float) for k in self.SCALAR_COLUMNS + self.WHEEL_COLUMNS}
        rows = np.frombuffer(self._buf, dtype="=f8").reshape(-1, self._width)   # (T, width)
        n = self._n
        k = 1 + len(self._ROW_SCALARS)
        x, y, heading, vx, vy, wz, speeds, slip, currents = self.plant.derive_samples(rows[:, k + 2 * n:])
        scalars = {name: rows[:, 1 + j] for j, name in enumerate(self._ROW_SCALARS)}
        scalars["bus_load_pct"] = self.tap.loads(rows[:, 0], scalars["bus_load_pct"])   # bits booked -> load
        cols = {"t": rows[:, 0], "true_x": x, "true_y": y, "true_heading": heading, "true_vx": vx,
                "true_vy": vy, "true_wz": wz, **scalars,
                "setpoints": rows[:, k:k + n], "measured_wheel_speeds": rows[:, k + n:k + 2 * n],
                "true_wheel_speeds": speeds, "wheel_slip": slip, "currents": currents}
        return {name: np.ascontiguousarray(cols[name]) for name in self.SCALAR_COLUMNS + self.WHEEL_COLUMNS}
