"""The roller-friction impulse solver: N one-dimensional Coulomb contacts coupled through the chassis.

Contact i has a slip velocity s_i (along its roller axis) and takes an impulse P_i bounded by
|P_i| <= b_i = mu_i N_i dt. Impulses change the slips linearly, s' = s + K P, with K the
Delassus matrix of the contacts (symmetric, positive semi-definite; constant in the body frame,
so its inverses are computed once). The Coulomb solution is the box-constrained problem

    minimise 1/2 P'KP + s'P  subject to  -b <= P <= b,

whose objective is exactly the change of kinetic energy the impulses cause: its minimiser over a
box that contains P = 0 can only remove energy. Its KKT conditions are Coulomb's law: a contact
inside its bound has zero slip afterwards (grip), a contact at its bound slips against it.

`solve` finds the exact minimiser with an active set (contacts clamped at a bound), using the
cached inverse of K's free block for each set; when nothing saturates that is one matrix-vector
product. If the active set does not settle in `ACTIVE_SET_PASSES` passes, `gauss_seidel` runs
projected Gauss-Seidel on accumulated, clamped impulses (the "sequential impulses" of rigid-body
engines), which decreases the same objective at every update.
"""

from __future__ import annotations

from operator import mul

import numpy as np

__all__ = ["ContactSolver", "ACTIVE_SET_PASSES"]

ACTIVE_SET_PASSES = 8


class ContactSolver:
    """Box-constrained Coulomb impulses for a fixed Delassus matrix K (N x N)."""

    def __init__(self, k: np.ndarray, singular: bool = False):
        """singular: K may be rank-deficient (prescribed wheel speeds, N > 3): pseudo-inverses."""
        k = np.asarray(k, dtype=float)
        self.k = k
        self.n = k.shape[0]
        self.singular = singular
        self.rows = tuple(tuple(float(v) for v in row) for row in k)
        self._cache: dict[int, tuple] = {}
        self.inverse_rows = self._block(0)[1]   # all free: the unconstrained solve
        self.calls = {"direct": 0, "active_set": 0, "gauss_seidel": 0}

    def _block(self, mask: int) -> tuple:
        """(free, inv(K_FF) rows, K_FC rows, clamped) for the contacts clamped in `mask`."""
        hit = self._cache.get(mask)
        if hit is not None:
            return hit
        free = [i for i in range(self.n) if not mask >> i & 1]
        clamped = [i for i in range(self.n) if mask >> i & 1]
        if free:
            kff = self.k[np.ix_(free, free)]
            inv = np.linalg.pinv(kff) if self.singular else np.linalg.inv(kff)
        else:
            inv = np.zeros((0, 0))
        entry = (tuple(free), tuple(tuple(float(v) for v in row) for row in inv),
                 tuple(tuple(float(self.k[i, j]) for j in clamped) for i in free), tuple(clamped))
        self._cache[mask] = entry
        return entry

    def solve(self, s: list[float], bounds: list[float], sweeps: int = 4) -> list[float]:
        """Impulses for slips s and bounds b (>= 0). Exact when the active set settles."""
        lam = [-sum(map(mul, row, s)) for row in self.inverse_rows]
        for v, b in zip(lam, bounds):
            if v > b or v < -b:
                break
        else:
            if not self.singular or self._consistent(s, lam, bounds):
                self.calls["direct"] += 1
                return lam
        found = self.active_set(s, bounds)
        if found is not None:
            lam = found
        if found is not None and (not self.singular or self._consistent(s, lam, bounds)):
            self.calls["active_set"] += 1
            return lam
        self.calls["gauss_seidel"] += 1
        return self.gauss_seidel(s, bounds, sweeps)

    def _consistent(self, s, lam, bounds, tol: float = 1e-9) -> bool:
        """With a singular K a free contact may be left slipping (inconsistent prescribed wheel
        speeds of N > 3 wheels): check that every free contact really grips."""
        for si, row, p, b in zip(s, self.rows, lam, bounds):
            if abs(p) < b and abs(si + sum(map(mul, row, lam))) > tol:
                return False
        return True

    def active_set(self, s: list[float], bounds: list[float]) -> list[float] | None:
        """Exact box-QP minimiser by an active set of clamped contacts, or None if unsettled."""
        n = self.n
        rows = self.rows
        mask = 0
        lam = [0.0] * n
        for _ in range(ACTIVE_SET_PASSES):
            free, inv, kfc, clamped = self._block(mask)
            if clamped:
                lc = [lam[j] for j in clamped]
                rhs = [s[i] + sum(map(mul, row, lc)) for i, row in zip(free, kfc)]
            else:
                rhs = [s[i] for i in free]
            for i, row in zip(free, inv):
                lam[i] = -sum(map(mul, row, rhs))
            changed = False
            for i in free:
                b = bounds[i]
                v = lam[i]
                if v > b:
                    lam[i] = b
                    mask |= 1 << i
                    changed = True
                elif v < -b:
                    lam[i] = -b
                    mask |= 1 << i
                    changed = True
            if changed:
                continue
            # clamped contacts must still want to go past their bound (gradient points outward)
            release = 0
            for i in clamped:
                if bounds[i] <= 0.0:
                    continue  # no friction under this wheel: stays at 0
                g = s[i] + sum(map(mul, rows[i], lam))
                if (lam[i] > 0.0 and g > 0.0) or (lam[i] < 0.0 and g < 0.0):
                    release |= 1 << i
            if not release:
                return lam
            mask &= ~release
        return None

    def gauss_seidel(self, s: list[float], bounds: list[float], sweeps: int) -> list[float]:
        """Projected Gauss-Seidel from zero: each contact in turn takes the impulse that would
        remove its current slip, its accumulated impulse clamped to its bound."""
        n = self.n
        rows = self.rows
        lam = [0.0] * n
        g = list(s)  # current slip s + K lam
        for _ in range(sweeps):
            for i in range(n):
                row = rows[i]
                kii = row[i]
                if kii <= 0.0:
                    continue
                old = lam[i]
                new = old - g[i] / kii
                b = bounds[i]
                if new > b:
                    new = b
                elif new < -b:
                    new = -b
                d = new - old
                if d != 0.0:
                    lam[i] = new
                    for j in range(n):
                        g[j] += row[j] * d
        return lam

    def objective(self, s, lam) -> float:
        """1/2 P'KP + s'P: the kinetic energy change these impulses cause."""
        p = np.asarray(lam)
        return float(0.5 * p @ self.k @ p + np.asarray(s) @ p)
