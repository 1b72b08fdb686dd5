"""Kinematics: golden values worked out by hand, the thesis's own equations, and properties."""

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings, strategies as st

from holocart.firmware.model.kinematics import (
    Kinematics,
    WheelGeometry,
    integrate_pose,
    limit_acceleration,
    rotate_to_body,
    rotate_to_world,
    wrap_angle,
)

from strategies import DEG, fl, geometries, good
SQ2 = math.sqrt(2.0)
SQ3 = math.sqrt(3.0)




# ---------------------------------------------------------------- robots worked out by hand
A, B, R_WHEEL = 0.2, 0.15, 0.05


def x_mecanum(a=A, b=B, r=R_WHEEL):
    """FL, FR, RL, RR at (±a, ±b), all rolling along +x, rollers at -45/+45/+45/-45 deg."""
    return Kinematics([
        WheelGeometry(a, b, 0.0, -45 * DEG, r),
        WheelGeometry(a, -b, 0.0, 45 * DEG, r),
        WheelGeometry(-a, b, 0.0, 45 * DEG, r),
        WheelGeometry(-a, -b, 0.0, -45 * DEG, r),
    ])


def kiwi(R=0.25, r=0.04):
    """3 omni wheels at 0, 120, 240 deg around the centre, rolling tangentially (CCW)."""
    return Kinematics([
        WheelGeometry(R * math.cos(t), R * math.sin(t), t + math.pi / 2, 0.0, r)
        for t in (0.0, 120 * DEG, 240 * DEG)
    ])


def x_drive(R=0.3, r=0.05):
    """4 omni wheels at the corners (45, 135, 225, 315 deg: FL, RL, RR, FR), tangential."""
    return Kinematics([
        WheelGeometry(R * math.cos(t), R * math.sin(t), t + math.pi / 2, 0.0, r)
        for t in (45 * DEG, 135 * DEG, 225 * DEG, 315 * DEG)
    ])


TWISTS = [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (0.3, -0.7, 1.9),
          (-1.2, 0.4, -0.5), (0.05, 0.05, -3.0)]


@pytest.mark.parametrize("vx,vy,wz", TWISTS)
def test_x_mecanum_ik_matches_the_standard_formulas(vx, vy, wz):
    # From model.md: l_FL = (1, -1)/sqrt2, cos(delta) = 1/sqrt2, so J_FL = [1, -1, x*ly - y*lx]/r
    # with x*ly - y*lx = a*(-1) - b*(1) = -(a+b); the other three follow the same way.
    k = A + B
    expected = [(vx - vy - k * wz) / R_WHEEL, (vx + vy + k * wz) / R_WHEEL,
                (vx + vy - k * wz) / R_WHEEL, (vx - vy + k * wz) / R_WHEEL]
    assert x_mecanum().ik(vx, vy, wz) == pytest.approx(expected, rel=1e-12, abs=1e-12)


def test_x_mecanum_jacobian_is_the_textbook_matrix():
    k = A + B
    J = np.array([[1, -1, -k], [1, 1, k], [1, 1, -k], [1, -1, k]]) / R_WHEEL
    kin = x_mecanum()
    np.testing.assert_allclose(kin.jacobian, J, atol=1e-12)
    assert kin.rank == 3 and kin.n == 4
    assert kin.condition == pytest.approx(np.linalg.cond(J))


@pytest.mark.parametrize("vx,vy,wz", TWISTS)
def test_x_mecanum_odometry_inverts_the_standard_formulas(vx, vy, wz):
    kin = x_mecanum()
    assert kin.fk(kin.ik(vx, vy, wz)) == pytest.approx((vx, vy, wz), abs=1e-12)


def test_x_mecanum_slip_is_the_fl_plus_fr_minus_rl_minus_rr_disagreement():
    # Left null vector of J: n = (1, 1, -1, -1)/2 (FL + FR = RL + RR for every twist), so the
    # residual of phi_dot is |n . phi_dot|; one wheel at 1 rad/s alone gives 0.5.
    kin = x_mecanum()
    assert kin.slip_residual([1.0, 0.0, 0.0, 0.0]) == pytest.approx(0.5)
    assert kin.slip_residual([0.0, 0.0, 0.0, -3.0]) == pytest.approx(1.5)
    assert kin.slip_residual(kin.ik(0.4, -0.3, 1.1)) == pytest.approx(0.0, abs=1e-12)


