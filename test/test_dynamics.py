"""Dynamics of the emulated PsD test: PDTC integrators with the ideal AC against closed forms and
scipy, stability limits, the servo loop (AC eq. 1 + actuators eq. 3) against its analysis, instruments.

Units: kg, m, s, N, A.  Every model here is small and short so the file runs in a few seconds.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from pdtm_ros.params import assembly
from pdtm_ros.params.config import load_config
from pdtm_ros.core.actuator import ActuatorParams, HydraulicActuators
from pdtm_ros.core.building import ShearBuilding, SpecimenDynamics
from pdtm_ros.core.controller import ActuatorController
from pdtm_ros.core.ground_motion import GroundMotion
from pdtm_ros.core.hysteresis import StorySpring
from pdtm_ros.core.instruments import ChannelSpec, Instruments
from pdtm_ros.core.integrators import (
    AlphaOS,
    ExplicitNewmark,
    UnstableTimeStepError,
    explicit_newmark_limit,
    numerical_damping,
)
from pdtm_ros.core.loop_design import analyse_loop, sampled_loop
from pdtm_ros.core.psd_test import PsDTest, ServoLoop, StepSchedule, run_ideal

CONFIG = "config/two_story_qhyst.yaml"
MASSES = [30000.0, 30000.0]  # the shipped config's building
STORY_K = [24.0e6, 18.0e6]
SERVO_H = 1.0 / 1024.0


@pytest.fixture(scope="module")
def cfg():
    from pathlib import Path

    return load_config(str(Path(__file__).resolve().parents[1] / CONFIG))


def elastic_building(masses=MASSES, ks=STORY_K, zeta: float = 0.0) -> ShearBuilding:
    return ShearBuilding(masses, [StorySpring("elastic", k) for k in ks], zeta)


def ideal_instruments(n: int, seed: int = 0) -> Instruments:
    """No noise, no bias, no quantisation, a range nothing reaches."""
    def spec():
        return ChannelSpec(np.zeros(n), np.zeros(n), np.full(n, np.inf), 0)

    return Instruments(spec(), spec(), seed)


def run_psd(building: ShearBuilding, integrator, accel: np.ndarray, name: str = "synthetic"):
    """Ideal-AC PsD test of ``building`` with ``integrator`` under accel (m/s^2) sampled at T_e."""
    gm = GroundMotion(name, integrator.dt, accel, f"synthetic:{name}")
    test = PsDTest(building, integrator, gm, ideal_instruments(building.n), StepSchedule(1, 0), 1.0 / integrator.dt)
    return run_ideal(test)


def fit_harmonic(t, y, w):
    """Complex amplitude X with y(t) ~ Im(X e^{i w t}) (least squares, one column per floor)."""
    g = np.column_stack([np.sin(w * t), np.cos(w * t)])
    coef, *_ = np.linalg.lstsq(g, y, rcond=None)
    return coef[0] + 1j * coef[1]


# --------------------------------------------------------------------------- #
# Harmonic steady state vs closed form
# --------------------------------------------------------------------------- #

T_E_FINE = 0.001


@pytest.mark.parametrize("ratio", (0.5, 1.0, 1.6))
def test_sdof_harmonic_steady_state_matches_frequency_response(ratio):
    m, k, zeta, amp = 2.0e4, 8.0e6, 0.05, 1.5  # omega = 20 rad/s
    w0 = np.sqrt(k / m)
    w = ratio * w0
    dur = 12.0  # transient e^{-zeta w0 (dur - 4)} ~ 3e-4
    t = np.arange(int(round(dur / T_E_FINE)) + 1) * T_E_FINE
    b = elastic_building([m], [k])
    c = numerical_damping(b.M, b.K, zeta, "rayleigh")
    assert c[0, 0] == pytest.approx(2 * zeta * w0 * m)
    hist = run_psd(b, ExplicitNewmark(b.M, c, b.K, T_E_FINE), amp * np.sin(w * t), "sine")
    sel = t > dur - 4.0
    x_fit = fit_harmonic(t[sel], hist.d[sel, 0], w)
    h = -amp / (w0 ** 2 - w ** 2 + 2j * zeta * w0 * w)  # relative displacement per ground acceleration
    assert abs(x_fit) == pytest.approx(abs(h), rel=5e-3)
    assert abs(x_fit / h - 1.0) < 5e-3  # phase too
    # at resonance the amplitude is amp / (2 zeta w0^2)
    if ratio == 1.0:
        assert abs(x_fit) == pytest.approx(amp / (2 * zeta * w0 ** 2), rel=5e-3)


@pytest.mark.parametrize("kind", ("rayleigh", "modal"))
@pytest.mark.parametrize("where", ("below_1", "at_1", "between", "above_2"))
def test_two_dof_harmonic_steady_state_matches_frequency_response(kind, where):
    b = elastic_building()
    w1, w2 = b.omega
    w = {"below_1": 0.7 * w1, "at_1": w1, "between": 0.5 * (w1 + w2), "above_2": 1.2 * w2}[where]
    zeta, amp, dur = 0.05, 1.0, 15.0
    c = numerical_damping(b.M, b.K, zeta, kind)
    t = np.arange(int(round(dur / T_E_FINE)) + 1) * T_E_FINE
    hist = run_psd(b, ExplicitNewmark(b.M, c, b.K, T_E_FINE), amp * np.sin(w * t), "sine")
    iota = np.ones(2)
    x_exact = np.linalg.solve(b.K - w ** 2 * b.M + 1j * w * c, -b.M @ iota * amp)
    sel = t > dur - 5.0
    x_fit = fit_harmonic(t[sel], hist.d[sel], w)
    np.testing.assert_allclose(np.abs(x_fit), np.abs(x_exact), rtol=5e-3)
    assert np.all(np.abs(x_fit / x_exact - 1.0) < 5e-3)


# --------------------------------------------------------------------------- #
# Explicit Newmark + ideal AC vs solve_ivp: second-order convergence
# --------------------------------------------------------------------------- #

DUR_SMOOTH = 3.0


def smooth_ag(t):
    """Smooth ground acceleration (m/s^2), zero with zero slope at t = 0 and t = DUR_SMOOTH."""
    env = np.sin(np.pi * t / DUR_SMOOTH) ** 2
    return 3.0 * np.sin(2 * np.pi * 3.1 * t) * env + 1.5 * np.sin(2 * np.pi * 5.3 * t + 0.4) * env ** 2


@pytest.fixture(scope="module")
def ivp_reference():
    b = elastic_building()
    c = numerical_damping(b.M, b.K, 0.05, "rayleigh")
    minv = np.linalg.inv(b.M)

    def rhs(t, y):
        x, v = y[:2], y[2:]
        return np.concatenate([v, -minv @ (c @ v + b.K @ x) - smooth_ag(t)])

    sol = solve_ivp(rhs, (0.0, DUR_SMOOTH), np.zeros(4), method="DOP853", rtol=1e-10, atol=1e-14,
                    dense_output=True)
    assert sol.success
    return b, c, sol


def newmark_error(ivp_reference, dt):
    _b, c, sol = ivp_reference
    b = elastic_building()
    t = np.arange(int(round(DUR_SMOOTH / dt)) + 1) * dt
    hist = run_psd(b, ExplicitNewmark(b.M, c, b.K, dt), smooth_ag(t), "smooth")
    ref = sol.sol(t)[:2].T
    return float(np.max(np.abs(hist.d - ref)) / np.max(np.abs(ref)))


def test_explicit_newmark_is_second_order_against_solve_ivp(ivp_reference):
    errs = {dt: newmark_error(ivp_reference, dt) for dt in (0.02, 0.01, 0.005)}
    for coarse, fine in ((0.02, 0.01), (0.01, 0.005)):
        ratio = errs[coarse] / errs[fine]
        assert 3.5 < ratio < 4.5, (coarse, fine, errs)
    assert errs[0.005] < 5e-3


def test_explicit_newmark_velocity_and_acceleration_consistent(ivp_reference):
    # the PDTC state (v, a) of step n must also converge to the reference
    _b, c, sol = ivp_reference
    b = elastic_building()
    dt = 0.0025
    t = np.arange(int(round(DUR_SMOOTH / dt)) + 1) * dt
    hist = run_psd(b, ExplicitNewmark(b.M, c, b.K, dt), smooth_ag(t), "smooth")
    ref = sol.sol(t)
    v_ref = ref[2:].T
    assert np.max(np.abs(hist.v - v_ref)) < 5e-3 * np.max(np.abs(v_ref))
    # equation of motion holds at every step with the measured force
    resid = b.M @ hist.a.T + c @ hist.v.T + hist.f_meas.T + b.M @ np.ones(2)[:, None] * hist.ag[None, :]
    assert np.max(np.abs(resid)) < 1e-6 * np.max(np.abs(hist.f_meas))


# --------------------------------------------------------------------------- #
# Stability limits
# --------------------------------------------------------------------------- #


def pulse(nsteps: int) -> np.ndarray:
    ag = np.zeros(nsteps + 1)
    ag[1:4] = [5.0, -3.0, 2.0]
    return ag


@pytest.mark.parametrize("alpha", (2.0 / 3.0, 0.8, 1.0))
@pytest.mark.parametrize("zeta", (0.0, 0.05))
def test_alpha_os_bounded_at_large_step(alpha, zeta):
    b = elastic_building()
    dt = 3.0 / b.omega[-1]  # T_e * omega_max = 3
    c = numerical_damping(b.M, b.K, zeta, "rayleigh")
    nsteps = 1500
    hist = run_psd(b, AlphaOS(b.M, c, b.K, dt, alpha=alpha), pulse(nsteps), "pulse")
    amp = np.abs(hist.d).max(axis=1)
    assert np.all(np.isfinite(hist.d))
    early, late = amp[:300].max(), amp[-300:].max()
    assert early > 0.0
    assert late <= 1.01 * early  # no growth (alpha = 1: energy conserving; alpha < 1: dissipative)
    if alpha == 1.0 and zeta == 0.0:
        assert late > 0.5 * early  # alpha = 1 has no numerical dissipation


def test_explicit_newmark_refuses_step_above_limit_and_names_it():
    b = elastic_building()
    wmax = b.omega[-1]
    for zeta in (0.0, 0.05):
        c = numerical_damping(b.M, b.K, zeta, "rayleigh")
        limit = explicit_newmark_limit(b.M, b.K, c)
        if zeta == 0.0:
            assert limit == pytest.approx(2.0 / wmax, rel=1e-12)
        else:  # T_e <= 2 (sqrt(zeta^2 + 1) - zeta) / omega
            assert limit == pytest.approx(2.0 * (np.sqrt(zeta ** 2 + 1) - zeta) / wmax, rel=1e-9)
        with pytest.raises(UnstableTimeStepError) as exc:
            ExplicitNewmark(b.M, c, b.K, 3.0 / wmax)
        msg = str(exc.value)
        assert f"{limit:.6g}" in msg and "stability limit" in msg
        assert "3.000" in msg  # T_e * omega_max
        with pytest.raises(UnstableTimeStepError):
            ExplicitNewmark(b.M, c, b.K, 1.001 * limit)
        ExplicitNewmark(b.M, c, b.K, 0.999 * limit)  # accepted


@pytest.mark.parametrize("zeta", (0.0, 0.05))
@pytest.mark.parametrize("frac", (0.95, 0.995))
def test_explicit_newmark_just_below_limit_stays_bounded(zeta, frac):
    b = elastic_building()
    c = numerical_damping(b.M, b.K, zeta, "rayleigh")
    dt = frac * explicit_newmark_limit(b.M, b.K, c)
    hist = run_psd(b, ExplicitNewmark(b.M, c, b.K, dt), pulse(2000), "pulse")
    amp = np.abs(hist.d).max(axis=1)
    assert np.all(np.isfinite(hist.d))
    assert amp[-400:].max() <= 1.05 * amp[:400].max()


def test_explicit_newmark_forced_above_limit_does_blow_up():
    # the refusal is not over-cautious: bypass it and the response explodes
    b = elastic_building()
    c = np.zeros((2, 2))
    dt = 1.02 * explicit_newmark_limit(b.M, b.K, c)
    integ = ExplicitNewmark(b.M, c, b.K, 0.5 * dt)
    integ.dt = dt
    integ._lhs_inv = np.linalg.inv(integ.M + 0.5 * dt * integ.C)
    hist = run_psd(b, integ, pulse(100), "pulse")
    amp = np.abs(hist.d).max(axis=1)
    assert np.all(np.isfinite(amp))
    assert amp[-10:].max() > 1e6 * amp[:8].max()


# --------------------------------------------------------------------------- #
# The servo loop (AC eq. 1 + actuators eq. 3 + specimen) against its analysis
# --------------------------------------------------------------------------- #


def actuators(n=2, kh=1.2e9, kq=3.0, u_max=np.inf, tau=0.002, leak=1e-10, f_max=np.inf, stroke=1e3):
    def v(x):
        return np.full(n, float(x))

    return ActuatorParams(v(kh), v(kq), v(u_max), v(tau), v(leak), v(f_max), v(stroke))


def servo_loop(building: ShearBuilding, params: ActuatorParams, gd, gf, h=SERVO_H) -> ServoLoop:
    return ServoLoop(SpecimenDynamics(building, h), HydraulicActuators(params, h),
                     ActuatorController(gd, gf), ideal_instruments(building.n))


def hold_command(loop: ServoLoop, d: np.ndarray, ticks: int) -> np.ndarray:
    xs = np.empty((ticks, len(d)))
    for k in range(ticks):
        x_m, f_m = loop.sample()
        loop.advance(x_m, f_m, d)
        xs[k] = loop.specimen.x
    return xs


CASES = {
    "shipped": None,  # the config's actuators and gains
    "leaky": dict(params=actuators(leak=1e-8), gd=[30.0, 30.0], gf=[7e-8, 7e-8]),
    "no_lag_low_margin": dict(params=actuators(tau=0.0, leak=0.0), gd=[30.0, 25.0], gf=[4e-8, 3e-8]),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_servo_loop_settles_to_steady_state_error(cfg, case):
    if CASES[case] is None:
        params = assembly.actuator_params(cfg)
        ac = cfg.sections["actuator_controller"]
        gd, gf = np.asarray(ac["gd"], float), np.asarray(ac["gf"], float)
    else:
        params, gd, gf = CASES[case]["params"], np.asarray(CASES[case]["gd"]), np.asarray(CASES[case]["gf"])
    b = elastic_building(zeta=cfg.sections["building"]["damping_ratio"])
    design = analyse_loop(b.M, b.C, b.K, params, gd, gf, SERVO_H)
    assert design.ok
    d = np.array([0.003, 0.005])
    xs = hold_command(servo_loop(b, params, gd, gf), d, 2048)  # 2 s at 1024 Hz
    err_sim = d - xs[-1]
    err_formula = design.steady_state_error @ d
    # the formula, written out: (Gd + Gf' K)^-1 Gf' K d with Gf' = Gf + leakage / Kq
    gf_eff = np.diag(gf + params.c_leak / params.kq)
    np.testing.assert_allclose(err_formula, np.linalg.solve(np.diag(gd) + gf_eff @ b.K, gf_eff @ b.K @ d),
                               rtol=1e-12)
    np.testing.assert_allclose(err_sim, err_formula, rtol=1e-3)
    assert np.all(np.abs(err_sim) > 1e-3 * np.abs(d))  # a real, finite tracking error (eq. 6 trade-off)
    # settled: the last half second stays put
    assert np.max(np.abs(xs[-512:] - xs[-1])) < 1e-6 * np.max(np.abs(d))
    if case == "leaky":
        # leakage matters here: the formula without it is off by far more than the tolerance
        err_noleak = np.linalg.solve(np.diag(gd) + np.diag(gf) @ b.K, np.diag(gf) @ b.K @ d)
        assert np.all(np.abs(err_noleak / err_sim - 1.0) > 1e-2)


@pytest.mark.parametrize("tau", (0.0, 0.002))
def test_gains_violating_condition5_diverge(tau):
    params = actuators(tau=tau)
    b = elastic_building(zeta=0.02)
    gd = np.array([30.0, 30.0])
    gf = np.array([2e-8, 2e-8])  # Kh Gf = 24 A/m < Gd = 30 A/m
    design = analyse_loop(b.M, b.C, b.K, params, gd, gf, SERVO_H)
    assert not np.any(design.condition5)
    assert np.all(design.condition5_margin < 1.0)
    assert not design.ok
    assert design.sampled_spectral_radius > 1.0
    assert not design.continuous_stable
    d = np.array([0.003, 0.005])
    xs = hold_command(servo_loop(b, params, gd, gf), d, 2048)
    env1 = np.abs(xs[:1024]).max()
    env2 = np.abs(xs[1024:]).max()
    assert env2 > 1e3 * env1  # grows without bound
    assert env2 > 1e3 * np.abs(d).max()


@pytest.mark.parametrize("tau", (0.0, 0.002))
def test_gains_meeting_condition5_settle(tau):
    params = actuators(tau=tau)
    b = elastic_building(zeta=0.02)
    gd = np.array([30.0, 30.0])
    gf = np.array([3e-8, 3e-8])  # Kh Gf = 36 A/m > Gd: margin 1.2
    design = analyse_loop(b.M, b.C, b.K, params, gd, gf, SERVO_H)
    assert np.all(design.condition5)
    assert design.ok
    d = np.array([0.003, 0.005])
    xs = hold_command(servo_loop(b, params, gd, gf), d, 2048)
    assert np.abs(xs).max() < 2.0 * np.abs(d).max()
    np.testing.assert_allclose(d - xs[-1], design.steady_state_error @ d, rtol=1e-3)


def test_shipped_loop_design_is_stable(cfg):
    design = assembly.loop_design(cfg)
    assert design.sampled_spectral_radius < 1.0
    assert design.sampled_stable and design.continuous_stable and design.ok
    assert np.all(design.condition5)
    assert np.all(design.condition5_margin > 1.0)
    assert np.isfinite(design.settling_time) and design.settling_time < cfg.shared["ramp_time"] + cfg.shared["hold_time"]
    assert design.condition6_ratio < 1.0


@pytest.mark.parametrize("tau,leak", ((0.0, 0.0), (0.002, 1e-9)))
def test_sampled_loop_reproduces_servo_loop_tick_by_tick(tau, leak):
    params = actuators(tau=tau, leak=leak)
    b = elastic_building(zeta=0.02)
    gd, gf = np.array([30.0, 25.0]), np.array([7e-8, 6e-8])
    loop = servo_loop(b, params, gd, gf)
    ad, bd = sampled_loop(b.M, b.C, b.K, params, gd, gf, SERVO_H)
    z = np.zeros(ad.shape[0])
    for k in range(3000):
        tk = k * SERVO_H
        d = np.array([0.004 * np.sin(2 * np.pi * 0.7 * tk), 0.006 * (1 - np.cos(2 * np.pi * 0.3 * tk))])
        x_m, f_m = loop.sample()
        loop.advance(x_m, f_m, d)
        z = ad @ z + bd @ d
        if k in (0, 1, 10, 999):
            np.testing.assert_allclose(loop.specimen.x, z[:2], rtol=1e-9, atol=1e-15)
    s, a = loop.specimen, loop.actuators
    sim = {"x": s.x, "v": s.v, "acc": s.a, "i": a.valve, "f": a.force}
    for j, key in enumerate(sim):
        lin = z[2 * j: 2 * j + 2]
        np.testing.assert_allclose(sim[key], lin, rtol=1e-9, atol=1e-9 * np.abs(lin).max(), err_msg=key)


# --------------------------------------------------------------------------- #
# Instruments
# --------------------------------------------------------------------------- #


def instruments(sigma_d=(0.0, 0.0), sigma_f=(0.0, 0.0), bias_d=(0.0, 0.0), bias_f=(0.0, 0.0),
                range_d=(0.25, 0.25), range_f=(1e6, 1e6), bits=0, seed=1) -> Instruments:
    a = lambda v: np.asarray(v, dtype=float)  # noqa: E731
    return Instruments(ChannelSpec(a(sigma_d), a(bias_d), a(range_d), bits),
                       ChannelSpec(a(sigma_f), a(bias_f), a(range_f), bits), seed)


def test_quantisation_to_lsb():
    bits = 10
    ins = instruments(range_d=(0.25, 0.5), range_f=(1e6, 2e5), bits=bits)
    lsb_d = 2 * np.array([0.25, 0.5]) / 2 ** bits
    lsb_f = 2 * np.array([1e6, 2e5]) / 2 ** bits
    rng = np.random.default_rng(0)
    for _ in range(200):
        x = rng.uniform(-0.2, 0.2, 2)
        f = rng.uniform(-1.5e5, 1.5e5, 2)
        xm, fm = ins.read(x, f)
        for y, true, lsb in ((xm, x, lsb_d), (fm, f, lsb_f)):
            codes = y / lsb
            np.testing.assert_allclose(codes, np.round(codes), atol=1e-9)
            assert np.all(np.abs(y - true) <= 0.5 * lsb * (1 + 1e-9))
    # fractions of an LSB
    xm, _ = ins.read(np.array([0.3, 0.6]) * lsb_d, np.zeros(2))
    np.testing.assert_allclose(xm, [0.0, lsb_d[1]])


def test_no_quantisation_with_zero_bits():
    ins = instruments(bits=0)
    x = np.array([0.0123456789, -0.0987654321])
    f = np.array([12345.6789, -98765.4321])
    xm, fm = ins.read(x, f)
    np.testing.assert_array_equal(xm, x)
    np.testing.assert_array_equal(fm, f)


@pytest.mark.parametrize("bits", (0, 16))
def test_clipping_at_range(bits):
    ins = instruments(range_d=(0.25, 0.1), range_f=(1e6, 5e5), bits=bits)
    xm, fm = ins.read(np.array([0.7, -3.0]), np.array([-2e6, 6e5]))
    np.testing.assert_allclose(xm, [0.25, -0.1], rtol=1e-12)
    np.testing.assert_allclose(fm, [-1e6, 5e5], rtol=1e-12)
    # noise and bias cannot push a reading past the range either
    ins = instruments(sigma_d=(0.05, 0.05), bias_d=(0.2, -0.2), range_d=(0.25, 0.25), bits=bits)
    for _ in range(500):
        xm, _ = ins.read(np.array([0.2, -0.2]), np.zeros(2))
        assert np.all(np.abs(xm) <= 0.25 + 1e-15)


def test_bias_is_added():
    ins = instruments(bias_d=(1e-3, -2e-3), bias_f=(100.0, -50.0))
    xm, fm = ins.read(np.array([0.01, 0.02]), np.array([1000.0, 2000.0]))
    np.testing.assert_allclose(xm, [0.011, 0.018])
    np.testing.assert_allclose(fm, [1100.0, 1950.0])


def read_many(ins: Instruments, count: int):
    xs = np.empty((count, 2))
    fs = np.empty((count, 2))
    for k in range(count):
        x, f = ins.read(np.zeros(2), np.zeros(2))
        xs[k], fs[k] = x, f
    return xs, fs


def test_seeded_reproducibility():
    kw = dict(sigma_d=(5e-6, 5e-6), sigma_f=(200.0, 300.0), bits=18)
    n = 5000  # crosses a noise block boundary
    a = read_many(instruments(seed=11, **kw), n)
    b = read_many(instruments(seed=11, **kw), n)
    c = read_many(instruments(seed=12, **kw), n)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])
    assert not np.array_equal(a[1], c[1])


def test_noise_is_the_seeded_standard_normal_stream():
    # a reading's noise depends only on the seed and on how many readings came before it
    sig_d, sig_f = np.array([1e-3, 2e-3]), np.array([100.0, 300.0])
    ins = instruments(sigma_d=sig_d, sigma_f=sig_f, range_d=(1e3, 1e3), range_f=(1e9, 1e9), seed=5)
    xs, fs = read_many(ins, 5000)
    assert ins.readings == 5000
    rng = np.random.default_rng(5)
    noise = np.vstack([rng.standard_normal((4096, 4)), rng.standard_normal((4096, 4))])[:5000]
    np.testing.assert_allclose(xs, noise[:, :2] * sig_d, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(fs, noise[:, 2:] * sig_f, rtol=1e-12, atol=1e-12)


def test_noise_std_close_to_sigma():
    sig_d, sig_f = np.array([5e-6, 2e-5]), np.array([200.0, 50.0])
    bias_d = np.array([1e-5, 0.0])
    ins = instruments(sigma_d=sig_d, sigma_f=sig_f, bias_d=bias_d, bits=0, seed=3)
    n = 20000
    xs, fs = read_many(ins, n)
    np.testing.assert_allclose(xs.std(axis=0), sig_d, rtol=0.03)
    np.testing.assert_allclose(fs.std(axis=0), sig_f, rtol=0.03)
    assert np.all(np.abs(xs.mean(axis=0) - bias_d) < 4 * sig_d / np.sqrt(n))
    assert np.all(np.abs(fs.mean(axis=0)) < 4 * sig_f / np.sqrt(n))
    # the displacement and force noises are independent
    assert abs(np.corrcoef(xs[:, 0], fs[:, 0])[0, 1]) < 0.05
