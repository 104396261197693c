"""Design analysis of the AC's servo loop (:mod:`.controller`, eq. 1).

It linearises the inner loop, eq. (4), with the building's initial
stiffness K, and adds what :mod:`.actuator` models (valve lag, leakage) and
the specimen's physical damping:

* condition (5) ``Kh Gf > Gd > 0`` (stability for a wide class of restoring forces):
  :func:`pdtm_ros.core.controller.condition5`,
* condition (6) ``Gf K << Gd``, reported as the ratio ``||Gd^-1 Gf K||_2``: :func:`condition6_ratio`,
* continuous closed-loop eigenvalues, and the spectral radius of the servo-rate
  loop exactly as the emulator samples it (AC at the servo rate with one
  period of computation delay, position/force exchange between actuators
  and specimen once per tick),
* the 2 % settling time of a step command and the steady-state tracking
  error ``(Gd + Gf K)^-1 Gf K d`` (leakage counted into Gf).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pdtm_ros.core.actuator import ActuatorParams, zoh_matrices
from pdtm_ros.core.controller import condition5


@dataclass
class LoopDesign:
    """Result of :func:`analyse_loop`; every field in SI units."""

    condition5: np.ndarray  # per floor: Kh Gf > Gd > 0
    condition5_margin: np.ndarray  # Kh Gf / Gd per floor (> 1 required)
    condition6_ratio: float  # ||Gd^-1 Gf K||_2 (<< 1 wanted)
    eigenvalues: np.ndarray  # continuous closed loop, 1/s
    sampled_spectral_radius: float  # servo-rate loop as emulated (< 1 required)
    settling_time: float  # s, 2 % band, step command on every floor
    steady_state_error: np.ndarray  # (Gd + Gf K)^-1 Gf K  (dimensionless matrix)
    relative_error_unit_step: np.ndarray  # error per floor for d = ones, fraction
    notes: list = field(default_factory=list)

    @property
    def continuous_stable(self) -> bool:
        return bool(np.all(self.eigenvalues.real < 0.0))

    @property
    def sampled_stable(self) -> bool:
        return self.sampled_spectral_radius < 1.0

    @property
    def ok(self) -> bool:
        return bool(np.all(self.condition5)) and self.continuous_stable and self.sampled_stable


def condition6_ratio(gd, gf, k) -> float:
    """Condition (6) of the paper, accuracy: the steady-state tracking error is small if::

        G^f K << G^d                                                      (6)

    reported as ``||(G^d)^-1 G^f K||_2`` (dimensionless, << 1 wanted; inf if some G^d <= 0): gd (A/m) and
    gf (A/N) vectors, K (N/m) the specimen's initial stiffness matrix."""
    gd, gf = np.asarray(gd, dtype=float), np.asarray(gf, dtype=float)
    if not np.all(gd > 0):
        return np.inf
    return float(np.linalg.norm(np.linalg.solve(np.diag(gd), np.diag(gf) @ k), 2))


def _continuous_loop(m, c, k, a: ActuatorParams, gd, gf):
    """A matrix of the linearised eq. (4), state [x, x', i, f], input d."""
    n = len(gd)
    z = np.zeros((n, n))
    eye = np.eye(n)
    minv = np.linalg.inv(m)
    kh, kq = np.diag(a.kh), np.diag(a.kq)
    lag = np.array([1.0 / t if t > 0 else 0.0 for t in a.tau])
    rows = [
        [z, eye, z, z],
        [-minv @ k, -minv @ c, z, minv],
        [-np.diag(lag * gd), z, -np.diag(lag), -np.diag(lag * gf)],
        [z, -kh, kh @ kq, -kh @ np.diag(a.c_leak)],
    ]
    A = np.block(rows)
    B = np.vstack([z, z, np.diag(lag * gd), z])
    instant = np.array([t <= 0 for t in a.tau])
    if instant.any():
        # valves without lag: substitute i = u into the force equation, keep i as a dummy decaying state
        for i in np.flatnonzero(instant):
            r_i, r_f = 2 * n + i, 3 * n + i
            A[r_i, :] = 0.0
            A[r_i, r_i] = -1.0
            A[r_f, 2 * n + i] = 0.0
            A[r_f, i] += -a.kh[i] * a.kq[i] * gd[i]
            A[r_f, 3 * n + i] += -a.kh[i] * a.kq[i] * gf[i]
            B[r_f, i] = a.kh[i] * a.kq[i] * gd[i]
    return A, B


def sampled_loop(m, c, k, a: ActuatorParams, gd, gf, h, lag: int = 1):
    """Exact linear map of one emulated servo tick, state [x, v, acc, i, f, u], input d.

    Mirrors :class:`pdtm_ros.core.psd_test.ServoLoop` for linear springs: eq. (1)
    on noise-free measurements, applied to the valves one tick later (state u);
    explicit-Newmark predictor of the specimen, actuators over the displacement
    increment, specimen corrector with f_{k+1}.  ``lag`` > 1: the valves get, over
    the interval from tick j, the current computed from sample j - lag (a slower AC;
    the state grows by lag - 1 delayed currents, :class:`pdtm_ros.core.plant.ValveHold`).
    """
    Ad, Bd = _sampled_loop(m, c, k, a, gd, gf, h)
    if lag <= 1:
        return Ad, Bd
    n, N = len(gd), Ad.shape[0]
    U = slice(5 * n, 6 * n)
    extra = (lag - 1) * n
    A2, B2 = np.zeros((N + extra, N + extra)), np.zeros((N + extra, n))
    A2[:N, :N], B2[:N] = Ad, Bd
    stage = [slice(N + j * n, N + (j + 1) * n) for j in range(lag - 1)]
    A2[stage[0], :N], B2[stage[0]] = Ad[U, :], Bd[U]  # eq. (1) from this tick's sample goes in the queue ...
    A2[U, :], B2[U] = 0.0, 0.0
    for j in range(1, lag - 1):
        A2[stage[j], stage[j - 1]] = np.eye(n)
    A2[U, stage[-1]] = np.eye(n)  # ... and reaches the valves lag ticks later
    return A2, B2