def test_x_mecanum_top_speeds_and_worst_direction_is_diagonal():
    # Pure x or y: every wheel at |v|/r -> v_max = r*L. Spin: (a+b)|wz|/r -> r*L/(a+b).
    # Direction u = (cos t, sin t): wheels at |cos t +- sin t|/r, worst at 45 deg: sqrt2/r.
    L = 30.0
    kin = x_mecanum()
    top = kin.top_speeds(L)
    assert top["vx"] == pytest.approx(R_WHEEL * L)
    assert top["vy"] == pytest.approx(R_WHEEL * L)
    assert top["wz"] == pytest.approx(R_WHEEL * L / (A + B))
    d = kin.worst_direction(L)
    assert d.worst_speed == pytest.approx(R_WHEEL * L / SQ2, rel=1e-12)
    assert min(abs(d.worst_angle - 45 * DEG), abs(d.worst_angle + 45 * DEG)) < 1e-9
    assert d.best_speed == pytest.approx(R_WHEEL * L, rel=1e-12)
    assert min(abs(d.best_angle), abs(d.best_angle - 90 * DEG)) < 1e-9


def test_kiwi_values_worked_out_by_hand():
    # J_i = [tau_x, tau_y, R]/r with tau_0 = (0, 1), tau_1 = (-sqrt3/2, -1/2),
    # tau_2 = (sqrt3/2, -1/2); p_i x tau_i = R for tangential wheels.
    R, r = 0.25, 0.04
    kin = kiwi(R, r)
    # pure spin: every wheel R*wz/r
    assert kin.ik(0.0, 0.0, 2.0) == pytest.approx([R * 2.0 / r] * 3)
    # pure vx: wheel 0 rolls along y (perpendicular to x) and reads 0, the others -+sqrt3/2 v/r
    assert kin.ik(1.0, 0.0, 0.0) == pytest.approx([0.0, -SQ3 / 2 / r, SQ3 / 2 / r], abs=1e-12)
    # pure vy: wheel 0 takes it all, the others half of it backwards
    assert kin.ik(0.0, 1.0, 0.0) == pytest.approx([1 / r, -0.5 / r, -0.5 / r])
    # N = 3: FK is exact, and there is never a slip residual
    assert kin.fk([R * 2.0 / r] * 3) == pytest.approx((0.0, 0.0, 2.0), abs=1e-12)
    assert kin.slip_residual([5.0, -1.0, 0.3]) == 0.0


def test_kiwi_top_speeds_and_directions():
    # vx: wheels 1, 2 see sqrt3/2 |vx|/r -> 2 r L / sqrt3; vy: wheel 0 sees |vy|/r -> r L.
    # The polygon conv(+-tau_i) is a regular hexagon with vertices at 90, +-30 deg (worst,
    # r L) and edge normals at 0, +-60 deg (best, 2 r L / sqrt3).
    R, r, L = 0.25, 0.04, 20.0
    kin = kiwi(R, r)
    top = kin.top_speeds(L)
    assert top == pytest.approx({"vx": 2 * r * L / SQ3, "vy": r * L, "wz": r * L / R})
    d = kin.worst_direction(L)
    assert d.worst_speed == pytest.approx(r * L, rel=1e-12)
    assert min(abs(d.worst_angle - t) for t in (90 * DEG, 30 * DEG, -30 * DEG)) < 1e-9
    assert d.best_speed == pytest.approx(2 * r * L / SQ3, rel=1e-12)
    assert min(abs(d.best_angle - t) for t in (0.0, 60 * DEG, -60 * DEG)) < 1e-9


def test_x_drive_values_worked_out_by_hand():
    # FL at 45 deg: tau = (-sin45, cos45) = (-1, 1)/sqrt2; RL (135): (-1, -1)/sqrt2;
    # RR (225): (1, -1)/sqrt2; FR (315): (1, 1)/sqrt2; third column R/r for all.
    R, r = 0.3, 0.05
    kin = x_drive(R, r)
    v = 1.0
    assert kin.ik(v, 0, 0) == pytest.approx([-v / SQ2 / r, -v / SQ2 / r, v / SQ2 / r, v / SQ2 / r])
    assert kin.ik(0, v, 0) == pytest.approx([v / SQ2 / r, -v / SQ2 / r, -v / SQ2 / r, v / SQ2 / r])
    assert kin.ik(0, 0, 1.5) == pytest.approx([R * 1.5 / r] * 4)
    # along the diagonal (1, 1)/sqrt2 only RL and FR turn, at full speed v/r
    assert kin.ik(v / SQ2, v / SQ2, 0) == pytest.approx([0.0, -v / r, 0.0, v / r], abs=1e-12)
    # left null vector (1, -1, 1, -1)/2: one wheel at 1 rad/s alone -> residual 0.5
    assert kin.slip_residual([1.0, 0.0, 0.0, 0.0]) == pytest.approx(0.5)


