"""Dynamics: feed-forward torques against the thesis's A^-1 form, least norm, and the pieces."""

import math

import numpy as np
import pytest
from hypothesis import assume, given, strategies as st

from holocart.firmware.model.dynamics import Dynamics, default_yaw_inertia, inertial_accel
from holocart.firmware.model.kinematics import Kinematics, WheelGeometry, integrate_pose, rotate_to_body

from strategies import DEG, fl, geometries, good
G = 9.80665






accel = st.tuples(fl(-5, 5), fl(-5, 5), fl(-20, 20))
body = st.tuples(fl(1.0, 80.0), fl(0.05, 20.0))  # mass kg, yaw inertia kg m^2


def x_mecanum(a=0.2, b=0.15, r=0.05):
    return Kinematics([
        WheelGeometry(a, b, 0.0, -45 * DEG, r),
        WheelGeometry(a, -b, 0.0, 45 * DEG, r),
        WheelGeometry(-a, b, 0.0, 45 * DEG, r),
        WheelGeometry(-a, -b, 0.0, -45 * DEG, r),
    ])


# ---------------------------------------------------------------- rigid body part
@given(geometries(), accel, body)
def test_feedforward_torques_produce_the_planned_wrench(wheels, a, mj):
    kin = good(wheels)
    M, Jz = mj
    dyn = Dynamics(kin, M, Jz, 0.0, 0.0)
    T = dyn.feedforward(*a, wheel_speeds=[1.0] * kin.n)
    np.testing.assert_allclose(kin.jacobian.T @ np.array(T), [M * a[0], M * a[1], Jz * a[2]],
                               rtol=1e-9, atol=1e-9 * (M + Jz))
    assert dyn.wrench(T) == pytest.approx((M * a[0], M * a[1], Jz * a[2]), rel=1e-9,
                                          abs=1e-9 * (M + Jz))


@given(geometries(min_n=3, max_n=3), accel, body)
def test_three_wheels_equal_the_thesis_inverse_of_A(wheels, a, mj):
    # eq. 3.8-3.12 generalised to rollers at delta: wheel i pushes with f_i along l_i, so the
    # columns of A are [l_x, l_y, x l_y - y l_x]; f = A^-1 B a; T_i = r_i cos(delta_i) f_i.
    kin = good(wheels)
    M, Jz = mj
    A = np.array([[math.cos(w.beta_rad + w.delta_rad), math.sin(w.beta_rad + w.delta_rad),
                   w.x_m * math.sin(w.beta_rad + w.delta_rad)
                   - w.y_m * math.cos(w.beta_rad + w.delta_rad)] for w in wheels]).T
    f = np.linalg.solve(A, np.diag([M, M, Jz]) @ np.array(a))
    T = [w.radius_m * math.cos(w.delta_rad) * fi for w, fi in zip(wheels, f)]
    got = Dynamics(kin, M, Jz, 0.0, 0.0).feedforward(*a, wheel_speeds=[0.0] * 3)
    assert got == pytest.approx(T, rel=1e-8, abs=1e-8 * (M + Jz))


@given(st.lists(st.tuples(fl(-math.pi, math.pi), fl(-math.pi, math.pi), fl(0.05, 0.5),
                          fl(0.02, 0.15)), min_size=3, max_size=3),
       fl(-10, 10), st.tuples(fl(-5, 5), fl(-5, 5), fl(-20, 20)), body, fl(0.0, 0.02))
def test_three_omni_wheels_equal_thesis_eq_3_17_in_its_own_notation(wheels, phi, u_dd, mj, eta):
    # Literal eq. 3.8 (world frame, heading phi, alpha_i wheel axis from y_l, theta_i of p_i
    # from y_l) and eq. 3.17: T = r (A^-1 B u'' + (M g eta / N)(1/r_i)). The thesis adds the
    # rolling term unsigned, i.e. for wheels turning forwards: wheel_speeds > 0 here.
    M, Jz = mj
    A = np.array([[-math.sin(phi + al), math.cos(phi + al), R * math.sin(al - th)]
                  for al, th, R, r in wheels]).T
    assume(np.linalg.cond(A) < 1e3)
    f = np.linalg.solve(A, np.diag([M, M, Jz]) @ np.array(u_dd))
    T = [r * (fi + M * G * eta / (3 * r)) for (al, th, R, r), fi in zip(wheels, f)]
    kin = Kinematics([WheelGeometry(-R * math.sin(th), R * math.cos(th), al + math.pi / 2, 0.0, r)
                      for al, th, R, r in wheels])
    ax, ay = rotate_to_body(u_dd[0], u_dd[1], phi)
    got = Dynamics(kin, M, Jz, eta, 0.0).feedforward(ax, ay, u_dd[2], wheel_speeds=[1.0] * 3)
    assert got == pytest.approx(T, rel=1e-8, abs=1e-8 * (M + Jz))


