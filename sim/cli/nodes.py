"""Single nodes in real time, for vcan bench tests and hardware-in-the-loop rehearsals.

- `holocart controller CONFIG --bus socketcan:vcan0`: the motion controller alone;
- `holocart drivers CONFIG --bus socketcan:vcan0`: one emulated driver per wheel with the plant
  behind them (what your own controller talks to instead of the robot);
- `holocart twist VX VY WZ --bus ...`: a twist stream at the command rate (ENABLE first);
- `holocart estop --bus ...`, `holocart reset --bus ...`.
Each runs until Ctrl-C / SIGTERM or --duration.

Without --bus they use python-can's own configuration (CAN_INTERFACE / CAN_CHANNEL /
CAN_BITRATE, ~/.canrc) when it names an interface, else the robot config's bus section: the
machine's adapter is set up once for every python-can program, the robot file travels between
machines (bus.factory.resolve_bus).

The nodes themselves are assembled by holocart.sim.bench.nodes; this module parses, opens buses,
prints and runs. Its heavier imports (the plant, the nodes) are made inside each command, so that
`holocart twist` or `estop` starts without loading pymunk.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import signal
import sys

from holocart.firmware.config import load_robot
from holocart.firmware.errors import UsageError
from holocart.firmware.runtime.realtime import policy
from holocart.sim.bench.progress import LoopWatch
from holocart.sim.cli import rt_args

BUS_HELP = ("bus spec, e.g. socketcan:vcan0 (default: python-can's configuration, CAN_INTERFACE / "
            "~/.canrc, if it names an interface, else the config's bus section)")


def _config_args(p) -> None:
    p.add_argument("config", help="robot YAML file")
    p.add_argument("--bus", help=BUS_HELP)
    p.add_argument("--set", action="append", default=[], metavar="PATH=VALUE",
                   help="override a config field, e.g. --set controller.loop_rate_hz=100 (repeatable)")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: run until Ctrl-C)")
    p.add_argument("--stats", action="store_true", help="print loop and frame statistics as JSON on exit")
    rt_args.add_arguments(p)


@contextlib.contextmanager
def _quiet_python_can(args):
    """Silence python-can's own log records while a bus is opened (unless -v).

    A bus that cannot be opened raises BusError, which the CLI prints as one line; python-can also
    logs the same failure at ERROR level ("Could not access SocketCAN device ..."), which would
    make it two lines.
    """
    if getattr(args, "verbose", False):
        yield
        return
    lg = logging.getLogger("can")
    old = lg.level
    lg.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        lg.setLevel(old)


def _choose(bus_cfg, args, name: str):
    """The bus this command opens (--bus > python-can config > robot config), refused in one line
    if it cannot reach another process: the lockstep bus lives on a simulated clock inside one
    process. python-can's virtual bus is allowed (tests, demos) with a one-line note."""
    from holocart.bus.factory import resolve_bus

    choice = resolve_bus(bus_cfg, args.bus, python_can=True)
    if choice.interface == "lockstep":
        raise UsageError(f"{choice.source}: the lockstep bus runs on a simulated clock inside one process; "
                          f"`holocart {name}` needs a bus other programs share (e.g. --bus socketcan:vcan0), "
                          "or use `holocart run`")
    return choice


def _note_in_process(choice, name: str) -> None:
    if choice.in_process:
        print(f"holocart {name}: note: {choice.describe()} is python-can's in-process virtual bus: it reaches "
              "no other process (use e.g. --bus socketcan:vcan0 to talk to other programs)",
              file=sys.stderr, flush=True)


def _open(choice, args):
    from holocart.bus.factory import open_choice

    with _quiet_python_can(args):
        return open_choice(choice)


def _origin(choice) -> str:
    return " (from python-can's configuration)" if choice.source == "python-can config" else ""


def _check_duration(args) -> None:
    rt_args.check_seconds(args.duration, "--duration")


def _run_realtime(build, clock, args, report, name: str) -> int:
    """Under the host's real-time policy, build the scheduler (`build()`) and run it until
    SIGINT/SIGTERM or --duration; print stats if asked. The clock restarts at 0 once the tasks
    are registered, and every task starts at its first slot: setup (opening buses, freezing the
    GC, building the schedule) is not run time."""
    _check_duration(args)
    with policy(rt_args.options(args)) as granted:
        for w in granted.warnings:
            print(f"holocart {name}: warning: {w}", file=sys.stderr, flush=True)
        sched = build()
        clock.restart()
        sched.start_over()   # every task from its first slot at t = 0: setup is not run time
        # say it live, once a second at most, when the loop cannot keep its rate
        sched.add("watch", 1.0, LoopWatch(sched, _warner(name), name=f"the {name} loop"))

        def stop(signum, frame):
            sched.stop()

        old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            sched.run_until(args.duration if args.duration is not None else math.inf)
        finally:
            for s, h in old.items():
                signal.signal(s, h)
    if args.stats:
        print(json.dumps({"scheduler": sched.stats(), "realtime": granted.as_dict(), **report()},
                         indent=2, default=float))
    return 0