def test_x_drive_is_fastest_along_the_axes_and_slowest_along_diagonals():
    R, r, L = 0.3, 0.05, 40.0
    kin = x_drive(R, r)
    top = kin.top_speeds(L)
    assert top["vx"] == pytest.approx(SQ2 * r * L) and top["vy"] == pytest.approx(SQ2 * r * L)
    d = kin.worst_direction(L)
    assert d.worst_speed == pytest.approx(r * L, rel=1e-12)
    assert min(abs(d.worst_angle - 45 * DEG), abs(d.worst_angle + 45 * DEG)) < 1e-9
    assert d.best_speed == pytest.approx(SQ2 * r * L, rel=1e-12)


def test_per_wheel_limits_change_the_top_speed():
    kin = x_mecanum()
    top = kin.top_speeds([30.0, 30.0, 30.0, 15.0])  # a weak rear-right motor
    assert top["vx"] == pytest.approx(R_WHEEL * 15.0)


# ---------------------------------------------------------------- the thesis, literally
@st.composite
def thesis_omni(draw):
    """Eq. 2.9 inputs: per wheel (alpha, theta, R, r); heading; world twist."""
    n = draw(st.integers(3, 8))
    wheels = [(draw(fl(-math.pi, math.pi)), draw(fl(-math.pi, math.pi)), draw(fl(0.05, 0.5)),
               draw(fl(0.02, 0.15))) for _ in range(n)]
    return wheels, draw(fl(-10, 10)), (draw(fl(-2, 2)), draw(fl(-2, 2)), draw(fl(-5, 5)))


@given(thesis_omni())
def test_ik_field_equals_thesis_eq_2_9_for_omni_wheels(case):
    wheels, phi, (xd, yd, om) = case
    # eq. 2.9: omega_i = (1/r_i)(-sin(phi+alpha_i) x' + cos(phi+alpha_i) y'
    #                            + R_i omega sin(alpha_i - theta_i))
    thesis = [(-math.sin(phi + al) * xd + math.cos(phi + al) * yd + R * om * math.sin(al - th)) / r
              for al, th, R, r in wheels]
    # alpha from y_l to the wheel axis y_w -> beta = alpha + 90 deg; theta from y_l to p_i.
    kin = Kinematics([WheelGeometry(-R * math.sin(th), R * math.cos(th), al + math.pi / 2, 0.0, r)
                      for al, th, R, r in wheels])
    assert kin.ik_field(xd, yd, om, phi) == pytest.approx(thesis, rel=1e-9, abs=1e-9)


def _thesis_eq_5_7(xd, yd, psi_dot, psi, alpha, delta, R, r, rotation_sign):
    """Eq. 5.7 (wheels rolling along E_x, alpha = angle of p_i from E_x) with the rotation
    term R psi' sin(alpha - delta) multiplied by rotation_sign."""
    rot = rotation_sign * R * psi_dot * math.sin(alpha - delta)
    return (xd * math.cos(psi + delta) + yd * math.sin(psi + delta) + rot) / (r * math.cos(delta))


@given(fl(-3, 3), fl(-1, 1), fl(-1, 1), fl(-3, 3))
def test_thesis_eq_5_7_agrees_once_its_rotation_sign_is_made_counter_clockwise(psi, xd, yd, wz):
    # model.md: eq. 5.3 is the velocity of a clockwise turn; with CCW psi' the term is
    # R psi' sin(delta - alpha). Check on the X-Mecanum cart.
    kin = x_mecanum()
    ours = kin.ik_field(xd, yd, wz, psi)
    R = math.hypot(A, B)
    for w, got in zip(kin.wheels, ours):
        al = math.atan2(w.y_m, w.x_m)
        ccw = _thesis_eq_5_7(xd, yd, wz, psi, al, w.delta_rad, R, w.radius_m, -1.0)
        printed_cw = _thesis_eq_5_7(xd, yd, -wz, psi, al, w.delta_rad, R, w.radius_m, +1.0)
        assert got == pytest.approx(ccw, rel=1e-9, abs=1e-9)
        assert got == pytest.approx(printed_cw, rel=1e-9, abs=1e-9)


