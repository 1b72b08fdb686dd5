"""The host side of a bench run: what a user's program would send the robot over CAN.

It plays a scenario's twist timeline as a twist stream at the protocol's command rate and sends
the lifecycle commands (enable, e-stop, reset) the scenario asks for. It is a plain node: it
talks only through its bus, and it empties its receive queue every tick (keeping the controller
state it reports), as any node must: a bus delivers every frame to every open bus object, and
a queue nobody reads grows for the whole run.
"""

from __future__ import annotations

import logging

import can

from holocart.bus.hostframes import host_protocol
from holocart.sim.bench.scenario import Scenario

log = logging.getLogger(__name__)


class TwistSender:
    """Encodes twist, e-stop and controller commands; shared by the bench host and `holocart twist`.
    The host frames are where the robot config puts them (`bus.host_id_base`, default: where its
    drivers protocol wants them); without a config, at holocart.dbc's ids."""

    def __init__(self, bus: can.BusABC, cfg=None):
        self.bus = bus
        p = host_protocol(0 if cfg is None else cfg.host_id_base)
        self.twist = p["TwistCommand"]
        self.ctrl = p["ControllerCommand"]
        self.estop_codec = p["EStop"]
        self.frame_values = {"body": p.value("TwistCommand", "frame", "BODY"),
                             "field": p.value("TwistCommand", "frame", "FIELD")}
        self.commands = {c: p.value("ControllerCommand", "command", c) for c in ("ENABLE", "DISABLE", "RESET")}
        self.protocol = p
        self.seq = 0
        self.sent = 0
        self.errors = 0
        self.saturated = 0

    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
            self.sent += 1
        except (can.CanError, OSError) as exc:
            self.errors += 1
            log.debug("host send failed: %s", exc)

    def send_twist(self, vx: float, vy: float, wz: float, frame: str = "body", now: float = 0.0) -> None:
        self.seq = (self.seq + 1) & 0xFF
        msg, saturated = self.twist.message_seq_checked((vx, vy, wz, self.frame_values[frame], self.seq), now)
        if saturated:
            self.saturated += 1
        self._send(msg)

    def command(self, name: str, now: float = 0.0) -> None:
        """Send ControllerCommand ENABLE / DISABLE / RESET."""
        self._send(self.ctrl.message_seq((self.commands[name],), timestamp=now))

    def estop(self, now: float = 0.0, source: int = 0) -> None:
        self._send(self.estop_codec.message_seq((source,), timestamp=now))


class ScenarioHost:
    """Plays a scenario: enable at t=0, then each phase's twist stream at the command rate."""

    def __init__(self, scenario: Scenario, bus: can.BusABC, command_rate_hz: float, cfg=None):
        self.scenario = scenario
        self.sender = TwistSender(bus, cfg)
        self.period_s = 1.0 / command_rate_hz
        self.phases = scenario.phase_times()
        self.index = 0
        self.started = False
        self.next_twist_s = 0.0
        p = self.sender.protocol
        self._state = p["ControllerState"]
        self._state_index = self._state.signal_names.index("state")
        self.state_names = p.choices("ControllerState", "state")
        self.controller_state: str | None = None   # as the controller last reported it
        self.rx_frames = 0
        self.rx_errors = 0

    def acceptance_filters(self) -> list[dict]:
        """The host reads only ControllerState: what its bus need deliver to it."""
        return [{"can_id": self._state.frame_id, "can_mask": 0x7FF, "extended": False}]

    def poll(self, limit: int = 1024) -> None:
        """Empty the receive queue (up to `limit` frames a tick, like a node's poll); remember the
        controller state it reported last. A broken interface is counted, never raised."""
        recv = self.sender.bus.recv
        state_id, length = self._state.frame_id, self._state.length
        for _ in range(limit):
            try:
                msg = recv(0.0)
            except (can.CanError, OSError) as exc:
                self.rx_errors += 1
                log.debug("host recv failed: %s", exc)
                return
            if msg is None:
                return
            self.rx_frames += 1
            if (msg.arbitration_id == state_id and len(msg.data) == length and not msg.is_extended_id
                    and not msg.is_remote_frame and not msg.is_error_frame):
                value = self._state.decode_seq(bytes(msg.data))[self._state_index]
                self.controller_state = self.state_names.get(int(value), str(value))

    def phase_at(self, now: float):
        """The (phase, start, end) running at `now` (the last one after the end)."""
        while self.index < len(self.phases) - 1 and now >= self.phases[self.index][2] - 1e-12:
            self.index += 1
        return self.phases[self.index]

    def tick(self, now: float) -> None:
        self.poll()
        if not self.started:
            self.started = True
            if self.scenario.enable:
                self.sender.command("ENABLE", now)
        if now + 1e-12 < self.next_twist_s:
            return
        self.next_twist_s += self.period_s
        phase, _, end = self.phase_at(now)
        if now >= end - 1e-12 or not phase.stream:
            return
        vx, vy, wz = phase.twist
        self.sender.send_twist(vx, vy, wz, phase.frame, now)
