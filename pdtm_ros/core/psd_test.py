"""A whole pseudo-dynamic test in one process: the reference the rig is judged by.

The servo tick is defined here once and every rig node performs its share of
it with the same core calls, in the same order:

1. the DAQ samples the specimen: ``y_k = instruments.read(x_k, f_k)``;
2. the AC applies eq. (1) to ``y_k`` and the ramp command ``d(k)``: ``u_k``,
   which reaches the valves one servo period later (the AC's computation
   and D/A delay: a current computed from sample k drives tick k+1);
3. the specimen predicts its next position ``x_{k+1} = x_k + h v_k + h^2/2 a_k``
   (explicit Newmark) and hands it to the actuators;
4. the actuators advance eq. (3) with ``u_{k-1}`` held and the piston moving
   from ``x_k`` to ``x_{k+1}``: ``f_{k+1}``;
5. the specimen takes ``f_{k+1}`` and finishes its step: ``F(x_{k+1})``,
   ``a_{k+1}``, ``v_{k+1}``.

Between the building and actuator nodes this is an exchange of positions and
forces once per tick; the AC works beside that exchange, a period ahead of
the valves, as a sampled digital controller does.

A PsD step n spans ``ramp + hold`` ticks; the command goes linearly from
``d_n`` to ``d_{n+1}`` over the ramp, then holds.  The PDTC reads the DAQ sample
taken at the end of the hold (which is also the AC's sample of the next
step's first tick).  Units: SI; lab time in s at the servo rate.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from pdtm_ros.core.actuator import HydraulicActuators
from pdtm_ros.core.building import ShearBuilding, SpecimenDynamics
from pdtm_ros.core.controller import ActuatorController
from pdtm_ros.core.ground_motion import GroundMotion
from pdtm_ros.core.instruments import Instruments
from pdtm_ros.core.integrators import PsDIntegrator
from pdtm_ros.core.plant import EmulatedPlant
from pdtm_ros.core.steps import RAMP_SHAPES, RunHistory, StepSchedule  # noqa: F401 (part of this module's API)


class ServoLoop:
    """Specimen, actuators, AC and DAQ advanced together tick by tick (the realistic AC); the plant is
    one :class:`pdtm_ros.core.plant.EmulatedPlant`."""

    def __init__(self, specimen: SpecimenDynamics, actuators: HydraulicActuators,
                 controller: ActuatorController, instruments: Instruments):
        self.plant = EmulatedPlant.build(specimen, actuators, instruments)
        self.specimen = specimen
        self.actuators = actuators
        self.controller = controller
        self.instruments = instruments
        self.u_valve = np.zeros(specimen.x.shape)  # currents driving the valves this tick, A

    def sample(self):
        """Step 1 of the tick: DAQ reading (x m, f N) of the current state (copies)."""
        x, f = self.plant.sample()
        return x.copy(), f.copy()

    def plant_step(self, u_valve) -> None:
        """Steps 3–5 of the tick with the valve currents u_valve (A) held: x_{k+1}, f_{k+1}, and the
        specimen's step (what a lab device does between two DAQ samples)."""
        self.plant.step(u_valve)

    def advance(self, x_meas, f_meas, d_cmd) -> np.ndarray:
        """Steps 2–5 of the tick; returns the currents (A) the AC computed from this sample."""
        u_now = self.u_valve
        self.u_valve = self.controller.current(x_meas, f_meas, d_cmd).copy()
        self.plant_step(u_now)
        return self.u_valve


@dataclass
class PsDTest:
    """Everything a test needs; built from a config by :mod:`pdtm_ros.params.assembly`."""

    building: ShearBuilding
    integrator: PsDIntegrator
    motion: GroundMotion  # resampled to T_e
    instruments: Instruments
    schedule: StepSchedule
    servo_rate_hz: float
    actuators: HydraulicActuators | None = None
    controller: ActuatorController | None = None

    @property
    def steps(self) -> int:
        return self.motion.npts - 1

    def servo_loop(self) -> ServoLoop:
        specimen = SpecimenDynamics(self.building, 1.0 / self.servo_rate_hz)
        return ServoLoop(specimen, self.actuators, self.controller, self.instruments)


def _new_history(steps: int, n: int, ag: np.ndarray, dt: float) -> RunHistory:
    z = lambda: np.zeros((steps + 1, n))  # noqa: E731
    return RunHistory(np.arange(steps + 1) * dt, ag[: steps + 1].copy(), z(), z(), z(), z(), z(), z(), z(), z())


def _store(hist: RunHistory, i: int, state, d_cmd, x_meas, f_meas, x_true, r_true) -> None:
    hist.d[i], hist.v[i], hist.a[i] = state.d, state.v, state.a
    hist.d_cmd[i], hist.x_meas[i], hist.f_meas[i] = d_cmd, x_meas, f_meas
    hist.x_true[i], hist.r_true[i] = x_true, r_true