def test_thesis_eq_5_7_as_printed_turns_the_wrong_way():
    kin = x_mecanum()
    fl_wheel = kin.wheels[0]
    printed = _thesis_eq_5_7(0, 0, 1.0, 0.0, math.atan2(B, A), fl_wheel.delta_rad,
                             math.hypot(A, B), R_WHEEL, +1.0)
    assert printed == pytest.approx(-kin.ik(0, 0, 1.0)[0])


# ---------------------------------------------------------------- properties, random robots


twist = st.tuples(fl(-3, 3), fl(-3, 3), fl(-6, 6))


@given(geometries(), twist)
def test_odometry_recovers_the_commanded_twist(wheels, xi):
    kin = good(wheels)
    assert kin.fk(kin.ik(*xi)) == pytest.approx(xi, abs=1e-9)


@given(geometries(), twist)
def test_ik_is_the_jacobian_times_the_twist_and_fills_the_callers_list(wheels, xi):
    kin = Kinematics(wheels)
    out = [0.0] * kin.n
    got = kin.ik(*xi, out=out)
    assert got is out
    np.testing.assert_allclose(out, kin.jacobian @ np.array(xi), rtol=1e-12, atol=1e-12)
    assert kin.ik(*xi) == out


@given(geometries(), st.lists(fl(-50, 50), min_size=8, max_size=8))
def test_fk_is_the_least_squares_twist(wheels, speeds):
    kin = good(wheels)
    speeds = speeds[: kin.n]
    expect = np.linalg.lstsq(kin.jacobian, np.array(speeds), rcond=None)[0]
    assert kin.fk(speeds) == pytest.approx(tuple(expect), abs=1e-9)
    np.testing.assert_allclose(kin.pinv, np.linalg.pinv(kin.jacobian), atol=1e-12)


@given(geometries(), twist, fl(1.0, 100.0))
def test_saturation_keeps_direction_and_brings_every_wheel_within_the_limit(wheels, xi, lim):
    kin = good(wheels)
    vx, vy, wz, s = kin.saturate(*xi, lim)
    peak_in = max(abs(w) for w in kin.ik(*xi))
    peak_out = max(abs(w) for w in kin.ik(vx, vy, wz))
    assert 0.0 < s <= 1.0
    assert peak_out <= lim * (1 + 1e-12)
    v_in, v_out = np.array(xi), np.array([vx, vy, wz])
    # parallel and the same sense: cross product zero, dot product = |in||out|
    assert np.linalg.norm(np.cross(v_in, v_out)) <= 1e-12 * (1 + np.linalg.norm(v_in)) ** 2
    assert v_in @ v_out >= 0.0
    np.testing.assert_allclose(v_out, s * v_in, rtol=1e-12, atol=1e-15)
    if peak_in <= lim:
        assert (vx, vy, wz, s) == (*xi, 1.0)
    else:  # the largest factor: the busiest wheel ends exactly at the limit
        assert peak_out == pytest.approx(lim, rel=1e-12)


@given(geometries(), twist, st.lists(fl(1.0, 100.0), min_size=8, max_size=8))
def test_per_wheel_saturation_respects_each_wheels_own_limit(wheels, xi, lims):
    kin = good(wheels)
    lims = lims[: kin.n]
    vx, vy, wz, s = kin.saturate(*xi, lims)
    out = kin.ik(vx, vy, wz)
    assert all(abs(w) <= L * (1 + 1e-12) for w, L in zip(out, lims))
    np.testing.assert_allclose([vx, vy, wz], s * np.array(xi), rtol=1e-12, atol=1e-15)
    ratios = [abs(w) / L for w, L in zip(kin.ik(*xi), lims)]
    if max(ratios) > 1.0:
        assert max(abs(w) / L for w, L in zip(out, lims)) == pytest.approx(1.0, rel=1e-12)
    else:
        assert s == 1.0


