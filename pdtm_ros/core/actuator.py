"""Electro-hydraulic actuators, eq. (3) of the paper: ``f' = -Kh x' + Kh Kq u``.

One actuator per floor, between the reaction wall and the floor.  Units:
force N, displacement m, servo-valve current A, Kh in N/m, Kq in (m/s)/A.

What a real actuator adds to eq. (3), and a rehearsal needs:

* servo-valve current saturation ``|u| <= u_max`` (rated current);
* first-order valve lag ``tau i' = -i + u`` (spool dynamics; tau = 0 → none);
* leakage across the piston, a flow proportional to the load pressure:
  ``f' = -Kh x' + Kh Kq i - Kh c_leak f``, which acts like force feedback
  (the paper: G^f should take leakage into account; c_leak/Kq adds to G^f);
* force capacity ``|f| <= f_max`` (relief valves) and stroke ``|x| <= stroke``
  (an excursion past it is counted and reported).

Over a servo tick the current is held (zero-order hold of the D/A converter)
and the piston moves at constant speed from the specimen's position x_k to
its predicted x_{k+1} (the exchange with the building); the linear part is
integrated exactly.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pdtm_ros.core.jit_cache import njit


@njit(cache=True, inline="always")
def actuator_step(valve, force, u, dx, x, h, phi, gam, u_max, f_max, stroke):
    """Eq. (3) over one servo tick (its matrices phi, gam: :func:`zoh_matrices`): advance valve state (A)
    and forces (N) over a tick of h s with current u (A) held and the piston moving by dx (m) at
    constant speed to its new position x (m).

    Returns 1 if any valve current saturated this tick, 2 if any piston is past
    its stroke (x in m), 3 for both, 0 otherwise.
    """
    n = force.shape[0]
    flags = 0
    for i in range(n):
        ui = u[i]
        if ui > u_max[i]:
            ui = u_max[i]
            flags |= 1
        elif ui < -u_max[i]:
            ui = -u_max[i]
            flags |= 1
        if abs(x[i]) > stroke[i]:
            flags |= 2
        q = valve[i]
        f = force[i]
        v = dx[i] / h
        qn = phi[i, 0, 0] * q + phi[i, 0, 1] * f + gam[i, 0, 0] * ui + gam[i, 0, 1] * v
        fn = phi[i, 1, 0] * q + phi[i, 1, 1] * f + gam[i, 1, 0] * ui + gam[i, 1, 1] * v
        if fn > f_max[i]:
            fn = f_max[i]
        elif fn < -f_max[i]:
            fn = -f_max[i]
        valve[i] = qn
        force[i] = fn
    return flags


def zoh_matrices(kh: float, kq: float, tau: float, c_leak: float, h: float):
    """Eq. (3) of the paper, the hydraulic actuator, with the valve lag and leakage of this module::

        f' = -Kh x' + Kh Kq i - Kh c_leak f       (3, with i = u and c_leak = 0 in the paper)
        tau i' = -i + u                           (valve spool; tau = 0: i = u)

    discretised exactly with a zero-order hold over h s (u and x' constant over the tick):
    ``[i, f]_{k+1} = phi [i, f]_k + gamma [u, x']``, as :func:`actuator_step` applies it.  f N, x' m/s,
    u and i A, Kh N/m, Kq (m/s)/A, c_leak (m/s)/N, tau s.  With state [i, f] and input [u, x']:
    ``A = [[-1/tau, 0], [Kh Kq, -Kh c_leak]]``, ``B = [[1/tau, 0], [0, -Kh]]``, ``phi = e^{A h}``,
    ``gamma = int_0^h e^{A s} ds B``.  A is lower triangular, so both have closed forms in its eigenvalues
    ``p = -1/tau`` and ``q = -Kh c_leak`` (``expm1`` keeps them exact for small exponents); only when p and
    q nearly coincide (the closed form's divided differences lose digits) is the matrix exponential taken
    numerically (scipy).
    """
    lam = kh * c_leak
    q = -lam
    if tau > 0.0:
        p = -1.0 / tau
        if abs(p - q) <= 1e-3 * max(abs(p), abs(q)):
            from scipy.linalg import expm

            a = np.array([[p, 0.0], [kh * kq, q]])
            b = np.array([[1.0 / tau, 0.0], [0.0, -kh]])
            aug = np.zeros((4, 4))
            aug[:2, :2], aug[:2, 2:] = a * h, b * h
            e = expm(aug)
            return e[:2, :2], e[:2, 2:]
        ep, eq = np.exp(p * h), np.exp(q * h)
        ip = np.expm1(p * h) / p  # int_0^h e^{p s} ds
        iq = np.expm1(q * h) / q if q != 0.0 else h
        phi = np.array([[ep, 0.0], [kh * kq * (ep - eq) / (p - q), eq]])
        gam = np.array([[ip / tau, 0.0], [kh * kq * (ip - iq) / (p - q) / tau, -kh * iq]])
        return phi, gam
    decay = np.exp(-lam * h)
    integral = h if lam == 0.0 else (1.0 - decay) / lam
    phi = np.array([[0.0, 0.0], [0.0, decay]])
    gam = np.array([[1.0, 0.0], [integral * kh * kq, -integral * kh]])
    return phi, gam


@dataclass
class ActuatorParams:
    """Per-floor actuator constants (vectors of length n)."""

    kh: np.ndarray  # hydraulic (oil column + connection) stiffness, N/m
    kq: np.ndarray  # current influence (flow gain / area), (m/s)/A
    u_max: np.ndarray  # rated servo-valve current, A
    tau: np.ndarray  # valve lag time constant, s
    c_leak: np.ndarray  # leakage coefficient, (m/s)/N
    f_max: np.ndarray  # force capacity, N
    stroke: np.ndarray  # half stroke, m


class HydraulicActuators:
    """The n actuators' state and their servo-tick update (eq. 3 with valve model)."""

    def __init__(self, params: ActuatorParams, h: float):
        self.p = params
        self.h = h
        n = len(params.kh)
        self.n = n
        self.phi = np.empty((n, 2, 2))
        self.gam = np.empty((n, 2, 2))
        for i in range(n):
            self.phi[i], self.gam[i] = zoh_matrices(params.kh[i], params.kq[i], params.tau[i],
                                                    params.c_leak[i], h)
        self.valve = np.zeros(n)
        self.force = np.zeros(n)
        self.stroke_exceeded = 0
        self.saturated_ticks = 0

    def step(self, u: np.ndarray, dx: np.ndarray, x: np.ndarray) -> None:
        """One servo tick: valve currents u (A) held, piston moved by dx (m) to x (m)."""
        flags = actuator_step(self.valve, self.force, u, dx, x, self.h, self.phi, self.gam,
                              self.p.u_max, self.p.f_max, self.p.stroke)
        self.saturated_ticks += flags & 1
        self.stroke_exceeded += flags >> 1
