"""Actuator controller (AC), eq. (1): ``u = -Gd (x - d) - Gf f``.

Units: u in A, x and d in m, f in N; Gd in A/m, Gf in A/N (diagonal gains,
stored as vectors).  The design analysis of the loop it closes (which needs
a model of the actuators and the specimen) is in :mod:`.loop_design`.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def ac_current(gd, gf, x_meas, f_meas, d, out):
    """Eq. (1): valve currents (A) from measured displacement (m), force (N) and command d (m)."""
    for i in range(out.shape[0]):
        out[i] = -gd[i] * (x_meas[i] - d[i]) - gf[i] * f_meas[i]


class ActuatorController:
    """The AC electronics: eq. (1) evaluated once per servo tick."""

    def __init__(self, gd, gf):
        self.gd = np.asarray(gd, dtype=float)
        self.gf = np.asarray(gf, dtype=float)
        self.u = np.zeros(len(self.gd))

    def current(self, x_meas, f_meas, d) -> np.ndarray:
        ac_current(self.gd, self.gf, x_meas, f_meas, d, self.u)
        return self.u
