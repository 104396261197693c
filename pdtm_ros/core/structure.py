"""Linear structural matrices of a shear building: stiffness, Rayleigh damping, natural frequencies.

What the specimen (:mod:`.building`) and the PDTC's numerical model
(:mod:`.integrators`, :func:`pdtm_ros.params.assembly.pdtc_matrices`) both need;
ROS-free and free of any plant model.  Units: kg, N/m, N s/m, rad/s.
"""
from __future__ import annotations

import numpy as np


def rayleigh_damping(m: np.ndarray, k: np.ndarray, zeta: float) -> np.ndarray:
    """Rayleigh damping matrix C = a0 M + a1 K with ratio zeta on the first and last modes."""
    if zeta == 0.0:
        return np.zeros_like(k)
    a0, a1 = rayleigh_coefficients(m, k, zeta)
    return a0 * m + a1 * k


def rayleigh_coefficients(m: np.ndarray, k: np.ndarray, zeta: float) -> tuple[float, float]:
    """a0 (1/s), a1 (s) of C = a0 M + a1 K with ratio zeta on the first and last modes (one mode: a1 = 0)
    — e.g. for an OpenSees ``rayleigh a0 0 0 a1`` (a1 on the initial stiffness) of the same test."""
    w = natural_frequencies(m, k)
    wi, wj = w[0], w[-1]
    if len(w) == 1:
        return 2.0 * zeta * wi, 0.0
    return 2.0 * zeta * wi * wj / (wi + wj), 2.0 * zeta / (wi + wj)


def modes(m: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues omega^2 ((rad/s)^2, ascending) and mass-normalised mode shapes (columns,
    ``phi.T M phi = I``) of ``K phi = omega^2 M phi``, M symmetric positive definite.

    numpy only (Cholesky M = L L^T, then the symmetric ``L^-1 K L^-T``), so that a test's assembly
    does not load scipy."""
    m = np.asarray(m, dtype=float)
    li = np.linalg.inv(np.linalg.cholesky(m))
    a = li @ np.asarray(k, dtype=float) @ li.T
    lam, vec = np.linalg.eigh(0.5 * (a + a.T))
    return lam, li.T @ vec


def natural_frequencies(m: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Circular natural frequencies (rad/s), ascending, of M x'' + K x = 0."""
    lam, _ = modes(m, k)
    return np.sqrt(np.clip(lam, 0.0, None))


def shear_stiffness(k_story) -> np.ndarray:
    """Tridiagonal stiffness matrix (N/m) of a shear building from story stiffnesses."""
    k_story = np.asarray(k_story, dtype=float)
    n = len(k_story)
    k = np.zeros((n, n))
    for i in range(n):
        k[i, i] += k_story[i]
        if i + 1 < n:
            k[i, i] += k_story[i + 1]
            k[i, i + 1] = k[i + 1, i] = -k_story[i + 1]
    return k