def _warner(name: str):
    """One warning line on stderr, as the CLI prints its others."""
    def warn(line: str) -> None:
        print(f"holocart {name}: warning: {line}", file=sys.stderr, flush=True)
    return warn


#: `holocart drivers` pauses its world over host stalls longer than this many driver periods
STALL_PERIODS = 5


def _clock(args, default_gap_s: float | None = None):
    """The wall clock of a node command: its spin, and whether it pauses over host stalls
    (--max-gap-ms; `default_gap_s` when not given, 0 = never)."""
    from holocart.firmware.runtime.clock import DEFAULT_SPIN_S, RealClock

    spin = rt_args.spin_s(args)
    rt_args.options(args)  # bad options fail before a bus is opened
    gap = rt_args.max_gap_s(args, default_gap_s)
    return RealClock(DEFAULT_SPIN_S if spin is None else spin, max_gap_s=gap)


# --- holocart controller ---------------------------------------------------------------------------

class controller:
    """holocart controller CONFIG: the motion controller alone, in real time, on a real bus."""

    add_arguments = staticmethod(_config_args)

    @staticmethod
    def run(args) -> int:
        from holocart.sim.bench.nodes import ControllerSide

        cfg = load_robot(args.config, args.set)
        clock = _clock(args)  # bad options fail before the bus is opened
        choice = _choose(cfg.bus, args, "controller")
        _check_duration(args)
        bus = _open(choice, args)
        try:
            side = ControllerSide.build(cfg, bus)
            print(f"holocart controller: {cfg.name} at {cfg.controller.loop_rate_hz:g} Hz on "
                  f"{bus.channel_info}{_origin(choice)}; Ctrl-C stops", file=sys.stderr, flush=True)
            _note_in_process(choice, "controller")
            return _run_realtime(lambda: side.schedule(clock), clock, args, side.report, "controller")
        finally:
            bus.shutdown()


# --- holocart drivers ------------------------------------------------------------------------------

class drivers:
    """holocart drivers CONFIG: one emulated motor driver per wheel, with the plant behind them."""

    add_arguments = staticmethod(_config_args)

    @staticmethod
    def run(args) -> int:
        from holocart.sim.bench.nodes import DriversSide

        cfg = load_robot(args.config, args.set)
        # the emulated world (plant and drivers) pauses over host stalls longer than a few
        # driver periods, instead of running its physics through them on stale currents
        clock = _clock(args, STALL_PERIODS / cfg.drivers.loop_rate_hz)  # (checked before any bus opens)
        choice = _choose(cfg.bus, args, "drivers")
        _check_duration(args)
        buses: list = []
        try:
            side = DriversSide.build(cfg, lambda: _open(choice, args), buses)
            print(f"holocart drivers: {cfg.name}, {len(side.nodes)} drivers (node ids "
                  f"{', '.join(str(i) for i in side.node_ids)}) at {cfg.drivers.loop_rate_hz:g} Hz on "
                  f"{buses[0].channel_info}{_origin(choice)}; Ctrl-C stops", file=sys.stderr, flush=True)
            _note_in_process(choice, "drivers")

            def report():
                return {**side.report(), "clock": {"max_gap_s": clock.max_gap_s, "pauses": clock.pauses,
                                                   "paused_s": clock.paused_s}}
            return _run_realtime(lambda: side.schedule(clock), clock, args, report, "drivers")
        finally:
            for b in buses:
                b.shutdown()


# --- host-side tools -------------------------------------------------------------------------------

def _host_choice(args, name: str):
    """(bus choice, default command rate) of a host command: --bus > python-can config > --config's
    bus section. Nothing is opened yet."""
    from holocart.firmware.config import BusConfig

    cfg_bus, rate = BusConfig(), BusConfig().protocol.command_rate_hz
    args.robot = None
    if args.config:
        cfg = load_robot(args.config)
        cfg_bus, rate = cfg.bus, cfg.bus.protocol.command_rate_hz
        args.robot = cfg    # the host frames go where the robot puts them (bus.host_id_base)
    if args.bus is None and not args.config:
        from holocart.bus.factory import python_can_config

        if not python_can_config():
            raise UsageError("no bus: give --bus SPEC (e.g. socketcan:vcan0) or --config CONFIG, or name one "
                              "in python-can's configuration (CAN_INTERFACE and CAN_CHANNEL, or ~/.canrc)")
    return _choose(cfg_bus, args, name), rate


