"""Tracking and error-growth metrics on synthetic signals with known answers."""
import numpy as np
import pytest

from pdtm_ros.core.metrics import (energy_balance, global_errors, normalised_peak_error, normalised_rms_error,
                                   power_law_fit, story_energy, tracking_delay, tracking_indicator)

DT = 1.0 / 1024


def _command(n=4096):
    t = np.arange(n) * DT
    return t, 0.01 * np.sin(2 * np.pi * 1.3 * t) + 0.004 * np.sin(2 * np.pi * 3.1 * t)


@pytest.mark.parametrize("lag", [0, 3, 17])
def test_j1_finds_a_known_delay(lag):
    t, d = _command()
    m = np.interp(t - lag * DT, t, d)
    assert tracking_delay(d, m, DT) == pytest.approx(lag * DT)


def test_j2_j3_known_gain():
    _, d = _command()
    m = 0.95 * d  # 5 % undershoot
    assert normalised_rms_error(d, m) == pytest.approx(5.0, rel=1e-9)
    assert normalised_peak_error(d, m) == pytest.approx(5.0, rel=1e-9)


def test_tracking_indicator_sign_follows_lag_or_lead():
    t, d = _command()
    lagging = np.interp(t - 5 * DT, t, d)
    leading = np.interp(t + 5 * DT, t, d)
    assert tracking_indicator(d, lagging) < 0  # lag removes damping: energy fed in, unstable side
    assert tracking_indicator(d, leading) > 0  # lead adds damping: safe side
    assert tracking_indicator(d, d) == pytest.approx(0.0, abs=1e-15)


def test_global_errors_normalised():
    _, d = _command()
    r = global_errors(d, d + 0.01 * np.max(np.abs(d)))
    assert r["peak_error_pct"] == pytest.approx(1.0, rel=1e-9)
    assert r["rms_error_pct"] > 0


def test_power_law_recovers_random_walk_and_white_noise():
    rng = np.random.default_rng(3)
    steps = np.arange(1, 401)
    walks = np.cumsum(rng.standard_normal((2000, 400)), axis=1)
    fit = power_law_fit(steps, walks.var(axis=0))
    assert fit["p"] == pytest.approx(1.0, abs=0.08) and fit["r2"] > 0.95
    white = rng.standard_normal((2000, 400))
    fit0 = power_law_fit(steps, white.var(axis=0))
    assert abs(fit0["p"]) < 0.05


def test_power_law_needs_points():
    with pytest.raises(ValueError, match="at least 3"):
        power_law_fit(np.array([1.0, 2.0]), np.array([1.0, 2.0]))


def test_energy_balance_closes_for_a_damped_oscillator():
    """Free vibration of a damped SDOF from an initial velocity: no input; kinetic energy goes to damping."""
    from pdtm_ros.core.metrics import energy_balance

    m, k, c = np.array([[2.0]]), 800.0, np.array([[4.0]])
    w = np.sqrt(k / 2.0)
    zeta = 4.0 / (2 * 2.0 * w)
    wd = w * np.sqrt(1 - zeta ** 2)
    t = np.linspace(0, 3, 30001)
    x = np.exp(-zeta * w * t) * np.sin(wd * t) / wd
    v = np.gradient(x, t)
    eb = energy_balance(m, c, np.zeros_like(t), x[:, None], v[:, None], k * x[:, None])
    assert np.max(np.abs(eb["input"])) == 0.0
    e0 = 0.5 * 2.0 * v[0] ** 2
    total = eb["kinetic"] + eb["damping"] + eb["restoring"]
    assert np.max(np.abs(total - e0)) < 1e-3 * e0
    assert eb["damping"][-1] > 0.99 * e0  # three seconds at 5 % damping: nearly all of it dissipated


def _epp_cycle(k=2.0e6, fy=1.0e4, n=400):
    """One story, elastic-perfectly-plastic (yield drift fy/k), driven 0 -> +2y -> -2y -> 0 with the kinks
    on samples: drift (m), shear (N) and the plastic deformation accumulated so far (m)."""
    y = fy / k
    knots_d = np.array([0, y, 2 * y, 0, -2 * y, 0.0])  # yield, plastic, unload to -fy at 0, plastic, unload
    knots_v = np.array([0, fy, fy, -fy, -fy, fy])
    plastic = np.array([0, 0, y, y, 3 * y, 3 * y])
    s = np.linspace(0, len(knots_d) - 1, n * (len(knots_d) - 1) + 1)
    idx = np.arange(len(knots_d))
    return np.interp(s, idx, knots_d), np.interp(s, idx, knots_v), np.interp(s, idx, plastic)


def test_story_energy_of_a_known_hysteresis_loop():
    """Elastic-perfectly-plastic: dissipated = fy x accumulated plastic deformation, recoverable = V²/2k."""
    k, fy = 2.0e6, 1.0e4
    drift, shear, plastic = _epp_cycle(k, fy)
    e = story_energy(drift[:, None], shear[:, None], [k])
    np.testing.assert_allclose(e["hysteretic"][:, 0], fy * plastic, atol=1e-9 * fy * plastic[-1])
    np.testing.assert_allclose(e["recoverable"][:, 0], 0.5 * shear ** 2 / k)
    assert e["hysteretic"][-1, 0] == pytest.approx(3 * fy * fy / k)


def test_story_energy_of_elastic_stories_is_all_recoverable():
    """Two elastic stories under an arbitrary drift history: nothing is dissipated; floor forces are turned
    into story shears (the floor-wise work equals the sum of the stories')."""
    rng = np.random.default_rng(3)
    k = np.array([24e6, 18e6])
    drift = np.cumsum(rng.normal(0, 1e-4, (500, 2)), axis=0)
    drift -= drift[0]  # from rest
    shear = drift * k
    d = np.cumsum(drift, axis=1)  # floor displacements
    f = shear - np.concatenate([shear[:, 1:], np.zeros((500, 1))], axis=1)  # floor forces
    e = story_energy(d, f, k)
    scale = e["recoverable"].max()
    assert np.abs(e["hysteretic"]).max() < 1e-9 * scale
    m = np.diag([3e4, 3e4])
    eb = energy_balance(m, np.zeros((2, 2)), np.zeros(500), d, np.zeros((500, 2)), f)
    np.testing.assert_allclose(e["restoring"].sum(axis=1), eb["restoring"], atol=1e-9 * scale)
