"""The roller-friction impulse solver is Coulomb's law: grip inside the bound (zero slip after),
slip at the bound (the impulse opposes the slip), and it never adds kinetic energy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import holocart.sim.plant.contact
from holocart.firmware.config import load_robot
from holocart.sim.plant.plant import Plant

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.yaml"))


def assert_coulomb(solver, s, bounds, lam, tol=1e-9):
    s = np.asarray(s)
    lam = np.asarray(lam)
    after = s + solver.k @ lam
    scale = 1.0 + np.max(np.abs(s))
    for i, (p, b, v) in enumerate(zip(lam, bounds, after)):
        assert abs(p) <= b * (1 + 1e-12) + 1e-15, f"contact {i} over its bound"
        if abs(p) < b * (1 - 1e-9):
            assert abs(v) < tol * scale, f"contact {i} inside its bound but slipping"
        elif b > 0.0:
            assert p * v <= tol * scale * b, f"contact {i} at its bound pushes along its slip"
    assert solver.objective(s, lam) <= 1e-15  # kinetic energy change


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_block_solve_satisfies_coulomb_and_matches_gauss_seidel(path):
    plant = Plant(load_robot(path))
    solver = plant.solver
    rng = np.random.default_rng(2)
    for _ in range(300):
        s = (rng.normal(size=plant.n) * rng.choice([1e-4, 0.1, 3.0])).tolist()
        bounds = (rng.uniform(0.0, 0.02, plant.n) * rng.choice([0.01, 1.0, 100.0])).tolist()
        lam = solver.solve(s, bounds)
        assert_coulomb(solver, s, bounds, lam)
        gs = solver.gauss_seidel(s, bounds, 400)
        assert solver.objective(s, gs) >= solver.objective(s, lam) - 1e-12
        assert np.allclose(gs, lam, atol=1e-7 * max(1e-3, max(bounds)))
    assert solver.calls["direct"] > 0 and solver.calls["active_set"] > 0


def test_each_gauss_seidel_sweep_removes_energy():
    solver = Plant(load_robot(CONFIGS[0])).solver
    rng = np.random.default_rng(4)
    for _ in range(100):
        s = rng.normal(size=solver.n).tolist()
        bounds = rng.uniform(0.0, 0.5, solver.n).tolist()
        prev = 0.0
        for sweeps in range(1, 8):
            e = solver.objective(s, solver.gauss_seidel(s, bounds, sweeps))
            assert e <= prev + 1e-15
            prev = e


def test_prescribed_speed_solver_handles_inconsistent_wheels():
    """With wheels held at speeds that no rigid motion matches (N > 3), the rank-deficient
    problem still ends at Coulomb's law: the wheels fight until friction saturates."""
    plant = Plant(load_robot(CONFIGS[[p.stem for p in CONFIGS].index("mecanum4")]))
    plant.drive_wheel_speeds([10.0, 10.0, 10.0, -10.0])
    plant.advance(0.3)
    t = plant.truth()
    calls = plant.drive_solver.calls
    assert calls["active_set"] + calls["gauss_seidel"] > 0
    lim = [plant.cfg.plant.friction_mu * n for n in t.normal_loads]
    assert all(abs(f) <= m * (1 + 1e-9) for f, m in zip(t.friction_forces, lim))
    assert max(abs(s) for s in t.slip) > 0.01  # they fight: something has to slip


def test_plant_still_conserves_energy_on_the_gauss_seidel_fallback(monkeypatch):
    """Force every saturated solve onto the sequential-impulse path: still dissipative."""
    monkeypatch.setattr(holocart.sim.plant.contact, "ACTIVE_SET_PASSES", 0)
    from holocart.sim.plant.plant import with_plant

    cfg = with_plant(load_robot(CONFIGS[0]), rolling_resistance_m=0.0, bearing_friction_nm=0.0,
                     arena={"size_m": None})
    plant = Plant(cfg)
    for i in range(plant.n):
        plant.set_motor_power(i, False)
    plant.set_body_twist(1.0, -0.5, 2.0, roll_wheels=False)
    plant.set_wheel_speeds([15.0 * (-1) ** i for i in range(plant.n)])
    e = plant.kinetic_energy()
    for _ in range(400):
        plant.step()
        e1 = plant.kinetic_energy()
        assert e1 <= e * (1 + 1e-12)
        e = e1
    assert plant.solver.calls["gauss_seidel"] > 0 and plant.solver.calls["active_set"] == 0
