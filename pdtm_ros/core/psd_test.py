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
from typing import TYPE_CHECKING, Callable

import numpy as np

from pdtm_ros.core.step_protocol import Integrated, Issue, PdtcStepper
from pdtm_ros.core.steps import RAMP_SHAPES, RunHistory, StepSchedule  # noqa: F401 (part of this module's API)

if TYPE_CHECKING:  # the servo loop's parts are imported where the realistic AC builds them: the ideal run needs none
    from pdtm_ros.core.actuator import HydraulicActuators
    from pdtm_ros.core.building import ShearBuilding, SpecimenDynamics
    from pdtm_ros.core.controller import ActuatorController
    from pdtm_ros.core.ground_motion import GroundMotion
    from pdtm_ros.core.instruments import Instruments
    from pdtm_ros.core.integrators import PsDIntegrator


class ServoLoop:
    """Specimen, actuators, AC and DAQ advanced together tick by tick (the realistic AC); the plant is
    one :class:`pdtm_ros.core.plant.EmulatedPlant`."""

    def __init__(self, specimen: SpecimenDynamics, actuators: HydraulicActuators,
                 controller: ActuatorController, instruments: Instruments):
        from pdtm_ros.core.plant import EmulatedPlant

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
        """Steps 2–5 of the tick; returns the currents (A) the AC computed from this sample (the loop's
        array ``u_valve``, updated in place: copy to keep)."""
        u = self.controller.current(x_meas, f_meas, d_cmd)
        self.plant_step(self.u_valve)
        self.u_valve[:] = u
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
        from pdtm_ros.core.building import SpecimenDynamics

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
    """Ideal AC: each command is imposed exactly; the force is read by the load cells from F(d).

    The PDTC's side is the rig's :class:`~pdtm_ros.core.step_protocol.PdtcStepper` (stamps: one per step).
    The kernels (a few calls a step) run as plain Python, the same numbers as compiled
    (:mod:`.jit_cache`): the run does not load numba."""
    b, integ, ins = test.building, test.integrator, test.instruments
    ag = test.motion.accel
    hist = _new_history(test.steps, b.n, ag, integ.dt)
    stepper = PdtcStepper(integ, ag, b.n, lambda k: k + 1, interlocked=False, checkpoints=False)
    impose, read, on_sample = b.impose, ins.read, stepper.on_sample  # (once, not at every step)
    d = np.zeros(b.n)
    r = impose(d, plain=True)
    k = 0
    while not stepper.done:
        x_m, f_m = read(d, r, plain=True)
        for act in on_sample(k, x_m.copy(), f_m.copy()):
            if isinstance(act, Integrated):
                _store(hist, act.step, act.state, act.d_cmd, act.x, act.f, act.d_cmd, r)
                if progress and not act.first:
                    progress(act.step)
            elif isinstance(act, Issue):
                d = act.d_next
                r = impose(d, plain=True)
        k += 1
    return hist


def run_realistic(test: PsDTest, progress: Callable[[int], None] | None = None,
                  keep_servo: bool = True, guard=None) -> RunHistory:
    """Realistic AC: every step runs the servo loop for ramp + hold ticks (see module doc), the ticks of
    a step in one compiled call (:mod:`.fused_servo`).

    The step-level protocol is the rig's: a :class:`~pdtm_ros.core.step_protocol.PdtcStepper` issues each
    command and integrates each end-of-step sample (stamps: servo ticks); the servo ticks of a step are one
    block between them.  ``guard`` (a :class:`pdtm_ros.core.interlocks.ServoGuard`) takes the place of the
    bare eq. (1), as in the AC node, with the AC's :class:`~pdtm_ros.core.ac_sequencer.AcSequencer`: every
    tick is checked against the limits and the sample that ends each step is verified before the PDTC
    integrates it (the PDTC takes it from the verdict, as in the sim rig).  On a trip the hold law runs, as
    the sim rig's AC runs it, until the hold position is reached and held for the step's hold ticks; the run
    then ends with the steps completed before the trip (``hist.trip`` says why)."""
    from pdtm_ros.core.ac_sequencer import AcSequencer
    from pdtm_ros.core.fused_servo import SERVO_KEYS, FusedServo

    loop = test.servo_loop()
    seq = None
    if guard is not None:
        loop.controller = guard
        seq = AcSequencer(guard, test.schedule)
    fused = FusedServo(loop, None if guard is None else guard.lim)
    integ, sched = test.integrator, test.schedule
    n = test.building.n
    ag = test.motion.accel
    hist = _new_history(test.steps, n, ag, integ.dt)
    total = test.steps * sched.ticks
    if guard is not None:  # room for the hold after a trip in the last step
        total += guard.ramp.ramp_ticks + sched.hold_ticks
    servo = np.zeros((len(SERVO_KEYS), total if keep_servo else 0, n))
    stepper = PdtcStepper(integ, ag, n, lambda tick: tick + sched.ticks, interlocked=seq is not None,
                          checkpoints=False)
    x_m, f_m = loop.sample()
    k = 0
    done = 0
    while True:
        # the step boundary at tick k: the AC's verdict on the sample that ends the step (or starts the test)
        if seq is None:
            actions = stepper.on_sample(k, x_m, f_m)
        else:
            seq.verify_step_end(k, k, x_m, f_m)  # (or the trip, if it tripped)
            actions = stepper.on_verdict(seq.lock)
        issue = None
        for act in actions:
            if isinstance(act, Integrated):
                _store(hist, act.step, act.state, act.d_cmd, act.x, act.f, loop.specimen.x, loop.specimen.restoring)
                done = act.step
                if progress and not act.first:
                    progress(act.step)
            elif isinstance(act, Issue):
                issue = act
        if issue is None:  # done, or tripped (the PDTC holds)
            break
        d_prev, d_next = issue.d_prev, issue.d_next
        if seq is not None:
            seq.on_command(issue.follows, d_prev, d_next)  # it starts at tick k (the sample it follows)
            seq.target(k)  # the step's command is the active one
        # the servo ticks of one PsD step (ramp + hold), in one compiled call
        ran, code = fused.run(sched.ticks, d_prev, d_next, sched.fractions, guard is not None, servo, k)
        k += ran
        x_m, f_m = fused.sample
        if guard is not None:
            if code:  # a limit exceeded at tick k: the hold answers that sample
                guard.tick = k
                guard.trip_on_limit(code, x_m, f_m, fused.d.copy())
            else:
                guard.armed_ticks(ran, d_next)
    if guard is not None and guard.trip is not None:
        k = _hold(fused, guard, sched.hold_ticks, servo, k)
        hist = _truncated(hist, done)
        hist.trip = guard.trip
    if keep_servo:
        hist.servo = {key: servo[i, :k] for i, key in enumerate(SERVO_KEYS)}
        hist.servo["t"] = np.arange(k) / test.servo_rate_hz
    return hist


def _hold(fused, guard, settle_ticks: int, servo, k: int) -> int:
    """After a trip: the servo ticks of the hold law (eq. (1) on the hold target's ramp) until it is
    done (see ServoGuard.hold_done); returns the next tick."""
    hold_from, hold_to, frac = guard.hold_ramp()
    ticks = len(frac) + settle_ticks
    ran, _ = fused.run(ticks, hold_from, hold_to, frac, False, servo, k)
    guard.held(ran, hold_to)
    return k + ran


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