@given(geometries(min_n=4), accel, body)
def test_more_than_three_wheels_get_the_least_norm_torques(wheels, a, mj):
    kin = good(wheels)
    M, Jz = mj
    Ba = np.array([M * a[0], M * a[1], Jz * a[2]])
    got = np.array(Dynamics(kin, M, Jz, 0.0, 0.0).feedforward(*a, wheel_speeds=[0.0] * kin.n))
    least_norm = np.linalg.lstsq(kin.jacobian.T, Ba, rcond=None)[0]
    scale = 1e-8 * (1 + np.abs(least_norm).max())
    np.testing.assert_allclose(got, least_norm, atol=scale)
    np.testing.assert_allclose(got, np.linalg.pinv(kin.jacobian.T) @ Ba, atol=scale)
    # any other split that gives the same wrench is longer: add a null-space component
    null = np.linalg.svd(kin.jacobian.T)[2][-1]
    assert np.linalg.norm(got + 0.1 * null) > np.linalg.norm(got)
    np.testing.assert_allclose(kin.jacobian.T @ null, 0.0, atol=1e-9)


def test_x_mecanum_pure_forward_acceleration_splits_evenly():
    # J^T T = (M a, 0, 0) with the four rows [1, -+1, -+k]/r: the least-norm split is equal
    # torques T = M a r / 4 on every wheel.
    kin = x_mecanum()
    M, a, r = 20.0, 1.5, 0.05
    T = Dynamics(kin, M, 1.0, 0.0, 0.0).feedforward(a, 0.0, 0.0, [0.0] * 4)
    assert T == pytest.approx([M * a * r / 4] * 4)


# ---------------------------------------------------------------- rolling resistance, inertia
def test_rolling_resistance_opposes_each_wheels_own_rotation():
    kin = x_mecanum()
    M, eta = 20.0, 0.004
    dyn = Dynamics(kin, M, 1.0, eta, 0.0)
    per_wheel = M * G / 4 * eta
    T = dyn.feedforward(0.0, 0.0, 0.0, [3.0, -2.0, 0.0, 1e-9])
    assert T == pytest.approx([per_wheel, -per_wheel, 0.0, per_wheel])
    assert dyn.rolling_torque(-5.0) == pytest.approx(-per_wheel)
    assert dyn.rolling_torque(0.0) == 0.0


def test_rolling_resistance_deadband_ramps_linearly_through_zero():
    kin = x_mecanum()
    M, eta, eps = 20.0, 0.004, 0.5
    per_wheel = M * G / 4 * eta
    dyn = Dynamics(kin, M, 1.0, eta, 0.0, rolling_deadband_rad_s=eps)
    T = dyn.feedforward(0.0, 0.0, 0.0, [0.25, -0.1, 0.0, 7.0])
    assert T == pytest.approx([0.5 * per_wheel, -0.2 * per_wheel, 0.0, per_wheel])
    assert [dyn.rolling_torque(w) for w in (0.25, -0.1, 0.0, 7.0)] == pytest.approx(T)


@given(geometries(), accel, st.tuples(fl(-3, 3), fl(-3, 3), fl(-6, 6)),
       st.lists(fl(0.0, 0.01), min_size=8, max_size=8))
def test_wheel_inertia_adds_jw_times_the_wheel_acceleration(wheels, a, dxi, jw):
    kin = good(wheels)
    jw = jw[: kin.n]
    base = Dynamics(kin, 10.0, 0.5, 0.0, 0.0)
    dyn = Dynamics(kin, 10.0, 0.5, 0.0, jw)
    speeds = [0.0] * kin.n
    T0 = np.array(base.feedforward(*a, speeds))
    # default: phi_ddot = J (ax, ay, alpha)
    np.testing.assert_allclose(np.array(dyn.feedforward(*a, speeds)) - T0,
                               np.array(jw) * (kin.jacobian @ np.array(a)), atol=1e-9)
    # planned body twist derivative given
    np.testing.assert_allclose(np.array(dyn.feedforward(*a, speeds, kin_accel=dxi)) - T0,
                               np.array(jw) * (kin.jacobian @ np.array(dxi)), atol=1e-9)
    # explicit wheel accelerations win
    wa = [float(i) - 2.5 for i in range(kin.n)]
    np.testing.assert_allclose(np.array(dyn.feedforward(*a, speeds, wa, kin_accel=dxi)) - T0,
                               np.array(jw) * np.array(wa), atol=1e-9)


