"""The ODrive profile against peers holocart did not write, on python-can's in-process `virtual`
bus in real time (the peers are real-time programs with their own threads and timeouts):

- PyPI odrive-can's `ODriveCAN` client (its own DBC, strict decode, RTR requests with a 0.5 s
  timeout, `set_axis_state` waiting for the heartbeat) brings an emulated axis to closed loop,
  sets a velocity, reads it back, and after silence sees the watchdog disarm it;
- holocart's ODrive client (the motion controller, drivers.protocol odrive) drives four of
  odrive-can's `ODriveCANMock` axes (strict DBC decode, DLC 8 only) to CLOSED_LOOP_CONTROL and
  their velocities follow its setpoints.

No sleeps hide races: every wait polls a condition against a generous deadline (a loaded host is
slow, never wrong), and the verdicts are what the peers report, not how fast.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import math
import threading
import time

import can
import pytest
from odrive_can.mock import ODriveCANMock
from odrive_can.odrive import ODriveCAN
from odrive_rig import peer_db, odrive_cfg

from holocart.bus.hostframes import host_protocol
from holocart.firmware.controller.lifecycle import ControllerState
from holocart.firmware.runtime.clock import RealClock
from holocart.sim.bench.host import TwistSender
from holocart.sim.bench.nodes import ControllerSide, DriversSide

_ids = itertools.count()
DEADLINE_S = 20.0
#: the nodes' clocks pause over host stalls longer than this (as `--max-gap-ms`): a stall of the
#: whole test process is the host's doing, not the firmware's
PAUSE_S = 0.02


def _channel() -> str:
    return f"odrive-peer-{next(_ids)}"


class RealtimeNodes:
    """A holocart schedule (drivers or controller) on a real clock, in a thread of its own."""

    def __init__(self, sched):
        self.sched = sched
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        try:
            self.sched.run_until(math.inf)
        except BaseException as exc:   # surfaced by stop()
            self.error = exc

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.sched.stop()
        self.thread.join(10.0)
        assert not self.thread.is_alive()
        if self.error is not None:
            raise self.error


async def _until(cond, what: str, deadline_s: float = DEADLINE_S) -> None:
    end = time.monotonic() + deadline_s
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"not within {deadline_s} s: {what}")
        await asyncio.sleep(0.02)


def test_odrive_can_client_drives_an_emulated_axis_to_closed_loop_and_the_watchdog_disarms_it():
    # a lighter loop than the shipped 1 kHz and a coarser encoder, whose 16-bit counter bridges
    # the stalls of a Python real-time loop sharing a loaded machine (as the vcan tests do)
    cfg = odrive_cfg("drivers.loop_rate_hz=250", "plant.step_s=0.002", "drivers.odrive.watchdog_timeout_s=0.5",
                     "motor.encoder_cpr=4096")
    ch = _channel()
    buses: list[can.BusABC] = []
    side = DriversSide.build(cfg, lambda: can.Bus(interface="virtual", channel=ch), buses)
    nodes = [w.node_id for w in cfg.wheels]
    # the robot rolls forward: 4 turns/s on every axis, negative on the inverted wheels'
    want = [-4.0 if w.inverted else 4.0 for w in cfg.wheels]
    peers = [can.Bus(interface="virtual", channel=ch) for _ in nodes]
    seen: dict = {}

    async def user_program() -> None:
        ods = [ODriveCAN(axis_id=n, can_bus=p) for n, p in zip(nodes, peers)]
        for od in ods:
            await od.start()                                 # waits for the first heartbeat
            od.clear_errors()
            od.set_controller_mode("VELOCITY_CONTROL", "PASSTHROUGH")
        # every axis at once (each call waits for its heartbeat, raises TimeoutError after 1 s)
        await asyncio.gather(*(od.set_axis_state("CLOSED_LOOP_CONTROL") for od in ods))
        seen["armed"] = [od.axis_state for od in ods]
        for od in ods:
            od.check_errors()                                # raises DriveError on any Axis_Error
        # a velocity stream for 2 s (each Set_Input_Vel feeds the watchdog), then read it back
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            for od, v in zip(ods, want):
                od.set_input_vel(v)
            await asyncio.sleep(0.05)
        seen["iq"] = (await ods[0].get_iq())["Iq_Setpoint"]    # an RTR request, 0.5 s timeout
        # (last: odrive-can hands a cyclic frame that races its RTR answer to the next request)
        seen["estimate"] = [(await od.get_encoder_estimates())["Vel_Estimate"] for od in ods]
        # silence longer than the watchdog: the axes disarm, the wheels are left to coast
        await _until(lambda: all(od.axis_state == "IDLE" for od in ods), "IDLE after the watchdog")
        seen["heartbeat"] = dict(ods[0]._last_heartbeat.data) if ods[0]._last_heartbeat else {}
        t = side.plant.truth()
        seen["currents"], seen["speeds"] = t.currents, t.wheel_speeds
        for od in ods:
            od.stop()                                        # (its reader thread ends)

    clock = RealClock(spin_s=0.0, max_gap_s=PAUSE_S)
    with RealtimeNodes(side.schedule(clock)):
        asyncio.run(asyncio.wait_for(user_program(), 60.0))
    for b in buses:
        b.shutdown()

    assert seen["armed"] == ["CLOSED_LOOP_CONTROL"] * 4
    assert seen["estimate"] == pytest.approx(want, rel=0.02)
    assert seen["iq"] != 0.0                                 # it drove the wheel to get there
    hb = seen["heartbeat"]
    assert str(hb["Axis_State"]) == "IDLE" and str(hb["Axis_Error"]) == "WATCHDOG_TIMER_EXPIRED"
    assert seen["currents"] == (0.0,) * 4                    # unpowered: the wheels coast ...
    assert all(abs(v) > 0.1 for v in seen["speeds"])         # ... the robot rolling on
    assert all("watchdog" in d.errors for d in side.nodes)


def test_holocart_controller_drives_odrive_can_mocks_to_closed_loop_and_their_velocity_follows():
    # the mocks send a heartbeat every 0.2 s and encoder estimates every 0.1 s, and they take 0.5 s
    # to change state; the controller is told so
    cfg = odrive_cfg("controller.loop_rate_hz=100", "drivers.odrive.heartbeat_ms=200", "drivers.odrive.encoder_ms=100",
                     "drivers.odrive.arm_timeout_s=2.0",
                     "controller.feedback_timeout_s=0.35", "controller.odometry_rate_hz=20",
                     "controller.state_rate_hz=10")
    ch = _channel()
    nodes = [w.node_id for w in cfg.wheels]
    mock_buses = [can.Bus(interface="virtual", channel=ch) for _ in nodes]
    mocks = [ODriveCANMock(axis_id=n, can_bus=b) for n, b in zip(nodes, mock_buses)]
    logging.getLogger("odrive").setLevel(logging.WARNING)
    loop = asyncio.new_event_loop()

    async def run_mocks():
        await asyncio.gather(*(m.main() for m in mocks))

    mock_task = loop.create_task(run_mocks())

    def serve_mocks() -> None:
        try:
            loop.run_until_complete(mock_task)
        except asyncio.CancelledError:    # (the end of the test)
            pass

    mock_thread = threading.Thread(target=serve_mocks, daemon=True)
    mock_thread.start()

    ctl_bus = can.Bus(interface="virtual", channel=ch)
    host_bus = can.Bus(interface="virtual", channel=ch)
    wire = can.Bus(interface="virtual", channel=ch)          # a listener: every frame on the bus
    side = ControllerSide.build(cfg, ctl_bus)
    ctl = side.node
    host = TwistSender(host_bus, cfg)
    kin = cfg.kinematics()
    twist = (0.2, 0.0, 0.0)
    want = [w * 19.0 / (2 * math.pi) * (-1 if cfg.wheels[i].inverted else 1)
            for i, w in enumerate(kin.ik(*twist))]
    try:
        with RealtimeNodes(side.schedule(RealClock(spin_s=0.0, max_gap_s=PAUSE_S))):
            host.command("ENABLE")
            end = time.monotonic() + DEADLINE_S
            ok = False
            while time.monotonic() < end:
                host.send_twist(*twist)
                time.sleep(0.02)    # the host's 50 Hz twist stream
                if ctl.state == ControllerState.ACTIVE and all(
                        abs(m.odrive.velocity - v) < 0.05 * abs(v) for m, v in zip(mocks, want)):
                    ok = True
                    break
            states = [m.odrive.axis_state for m in mocks]
            setpoints = [m.odrive.model.setpoint for m in mocks]
            velocities = [m.odrive.velocity for m in mocks]
            ctl_state = ctl.state
    finally:
        loop.call_soon_threadsafe(mock_task.cancel)
        mock_thread.join(10.0)
        loop.close()
        for m in mocks:
            m.notifier.stop()
    frames = []
    while (m := wire.recv(0)) is not None:
        frames.append(m)
    for b in (ctl_bus, host_bus, wire):
        b.shutdown()
    assert ctl_state == ControllerState.ACTIVE, (ctl_state, ctl.fault_log, ctl.counters())
    assert states == ["CLOSED_LOOP_CONTROL"] * 4
    assert ok, (velocities, want)
    assert setpoints == pytest.approx(want, rel=0.05)
    # everything the controller sent to the axes is DLC 8 and decodes strictly with ODrive's DBC
    db = peer_db()
    host_ids = {c.frame_id for c in host_protocol(cfg.host_id_base)}
    sent = [m for m in frames if m.arbitration_id & 0x1F in (0x02, 0x07, 0x0B, 0x0D, 0x18)
            and m.arbitration_id not in host_ids and m.arbitration_id >> 5 in nodes]
    names = {db.get_message_by_frame_id(m.arbitration_id).name.split("_", 1)[1] for m in sent}
    assert {"Clear_Errors", "Set_Controller_Mode", "Set_Axis_State", "Set_Input_Vel"} <= names
    for m in sent:
        msg = db.get_message_by_frame_id(m.arbitration_id)
        assert len(m.data) == m.dlc == 8, msg.name
        msg.decode(m.data, allow_truncated=False)