def test_saturation_scales_the_whole_twist_not_one_axis():
    # X-Mecanum, 0.05 m wheels, 20 rad/s: (1, 0.5, 0) would need FR = 1.5/0.05 = 30 rad/s.
    # Per-axis clipping would change the heading of travel; one factor 2/3 keeps it.
    kin = x_mecanum()
    vx, vy, wz, s = kin.saturate(1.0, 0.5, 0.0, 20.0)
    assert s == pytest.approx(2.0 / 3.0)
    assert (vx, vy, wz) == pytest.approx((2.0 / 3.0, 1.0 / 3.0, 0.0))
    assert kin.saturate(0.1, 0.1, 0.1, 20.0) == (0.1, 0.1, 0.1, 1.0)


@given(geometries(min_n=4), twist, st.integers(0, 7), fl(0.1, 10.0))
def test_slip_residual_is_zero_for_consistent_wheels_and_positive_when_one_is_off(
        wheels, xi, k, d):
    kin = good(wheels)
    k %= kin.n
    # Without wheel k the rest must still pin the twist (well), or its reading is just "motion".
    # Then |(I - J J+) e_k|^2 = 1/(1 + J_k (J'^T J')^-1 J_k^T) >= 1/(352/6.7e-3)^2 here.
    assume(np.linalg.cond(np.delete(kin.jacobian, k, axis=0)) < 1e3)
    speeds = kin.ik(*xi)
    assert kin.slip_residual(speeds) <= 1e-9 * (1 + max(map(abs, speeds)))
    speeds[k] += d
    expect = np.linalg.norm(speeds - kin.jacobian @ (kin.pinv @ speeds))
    assert kin.slip_residual(speeds) == pytest.approx(expect, rel=1e-9, abs=1e-12)
    assert kin.slip_residual(speeds) > 1e-5 * d


@given(geometries(min_n=3, max_n=3), st.lists(fl(-50, 50), min_size=3, max_size=3))
def test_three_wheels_never_report_slip(wheels, speeds):
    kin = good(wheels)
    assert kin.slip_residual(speeds) == 0.0


@given(geometries(), fl(1.0, 100.0))
@settings(deadline=None, max_examples=50)
def test_worst_and_best_directions_bound_a_dense_search(wheels, lim):
    kin = good(wheels)
    d = kin.worst_direction(lim)
    t = np.linspace(0, math.pi, 20000, endpoint=False)
    speed = lim / np.max(np.abs(kin.jacobian[:, :2] @ np.stack([np.cos(t), np.sin(t)])), axis=0)
    assert d.worst_speed <= speed.min() * (1 + 1e-12)
    assert d.worst_speed == pytest.approx(speed.min(), rel=1e-3)
    # The best direction can be a narrow peak (two wheels nearly parallel) that a grid misses,
    # so only ">= every grid sample"; attained at its angle (below) makes it the true maximum.
    assert d.best_speed >= speed.max() * (1 - 1e-12)
    for ang, spd in ((d.worst_angle, d.worst_speed), (d.best_angle, d.best_speed)):
        assert -math.pi / 2 < ang <= math.pi / 2
        w = kin.ik(spd * math.cos(ang), spd * math.sin(ang), 0.0)
        assert max(map(abs, w)) == pytest.approx(lim, rel=1e-9)


@given(geometries(), fl(1.0, 100.0))
def test_top_speeds_put_the_busiest_wheel_exactly_at_its_limit(wheels, lim):
    kin = good(wheels)
    top = kin.top_speeds(lim)
    for key, xi in (("vx", (1, 0, 0)), ("vy", (0, 1, 0)), ("wz", (0, 0, 1))):
        w = kin.ik(*(top[key] * c for c in xi))
        assert max(map(abs, w)) == pytest.approx(lim, rel=1e-12)


# ---------------------------------------------------------------- construction checks
def test_wheels_on_one_axis_with_parallel_rollers_are_rejected_with_a_reason():
    kin = Kinematics([WheelGeometry(x, 0.0, math.pi / 2, 0.0, 0.05) for x in (-0.2, 0.0, 0.2)])
    assert kin.rank == 2
    assert kin.condition == math.inf
    assert "rank" in kin.controllability_problem()
    assert x_mecanum().controllability_problem(max_condition=1e3) is None
    assert "2 wheels" in Kinematics(x_mecanum().wheels[:2]).controllability_problem()