def test_scalar_wheel_inertia_applies_to_every_wheel():
    kin = x_mecanum()
    dyn = Dynamics(kin, 10.0, 0.5, 0.0, 0.002)
    T = dyn.feedforward(0.0, 0.0, 0.0, [0.0] * 4, wheel_accels=[10.0, -10.0, 5.0, 0.0])
    assert T == pytest.approx([0.02, -0.02, 0.01, 0.0])


def test_feedforward_fills_the_callers_list():
    kin = x_mecanum()
    out = [9.9] * 4
    dyn = Dynamics(kin, 10.0, 0.5, 0.003, 0.001)
    got = dyn.feedforward(0.4, -0.2, 1.0, [1.0, 2.0, -3.0, 0.0], out=out)
    assert got is out
    assert out == dyn.feedforward(0.4, -0.2, 1.0, [1.0, 2.0, -3.0, 0.0])


# ---------------------------------------------------------------- helpers
@given(fl(-2, 2), fl(-2, 2), fl(-3, 3), fl(-2, 2), fl(-2, 2), fl(-3, 3), fl(-3, 3))
def test_inertial_accel_is_the_world_acceleration_seen_in_the_body(vx, vy, wz, dvx, dvy, dwz, psi):
    # differentiate the world velocity R(psi(t)) v_b(t) numerically, rotate into the body
    h = 1e-6

    def v_world(t):
        p = psi + wz * t + 0.5 * dwz * t * t
        bx, by = vx + dvx * t, vy + dvy * t
        return np.array([math.cos(p) * bx - math.sin(p) * by, math.sin(p) * bx + math.cos(p) * by])

    aw = (v_world(h) - v_world(-h)) / (2 * h)
    ab = rotate_to_body(aw[0], aw[1], psi)
    got = inertial_accel(vx, vy, wz, dvx, dvy, dwz)
    assert got[:2] == pytest.approx(ab, abs=1e-6)
    assert got[2] == dwz


def test_driving_a_circle_at_constant_speed_needs_centripetal_force():
    # v = 1 m/s forward, wz = 0.5 rad/s (radius 2 m, CCW): a = v wz = 0.5 m/s^2 to the left
    assert inertial_accel(1.0, 0.0, 0.5, 0.0, 0.0, 0.0) == (0.0, 0.5, 0.0)
    # and the pose moves left of the straight line, consistent with that
    _, y, _ = integrate_pose(0, 0, 0, 1.0, 0.0, 0.5, 0.1)
    assert y > 0


def test_default_yaw_inertia_is_half_m_r_squared_of_the_farthest_wheel():
    assert default_yaw_inertia(20.0, [(0.2, 0.15), (-0.1, 0.0), (0.0, -0.05)]) == \
        pytest.approx(0.5 * 20.0 * 0.25 ** 2)
    kin = x_mecanum()
    assert default_yaw_inertia(20.0, kin.wheels) == pytest.approx(0.5 * 20.0 * 0.25 ** 2)
    assert Dynamics(kin, 20.0, None, 0.0, 0.0).yaw_inertia_kgm2 == pytest.approx(0.625)


@pytest.mark.parametrize("kwargs,match", [
    (dict(mass_kg=0.0), "mass_kg"),
    (dict(yaw_inertia_kgm2=-1.0), "yaw_inertia"),
    (dict(rolling_resistance_m=-0.001), "rolling_resistance"),
    (dict(wheel_inertia_kgm2=[0.001] * 3), "3 entries for 4 wheels"),
    (dict(wheel_inertia_kgm2=-0.001), "wheel_inertia"),
])
def test_impossible_body_parameters_are_rejected(kwargs, match):
    args = dict(mass_kg=10.0, yaw_inertia_kgm2=0.5, rolling_resistance_m=0.0,
                wheel_inertia_kgm2=0.0) | kwargs
    with pytest.raises(ValueError, match=match):
        Dynamics(x_mecanum(), **args)
