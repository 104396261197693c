"""Story force–drift laws: elastic, bilinear (kinematic hardening), Q-hyst.

Units: drift in m, force in N, stiffness in N/m.

Every law is a pure function of (parameters, committed state, trial drift)
that writes a *trial* state; ``commit`` copies trial to committed, ``revert``
does the opposite.  The kernels are compiled with numba because the servo-rate
inner loop calls them tens of thousands of times per second of test; the
Python class :class:`StorySpring` wraps one spring for tests and tools.

Q-hyst follows Saiidi (1982), the model named by the seed paper (Ref. 13):
bilinear primary curve; unloading stiffness ``Ku = K0 (dy/dm)^0.5`` with dm
the largest previous excursion (``Ku = K0`` before yield); once the force
crosses zero, reloading aims at the previous maximum point in the loading
direction (the yield point if there is none yet); partial reversals unload
with Ku, and going back along an unloading line rejoins the branch it left.
If an unloading line reaches zero force only beyond the previous peak on the
other side (large ductility with a steep post-yield slope), it keeps its
slope until it meets the skeleton curve, so the force never jumps.
"""
from __future__ import annotations

import math

import numpy as np
from pdtm_ros.core.jit_cache import njit

ELASTIC, BILINEAR, QHYST = 0, 1, 2
KIND_NAMES = {"elastic": ELASTIC, "bilinear": BILINEAR, "qhyst": QHYST}

# State layout (one float64 row per spring; the same row size for every kind).
S_U, S_F, S_MODE, S_UMAXP, S_FMAXP, S_UMAXN, S_FMAXN = 0, 1, 2, 3, 4, 5, 6
S_KU, S_U0, S_RDIR, S_PREV, S_UR, S_FR = 7, 8, 9, 10, 11, 12
STATE_SIZE = 13

# Q-hyst branch modes
M_ELASTIC, M_PRIMARY, M_UNLOAD, M_RELOAD = 0.0, 1.0, 2.0, 3.0


def initial_state(kind: int, k0: float, fy: float) -> np.ndarray:
    """Virgin state row of a spring (zero drift, zero force)."""
    s = np.zeros(STATE_SIZE)
    if kind == QHYST:
        dy = fy / k0
        s[S_MODE] = M_ELASTIC
        s[S_UMAXP], s[S_FMAXP] = dy, fy
        s[S_UMAXN], s[S_FMAXN] = -dy, -fy
        s[S_KU] = k0
    return s


@njit(cache=True, inline="always")
def _primary(u, k0, fy, alpha):
    """Bilinear primary (skeleton) curve: force and slope at drift u."""
    dy = fy / k0
    if abs(u) <= dy:
        return k0 * u, k0
    sgn = 1.0 if u > 0.0 else -1.0
    return sgn * (fy + alpha * k0 * (abs(u) - dy)), alpha * k0


@njit(cache=True, inline="always")
def _qhyst(p, s, u):
    """Walk the Q-hyst branches from the state row ``s`` (modified in place) to drift u.

    Returns (force N, tangent N/m).  Several branch changes within one
    increment are handled, so large PsD steps are as exact as small servo ticks.
    """
    k0, fy, alpha = p[0], p[1], p[2]
    dy = fy / k0
    uc = s[S_U]
    fc = s[S_F]
    if u == uc:
        return fc, _qhyst_slope(p, s)
    d = 1.0 if u > uc else -1.0
    for _ in range(64):
        mode = s[S_MODE]
        if mode == M_ELASTIC:
            lim = d * dy
            if (u - lim) * d <= 0.0:
                s[S_U], s[S_F] = u, k0 * u
                return k0 * u, k0
            s[S_U], s[S_F], s[S_MODE] = lim, d * fy, M_PRIMARY
        elif mode == M_PRIMARY:
            pdir = 1.0 if s[S_F] > 0.0 else -1.0
            if d == pdir:
                f, k = _primary(u, k0, fy, alpha)
                s[S_U], s[S_F] = u, f
                if pdir > 0.0:
                    s[S_UMAXP], s[S_FMAXP] = u, f
                else:
                    s[S_UMAXN], s[S_FMAXN] = u, f
                return f, k
            _start_unloading(s, k0, dy, M_PRIMARY)
        elif mode == M_UNLOAD:
            ku, ur, fr = s[S_KU], s[S_UR], s[S_FR]
            toward_zero = -1.0 if fr > 0.0 else 1.0
            if fr == 0.0:
                toward_zero = d
            if d == toward_zero:
                u0 = ur - fr / ku
                if (u - u0) * d <= 0.0:
                    f = fr + ku * (u - ur)
                    s[S_U], s[S_F] = u, f
                    return f, ku
                peak = s[S_UMAXP] if d > 0.0 else s[S_UMAXN]
                if (peak - u0) * d > 1e-15:
                    s[S_U], s[S_F], s[S_MODE] = u0, 0.0, M_RELOAD
                    s[S_U0], s[S_RDIR] = u0, d
                    continue
                # zero force is reached beyond the previous peak on that side: keep the unloading
                # slope until the line meets the skeleton's post-yield branch (no force jump)
                if ku <= alpha * k0:
                    f = fr + ku * (u - ur)
                    s[S_U], s[S_F] = u, f
                    return f, ku
                u_hit = (d * fy - alpha * k0 * d * dy - fr + ku * ur) / (ku - alpha * k0)
                if (u - u_hit) * d <= 0.0:
                    f = fr + ku * (u - ur)
                    s[S_U], s[S_F] = u, f
                    return f, ku
                f_hit = fr + ku * (u_hit - ur)
                s[S_U], s[S_F], s[S_MODE] = u_hit, f_hit, M_PRIMARY
                if d > 0.0:
                    s[S_UMAXP], s[S_FMAXP] = u_hit, f_hit
                else:
                    s[S_UMAXN], s[S_FMAXN] = u_hit, f_hit
            else:
                if (u - ur) * d <= 0.0:
                    f = fr + ku * (u - ur)
                    s[S_U], s[S_F] = u, f
                    return f, ku
                s[S_U], s[S_F], s[S_MODE] = ur, fr, s[S_PREV]
        else:  # M_RELOAD toward the previous peak in direction S_RDIR
            rdir, u0 = s[S_RDIR], s[S_U0]
            if rdir > 0.0:
                ut, ft = s[S_UMAXP], s[S_FMAXP]
            else:
                ut, ft = s[S_UMAXN], s[S_FMAXN]
            span = ut - u0
            if span * rdir <= 1e-15:
                # the peak lies behind the zero crossing: go straight to the skeleton
                f, k = _primary(u, k0, fy, alpha)
                s[S_U], s[S_F], s[S_MODE] = u, f, M_PRIMARY
                return f, k
            kr = ft / span
            if d == rdir:
                if (u - ut) * d <= 0.0:
                    f = kr * (u - u0)
                    s[S_U], s[S_F] = u, f
                    return f, kr
                s[S_U], s[S_F], s[S_MODE] = ut, ft, M_PRIMARY
            else:
                _start_unloading(s, k0, dy, M_RELOAD)
    return s[S_F], k0  # unreachable in practice: 64 branch changes in one increment