@pytest.mark.parametrize("bad", [
    WheelGeometry(0.1, 0.1, 0.0, 0.0, 0.0),
    WheelGeometry(0.1, 0.1, 0.0, 0.0, -0.05),
    WheelGeometry(0.1, 0.1, 0.0, math.pi / 2, 0.05),
    WheelGeometry(0.1, 0.1, 0.0, -100 * DEG, 0.05),
    WheelGeometry(math.nan, 0.1, 0.0, 0.0, 0.05),
])
def test_an_impossible_wheel_is_rejected_at_construction(bad):
    with pytest.raises(ValueError, match="wheel 1"):
        Kinematics([WheelGeometry(0.0, 0.2, 0.0, 0.0, 0.05), bad])


def test_geometry_is_frozen():
    w = WheelGeometry(0.1, 0.1, 0.0, 0.0, 0.05)
    with pytest.raises(AttributeError):
        w.radius_m = 1.0


# ---------------------------------------------------------------- frames
@given(fl(-5, 5), fl(-5, 5), fl(-10, 10))
def test_body_and_world_rotations_are_inverse(vx, vy, h):
    assert rotate_to_world(*rotate_to_body(vx, vy, h), h) == pytest.approx((vx, vy), abs=1e-12)


def test_field_forward_seen_from_a_robot_facing_left_is_to_its_right():
    assert rotate_to_body(1.0, 0.0, math.pi / 2) == pytest.approx((0.0, -1.0), abs=1e-15)
    assert rotate_to_world(1.0, 0.0, math.pi / 2) == pytest.approx((0.0, 1.0), abs=1e-15)


def test_wrap_angle_is_half_open_at_minus_pi():
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(-math.pi) == math.pi
    assert wrap_angle(3 * math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-0.5) == -0.5


# ---------------------------------------------------------------- pose integration
def _euler(x, y, psi, vx, vy, wz, dt, n=10_000, midpoint=False):
    h = dt / n
    k = np.arange(n) + (0.5 if midpoint else 0.0)
    p = psi + wz * h * k
    c, s = np.cos(p), np.sin(p)
    return (x + h * np.sum(c * vx - s * vy), y + h * np.sum(s * vx + c * vy), psi + wz * dt)


@given(fl(-5, 5), fl(-5, 5), fl(-4, 4), fl(-1.5, 1.5), fl(-1.5, 1.5), fl(-4, 4), fl(0.0, 0.01))
@settings(deadline=None)
def test_one_pose_step_equals_a_fine_euler_integration(x, y, psi, vx, vy, wz, dt):
    # Euler with 10,000 substeps errs by about |v| |wz| dt^2 / 2e4 <= 4e-8 here.
    ex, ey, epsi = _euler(x, y, psi, vx, vy, wz, dt)
    gx, gy, gpsi = integrate_pose(x, y, psi, vx, vy, wz, dt)
    assert (gx, gy) == pytest.approx((ex, ey), abs=1e-7)
    assert abs(wrap_angle(gpsi - epsi)) < 1e-12
    assert -math.pi < gpsi <= math.pi


@given(fl(-4, 4), fl(-2, 2), fl(-2, 2), st.one_of(fl(-3, 3), fl(-0.011, 0.011)), fl(0.0, 3.0))
@settings(deadline=None, max_examples=50)
def test_a_long_arc_equals_a_fine_midpoint_integration(psi, vx, vy, wz, dt):
    # Long steps and the series/closed-form switch at |wz dt| = 1e-2 (midpoint error ~1e-9).
    ex, ey, _ = _euler(0.0, 0.0, psi, vx, vy, wz, dt, n=200_000, midpoint=True)
    gx, gy, _ = integrate_pose(0.0, 0.0, psi, vx, vy, wz, dt)
    assert (gx, gy) == pytest.approx((ex, ey), abs=1e-7)


@pytest.mark.parametrize("wz", [0.0099999, 0.01, 0.0100001, -0.0100001])
def test_pose_is_continuous_across_the_small_angle_series(wz):
    # Exact: (sin(th)/wz, (1 - cos th)/wz = 2 sin^2(th/2)/wz) for vx = 1 from the origin facing +x, dt = 1.
    gx, gy, _ = integrate_pose(0.0, 0.0, 0.0, 1.0, 0.0, wz, 1.0)
    assert gx == pytest.approx(math.sin(wz) / wz, abs=1e-15)
    assert gy == pytest.approx(2 * math.sin(wz / 2) ** 2 / wz, abs=1e-15)


