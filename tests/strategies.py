"""Hypothesis strategies shared by the model tests: random wheel layouts and finite floats."""

from __future__ import annotations

import math

from hypothesis import assume, strategies as st

from holocart.firmware.model.kinematics import Kinematics, WheelGeometry

DEG = math.pi / 180.0


def fl(lo, hi):
    """Finite floats in [lo, hi]."""
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@st.composite
def geometries(draw, min_n=3, max_n=8):
    """N wheels anywhere within 0.5 m, any rolling direction, |roller angle| <= 80 deg."""
    n = draw(st.integers(min_n, max_n))
    return [WheelGeometry(draw(fl(-0.5, 0.5)), draw(fl(-0.5, 0.5)), draw(fl(-math.pi, math.pi)),
                          draw(fl(-80 * DEG, 80 * DEG)), draw(fl(0.02, 0.15)))
            for _ in range(n)]


def good(wheels):
    """The Kinematics of a layout that can drive every twist, reasonably conditioned (else skip it)."""
    kin = Kinematics(wheels)
    assume(kin.rank == 3 and kin.condition < 1e3)
    return kin