def run_ideal(test: PsDTest, progress: Callable[[int], None] | None = None) -> RunHistory:
    """Ideal AC: each command is imposed exactly; the force is read by the load cells from F(d)."""
    b, integ, ins = test.building, test.integrator, test.instruments
    ag = test.motion.accel
    hist = _new_history(test.steps, b.n, ag, integ.dt)
    zero = np.zeros(b.n)
    r = b.impose(zero)
    x_m, f_m = ins.read(zero, r)
    state = integ.start(f_m.copy(), ag[0])
    _store(hist, 0, state, zero, x_m, f_m, zero, r)
    for n in range(test.steps):
        d_cmd = integ.predict(ag[n + 1])
        r = b.impose(d_cmd)
        x_m, f_m = ins.read(d_cmd, r)
        state = integ.correct(f_m.copy())
        _store(hist, n + 1, state, d_cmd, x_m, f_m, d_cmd, r)
        if progress:
            progress(n + 1)
    return hist


def run_realistic(test: PsDTest, progress: Callable[[int], None] | None = None,
                  keep_servo: bool = True, guard=None) -> RunHistory:
    """Realistic AC: every step runs the servo loop for ramp + hold ticks (see module doc).

    ``guard`` (a :class:`pdtm_ros.core.interlocks.ServoGuard`) takes the place of the bare eq. (1), as
    in the AC node: every tick is checked against the limits and the sample that ends each step is
    verified before the PDTC integrates it.  On a trip the hold law runs, as the sim rig's AC runs it,
    until the hold position is reached and held for the step's hold ticks; the run then ends with the
    steps completed before the trip (``hist.trip`` says why)."""
    loop = test.servo_loop()
    if guard is not None:
        loop.controller = guard
    integ, sched = test.integrator, test.schedule
    n = test.building.n
    ag = test.motion.accel
    hist = _new_history(test.steps, n, ag, integ.dt)
    total = test.steps * sched.ticks
    if guard is not None:  # room for the hold after a trip in the last step
        total += guard.ramp.ramp_ticks + sched.hold_ticks
    servo = {k: np.zeros((total, n)) for k in ("d_cmd", "x_meas", "f_meas", "u", "x_true", "f_true")} \
        if keep_servo else None
    x_m, f_m = loop.sample()
    state = integ.start(f_m, ag[0])
    _store(hist, 0, state, np.zeros(n), x_m, f_m, loop.specimen.x, loop.specimen.restoring)
    d_prev = np.zeros(n)
    k = 0
    done = 0
    if guard is not None:
        guard.verify(x_m, f_m, d_prev, 0)
    for step in range(test.steps):
        if guard is not None and guard.trip is not None:
            break
        d_next = integ.predict(ag[step + 1])
        for j in range(sched.ticks):
            d = sched.command(d_prev, d_next, j)
            if servo is not None:
                servo["d_cmd"][k], servo["x_meas"][k], servo["f_meas"][k] = d, x_m, f_m
                servo["x_true"][k], servo["f_true"][k] = loop.specimen.x, loop.actuators.force
            u = loop.advance(x_m, f_m, d)
            if servo is not None:
                servo["u"][k] = u
                if guard is not None:
                    servo["d_cmd"][k] = guard.target
            x_m, f_m = loop.sample()
            k += 1
            if guard is not None and guard.trip is not None:
                break
        if guard is not None and (guard.trip is not None or not guard.verify(x_m, f_m, d_next, k)):
            break
        state = integ.correct(f_m)
        _store(hist, step + 1, state, d_next, x_m, f_m, loop.specimen.x, loop.specimen.restoring)
        d_prev = d_next
        done = step + 1
        if progress:
            progress(step + 1)
    if guard is not None and guard.trip is not None:
        k = _hold(loop, guard, sched.hold_ticks, servo, k, x_m, f_m)
        hist = _truncated(hist, done)
        hist.trip = guard.trip
    if servo is not None:
        hist.servo = {key: v[:k] for key, v in servo.items()}
        hist.servo["t"] = np.arange(k) / test.servo_rate_hz
    return hist


def _hold(loop: ServoLoop, guard, settle_ticks: int, servo, k: int, x_m, f_m) -> int:
    """After a trip: the servo ticks of the hold law until it is done (see ServoGuard.hold_done)."""
    while not guard.hold_done(settle_ticks):
        if servo is not None:
            servo["x_meas"][k], servo["f_meas"][k] = x_m, f_m
            servo["x_true"][k], servo["f_true"][k] = loop.specimen.x, loop.actuators.force
        u = loop.advance(x_m, f_m, guard.target)
        if servo is not None:
            servo["u"][k], servo["d_cmd"][k] = u, guard.target
        x_m, f_m = loop.sample()
        k += 1
    return k


def _truncated(hist: RunHistory, done: int) -> RunHistory:
    """The history of the first ``done`` steps (index 0 .. done)."""
    keep = {name: getattr(hist, name)[: done + 1] for name in ("t", "ag", "d", "d_cmd", "x_meas", "f_meas",
                                                                "v", "a", "x_true", "r_true")}
    return RunHistory(**keep)


def run(test: PsDTest, ac: str, progress=None, keep_servo: bool = True) -> tuple[RunHistory, float]:
    """Run the test with 'ideal' or 'realistic' AC; returns (history, wall time s)."""
    t0 = time.perf_counter()
    if ac == "ideal":
        hist = run_ideal(test, progress)
    elif ac == "realistic":
        hist = run_realistic(test, progress, keep_servo)
    else:
        raise ValueError(f"ac mode {ac!r}: use 'ideal' or 'realistic'")
    return hist, time.perf_counter() - t0
