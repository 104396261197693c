"""The error-growth statistics of a PsD test, and the linear model that explains them (ROS-free; SI units).

The paper (McClamroch, Serakos & Hanson; its Ref. 5 for elastic buildings): the variance of the PsD
response error grows about linearly with the test's duration.  Given the displacement errors of a
Monte Carlo over the instruments' noise (runs x steps+1 x floors, each run minus the noise-free test):

* **variance** per step across runs (ddof = 1), ``var_n``;
* **envelope**: ``var_n`` oscillates at twice the natural frequencies (the error is a sum of
  randomly excited modes).  What is fitted is its upper envelope (:func:`envelope`): the window is cut
  into whole blocks of one fundamental natural period ``T_1 / T_e`` steps, and each block gives one
  point, its largest variance at the step where it occurs (every block holds two of the fundamental's
  variance peaks, so the dips between them are left out; a peak taken at its own step does not shift
  the trend);
* **fit** ``env ~ c n^p`` by least squares in log-log (:func:`pdtm_ros.core.metrics.power_law_fit`,
  every block weighted alike) over two windows (:data:`WINDOWS`): ``late``, from the first
  natural period on (``n >= T_1 / T_e``: after the start-up transient, in which a white force error,
  integrated twice, makes the variance grow like ``n^3``), and ``whole``, from step 1;
* **95 % confidence interval on p** by the bootstrap over runs (:func:`bootstrap_exponents`:
  scipy.stats.bootstrap, percentile method; runs resampled with replacement, the variance, its
  envelope and p recomputed for each resample).

The linear model (:func:`linear_error_variance`) is exact for a linear specimen with the ideal AC:
the error then follows ``x_{n+1} = A x_n + B eps_{n+1}`` with the integrator's own step as A, B
(taken from the integrator class itself, by linearity) and eps the load-cell noise, so
``P_{n+1} = A P_n A^T + B S B^T``.  Undamped explicit Newmark (the paper's PDTC) has its
eigenvalues on the unit circle, ``exp(+-i theta_j)`` with ``cos theta_j = 1 - (omega_j T)^2 / 2``,
and the variance grows linearly; :func:`undamped_variance_slope` is that slope.  For the realistic AC
the loop adds forces in phase with the command and its increment: :func:`equivalent_stiffness_damping`
measures them, and the linear model with them added predicts the realistic variance curve.
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import eigh

from pdtm_ros.core.metrics import power_law_fit
from pdtm_ros.core.structure import natural_frequencies

#: fit windows: name -> first step, in fundamental periods (late) or steps (whole: step 1)
WINDOWS = ("late", "whole")


def period_steps(m: np.ndarray, k: np.ndarray, dt: float) -> int:
    """Steps T_e in the fundamental natural period T_1 = 2 pi / omega_1 of (M, K) (at least 3)."""
    return max(3, int(round(2.0 * np.pi / natural_frequencies(m, k)[0] / dt)))


def window_start(window: str, period: int) -> int:
    """First step of a fit window: ``late`` the first natural period, ``whole`` step 1."""
    if window == "late":
        return period
    if window == "whole":
        return 1
    raise ValueError(f"fit window {window!r}: use one of {WINDOWS}")


def envelope(var: np.ndarray, period: int, n0: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Upper envelope of a variance curve (steps[, floors]) from step n0 on: in each whole block of
    ``period`` steps, the largest value at the step where it occurs.  Returns (steps (blocks x floors),
    values (blocks x floors)).  Taken at its own step, a peak shifts no trend (a moving maximum would:
    by half its window on a growing curve)."""
    var = np.asarray(var, float).reshape(len(var), -1)
    blocks = (len(var) - n0) // period
    if blocks < 1:
        return np.empty((0, var.shape[1]), int), np.empty((0, var.shape[1]))
    seg = var[n0:n0 + blocks * period].reshape(blocks, period, -1)
    j = seg.argmax(axis=1)
    n = n0 + np.arange(blocks)[:, None] * period + j
    return n, np.take_along_axis(seg, j[:, None, :], axis=1)[:, 0, :]