@njit(cache=True, inline="always")
def _start_unloading(s, k0, dy, prev_mode):
    dm = max(s[S_UMAXP], -s[S_UMAXN], dy)
    s[S_KU] = k0 * math.sqrt(dy / dm)
    s[S_UR], s[S_FR] = s[S_U], s[S_F]
    s[S_PREV] = prev_mode
    s[S_MODE] = M_UNLOAD


@njit(cache=True, inline="always")
def _qhyst_slope(p, s):
    mode = s[S_MODE]
    if mode == M_ELASTIC:
        return p[0]
    if mode == M_UNLOAD:
        return s[S_KU]
    if mode == M_PRIMARY:
        return p[2] * p[0]
    ut = s[S_UMAXP] if s[S_RDIR] > 0.0 else s[S_UMAXN]
    ft = s[S_FMAXP] if s[S_RDIR] > 0.0 else s[S_FMAXN]
    return ft / (ut - s[S_U0])


@njit(cache=True, inline="always")
def _bilinear(p, s, u):
    """Bilinear with kinematic hardening (OpenSees Steel01 without isotropic hardening)."""
    k0, fy, alpha = p[0], p[1], p[2]
    f = s[S_F] + k0 * (u - s[S_U])
    upper = alpha * k0 * u + (1.0 - alpha) * fy
    lower = alpha * k0 * u - (1.0 - alpha) * fy
    k = k0
    if f > upper:
        f, k = upper, alpha * k0
    elif f < lower:
        f, k = lower, alpha * k0
    s[S_U], s[S_F] = u, f
    return f, k


@njit(cache=True, inline="always")
def spring_trial(kind, p, committed, trial, u):
    """Trial force (N) and tangent (N/m) at drift u (m); writes the trial state row."""
    for q in range(trial.shape[0]):  # trial = committed (an explicit loop: a numba slice copy costs ~25 ns)
        trial[q] = committed[q]
    if kind == ELASTIC:
        trial[S_U], trial[S_F] = u, p[0] * u
        return p[0] * u, p[0]
    if kind == BILINEAR:
        return _bilinear(p, trial, u)
    return _qhyst(p, trial, u)


class StorySpring:
    """One story's force–drift law with explicit trial / commit / revert state."""

    def __init__(self, kind: str, k0: float, fy: float = np.inf, alpha: float = 0.0):
        if kind not in KIND_NAMES:
            raise ValueError(f"unknown hysteresis {kind!r}: use one of {sorted(KIND_NAMES)}")
        self.kind_name = kind
        self.kind = KIND_NAMES[kind]
        fy_eff = fy if np.isfinite(fy) else 1e300
        self.params = np.array([k0, fy_eff, alpha], dtype=float)
        self.committed = initial_state(self.kind, k0, fy_eff)
        self.trial = self.committed.copy()

    @property
    def k0(self) -> float:
        return float(self.params[0])

    def set_trial(self, drift: float) -> tuple[float, float]:
        """Force (N) and tangent (N/m) at trial drift (m); the committed state is untouched."""
        f, k = spring_trial(self.kind, self.params, self.committed, self.trial, float(drift))
        return float(f), float(k)

    def commit(self) -> None:
        self.committed[:] = self.trial

    def revert(self) -> None:
        self.trial[:] = self.committed

    @property
    def force(self) -> float:
        return float(self.committed[S_F])

    @property
    def drift(self) -> float:
        return float(self.committed[S_U])