def _open_host(choice, args, name: str):
    bus = _open(choice, args)
    _note_in_process(choice, name)
    return bus


def _host_args(p) -> None:
    p.add_argument("--bus", help=BUS_HELP.replace("the config's", "--config's"))
    p.add_argument("--config", help="robot YAML whose bus section (and command rate) to use")


def max_twist_rate(bitrate: int) -> float:
    """TwistCommand frames per second the bus can carry at all (every frame at its worst-case
    stuffed length, bus.bits), at `bitrate` bit/s."""
    from holocart.bus.bits import stuffed_bounds
    from holocart.bus.codec import protocol

    return bitrate / stuffed_bounds(protocol()["TwistCommand"].length)[1]


class twist:
    """holocart twist VX VY WZ: stream a body (or field-centric) twist at the command rate."""

    @staticmethod
    def add_arguments(p) -> None:
        p.add_argument("vx", type=float, help="m/s, forward")
        p.add_argument("vy", type=float, help="m/s, left")
        p.add_argument("wz", type=float, help="rad/s, counter-clockwise")
        p.add_argument("--for", dest="for_s", type=float, default=1.0, help="seconds to stream (default 1)")
        p.add_argument("--field", action="store_true", help="field-centric (world frame) twist")
        p.add_argument("--rate", type=float, help="frames per second, at most what the bus carries at its "
                                                  "bitrate (default: the config's command rate, or 50)")
        p.add_argument("--no-enable", action="store_true", help="do not send ControllerCommand ENABLE first")
        _host_args(p)

    @staticmethod
    def run(args) -> int:
        from holocart.firmware.runtime.clock import RealClock
        from holocart.sim.bench.host import TwistSender

        for name in ("vx", "vy", "wz"):
            if not math.isfinite(getattr(args, name)):
                raise UsageError(f"{name}: must be a finite number, got {getattr(args, name)}")
        rt_args.check_seconds(args.for_s, "--for")
        choice, rate = _host_choice(args, "twist")
        bitrate = choice.bitrate or 1_000_000
        top = max_twist_rate(bitrate)
        if args.rate is not None:
            if not (args.rate > 0 and args.rate <= top):
                raise UsageError(f"--rate: must be > 0 and at most {top:.0f} frames/s (what "
                                  f"{bitrate} bit/s carries), got {args.rate:g}")
            rate = args.rate
        bus = _open_host(choice, args, "twist")
        try:
            s = TwistSender(bus, args.robot)
            clock = RealClock(spin_s=0.0)
            if not args.no_enable:
                s.command("ENABLE")
            frame = "field" if args.field else "body"
            stopped = {"v": False}

            def stop(signum, frame_):
                stopped["v"] = True

            old = signal.signal(signal.SIGINT, stop)
            try:
                n = max(1, int(round(args.for_s * rate)))
                for k in range(n):
                    if stopped["v"]:
                        break
                    clock.sleep_until(k / rate)
                    s.send_twist(args.vx, args.vy, args.wz, frame)
            finally:
                signal.signal(signal.SIGINT, old)
            if s.saturated:
                print(f"holocart twist: {s.saturated} frames saturated to the DBC range", file=sys.stderr)
            print(f"holocart twist: sent {s.sent} frames ({s.errors} failed) on {bus.channel_info}",
                  file=sys.stderr)
            return 0 if s.errors == 0 else 1
        finally:
            bus.shutdown()


class estop:
    """holocart estop: send the emergency stop frame (highest priority on the bus)."""

    @staticmethod
    def add_arguments(p) -> None:
        _host_args(p)

    @staticmethod
    def run(args) -> int:
        from holocart.sim.bench.host import TwistSender

        choice, _ = _host_choice(args, "estop")
        bus = _open_host(choice, args, "estop")
        try:
            s = TwistSender(bus, args.robot)
            s.estop()
            return 0 if s.errors == 0 else 1
        finally:
            bus.shutdown()


class reset:
    """holocart reset: clear a latched controller FAULT (ControllerCommand RESET)."""

    @staticmethod
    def add_arguments(p) -> None:
        _host_args(p)
        p.add_argument("--enable", action="store_true", help="send ENABLE after the reset")

    @staticmethod
    def run(args) -> int:
        from holocart.sim.bench.host import TwistSender

        choice, _ = _host_choice(args, "reset")
        bus = _open_host(choice, args, "reset")
        try:
            s = TwistSender(bus, args.robot)
            s.command("RESET")
            if args.enable:
                s.command("ENABLE")
            return 0 if s.errors == 0 else 1
        finally:
            bus.shutdown()
