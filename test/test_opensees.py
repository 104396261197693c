"""Cross-check of the ideal-AC PsD test against OpenSees (openseespy).

The model: the shipped config's two-story shear building (masses, story stiffnesses,
yield forces, post-yield ratios), bilinear kinematic-hardening stories, El Centro
1940 NS (first 10 s, scaled up so both stories yield), the PDTC's explicit Newmark
(gamma = 1/2, beta = 0) and its Rayleigh damping, the ideal actuator controller.

OpenSees side: 1-D model, one zeroLength element per story between consecutive floor
nodes on ``Steel01(Fy, E0 = k, b = alpha)`` with the isotropic-hardening parameters
at their "off" values (pure kinematic hardening), ``rayleigh(a0, 0, a1, 0)`` (a1 on
the *initial* stiffness, as the PDTC's C = a0 M + a1 K uses K initial; zeroLength
needs ``-doRayleigh 1`` to take part), ``integrator NewmarkExplicit 0.5`` with the
``Linear`` algorithm: the same explicit scheme, step for step.

OpenSees starts from zero acceleration while the PDTC starts from a0 = -iota ag(0);
the record is therefore prefixed with one zero sample for the step-by-step check.
Units: kg, m, s, N.  openseespy prints "Process 0 Terminating" at exit; that is normal.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

try:
    import openseespy.opensees as ops
except Exception as exc:  # pragma: no cover - depends on the machine
    pytest.skip(f"openseespy cannot be loaded ({type(exc).__name__}: {exc}); it needs the system BLAS/LAPACK: "
                "apt-get install libblas3 liblapack3 (or put openseespy's bundled lib/ on LD_LIBRARY_PATH)",
                allow_module_level=True)

from pdtm_ros.params import assembly
from pdtm_ros.params.config import load_config
from pdtm_ros.core.building import ShearBuilding, natural_frequencies
from pdtm_ros.core.ground_motion import GroundMotion, GroundMotionError, el_centro
from pdtm_ros.core.hysteresis import StorySpring
from pdtm_ros.core.instruments import ChannelSpec, Instruments
from pdtm_ros.core.integrators import make_integrator
from pdtm_ros.core.psd_test import PsDTest, StepSchedule, run_ideal
from pdtm_ros.hil.opensees_model import shear_building_run

CONFIG = Path(__file__).resolve().parents[1] / "config" / "two_story_qhyst.yaml"
DURATION = 10.0  # s of El Centro
SCALE = 2.0  # so that both stories yield


@pytest.fixture(scope="module")
def cfg():
    return load_config(str(CONFIG))


@pytest.fixture(scope="module")
def motion():
    try:
        return el_centro("180").truncated(DURATION).scaled(SCALE)
    except GroundMotionError as exc:
        pytest.skip(f"El Centro record unavailable: {exc}")


def story_props(cfg):
    b = cfg.sections["building"]
    return list(zip(b["story_stiffness"], b["yield_force"], b["post_yield_ratio"])), list(b["mass"])


def rayleigh_coefficients(m, k, zeta):
    """a0, a1 of C = a0 M + a1 K with ratio zeta on modes 1 and n (the PDTC's rule)."""
    w = natural_frequencies(m, k)
    wi, wj = w[0], w[-1]
    return 2.0 * zeta * wi * wj / (wi + wj), 2.0 * zeta / (wi + wj)


def ideal_instruments(n):
    def spec():
        return ChannelSpec(np.zeros(n), np.zeros(n), np.full(n, np.inf), 0)

    return Instruments(spec(), spec(), 0)


def pdtm_run(cfg, accel, dt, kind="bilinear", integrator="explicit_newmark", alpha=1.0):
    """Ideal-AC PsD test of the config's building with ``kind`` stories and the PDTC's ``integrator``
    (alpha for alpha-OS); floor displacements (m) per step."""
    props, masses = story_props(cfg)
    building = ShearBuilding(masses, [StorySpring(kind, k, fy, a) for k, fy, a in props], 0.0)
    m, c, k = assembly.pdtc_matrices(cfg)
    test = PsDTest(building, make_integrator(integrator, m, c, k, dt, alpha=alpha),
                   GroundMotion("gm", dt, accel, "test"),
                   ideal_instruments(len(masses)), StepSchedule(1, 0), 1.0 / dt)
    hist = run_ideal(test)
    return hist


def opensees_run(cfg, accel, dt, material="Steel01", beta_k="init", integrator=("NewmarkExplicit", 0.5),
                 algorithm=("Linear",)):
    """Same building in OpenSees (by default explicit Newmark); floor displacements (m) and velocities (m/s)
    per step."""
    props, masses = story_props(cfg)
    m, c, k = assembly.pdtc_matrices(cfg)
    zeta = cfg.sections["pdtc"]["damping_ratio"]
    a0, a1 = rayleigh_coefficients(m, k, zeta)
    np.testing.assert_allclose(a0 * m + a1 * k, c, rtol=1e-12, atol=1e-9)  # the PDTC's own C
    return shear_building_run(masses, props, a0, a1, accel, dt, material, beta_k, integrator, algorithm)


@pytest.fixture(scope="module")
def padded(motion):
    return np.concatenate([[0.0], motion.accel])


def test_record_makes_both_stories_yield(cfg, motion, padded):
    hist = pdtm_run(cfg, padded, motion.dt)
    props, _ = story_props(cfg)
    dy = np.array([fy / k for k, fy, _a in props])
    drift = np.abs(np.diff(np.column_stack([np.zeros(len(hist.d)), hist.d]), axis=1)).max(axis=0)
    assert np.all(drift > 2.0 * dy), drift / dy


def test_bilinear_peaks_match_opensees(cfg, motion):
    """The brief's check: peak floor displacements within 1 % (record as is, no padding)."""
    hist = pdtm_run(cfg, motion.accel, motion.dt)
    u, _v = opensees_run(cfg, motion.accel, motion.dt)
    peak_ours = np.abs(hist.d).max(axis=0)
    peak_ops = np.abs(u).max(axis=0)
    np.testing.assert_allclose(peak_ours, peak_ops, rtol=1e-2)


def test_bilinear_history_matches_opensees_step_by_step(cfg, motion, padded):
    """Same scheme, same material law: the whole history agrees to round-off once both start at rest."""
    hist = pdtm_run(cfg, padded, motion.dt)
    u, v = opensees_run(cfg, padded, motion.dt)
    scale = np.abs(u).max()
    assert np.max(np.abs(hist.d - u)) < 1e-8 * scale
    assert np.max(np.abs(hist.v - v)) < 1e-8 * np.abs(v).max()
    np.testing.assert_allclose(np.abs(hist.d).max(axis=0), np.abs(u).max(axis=0), rtol=1e-8)


def test_elastic_history_matches_opensees(cfg, motion, padded):
    hist = pdtm_run(cfg, padded, motion.dt, kind="elastic")
    u, _v = opensees_run(cfg, padded, motion.dt, material="Elastic")
    assert np.max(np.abs(hist.d - u)) < 1e-8 * np.abs(u).max()


def test_damping_on_tangent_stiffness_would_differ(cfg, motion, padded):
    """Sanity of the comparison: Rayleigh damping on the *current* stiffness (not what the PDTC does)
    gives a visibly different inelastic response, so the agreement above is not a coincidence."""
    hist = pdtm_run(cfg, padded, motion.dt)
    u, _v = opensees_run(cfg, padded, motion.dt, beta_k="current")
    assert np.max(np.abs(hist.d - u)) > 1e-3 * np.abs(u).max()


# --------------------------------------------------------------------------- #
# Q-hyst vs OpenSees Hysteretic (pinchX = pinchY = 1, no damage, beta = 0.5)
# --------------------------------------------------------------------------- #


def hysteretic_tag(k0, fy, alpha, tag=1):
    dy = fy / k0
    e2, e3 = 200 * dy, 400 * dy
    s2, s3 = fy + alpha * k0 * (e2 - dy), fy + alpha * k0 * (e3 - dy)
    ops.wipe()
    ops.model("basic", "-ndm", 1, "-ndf", 1)
    ops.uniaxialMaterial("Hysteretic", tag, fy, dy, s2, e2, s3, e3, -fy, -dy, -s2, -e2, -s3, -e3,
                         1.0, 1.0, 0.0, 0.0, 0.5)
    ops.testUniaxialMaterial(tag)


def drift_path(targets, step):
    out, u = [], 0.0
    for t in targets:
        n = max(1, int(np.ceil(abs(t - u) / step)))
        out.extend(np.linspace(u, t, n + 1)[1:])
        u = t
    return np.array(out)


@pytest.mark.parametrize("story", (0, 1))
def test_qhyst_matches_opensees_hysteretic_on_symmetric_cycles(cfg, story):
    """Cycles of equal amplitude both ways (with partial reversals): there the two laws coincide.

    (With unequal excursions they differ: OpenSees's Hysteretic degrades the unloading stiffness
    with the ductility of the side being unloaded from, Q-hyst here with the largest excursion
    of either side.)
    """
    props, _ = story_props(cfg)
    k0, fy, alpha = props[story]
    dy = fy / k0
    targets = np.array([0.5, -0.5, 2, -2, 1.2, 1.6, -3, 3, 2.4, 2.8, -3, 5, -5, 4, 4.5, -1, -0.5, -6, 6]) * dy
    path = drift_path(targets, dy / 40)
    hysteretic_tag(k0, fy, alpha)
    spring = StorySpring("qhyst", k0, fy, alpha)
    f_ops, f_ours = np.empty(len(path)), np.empty(len(path))
    for i, u in enumerate(path):
        ops.setStrain(float(u))
        f_ops[i] = ops.getStress()
        f_ours[i], _ = spring.set_trial(float(u))
        spring.commit()
    ops.wipe()
    assert np.max(np.abs(f_ops - f_ours)) < 1e-3 * fy, np.max(np.abs(f_ops - f_ours)) / fy


# --------------------------------------------------------------------------- #
# alpha-OS vs OpenSees AlphaOS / AlphaOS_TP with `algorithm Linear -initial`
# --------------------------------------------------------------------------- #

ALPHA_OS = {"alpha_os": "AlphaOS", "alpha_os_tp": "AlphaOS_TP"}


@pytest.mark.parametrize("alpha", (1.0, 2.0 / 3.0))
@pytest.mark.parametrize("name", sorted(ALPHA_OS))
def test_alpha_os_matches_opensees_step_by_step(cfg, motion, padded, name, alpha):
    """Each alpha-OS variant is its OpenSees namesake with the OS correction on the initial stiffness
    (a lab cannot measure the tangent), step for step within 1e-6 relative, on the yielding bilinear
    building with Rayleigh damping and the ideal AC (no noise)."""
    hist = pdtm_run(cfg, padded, motion.dt, integrator=name, alpha=alpha)
    u, v = opensees_run(cfg, padded, motion.dt, integrator=(ALPHA_OS[name], alpha), algorithm=("Linear", "-initial"))
    assert np.max(np.abs(hist.d - u)) < 1e-6 * np.abs(u).max(), np.max(np.abs(hist.d - u)) / np.abs(u).max()
    assert np.max(np.abs(hist.v - v)) < 1e-6 * np.abs(v).max()


def test_alpha_os_variants_differ_on_a_yielding_building(cfg, motion, padded):
    """Sanity of the two checks above: at alpha = 2/3 the variants differ visibly once the stories yield
    (each matches only its own namesake), and with the current tangent OpenSees differs from both."""
    a = 2.0 / 3.0
    d_os = pdtm_run(cfg, padded, motion.dt, integrator="alpha_os", alpha=a).d
    d_tp = pdtm_run(cfg, padded, motion.dt, integrator="alpha_os_tp", alpha=a).d
    scale = np.abs(d_tp).max()
    assert np.max(np.abs(d_os - d_tp)) > 1e-3 * scale
    u_tangent, _v = opensees_run(cfg, padded, motion.dt, integrator=("AlphaOS_TP", a), algorithm=("Linear",))
    assert np.max(np.abs(d_tp - u_tangent)) > 1e-3 * scale
