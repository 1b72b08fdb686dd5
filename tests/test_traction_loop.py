"""Traction through the whole robot: commanded to 95 % of its traction limit, no wheel slips.

The plant alone is exact at its limit (tests/test_plant_traction.py); this runs the real bench
(controller, drivers, plant, lockstep bus) through an acceleration ramp and a braking ramp at a
fraction of the limit, so the drivers' velocity loops are in the way, as on the robot.

The limit comes from the model (model.md), not from the plant: for a body acceleration a along d
the controller's feed-forward asks for the least-norm wheel torques T = (Jᵀ)⁺ B a d, wheel i pushes
the chassis with f_i = T_i / (r_i cos δ_i), and the floor carries |f_i| ≤ μ N_i with the static
share N_i = M g / N of every shipped (symmetric) layout. So a_lim = min_i μ N_i / |f_i(a = 1)|:
μ g cos 45° forward and sideways for mecanum4, μ g / √3 forward and μ g / 2 sideways for kiwi3.

Slip is the plant's own, at every plant step: the slip along a wheel's roller axis left after the
contact solve. A contact inside its Coulomb bound grips and leaves float rounding only
(≤ 1e-15 m/s here); one at its bound slides. The tolerance, 1e-9 m/s as in the plant's own
traction test, is far below the encoder's quantization (one count per tick at the contact is
2.9 mm/s on mecanum4, 3.3 mm/s on kiwi3): the loop's quantized speed estimate is what used to
push contacts over their bound, and those slips (0.2-1.1 mm/s at 95 %) slide on the floor although
no encoder would see them, so a quantization-sized tolerance would hide exactly this fault.

Braking stops short of rest on purpose: in the last milliseconds of a stop the controller's
rolling-resistance feed-forward fades out (over its 0.1 rad/s deadband on the commanded speed,
which leads the wheel by the bus and hold delays) while the plant's Coulomb rolling resistance
acts until the wheel stands still; the unbalanced η·N_i is 6-8 % of the traction budget and
briefly adds to the braking force (at 95 % the friction use peaks at 0.999 on kiwi3). That is
the controller's feed-forward model, not the drivers' loop tested here.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from holocart.firmware.config import load_robot
from holocart.sim.bench.bench import Bench
from holocart.sim.plant.plant import GRAVITY, with_plant
from holocart.sim.bench.scenario import Scenario

ROOT = Path(__file__).resolve().parents[1]
MU = 0.2
SLIP_TOL = 1e-9           # m/s: float rounding of a gripping contact is below 1e-15
RAMP_S = 0.5              # the acceleration ramp lasts this long at the commanded acceleration
HOLD_S = 0.1
BRAKE_TO = 0.2            # then it brakes at the same rate to this fraction of the speed (not to
                          # rest: see the module docstring)
DIRECTIONS = {"forward": (1.0, 0.0), "sideways": (0.0, 1.0)}


def with_controller(cfg, **changes):
    """A copy of a RobotConfig with some `controller` fields changed (configs are frozen)."""
    data = cfg.model_dump()
    data["controller"] = {**data["controller"], **changes}
    return type(cfg).model_validate(data)


def traction_limit(cfg, direction) -> float:
    """Body acceleration (m/s²) along `direction` at which the most loaded wheel needs mu N_i."""
    jac = np.array(cfg.kinematics().jacobian)
    m = cfg.chassis.mass_kg
    b = np.diag([m, m, cfg.yaw_inertia_kgm2])
    torques = np.linalg.pinv(jac.T) @ b @ np.array([direction[0], direction[1], 0.0])
    lever = np.array([w.radius_m * math.cos(w.delta_rad) for w in cfg.wheels])
    force = np.abs(torques / lever)
    load = cfg.plant.friction_mu * m * GRAVITY / len(cfg.wheels)
    return float(load / force.max())


def ramp_run(robot: str, direction: str, ratio: float, brake_to: float = BRAKE_TO):
    """Accelerate at ratio × the limit, hold, brake at the same rate to brake_to × the speed,
    hold. Returns (limit, commanded acceleration, per plant step: (time, max |slip|,
    max |f_i| / mu N_i, speed along d))."""
    cfg = with_plant(load_robot(ROOT / "configs" / f"{robot}.yaml"), friction_mu=MU)
    d = DIRECTIONS[direction]
    a_lim = traction_limit(cfg, d)
    accel = ratio * a_lim
    cfg = with_controller(cfg, max_linear_accel_m_s2=accel)
    speed = accel * RAMP_S
    sc = Scenario.model_validate({"name": "traction", "phases": [
        {"name": "accelerate", "for_s": RAMP_S + HOLD_S, "twist": [speed * d[0], speed * d[1], 0.0]},
        {"name": "brake", "for_s": (1.0 - brake_to) * RAMP_S + HOLD_S,
         "twist": [brake_to * speed * d[0], brake_to * speed * d[1], 0.0]}]})
    bench = Bench(cfg, sc)
    plant = bench.plant
    step = plant.advance          # the bench schedules plant.advance: observe every plant step
    rows = []

    def advance(t: float) -> None:
        step(t)
        tr = plant.truth()
        use = max(abs(f) / (m * n) for f, m, n in zip(tr.friction_forces, tr.mu, tr.normal_loads))
        rows.append((tr.time, max(abs(s) for s in tr.slip), use, tr.vx * d[0] + tr.vy * d[1]))

    plant.advance = advance
    bench.run()
    return a_lim, accel, np.array(rows)


@pytest.mark.parametrize("robot,direction,closed_form", [
    ("mecanum4", "forward", math.cos(math.pi / 4)), ("mecanum4", "sideways", math.cos(math.pi / 4)),
    ("kiwi3", "forward", 1 / math.sqrt(3)), ("kiwi3", "sideways", 0.5)])
def test_the_traction_limit_is_the_roller_friction_model_s(robot, direction, closed_form):
    """The Jacobian route gives the hand-derived limits: every mecanum wheel pushes along its 45°
    roller, so μ g cos 45°; kiwi3's two driving wheels sit at ±60° to x (μ g / √3), and sideways
    the rear wheel alone carries the whole push against two halves (μ g / 2)."""
    cfg = with_plant(load_robot(ROOT / "configs" / f"{robot}.yaml"), friction_mu=MU)
    # (rel 1e-5: kiwi3.yaml writes its wheel positions with six decimals)
    assert traction_limit(cfg, DIRECTIONS[direction]) == pytest.approx(MU * GRAVITY * closed_form, rel=1e-5)


@pytest.mark.parametrize("direction", sorted(DIRECTIONS))
@pytest.mark.parametrize("robot", ["mecanum4", "kiwi3", "hex6"])
def test_at_95_percent_of_the_traction_limit_no_wheel_slips(robot, direction):
    a_lim, accel, rows = ramp_run(robot, direction, 0.95)
    t, slip, use, v = rows.T
    worst = int(np.argmax(slip))
    assert slip.max() < SLIP_TOL, (f"{robot} {direction}: a wheel slips at t={t[worst]:.4f} s "
                                   f"({slip.max():.2e} m/s); peak friction use {use.max():.4f}")
    assert use.max() < 1.0
    # ... while really accelerating and braking at the commanded rate (the ramp's middle)
    for t0, span in ((0.2 * RAMP_S, 0.6 * RAMP_S), (RAMP_S + HOLD_S + 0.1 * RAMP_S, 0.6 * RAMP_S)):
        i0, i1 = np.searchsorted(t, [t0, t0 + span])
        measured = abs(v[i1] - v[i0]) / (t[i1] - t[i0])
        assert measured == pytest.approx(accel, rel=0.01)
    # and the friction really was used up to the commanded share of the limit
    assert use.max() > 0.95


@pytest.mark.parametrize("robot", ["mecanum4", "kiwi3"])
def test_past_the_traction_limit_the_same_measurement_sees_the_wheels_slip(robot):
    """The limit above is the plant's: 3 % past it the wheels must slip, and do."""
    a_lim, accel, rows = ramp_run(robot, "forward", 1.03)
    t, slip, use, v = rows.T
    assert slip.max() > 1e-3
    assert use.max() == pytest.approx(1.0, abs=1e-9)
