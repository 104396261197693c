"""The building/actuator exchange of the rig against a tightly coupled solution.

The rig exchanges positions and forces between the building and actuator
nodes once per servo tick (see pdtm_ros.core.psd_test).  The tightly coupled
reference integrates specimen + actuators as one linear system exactly over
each tick (matrix exponential) with the same sampled AC, so the only
difference left is the exchange itself.  Its error must shrink as the
exchange (servo) rate rises.
"""
import numpy as np
from scipy.linalg import expm

from pdtm_ros.params import assembly
from pdtm_ros.params.config import load_config
from pdtm_ros.core.building import SpecimenDynamics
from pdtm_ros.core.instruments import ChannelSpec, Instruments
from pdtm_ros.core.psd_test import ServoLoop


def _noise_free(n):
    z = np.zeros(n)
    return Instruments(ChannelSpec(z, z, np.full(n, 1e9), 0), ChannelSpec(z, z, np.full(n, 1e12), 0), seed=0)


def _elastic_cfg():
    cfg = load_config("config/two_story_qhyst.yaml")
    cfg = cfg.replace(building={"hysteresis": ["elastic", "elastic"]})
    return cfg


def _command(t):
    """A cosine ramp to (3, 5) mm over 40 ms, then hold."""
    s = np.clip(t / 0.04, 0.0, 1.0)
    return np.array([0.003, 0.005]) * (0.5 - 0.5 * np.cos(np.pi * s))


def _emulated(cfg, rate, duration):
    cfg = cfg.with_overrides(servo_rate_hz=rate)
    b = assembly.make_building(cfg)
    act = assembly.make_actuators(cfg)
    loop = ServoLoop(SpecimenDynamics(b, 1.0 / rate), act, assembly.make_controller(cfg), _noise_free(b.n))
    ticks = int(round(duration * rate))
    xs = np.empty((ticks + 1, b.n))
    x_m, f_m = loop.sample()
    xs[0] = x_m
    for k in range(ticks):
        loop.advance(x_m, f_m, _command(k / rate))
        x_m, f_m = loop.sample()
        xs[k + 1] = x_m
    return xs


def _tightly_coupled(cfg, rate, duration):
    """Specimen + actuators integrated exactly over each tick, u held (ZOH) one period after its
    sample (as the emulated AC), elastic springs."""
    cfg = cfg.with_overrides(servo_rate_hz=rate)
    b = assembly.make_building(cfg)
    a = assembly.actuator_params(cfg)
    ac = cfg.sections["actuator_controller"]
    gd, gf = np.array(ac["gd"]), np.array(ac["gf"])
    n, h = b.n, 1.0 / rate
    minv = np.linalg.inv(b.M)
    Z, eye = np.zeros((n, n)), np.eye(n)
    kh, kq = np.diag(a.kh), np.diag(a.kq)
    A = np.block([[Z, eye, Z, Z],
                  [-minv @ b.K, -minv @ b.C, Z, minv],
                  [Z, Z, -np.diag(1 / a.tau), Z],
                  [Z, -kh, kh @ kq, -kh @ np.diag(a.c_leak)]])
    B = np.vstack([Z, Z, np.diag(1 / a.tau), Z])
    aug = np.zeros((5 * n, 5 * n))
    aug[:4 * n, :4 * n], aug[:4 * n, 4 * n:] = A * h, B * h
    e = expm(aug)
    phi, gam = e[:4 * n, :4 * n], e[:4 * n, 4 * n:]
    ticks = int(round(duration * rate))
    z = np.zeros(4 * n)
    u_valve = np.zeros(n)  # the AC's current reaches the valves one period after its sample
    xs = np.empty((ticks + 1, n))
    xs[0] = 0.0
    for k in range(ticks):
        u = -gd * (z[:n] - _command(k / rate)) - gf * z[3 * n:]
        z = phi @ z + gam @ np.clip(u_valve, -a.u_max, a.u_max)
        u_valve = u
        xs[k + 1] = z[:n]
    return xs


def test_exchange_error_shrinks_with_rate():
    cfg = _elastic_cfg()
    duration = 0.25
    errors = []
    for rate in (1024.0, 2048.0, 4096.0, 8192.0):
        em, tc = _emulated(cfg, rate, duration), _tightly_coupled(cfg, rate, duration)
        errors.append(np.abs(em - tc).max() / np.abs(tc).max())
    print("relative exchange error at 1024/2048/4096/8192 Hz:", ["%.3e" % e for e in errors])
    assert errors[0] < 0.05, errors  # already small at the default rate
    for coarse, fine in zip(errors, errors[1:]):
        assert fine < 0.6 * coarse, errors  # at least first order in the exchange period
    assert errors[-1] < errors[0] / 4, errors


def test_final_position_agrees_with_tight_coupling():
    """At the end of the hold both solutions reach the same steady state (exchange adds no bias)."""
    cfg = _elastic_cfg()
    em, tc = _emulated(cfg, 1024.0, 0.5), _tightly_coupled(cfg, 1024.0, 0.5)
    np.testing.assert_allclose(em[-1], tc[-1], rtol=1e-4)
