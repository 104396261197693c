"""Tracking and error metrics of a PsD test (ROS-free; SI units).

* vRTHS benchmark tracking indicators (Silva, Dyke, Spencer et al. 2020):
  J1 = the delay (s) that maximises the cross-correlation of measured with
  commanded displacement; J2 = 100 σ(x_m − x_d) / σ(x_d);
  J3 = 100 max|x_m − x_d| / max|x_d|.
* OpenFresco's tracking indicator ``TI = ½ (∫ x_m dx_d − ∫ x_d dx_m)``: the
  area enclosed by the measured-vs-commanded path.  A measurement that leads
  the command gives TI > 0 (damping added: safe side); one that lags gives
  TI < 0 (damping removed, energy fed into the test: the unstable side, as
  a delay in a stiffness loop always is).
* Global errors of a response against a reference (as J4–J9 of the
  benchmark): RMS and peak of the difference, normalised by the reference's.
* The paper's error-growth finding: a power-law fit ``var ~ n^p`` with R².
* Energy balance of the PsD equation, and the split of the restoring work
  into recoverable strain energy and hysteretic (dissipated) energy per story.
"""
from __future__ import annotations

import numpy as np


def tracking_delay(commanded: np.ndarray, measured: np.ndarray, dt: float, max_lag: int = 49) -> float:
    """J1: the lag (s) of the measurement behind the command that maximises their correlation
    coefficient over the overlapping samples (0..max_lag samples searched)."""
    d = np.asarray(commanded, float)
    m = np.asarray(measured, float)
    n = len(d)
    lags = np.arange(0, min(max_lag, n - 3) + 1)
    corr = [np.corrcoef(d[: n - k], m[k:])[0, 1] for k in lags]
    return float(lags[int(np.nanargmax(corr))] * dt)


def normalised_rms_error(commanded: np.ndarray, measured: np.ndarray) -> float:
    """J2 (%): 100 σ(x_m − x_d) / σ(x_d)."""
    d = np.asarray(commanded, float)
    return float(100.0 * np.std(np.asarray(measured, float) - d) / np.std(d))


def normalised_peak_error(commanded: np.ndarray, measured: np.ndarray) -> float:
    """J3 (%): 100 max|x_m − x_d| / max|x_d|."""
    d = np.asarray(commanded, float)
    return float(100.0 * np.max(np.abs(np.asarray(measured, float) - d)) / np.max(np.abs(d)))


def tracking_indicator(commanded: np.ndarray, measured: np.ndarray) -> float:
    """OpenFresco TI (m²): ½(∫ x_m dx_d − ∫ x_d dx_m), trapezoidal; < 0 when the measurement lags."""
    d = np.asarray(commanded, float)
    m = np.asarray(measured, float)
    dd, dm = np.diff(d), np.diff(m)
    mm, md = 0.5 * (m[1:] + m[:-1]), 0.5 * (d[1:] + d[:-1])
    return float(0.5 * (np.sum(mm * dd) - np.sum(md * dm)))


def global_errors(reference: np.ndarray, response: np.ndarray) -> dict[str, float]:
    """RMS and peak of (response − reference), normalised by the reference's RMS and peak (%)."""
    ref = np.asarray(reference, float)
    err = np.asarray(response, float) - ref
    return {"rms_error_pct": float(100.0 * np.sqrt(np.mean(err ** 2)) / np.sqrt(np.mean(ref ** 2))),
            "peak_error_pct": float(100.0 * np.max(np.abs(err)) / np.max(np.abs(ref)))}


