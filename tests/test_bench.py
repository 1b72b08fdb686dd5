"""The bench's own wiring: bounded queues, the host's view of the controller, the real-time schedule."""

from __future__ import annotations

from pathlib import Path

import pytest

from firmware.config import load_robot
from sim.bench import Bench
from sim.scenario import Scenario

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def cfg():
    return load_robot(ROOT / "configs" / "mecanum4.yaml")


def _queued(bus) -> int:
    """Frames waiting in a bus object's receive queue (lockstep deque or virtual queue)."""
    inner = getattr(bus, "inner", bus)
    return len(inner._rx) if hasattr(inner, "_rx") else inner.queue.qsize()


SHORT = Scenario.model_validate({"name": "short", "phases": [{"name": "fwd", "for_s": 0.4, "twist": [0.3, 0, 0]}]})
FAULTY = Scenario.model_validate({"name": "faulty", "phases": [{"name": "fwd", "for_s": 0.4, "twist": [0.3, 0, 0]}],
                                  "events": [{"at_s": 0.1, "do": "drop", "ids": [0x300], "probability": 0.2}]})


@pytest.mark.parametrize("scenario", [SHORT, FAULTY], ids=["plain", "behind-fault-injectors"])
@pytest.mark.parametrize("realtime", [False, True], ids=["lockstep", "realtime-virtual"])
def test_no_receive_queue_grows_and_the_host_sees_the_controller_state(cfg, realtime, scenario):
    b = Bench(cfg, scenario, realtime=realtime)
    r = b.run()
    assert len(r.frames) > 1000
    assert _queued(b.host.sender.bus) == 0           # was: every frame of the run, never read
    for node in [b.controller, *b.drivers]:
        assert _queued(node.bus) <= 8                # what arrived after a node's last poll
    assert b.host.controller_state == "ACTIVE"
    assert b.host.rx_frames >= 3                    # ControllerState at 10 Hz for 0.4 s


def test_the_lockstep_host_is_only_delivered_what_it_reads(cfg):
    b = Bench(cfg, SHORT)
    r = b.run()
    states = sum(1 for m in r.frames if m.arbitration_id == 0x300)
    assert b.host.rx_frames == states                # its acceptance filter: ControllerState only


def test_real_time_wakes_once_per_controller_period_and_starts_at_zero(cfg):
    b = Bench(cfg, SHORT, realtime=True)
    r = b.run()
    tasks = r.scheduler_stats["tasks"]
    c, plant = tasks["controller"], tasks["plant"]
    assert plant["period_s"] == pytest.approx(1e-3)  # two 0.5 ms plant steps per wake-up
    assert c["ticks"] + c["skipped"] >= 395          # every 1 ms slot of the 0.4 s run, from t = 0
    for i in range(4):
        d = tasks[f"driver{i}"]
        assert d["ticks"] + d["skipped"] >= 395
    # the plant still takes its fixed 0.5 ms steps, up to the last wake-up
    steps = b.plant.time / cfg.plant.step_s
    assert steps == pytest.approx(round(steps), abs=1e-6)
    assert 0.399 <= b.plant.time <= 0.4 + cfg.plant.step_s + 1e-9


def test_the_host_survives_a_broken_interface_and_bad_state_frames(cfg):
    import can

    from sim.host import ScenarioHost

    class Flaky(can.BusABC):
        def __init__(self, frames):
            self.frames = list(frames)
            self.sent = []
            super().__init__(channel="flaky")

        def _recv_internal(self, timeout):
            if not self.frames:
                return None, False
            f = self.frames.pop(0)
            if isinstance(f, Exception):
                raise f
            return f, False

        def send(self, msg, timeout=None):
            self.sent.append(msg)

    state = lambda data, **kw: can.Message(arbitration_id=0x300, data=data, is_extended_id=False, **kw)  # noqa: E731
    good = bytes([1, 0, 0, 0, 0, 0, 0, 0])      # state ACTIVE
    bus = Flaky([state(good[:3]),                                          # wrong length
                 can.Message(arbitration_id=0x300, data=good, is_extended_id=True),
                 can.CanOperationError("interface down"),                  # ends this tick's poll
                 state(good)])
    host = ScenarioHost(SHORT, bus, cfg.bus.protocol.command_rate_hz)
    host.tick(0.0)
    assert host.rx_errors == 1 and host.rx_frames == 2 and host.controller_state is None
    assert bus.sent                                                        # ENABLE went out anyway
    host.tick(0.005)
    assert host.controller_state == "ACTIVE" and host.rx_frames == 3
    bus.shutdown()