@given(fl(-5, 5), fl(-5, 5), fl(-4, 4), fl(-2, 2), fl(-2, 2), fl(0.0, 5.0))
def test_without_yaw_rate_the_pose_moves_on_a_straight_line(x, y, psi, vx, vy, dt):
    gx, gy, gpsi = integrate_pose(x, y, psi, vx, vy, 0.0, dt)
    wx, wy = rotate_to_world(vx, vy, psi)
    assert (gx, gy) == pytest.approx((x + wx * dt, y + wy * dt), abs=1e-12)
    assert gpsi == pytest.approx(wrap_angle(psi), abs=1e-15)


def test_driving_forward_while_turning_traces_a_circle():
    # v = 1, wz = 1: radius 1; a quarter turn from the origin facing +x ends at (1, 1) facing +y;
    # a full turn returns to the start.
    x, y, psi = integrate_pose(0, 0, 0, 1.0, 0.0, 1.0, math.pi / 2)
    assert (x, y, psi) == pytest.approx((1.0, 1.0, math.pi / 2))
    x, y, psi = integrate_pose(0, 0, 0, 1.0, 0.0, 1.0, 2 * math.pi)
    assert (x, y) == pytest.approx((0.0, 0.0), abs=1e-12)
    assert abs(wrap_angle(psi)) < 1e-12


# ---------------------------------------------------------------- acceleration limiter
@given(st.tuples(fl(-3, 3), fl(-3, 3), fl(-6, 6)), st.tuples(fl(-3, 3), fl(-3, 3), fl(-6, 6)),
       fl(1e-3, 0.1), fl(0.1, 10), fl(0.1, 20), st.one_of(st.none(), fl(0.1, 20)),
       st.one_of(st.none(), fl(0.1, 40)))
def test_acceleration_limit_keeps_direction_and_respects_both_limits(
        prev, target, dt, lin, ang, lin_dec, ang_dec):
    out = limit_acceleration(prev, target, dt, lin, ang, lin_dec, ang_dec)
    want = np.subtract(target, prev)
    got = np.subtract(out, prev)
    lin_lim = lin_dec if lin_dec is not None and np.dot(prev[:2], want[:2]) < 0 else lin
    ang_lim = ang_dec if ang_dec is not None and prev[2] * want[2] < 0 else ang
    assert math.hypot(got[0], got[1]) <= lin_lim * dt * (1 + 1e-9)
    assert abs(got[2]) <= ang_lim * dt * (1 + 1e-9)
    # one factor 0 <= k <= 1 for the whole change
    n_want = np.linalg.norm(want)
    if n_want > 0:
        k = got @ want / n_want ** 2
        assert -1e-12 <= k <= 1 + 1e-12
        np.testing.assert_allclose(got, k * want, atol=1e-12)
        if k < 1 - 1e-9:  # clamped: one of the limits is reached exactly
            assert (math.hypot(got[0], got[1]) == pytest.approx(lin_lim * dt, rel=1e-9)
                    or abs(got[2]) == pytest.approx(ang_lim * dt, rel=1e-9))
    if math.hypot(want[0], want[1]) <= lin_lim * dt and abs(want[2]) <= ang_lim * dt:
        assert out == pytest.approx(target, abs=1e-12)


def test_acceleration_limit_examples():
    # 1 m/s^2 for 0.1 s from rest toward (3, 4): 0.1 m/s along (0.6, 0.8)
    assert limit_acceleration((0, 0, 0), (3, 4, 0), 0.1, 1.0, 1.0) == pytest.approx(
        (0.06, 0.08, 0.0))
    # yaw limit binds: wz may change by 0.2 -> k = 0.1, which also shrinks the linear part
    assert limit_acceleration((0, 0, 0), (0.1, 0, 2.0), 0.1, 10.0, 2.0) == pytest.approx(
        (0.01, 0.0, 0.2))
    # slowing down uses the deceleration limit, speeding up the acceleration limit
    assert limit_acceleration((1, 0, 0), (0, 0, 0), 0.1, 1.0, 1.0, max_lin_dec=5.0) == \
        pytest.approx((0.5, 0.0, 0.0))
    assert limit_acceleration((1, 0, 0), (2, 0, 0), 0.1, 1.0, 1.0, max_lin_dec=5.0) == \
        pytest.approx((1.1, 0.0, 0.0))
    assert limit_acceleration((0, 0, 2), (0, 0, 0), 0.1, 1.0, 1.0, max_ang_dec=10.0) == \
        pytest.approx((0.0, 0.0, 1.0))
    assert limit_acceleration((1, 2, 3), (4, 5, 6), 0.0, 1.0, 1.0) == (1, 2, 3)