def power_law_fit(n: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """Least-squares fit of log y = log c + p log n over the points with n > 0 and y > 0.

    Returns p, c and R² of the fit in log–log space.
    """
    n = np.asarray(n, float)
    y = np.asarray(y, float)
    ok = (n > 0) & (y > 0) & np.isfinite(y)
    if ok.sum() < 3:
        raise ValueError("power-law fit needs at least 3 points with n > 0 and y > 0")
    ln, ly = np.log(n[ok]), np.log(y[ok])
    p, logc = np.polyfit(ln, ly, 1)
    fit = logc + p * ln
    ss_res = float(np.sum((ly - fit) ** 2))
    ss_tot = float(np.sum((ly - ly.mean()) ** 2))
    return {"p": float(p), "c": float(np.exp(logc)), "r2": 1.0 - ss_res / ss_tot if ss_tot > 0 else 1.0}


def energy_balance(m: np.ndarray, c: np.ndarray, ag: np.ndarray, d: np.ndarray, v: np.ndarray,
                   r: np.ndarray, iota: np.ndarray | None = None) -> dict[str, np.ndarray | float]:
    """Energy balance of the PsD equation ``M a + C v + r = -M iota ag`` along the PDTC's history (J).

    Input ``E_in = -∫ (M iota ag)·dd``, kinetic ``½ vᵀMv``, damping ``∫ (C v)·dd``, restoring
    (hysteretic + recoverable strain) ``∫ r·dd`` with the *measured* force r, all by the trapezoidal
    rule over the steps; ``error = E_in - (E_k + E_d + E_r)``, and its peak relative to max |E_in|.
    """
    iota = np.ones(d.shape[1]) if iota is None else iota
    dd = np.diff(d, axis=0)
    load = -(ag[:, None] * (m @ iota)[None, :])

    def work(force):
        return np.concatenate([[0.0], np.cumsum(np.sum(0.5 * (force[1:] + force[:-1]) * dd, axis=1))])

    e_in = work(load)
    e_d = work(v @ c.T)
    e_r = work(r)
    e_k = 0.5 * np.einsum("ni,ij,nj->n", v, m, v)
    err = e_in - (e_k + e_d + e_r)
    scale = max(float(np.max(np.abs(e_in))), 1e-30)
    return {"input": e_in, "kinetic": e_k, "damping": e_d, "restoring": e_r, "error": err,
            "relative_error": float(np.max(np.abs(err)) / scale)}


def story_drift_shear(d: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Story drifts ``d_j - d_(j-1)`` (m) and story shears ``Σ_(i>=j) f_i`` (N) of a shear building from
    floor displacements and floor forces (steps x floors)."""
    d = np.asarray(d, float)
    f = np.asarray(f, float)
    return np.diff(d, axis=1, prepend=0.0), np.cumsum(f[:, ::-1], axis=1)[:, ::-1]


def story_energy(d: np.ndarray, f: np.ndarray, k_story) -> dict[str, np.ndarray]:
    """Restoring work of a shear building per story, split into recoverable and hysteretic parts (J).

    ``d`` floor displacements (m) and ``f`` floor restoring forces (N), steps x floors.  Story j has the
    drift ``δ_j = d_j - d_(j-1)`` and the shear ``V_j = Σ_(i>=j) f_i`` (the floor forces above it), so
    the floor-wise work ``∫ f·dd`` equals ``Σ_j ∫ V_j dδ_j`` (trapezoidal rule, exactly).

    Assumption: the story unloads elastically along its initial stiffness ``k_story`` (N/m; the PDTC's
    estimate), so the energy it would give back at time t is ``E_s = ½ V_j² / k_j``; what the work does
    not store that way is dissipated, ``E_h = ∫ V_j dδ_j − E_s``.  Exact for an elastic story (E_h = 0)
    and for a bilinear one (it unloads with k_j).  A Q-hyst story unloads softer, with
    ``k_j (d_y/d_max)^0.5``: it gives back more than ½V²/k_j, so near a peak E_h is overstated by up to
    ½V²(1/k_u − 1/k_j) and dips by that much while the story unloads.  With a measured force, whatever in
    it is not F(x) (noise, the specimen's inertia and damping, the effect of a tracking error) ends up
    in E_h too.
    """
    drift, shear = story_drift_shear(d, f)
    steps = 0.5 * (shear[1:] + shear[:-1]) * np.diff(drift, axis=0)
    work = np.concatenate([np.zeros((1, d.shape[1])), np.cumsum(steps, axis=0)])
    recoverable = 0.5 * shear ** 2 / np.asarray(k_story, float)[None, :]
    return {"restoring": work, "recoverable": recoverable, "hysteretic": work - recoverable}