def fit_growth(var: np.ndarray, period: int, window: str = "late") -> list[dict]:
    """``env ~ c n^p`` per floor over ``window``: [{p, c, r2, n0, n1, points}] (p None when nothing grows)."""
    var = np.asarray(var, float).reshape(len(var), -1)
    n0 = window_start(window, period)
    steps, env = envelope(var, period, n0)
    out = []
    for i in range(var.shape[1]):
        try:
            fit = power_law_fit(steps[:, i], env[:, i])
        except ValueError:  # no error at all (noise off), or too short a test: nothing to fit
            fit = {"p": None, "c": None, "r2": None, "note": "no error variance to fit (or under 3 periods)"}
        out.append({**fit, "n0": int(n0), "n1": int(n0 + len(steps) * period - 1), "points": int(len(steps))})
    return out


def growth_exponents(err: np.ndarray, period: int, windows=WINDOWS) -> np.ndarray:
    """p per window and floor (windows x floors; NaN where nothing grows) of errors (runs x steps+1 x floors)."""
    var = np.asarray(err, float).var(axis=0, ddof=1)
    return np.array([[np.nan if f["p"] is None else f["p"] for f in fit_growth(var, period, w)]
                     for w in windows])


def bootstrap_exponents(err: np.ndarray, period: int, windows=WINDOWS, resamples: int = 999,
                        seed: int = 0, level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Percentile bootstrap over runs of p: (low, high) arrays, windows x floors."""
    from scipy.stats import bootstrap

    err = np.asarray(err, float)
    if len(err) < 3:
        raise ValueError("the bootstrap of p needs at least 3 runs")
    shape = (len(windows), err.shape[2])

    def stat(idx):
        return growth_exponents(err[idx.astype(int)], period, windows).ravel()

    ci = bootstrap((np.arange(len(err)),), stat, vectorized=False, n_resamples=resamples, method="percentile",
                   confidence_level=level, rng=seed).confidence_interval
    return np.reshape(ci.low, shape), np.reshape(ci.high, shape)


def growth_report(err: np.ndarray, period: int, resamples: int = 999, seed: int = 0) -> dict:
    """The study's fits: per window, per floor, p with its bootstrap 95 % CI, c, R² and the steps fitted."""
    var = np.asarray(err, float).var(axis=0, ddof=1)
    fits = {w: fit_growth(var, period, w) for w in WINDOWS}
    low = high = np.full((len(WINDOWS), var.shape[1]), np.nan)
    fitted = [w for w in WINDOWS if all(f["p"] is not None for f in fits[w])]
    if len(err) >= 3 and fitted:  # a CI only where every floor has a p
        lo, hi = bootstrap_exponents(err, period, fitted, resamples, seed)
        rows = [WINDOWS.index(w) for w in fitted]
        low, high = low.copy(), high.copy()
        low[rows], high[rows] = lo, hi
    out = {"period_steps": int(period),
           "envelope": "per block of one fundamental period: its largest variance, at its own step",
           "bootstrap": {"resamples": int(resamples), "level": 0.95, "method": "percentile, runs resampled"}}
    for j, w in enumerate(WINDOWS):
        out[w] = [{"floor": i + 1, **f, "p_ci": [None if np.isnan(low[j, i]) else float(low[j, i]),
                                                 None if np.isnan(high[j, i]) else float(high[j, i])]}
                  for i, f in enumerate(fits[w])]
    return out


# --------------------------------------------------------------------------- #
# the linear model
# --------------------------------------------------------------------------- #

def _state_keys(integ) -> list[str]:
    ck = integ.checkpoint()
    n = len(integ.M)
    return [k for k, v in ck.items() if isinstance(v, list) and len(v) == n]


def _flat(ck: dict, keys, extra) -> np.ndarray:
    return np.concatenate([np.asarray(ck[k], float) for k in keys] + [extra])


def error_transition(integ, k_spec: np.ndarray, c_rate: np.ndarray | None = None):
    """(A, B, G, keys) of the error of ``integ`` (a started :class:`~.integrators.PsDIntegrator`, reset here)
    on a linear specimen that answers a command ``c`` with ``r = K c + C_rate (c - c_prev) / T_e + eps``.

    State x = the integrator's step state (its checkpoint's arrays, ``keys``, each of n) and the last
    command c_prev; ``x_{n+1} = A x_n + B eps_{n+1}``, ``x_0 = G eps_0``.  Built by running the
    integrator's own predict/correct on unit states at zero ground motion: the scheme is linear, so
    this is its step exactly (no second copy of its formulas)."""
    n = len(integ.M)
    c_rate = np.zeros((n, n)) if c_rate is None else np.asarray(c_rate, float)
    k_spec = np.asarray(k_spec, float)
    integ.start(np.zeros(n), 0.0)
    keys = _state_keys(integ)
    template = integ.checkpoint()
    size = len(keys) * n + n

    def unflat(x):
        ck = dict(template)
        for j, key in enumerate(keys):
            ck[key] = x[j * n:(j + 1) * n].tolist()
        return ck, x[-n:]

    def step(x, eps):
        ck, c_prev = unflat(x)
        integ.restore(ck)
        c = integ.predict(0.0)
        integ.correct(k_spec @ c + c_rate @ (c - c_prev) / integ.dt + eps)
        return _flat(integ.checkpoint(), keys, c)

    zero = np.zeros(n)
    a = np.column_stack([step(e, zero) for e in np.eye(size)])
    b = np.column_stack([step(np.zeros(size), e) for e in np.eye(n)])
    g = []
    for e in np.eye(n):
        integ.start(e, 0.0)
        g.append(_flat(integ.checkpoint(), keys, zero))
    integ.start(zero, 0.0)
    return a, b, np.column_stack(g), keys


def linear_error_variance(integ, k_spec, noise_cov, steps: int, c_rate=None, noise_cov0=None) -> np.ndarray:
    """Exact variance (steps+1 x floors, m²) of the PDTC displacement error of the linear model of
    :func:`error_transition` with white force errors of covariance ``noise_cov`` (N², n x n) every step
    (``noise_cov0`` at the start, default the same)."""
    a, b, g, keys = error_transition(integ, k_spec, c_rate)
    n = len(integ.M)
    s = np.asarray(noise_cov, float)
    s0 = s if noise_cov0 is None else np.asarray(noise_cov0, float)
    q = b @ s @ b.T
    p = g @ s0 @ g.T
    d = slice(keys.index("d") * n, keys.index("d") * n + n)
    out = np.empty((steps + 1, n))
    out[0] = np.diag(p)[d]
    for i in range(steps):
        p = a @ p @ a.T + q
        out[i + 1] = np.diag(p)[d]
    return out


def undamped_variance_slope(m, k, dt: float, noise_cov) -> np.ndarray:
    """Growth per step (m² per step, per floor) of the displacement-error variance of undamped explicit
    Newmark (gamma = 1/2, beta = 0) on a linear specimen, ideal AC, white load-cell errors of covariance S.

    With mass-normalised modes phi_j (phi^T M phi = I), ``Omega_j = omega_j T_e`` and the modal error
    ``q_{n+1} - 2 cos(theta_j) q_n + q_{n-1} = -T_e^2 phi_j^T eps_n``, ``cos theta_j = 1 - Omega_j^2 / 2``,
    ``Var q_n = T_e^4 phi_j^T S phi_j sum_{m<=n} sin^2(m theta_j) / sin^2 theta_j``
    ``-> n T_e^2 phi_j^T S phi_j / (2 omega_j^2 (1 - Omega_j^2 / 4))``; the modes' cross terms stay bounded, so

    ``d Var e_i / dn = sum_j phi_ij^2 T_e^2 (phi_j^T S phi_j) / (2 omega_j^2 (1 - (omega_j T_e)^2 / 4))``.
    Needs ``omega_max T_e < 2`` (the stability limit)."""
    lam, phi = eigh(np.asarray(k, float), np.asarray(m, float))
    big = lam * dt * dt
    if np.any(big >= 4.0):
        raise ValueError("undamped explicit Newmark is unstable (omega_max T_e >= 2): no linear growth")
    s = np.asarray(noise_cov, float)
    modal = np.einsum("ij,ik,kj->j", phi, s, phi)  # phi_j^T S phi_j
    per_mode = dt * dt * modal / (2.0 * lam * (1.0 - big / 4.0))
    return (phi ** 2) @ per_mode


def equivalent_stiffness_damping(d_cmd: np.ndarray, f_meas: np.ndarray, k: np.ndarray, dt: float):
    """What a servo loop adds to a linear specimen, seen at the PsD rate (noise-free run, steps+1 x floors).

    Least squares of ``f_n - K c_n = dK c_n + C_rate (c_n - c_{n-1}) / T_e`` over the steps (c = command,
    f = force read at the end of the hold, K = the specimen's stiffness): ``dK`` (N/m; undershoot < 0)
    and ``C_rate`` (N s/m: > 0 dissipates, < 0 feeds energy).  Returns (dK, C_rate, rms of the fit's
    residual / rms of f)."""
    c = np.asarray(d_cmd, float)
    f = np.asarray(f_meas, float)
    rate = np.diff(c, axis=0) / dt
    x = np.hstack([c[1:], rate])
    y = f[1:] - c[1:] @ np.asarray(k, float).T
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    n = c.shape[1]
    resid = y - x @ coef
    return coef[:n].T, coef[n:].T, float(np.sqrt(np.mean(resid ** 2)) / np.sqrt(np.mean(f[1:] ** 2)))


def modal_damping_ratios(m, k, c) -> np.ndarray:
    """zeta_j = phi_j^T C phi_j / (2 omega_j) per mode (mass-normalised phi) of a damping-like matrix C."""
    lam, phi = eigh(np.asarray(k, float), np.asarray(m, float))
    cs = 0.5 * (np.asarray(c, float) + np.asarray(c, float).T)
    return np.einsum("ij,ik,kj->j", phi, cs, phi) / (2.0 * np.sqrt(lam))


def effective_force_noise(err: np.ndarray, m, k_eff, c_rate, dt: float) -> tuple[np.ndarray, float]:
    """The force errors a loop feeds an *undamped explicit-Newmark* PDTC, recovered from its displacement
    errors (runs x steps+1 x floors): there the command is d_n and ``M a_n + r_n = P_n``, so the force
    error is ``-M (e_{n+1} - 2 e_n + e_{n-1}) / T_e^2``; what the linear loop model
    ``r = K_eff c + C_rate (c_n - c_{n-1}) / T_e`` does not explain of it is the noise
    ``eta_n``.  Returns (covariance of eta over runs and steps n >= 1, N²; its mean lag-1
    autocorrelation over floors: 0 for white noise)."""
    e = np.asarray(err, float)
    mass = np.asarray(m, float)
    acc = (e[:, 2:] - 2.0 * e[:, 1:-1] + e[:, :-2]) / (dt * dt)
    dr = -acc @ mass.T
    c_n = e[:, 1:-1]
    rate = (e[:, 1:-1] - e[:, :-2]) / dt
    eta = dr - c_n @ np.asarray(k_eff, float).T - rate @ np.asarray(c_rate, float).T
    flat = eta.reshape(-1, eta.shape[-1])
    cov = np.cov(flat, rowvar=False)
    lag1 = np.mean([np.corrcoef(eta[:, 1:, i].ravel(), eta[:, :-1, i].ravel())[0, 1] for i in range(eta.shape[-1])])
    return cov, float(lag1)
