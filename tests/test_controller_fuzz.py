"""Fuzz: random frames (our ids and others, any DLC, random data, remote and error frames) into a
running controller. Nothing may escape, the state machine stays sane, and every malformed frame
is counted under the reason the protocol gives for it."""

from __future__ import annotations

import math
from pathlib import Path
import random
from collections import Counter

import can
import pytest

from holocart.bus.codec import protocol
from holocart.firmware.runtime.clock import SimClock
from holocart.firmware.config import load_robot
from holocart.firmware.controller.node import MotionController
from holocart.firmware.runtime.scheduler import Scheduler
from fakes import RecordingBus
from rigs import FakeDrivers

PROTO = protocol()
CONFIGS = Path(__file__).resolve().parents[1] / "configs"
CFG = load_robot(CONFIGS / "mecanum4.yaml")
_b = RecordingBus(maxlen=1)
_c = MotionController(CFG, _b)
OUR_IDS = sorted(_c.handlers)
TX_IDS = sorted(_c.tx_ids)   # from anyone else, an id clash: FAULT, so they are made rare too
_b.shutdown()
ESTOP = PROTO["EStop"].frame_id
OTHER_IDS = sorted(c.frame_id for c in PROTO if c.frame_id not in OUR_IDS and c.frame_id not in TX_IDS)
FEEDBACK = sorted(i for i in OUR_IDS if PROTO.by_id(i).kind in ("DriverFeedback", "DriverHeartbeat"))
COMMANDS = sorted(set(OUR_IDS) - set(FEEDBACK) - {ESTOP})


def random_frame(rng: random.Random) -> can.Message:
    # weights chosen so the controller spends real time in every state: random e-stops and
    # random driver error bits would otherwise keep it in FAULT almost all the time
    r = rng.random()
    if r < 0.0003:
        fid = ESTOP
    elif r < 0.0006:
        fid = rng.choice(TX_IDS)
    elif r < 0.35:
        fid = rng.choice(COMMANDS)
    elif r < 0.353:
        fid = rng.choice(FEEDBACK)
    elif r < 0.60:
        fid = rng.choice(OTHER_IDS)
    else:
        fid = rng.randrange(0x800)
        while fid in TX_IDS:
            fid = rng.randrange(0x800)
    ext = rng.random() < 0.05
    if ext:
        fid = rng.randrange(1 << 29)
    remote = rng.random() < 0.03
    error = rng.random() < 0.02
    c = PROTO.by_id(fid)
    # bias the DLC toward the right one, so many frames get past the length check
    dlc = c.length if (c is not None and rng.random() < 0.6) else rng.randrange(9)
    data = b"" if remote else bytes(rng.getrandbits(8) for _ in range(dlc))
    return can.Message(arbitration_id=fid, is_extended_id=ext, is_remote_frame=remote,
                       is_error_frame=error, dlc=dlc, data=data)


def check_invariants(ctl: MotionController) -> None:
    assert ctl.state in (ctl.INACTIVE, ctl.ACTIVE, ctl.FAULT)
    assert (ctl.fault_bits != 0) == (ctl.state == ctl.FAULT)
    assert ctl.fault_bits & ~sum(ctl.fault_masks.values()) == 0
    sp = ctl.wheel_setpoints
    tq = ctl.wheel_torques
    if ctl.state != ctl.ACTIVE:
        assert sp == (0.0,) * ctl.n and tq == (0.0,) * ctl.n and ctl.cmd_twist == (0.0, 0.0, 0.0)
    assert all(math.isfinite(v) for v in sp + tq + ctl.cmd_twist + ctl.odom_pose + ctl.odom_twist)
    assert max(abs(v) for v in sp) <= ctl.limiter.max_wheel_speed * (1 + 1e-9)
    vx, vy, wz = ctl.cmd_twist
    assert math.hypot(vx, vy) <= ctl.limiter.max_lin * (1 + 1e-9) and abs(wz) <= ctl.limiter.max_ang * (1 + 1e-9)
    assert -math.pi <= ctl.odom_pose[2] <= math.pi


def run_fuzz(n_frames: int, seed: int, per_tick: int = 100, check_every: int = 1) -> dict:
    rng = random.Random(seed)
    bus = RecordingBus()
    ctl = MotionController(CFG, bus)
    clock = SimClock()
    sched = Scheduler(clock)
    drv = FakeDrivers(CFG, bus)  # keeps valid feedback flowing, so ACTIVE is reachable
    sched.add("drivers", 0.002, drv.step)
    sched.add_node(ctl, 0.001)
    expected = Counter()
    injected = 0
    states = Counter()
    tick = 0
    enable = PROTO["ControllerCommand"].message({"command": "ENABLE"})
    reset = PROTO["ControllerCommand"].message({"command": "RESET"})
    while injected < n_frames:
        batch = [random_frame(rng) for _ in range(min(per_tick, n_frames - injected))]
        for m in batch:
            if (m.arbitration_id in ctl.tx_ids and not m.is_extended_id and not m.is_remote_frame
                    and not m.is_error_frame):
                expected["id_clash"] += 1   # our own id from elsewhere: a clash, not a reject
                continue
            reason = PROTO.classify(m)
            if reason is not None:
                expected[reason] += 1
        injected += len(batch)
        if tick % 20 == 0:  # keep the lifecycle moving: reset and enable now and then
            batch += [reset, enable]
        bus.inject(*batch)
        sched.run_for(0.001)
        drv.frames.clear()
        tick += 1
        states[ctl.state_name] += 1
        if tick % check_every == 0:
            check_invariants(ctl)
    check_invariants(ctl)
    bus.shutdown()
    rej = ctl.rejected
    assert ctl.id_clashes == expected.pop("id_clash", 0)
    for reason, k in expected.items():
        assert rej[reason] == k, (reason, rej[reason], k)
    assert rej["handler_error"] == 0
    return {"ctl": ctl, "states": states, "expected": expected, "rejected": dict(rej)}


def test_100k_random_frames_into_a_running_controller():
    out = run_fuzz(100_000, seed=1)
    ctl = out["ctl"]
    # the fuzz reached every state and counted what it rejected (incl. semantic rejects)
    assert set(out["states"]) == {"INACTIVE", "ACTIVE", "FAULT"}, out["states"]
    assert min(out["states"].values()) >= 50, out["states"]
    assert ctl.rejected_total >= sum(out["expected"].values())
    assert ctl.rejected["bad_command"] > 0 and ctl.rejected["bad_value"] > 0
    assert ctl.estops > 0 and ctl.twists_received > 0


@pytest.mark.slow
def test_a_million_random_frames_into_a_running_controller():
    out = run_fuzz(1_000_000, seed=2, per_tick=200, check_every=5)
    assert set(out["states"]) == {"INACTIVE", "ACTIVE", "FAULT"}