def _sampled_loop(m, c, k, a: ActuatorParams, gd, gf, h):
    n = len(gd)
    N = 6 * n
    X, V, ACC, I, F, U = (slice(j * n, (j + 1) * n) for j in range(6))
    eye = np.eye(n)
    Ad = np.zeros((N, N))
    Bd = np.zeros((N, n))
    # x_{k+1}
    Ad[X, X] = eye
    Ad[X, V] = h * eye
    Ad[X, ACC] = 0.5 * h * h * eye
    # u_{k+1} (to be applied next tick) = -gd (x_k - d) - gf f_k
    Ad[U, X] = -np.diag(gd)
    Ad[U, F] = -np.diag(gf)
    Bd[U, :] = np.diag(gd)
    # [i, f]_{k+1} = phi [i, f]_k + gam [u_k, (x_{k+1} - x_k)/h]
    for j in range(n):
        phi, gam = zoh_matrices(a.kh[j], a.kq[j], a.tau[j], a.c_leak[j], h)
        for row, sl in ((0, I), (1, F)):
            r = sl.start + j
            Ad[r, I.start + j] += phi[row, 0]
            Ad[r, F.start + j] += phi[row, 1]
            Ad[r, U.start + j] += gam[row, 0]
            Ad[r, V.start + j] += gam[row, 1]
            Ad[r, ACC.start + j] += gam[row, 1] * 0.5 * h
    # acc_{k+1} = minv_eff (f_{k+1} - K x_{k+1} - C (v + h/2 acc)),  v_{k+1} = v + h/2 (acc + acc_{k+1})
    minv_eff = np.linalg.inv(m + 0.5 * h * c)
    damp = np.zeros((n, N))
    damp[:, V] = c
    damp[:, ACC] = 0.5 * h * c
    Ad[ACC, :] = minv_eff @ (Ad[F, :] - k @ Ad[X, :] - damp)
    Bd[ACC, :] = minv_eff @ Bd[F, :]
    Ad[V, :] = 0.5 * h * Ad[ACC, :]
    Bd[V, :] = 0.5 * h * Bd[ACC, :]
    Ad[V, V] += eye
    Ad[V, ACC] += 0.5 * h * eye
    return Ad, Bd


def spectral_radius(ad: np.ndarray) -> float:
    """max |eig(Ad)| of a sampled loop's state matrix: it is stable iff this is < 1; the closer to 1, the
    slower its transients die out (by this factor each servo tick)."""
    return float(np.max(np.abs(np.linalg.eigvals(ad))))


def analyse_loop(m, c, k, a: ActuatorParams, gd, gf, h, horizon: float = 2.0) -> LoopDesign:
    """Design figures of the inner loop for specimen (M, C, initial K), actuators and gains."""
    gd = np.asarray(gd, dtype=float)
    gf = np.asarray(gf, dtype=float)
    cond5, margin5 = condition5(a.kh, gd, gf)
    gd_m = np.diag(gd)
    gf_eff = np.diag(gf + np.asarray(a.c_leak) / np.asarray(a.kq))
    ratio6 = condition6_ratio(gd, gf, k)
    A, _ = _continuous_loop(m, c, k, a, gd, gf)
    eig = np.linalg.eigvals(A)
    Ad, Bd = sampled_loop(m, c, k, a, gd, gf, h)
    rho = spectral_radius(Ad)
    try:
        err = np.linalg.solve(gd_m + gf_eff @ k, gf_eff @ k)
    except np.linalg.LinAlgError:
        err = np.full_like(k, np.nan)
    rel = err @ np.ones(len(gd))
    settle = _settling_time(Ad, Bd, h, horizon) if rho < 1.0 else np.inf
    return LoopDesign(cond5, margin5, ratio6, eig, rho, settle, err, rel)


def _settling_time(Ad, Bd, h, horizon):
    """Time (s) after which every floor stays within 2 % of its final value, unit step on all floors."""
    n = Bd.shape[1]
    steps = int(round(horizon / h))
    z = np.zeros(Ad.shape[0])
    d = np.ones(n)
    xs = np.empty((steps, n))
    for s in range(steps):
        z = Ad @ z + Bd @ d
        xs[s] = z[:n]
    final = np.linalg.solve(np.eye(Ad.shape[0]) - Ad, Bd @ d)[:n]
    band = 0.02 * np.maximum(np.abs(final), 1e-12)
    outside = np.any(np.abs(xs - final) > band, axis=1)
    idx = np.flatnonzero(outside)
    if len(idx) == 0:
        return h
    if idx[-1] == steps - 1:
        return np.inf
    return float((idx[-1] + 2) * h)
