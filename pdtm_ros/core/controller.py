"""Actuator controller (AC), eq. (1): ``u = -Gd (x - d) - Gf f``.

Units: u in A, x and d in m, f in N; Gd in A/m, Gf in A/N (diagonal gains,
stored as vectors).  The gains' stability condition (5) is :func:`condition5`
(the AC refuses to start without it); the design analysis of the loop it
closes (which needs a model of the actuators and the specimen) is in
:mod:`.loop_design`.
"""
from __future__ import annotations

import numpy as np
from pdtm_ros.core.jit_cache import njit


@njit(cache=True, inline="always")
def ac_current(gd, gf, x_meas, f_meas, d, out):
    """Eq. (1) of the paper, the AC's control law, per floor i::

        u = -G^d (x - d) - G^f f                                          (1)

    u valve currents (A, into ``out``), x measured displacement (m), d command (m), f load-cell force (N);
    G^d (``gd``, A/m) and G^f (``gf``, A/N) diagonal gains, stored as vectors."""
    for i in range(out.shape[0]):
        out[i] = -gd[i] * (x_meas[i] - d[i]) - gf[i] * f_meas[i]


def condition5(kh, gd, gf) -> tuple[np.ndarray, np.ndarray]:
    """Condition (5) of the paper, per floor: the inner loop is stable for a wide class of restoring forces if::

        Kh G^f > G^d > 0                                                  (5)

    kh (N/m), gd (A/m), gf (A/N) vectors.  Returns (it holds, per floor; the margin Kh G^f / G^d, > 1 needed)."""
    kh, gd, gf = (np.asarray(v, dtype=float) for v in (kh, gd, gf))
    with np.errstate(divide="ignore", invalid="ignore"):
        margin = np.where(gd > 0, kh * gf / gd, 0.0)
    return (kh * gf > gd) & (gd > 0), margin


def condition5_violation(kh, gd, gf) -> str | None:
    """What is wrong when (5) fails (:func:`condition5`), on the first floor it fails on, and what to do; None
    when it holds."""
    kh, gd, gf = (np.asarray(v, dtype=float) for v in (kh, gd, gf))
    ok, _margin = condition5(kh, gd, gf)
    bad = np.flatnonzero(~ok)
    if not len(bad):
        return None
    i = int(bad[0])
    return (f"condition (5) Kh*Gf > Gd > 0 fails on floor {i + 1} (Kh*Gf = {kh[i] * gf[i]:.4g} A/m, "
            f"Gd = {gd[i]:.4g} A/m): raise gf or lower gd")


class ActuatorController:
    """The AC electronics: eq. (1) evaluated once per servo tick."""

    def __init__(self, gd, gf):
        self.gd = np.asarray(gd, dtype=float)
        self.gf = np.asarray(gf, dtype=float)
        self.u = np.zeros(len(self.gd))

    def current(self, x_meas, f_meas, d) -> np.ndarray:
        ac_current(self.gd, self.gf, x_meas, f_meas, d, self.u)
        return self.u
