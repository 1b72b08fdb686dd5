"""One side of the robot on a real bus, for `holocart controller` and `holocart drivers`: the nodes,
their transceivers' acceptance filters and the fixed-rate schedule they run on.

The command line opens the buses and runs the schedule; what runs, and in which order, is here,
next to the whole-robot bench, so that both assemble nodes the same way.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import can
from can.interfaces.socketcan import SocketcanBus

from holocart.firmware.config import RobotConfig
from holocart.firmware.controller.node import MotionController
from holocart.firmware.driver.node import MotorDriver
from holocart.firmware.runtime.clock import Clock
from holocart.firmware.runtime.node import Node
from holocart.firmware.runtime.scheduler import Scheduler
from holocart.sim.plant.plant import Plant

__all__ = ["ControllerSide", "DriversSide", "accept_only_own_frames"]

log = logging.getLogger(__name__)


def accept_only_own_frames(bus: can.BusABC, node: Node) -> None:
    """Program the bus with the node's acceptance filters (SocketCAN: in the kernel).

    The emulated drivers share one process but each has its own socket, as separate boards have
    their own transceivers; without a filter every driver socket also receives every other
    driver's feedback and all controller status traffic only to drop it, ~7x the useful receive
    work, which is what costs on a slow host such as User-Mode Linux. (The controller keeps
    seeing everything: its ControllerState.rejected counts foreign and malformed frames.)
    Only where the interface filters below python-can (SocketCAN: the kernel): python-can's
    software filtering makes a non-blocking recv() return None at the first rejected frame, so
    a node draining its queue would stop early and see its setpoints a tick late.
    """
    if isinstance(bus, SocketcanBus):
        bus.set_filters(node.acceptance_filters())


@dataclass
class ControllerSide:
    """The motion controller alone, as `holocart controller` runs it."""

    cfg: RobotConfig
    node: MotionController

    @classmethod
    def build(cls, cfg: RobotConfig, bus: can.BusABC) -> ControllerSide:
        return cls(cfg, MotionController(cfg, bus))

    def schedule(self, clock: Clock) -> Scheduler:
        sched = Scheduler(clock, catch_exceptions=True)
        sched.add_node(self.node, 1.0 / self.cfg.controller.loop_rate_hz)
        return sched

    def report(self) -> dict:
        return {"controller": self.node.counters()}


@dataclass
class DriversSide:
    """One emulated motor driver per wheel, each on its own transceiver, with the plant behind them."""

    cfg: RobotConfig
    plant: Plant
    nodes: list[MotorDriver]
    errors: dict[int, int] = field(default_factory=dict)   # node id -> ticks that raised

    @classmethod
    def build(cls, cfg: RobotConfig, open_bus: Callable[[], can.BusABC], buses: list[can.BusABC]) -> DriversSide:
        """open_bus() opens one transceiver; each is appended to `buses` as it opens (so the caller
        can shut down what was opened if a later one fails)."""
        plant = Plant(cfg)
        nodes = []
        for i in range(len(cfg.wheels)):  # one transceiver per driver, as separate boards
            bus = open_bus()
            buses.append(bus)
            nodes.append(MotorDriver(cfg, i, bus, plant.ports[i]))
            accept_only_own_frames(bus, nodes[-1])
        return cls(cfg, plant, nodes)

    def schedule(self, clock: Clock) -> Scheduler:
        """One task per driver period (every distinct instant costs a sleep and a spin): the plant
        steps up to the instant in its fixed steps, then every driver runs at the plant's time, so
        the encoder count a driver reads and the time it reads it at agree (its speed estimate
        divides one by the other), however late a loaded host wakes it. As separate tasks each
        driver would read its own, later time from the clock (after the plant and the drivers
        before it, a millisecond or more in User-Mode Linux, plus any preemption) and attribute
        to it encoder counts of the plant's earlier time: under a loaded host that jitter alone
        made the wheels drift apart by up to 50 % and a sideways robot yaw."""
        period = 1.0 / self.cfg.drivers.loop_rate_hz
        sched = Scheduler(clock, catch_exceptions=True)
        sched.add("drivers", period, self.world_tick)
        return sched

    def world_tick(self, now: float) -> None:
        """The plant up to `now`, then each driver's poll and tick at the step boundary just
        reached (the encoders' instant). A driver that raises is logged and counted; the others
        still run (the scheduler's catch_exceptions, per node)."""
        plant = self.plant
        plant.advance(now)
        t = plant.time
        for d in self.nodes:
            try:
                d.poll(t)
                d.tick(t)
            except Exception:
                self.errors[d.node_id] = self.errors.get(d.node_id, 0) + 1
                log.exception("driver %d raised", d.node_id)

    @property
    def node_ids(self) -> Sequence[int]:
        return [d.node_id for d in self.nodes]

    def report(self) -> dict:
        t = self.plant.truth()
        return {"drivers": {d.node_id: {**d.counters(), "tick_errors": self.errors.get(d.node_id, 0)}
                            for d in self.nodes},
                "truth": {"x": t.x, "y": t.y, "heading": t.heading, "vx": t.vx, "vy": t.vy, "wz": t.wz}}
