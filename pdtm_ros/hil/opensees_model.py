"""The two-story test building as an OpenSees (openseespy) model, explicit Newmark by default: the
cross-check of the ideal-AC PsD test (test/test_opensees.py) and the other side of the start-up benchmark
(bench/bench_startup.py).

One node per floor with its mass over a fixed ground node, one ``zeroLength`` element per story on
``Steel01(Fy, E0 = k, b = alpha)`` with the isotropic-hardening parameters at their "off" values (pure
kinematic hardening, as the bilinear story law) or on ``Elastic(k)``, ``-doRayleigh 1`` so that the elements
take part in ``rayleigh(a0, 0, a1, 0)`` (a1 on the *initial* stiffness, as the PDTC's C = a0 M + a1 K), the
record as ``UniformExcitation``.  openseespy is imported when a model is run and nothing of pdtm_ros is: an
OpenSees process pays for OpenSees only.  Units: kg, m, s, N.
"""
from __future__ import annotations

import numpy as np


def shear_building_run(masses, stories, a0: float, a1: float, accel, dt: float, material: str = "Steel01",
                       beta_k: str = "init", integrator=("NewmarkExplicit", 0.5), algorithm=("Linear",)):
    """Floor displacements (m) and velocities (m/s) per step, (len(accel), n) each, of the building with floor
    ``masses`` (kg) and ``stories`` (k N/m, Fy N, alpha) under ``accel`` (m/s^2, every ``dt`` s), from rest.
    ``beta_k``: Rayleigh's stiffness term on the initial ("init") or the current ("current") stiffness."""
    import openseespy.opensees as ops

    ops.wipe()
    ops.model("basic", "-ndm", 1, "-ndf", 1)
    ops.node(0, 0.0)
    ops.fix(0, 1)
    for i, mass in enumerate(masses):
        ops.node(i + 1, 0.0)
        ops.mass(i + 1, mass)
    for i, (ks, fy, alpha) in enumerate(stories):
        if material == "Steel01":
            # a1 = a3 = 0: no isotropic hardening (a2 = a4 = 1 are then irrelevant)
            ops.uniaxialMaterial("Steel01", i + 1, fy, ks, alpha, 0.0, 1.0, 0.0, 1.0)
        else:
            ops.uniaxialMaterial("Elastic", i + 1, ks)
        ops.element("zeroLength", i + 1, i, i + 1, "-mat", i + 1, "-dir", 1, "-doRayleigh", 1)
    ops.timeSeries("Path", 1, "-dt", dt, "-values", *map(float, accel))
    ops.pattern("UniformExcitation", 1, 1, "-accel", 1)
    if beta_k == "init":
        ops.rayleigh(a0, 0.0, a1, 0.0)
    else:
        ops.rayleigh(a0, a1, 0.0, 0.0)
    ops.constraints("Plain")
    ops.numberer("Plain")
    ops.system("FullGeneral")
    ops.algorithm(*algorithm)
    ops.integrator(*integrator)
    ops.analysis("Transient")
    n = len(masses)
    steps = len(accel) - 1
    u = np.zeros((steps + 1, n))
    v = np.zeros((steps + 1, n))
    for s in range(steps):
        if ops.analyze(1, dt) != 0:
            ops.wipe()
            raise RuntimeError(f"OpenSees failed at step {s + 1}")
        u[s + 1] = [ops.nodeDisp(i + 1, 1) for i in range(n)]
        v[s + 1] = [ops.nodeVel(i + 1, 1) for i in range(n)]
    ops.wipe()
    return u, v
