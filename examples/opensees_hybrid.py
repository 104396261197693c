"""A hybrid test with OpenSees against `pdtm site`: OpenSees integrates the two-story building's
equation of motion, the lab (through the site) gives its restoring force.

    .venv/bin/pdtm site --ac realistic --clock sim --port 0 --duration 2 &   # prints: pdtm site: listening on 127.0.0.1:PORT
    .venv/bin/python examples/opensees_hybrid.py --port PORT --duration 2

The OpenSees model: one node per floor with the PDTC's floor mass, a ``genericClient`` element on the
floor DOFs (the specimen: the site answers its restoring force, its initial stiffness for
``algorithm Linear -initial``, zero mass and damping), Rayleigh damping ``a0 M + a1 K_initial`` of the
config's ``pdtc.damping_ratio``, the config's ground motion as ``UniformExcitation``.  It starts where
the PDTC starts (eq. (2) at rest: a0 = -iota ag(0) - M^-1 r0, r0 the site's force at rest), so that with
``NewmarkExplicit`` it runs the same test as `pdtm simulate`.  Units: kg, m, s, N.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import openseespy.opensees as ops

from pdtm_ros.core.structure import rayleigh_coefficients
from pdtm_ros.params import assembly
from pdtm_ros.params.config import load_config

ROOT = Path(__file__).resolve().parents[1]


def hybrid_test(port: int, config: str, duration: float | None = None, integrator: str = "newmark",
                alpha: float = 1.0, host: str = "127.0.0.1") -> dict:
    """Run the test against the site at host:port; floor displacements (m) per step and their peaks."""
    cfg = load_config(config)
    motion = assembly.make_motion(cfg, {"duration": duration} if duration else None)
    m, _c, k = assembly.pdtc_matrices(cfg)
    a0, a1 = rayleigh_coefficients(m, k, cfg.sections["pdtc"]["damping_ratio"])
    n, dt = len(m), motion.dt
    ops.wipe()
    ops.model("basic", "-ndm", 1, "-ndf", 1)
    ops.node(0, 0.0)
    ops.fix(0, 1)
    for i in range(n):
        ops.node(i + 1, 0.0)
        ops.mass(i + 1, float(m[i, i]))
    ops.element("genericClient", 1, "-node", *range(1, n + 1), *sum((["-dof", 1] for _ in range(n)), []),
                "-server", port, host)
    ops.timeSeries("Path", 1, "-dt", dt, "-values", *map(float, motion.accel))
    ops.pattern("UniformExcitation", 1, 1, "-accel", 1)
    ops.rayleigh(a0, 0.0, a1, 0.0)  # a1 on the initial stiffness: the PDTC's C = a0 M + a1 K
    ops.constraints("Plain")
    ops.numberer("Plain")
    ops.system("FullGeneral")
    if integrator == "alphaos":
        ops.algorithm("Linear", "-initial")
        ops.integrator("AlphaOS", alpha)
    else:
        ops.algorithm("Linear")
        ops.integrator("NewmarkExplicit", 0.5)
    ops.analysis("Transient")  # (connects: the element's first update)
    r0 = np.asarray(ops.eleResponse(1, "forces"), float)  # the site's force at rest (getForce)
    acc0 = -motion.accel[0] - r0 / np.diag(m)
    for i in range(n):
        ops.setNodeAccel(i + 1, 1, float(acc0[i]), "-commit")
    ops.analysis("Transient")  # the integrator takes the initial acceleration up
    d = np.zeros((motion.npts, n))
    step_s = np.zeros(motion.npts - 1)  # wall time of each analysis step: one PsD step in the lab, s
    for s in range(1, motion.npts):
        t = time.perf_counter()
        if ops.analyze(1, dt) != 0:
            raise RuntimeError(f"OpenSees failed at step {s}")
        step_s[s - 1] = time.perf_counter() - t
        d[s] = [ops.nodeDisp(i + 1, 1) for i in range(n)]
    ops.wipe()  # the element's destructor sends code 99: the site ends the test
    return {"steps": motion.npts - 1, "peak_displacement": np.abs(d).max(axis=0).tolist(), "d": d.tolist(),
            "step_wall_s": step_s.tolist()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--port", type=int, required=True, help="the port `pdtm site` printed")
    p.add_argument("--config", default=str(ROOT / "config" / "two_story_qhyst.yaml"))
    p.add_argument("--duration", type=float, help="s of the record (the site's --duration)")
    p.add_argument("--integrator", choices=["newmark", "alphaos"], default="newmark")
    p.add_argument("--alpha", type=float, default=1.0, help="AlphaOS's alpha (OpenSees: 2/3..1)")
    p.add_argument("--out", help="write the displacements and peaks as JSON here")
    args = p.parse_args(argv)
    res = hybrid_test(args.port, args.config, args.duration, args.integrator, args.alpha)
    print("peak floor displacement [" + ", ".join(f"{1000 * v:.3f}" for v in res["peak_displacement"]) + "] mm")
    if args.out:
        Path(args.out).write_text(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
