"""Loading the compiled (numba) kernels before tick 0, once for every node and the lab device.

The kernels are cached on disk (``cache=True``), but loading them still costs a process tens of ms to
seconds at its first call; a servo loop must not pay that at tick 0 (a sim-clock lockstep would only be
slower, a real-clock loop would miss its first periods).  :func:`warm_up` runs the kernels of the parts
given once, on deep copies, so the parts themselves (their state, their instruments' noise sequence)
stay as they were.  The parts are told apart by class name, so that this module imports none of their
modules: the controller nodes must not load the plant's (``test/test_contract.py``).  ROS-free.
"""
from __future__ import annotations

import copy

import numpy as np


def _specimen(s, z, h):  # core.building.SpecimenDynamics: the specimen's servo tick
    s.predict()
    s.correct(z)


def _building(b, z, h):  # core.building.ShearBuilding: its tick, and a displacement imposed (ideal AC)
    from pdtm_ros.core.building import SpecimenDynamics

    _specimen(SpecimenDynamics(b, h), z, h)
    b.impose(z)


_RUNS = {
    "ServoGuard": lambda g, z, h: (g.verify(z, z, z, 0), g.current(z, z, z)),  # eq. (1) with the limits
    "HydraulicActuators": lambda a, z, h: a.step(z, z, z),  # eq. (3) over a tick
    "SpecimenDynamics": _specimen,
    "ShearBuilding": _building,
    "Instruments": lambda i, z, h: i.read(z, z),  # a DAQ reading
}


def warm_up(n: int, h: float, *parts) -> None:
    """Run the compiled kernels of ``parts`` (n floors, servo period h s) once on throw-away copies: a
    ServoGuard, HydraulicActuators, a ShearBuilding or SpecimenDynamics, Instruments (core classes)."""
    z = np.zeros(n)
    for part in parts:
        run = next((_RUNS[c.__name__] for c in type(part).__mro__ if c.__name__ in _RUNS), None)
        if run is None:
            raise TypeError(f"warm_up: no compiled kernels known for {type(part).__name__}")
        run(copy.deepcopy(part), z, h)
