"""The PsD step protocol (core/step_protocol.py) without ROS: the PDTC stepper and the AC sequencer that the
rig nodes and the reference run drive, fed samples, verdicts and operator events by hand.

Stamps here are servo ticks, as in the reference run (the rig uses ns of the DAQ stamps)."""
from __future__ import annotations

import copy
import json
from dataclasses import replace

import numpy as np
import pytest

from conftest import CONFIG
from pdtm_ros.core.ac_sequencer import AcSequencer
from pdtm_ros.core.step_protocol import Abandoned, Done, Hold, Interlock, Issue, PdtcStepper
from pdtm_ros.params import assembly
from pdtm_ros.params.config import load_config

TICKS = 160  # ramp 64 + hold 96 servo ticks per PsD step (the shipped test)


@pytest.fixture(scope="module")
def cfg():
    c = load_config(CONFIG)
    c = c.replace(pdtc={"motion.duration": 0.1})  # 9 PsD steps
    return c


def stepper(cfg, interlocked=False, sim_clock=True):
    integ = assembly.make_integrator_from(cfg)
    ag = assembly.make_motion(cfg).accel
    return PdtcStepper(integ, ag, cfg.n_floors, lambda k: k + TICKS, interlocked, sim_clock)


def kinds(actions):
    return [type(a).__name__ for a in actions]


def sample(step):
    """A made-up end-of-step DAQ sample (x m, f N) of step ``step``."""
    return np.array([1e-3, 2e-3]) * step, np.array([1e4, -5e3]) * step


def verdict(lock, tick, x, f):
    """The AC verified the sample at ``tick``: its interlock message as the PDTC reads it."""
    return replace(lock, checked_ns=tick, checked_trips=lock.trips, checked_x=[float(v) for v in x],
                   checked_f=[float(v) for v in f])


# --------------------------------------------------------------------------- the PDTC stepper

def test_stepper_integrates_eq2_from_the_measured_force_and_issues_each_step(cfg):
    s = stepper(cfg)
    integ = assembly.make_integrator_from(cfg)  # the same integrator, driven by hand
    ag = assembly.make_motion(cfg).accel
    x, f = sample(0)
    out = s.on_sample(0, x, f)
    assert kinds(out) == ["Integrated", "Issue"]
    assert out[0].first and out[0].step == 0
    np.testing.assert_array_equal(out[0].state.d, integ.start(f, ag[0]).d)
    d1 = integ.predict(ag[1])
    issue = out[1]
    assert issue.step == 1 and issue.follows == 0
    np.testing.assert_array_equal(issue.d_prev, np.zeros(2))
    np.testing.assert_array_equal(issue.d_next, d1)
    # samples before the step's end are not read; the one at its end is
    assert s.on_sample(TICKS - 1, *sample(9)) == []
    x, f = sample(1)
    out = s.on_sample(TICKS, x, f)
    assert kinds(out) == ["Integrated", "Issue"]
    done = out[0]
    assert done.step == 1 and not done.first and done.stamp == TICKS
    np.testing.assert_array_equal(done.d_cmd, d1)
    np.testing.assert_array_equal(done.state.d, integ.correct(f).d)
    assert out[1].follows == TICKS and out[1].step == 2
    np.testing.assert_array_equal(out[1].d_prev, d1)
    assert done.checkpoint["step"] == 1 and done.checkpoint["follows_ns"] == TICKS
    for n in range(2, s.steps + 1):
        out = s.on_sample(n * TICKS, *sample(n))
    assert kinds(out) == ["Integrated", "Done"] and out[0].checkpoint is None and out[1].steps == s.steps == 9
    assert s.on_sample((s.steps + 1) * TICKS, *sample(1)) == [] and s.advance() == []


def test_stepper_interlocked_integrates_only_a_verified_sample_of_the_commands_epoch(cfg):
    s = stepper(cfg, interlocked=True)
    assert s.on_sample(0, *sample(0)) == []  # the DAQ alone: not verified
    lock = Interlock()
    assert s.on_verdict(lock) == []  # no verdict yet
    out = s.on_verdict(verdict(lock, 0, *sample(0)))
    assert kinds(out) == ["Integrated", "Issue"] and s.samples_from_ac == 0  # the DAQ's copy was here
    # the verdict carries the sample bit for bit when the DAQ's copy is not here (sim rig)
    x, f = np.array([0.1 + 0.2, -1e-300]), np.array([5.0e5 / 3, 0.0])
    out = s.on_verdict(verdict(lock, TICKS, x, f))
    assert kinds(out) == ["Integrated", "Issue"] and s.samples_from_ac == 1
    np.testing.assert_array_equal(out[0].f, f)
    np.testing.assert_array_equal(out[0].x, x)
    # a verdict on an earlier sample does not end step 2
    assert s.on_verdict(verdict(lock, TICKS, x, f)) == []
    assert s.issued and s.step == 1


def test_trip_abandons_the_step_holds_and_reissues_it_from_the_last_completed_step_after_reset(cfg):
    s = stepper(cfg, interlocked=True)
    lock = Interlock()
    s.on_verdict(verdict(lock, 0, *sample(0)))
    out = s.on_verdict(verdict(lock, TICKS, *sample(1)))
    issued = out[-1]
    assert issued.step == 2
    # tripped during step 2: void, the PDTC holds
    tripped = verdict(lock, TICKS, *sample(1))
    tripped = replace(tripped, armed=False, trips=1, detail="force limit on floor 1", resume_ns=-1)
    out = s.on_verdict(tripped)
    assert kinds(out) == ["Abandoned", "Hold"]
    assert out[0] == Abandoned("step 2", 1)
    assert out[1].step == 1 and not out[1].in_progress and "interlock tripped: force limit on floor 1" in out[1].why
    # a verdict from before the trip on a later sample never completes the void step
    late = replace(tripped, checked_ns=2 * TICKS, checked_trips=0, checked_x=[1.0, 1.0], checked_f=[1.0, 1.0])
    assert kinds(s.on_verdict(late)) == ["Hold"] and s.step == 1
    # reset: the same step again, from the sample the AC resumes at
    reset = replace(tripped, armed=True, resume_ns=1000, detail="reset after: force limit on floor 1")
    out = s.on_verdict(reset)
    assert kinds(out) == ["Issue"]
    again = out[0]
    assert again.step == 2 and again.follows == 1000
    np.testing.assert_array_equal(again.d_prev, issued.d_prev)
    np.testing.assert_array_equal(again.d_next, issued.d_next)
    assert s.cmd_trips == 1
    out = s.on_verdict(verdict(reset, 1000 + TICKS, *sample(2)))
    assert kinds(out) == ["Integrated", "Issue"] and out[0].step == 2


def test_trip_after_the_step_end_was_verified_keeps_that_step(cfg):
    s = stepper(cfg, interlocked=True)
    lock = Interlock()
    s.on_verdict(verdict(lock, 0, *sample(0)))
    both = verdict(lock, TICKS, *sample(1))  # verified, then the AC tripped, before the PDTC heard either
    both = replace(both, armed=False, trips=1, detail="e-stop: test")
    out = s.on_verdict(both)
    assert kinds(out) == ["Integrated", "Hold"] and out[0].step == 1  # step 1 completes; the PDTC then holds


def test_a_trip_at_the_start_waits_for_the_sample_the_ac_resumes_at(cfg):
    s = stepper(cfg, interlocked=True)
    lock = Interlock(armed=False, trips=1, detail="e-stop: before the start")
    out = s.on_verdict(lock)
    assert kinds(out) == ["Abandoned", "Hold"] and out[0].what == "the start"
    reset = Interlock(armed=True, trips=1, resume_ns=500)
    assert s.on_verdict(reset) == []  # no verdict yet on sample 500
    out = s.on_verdict(verdict(reset, 500, *sample(0)))
    assert kinds(out) == ["Integrated", "Issue"] and out[0].first and out[1].follows == 500


def test_pause_lets_the_step_in_progress_finish_and_withholds_the_next_command(cfg):
    s = stepper(cfg)
    s.on_sample(0, *sample(0))
    out = s.pause("operator", "operator pause")
    assert out == [Hold(0, True, "operator pause")]
    out = s.on_sample(TICKS, *sample(1))
    assert kinds(out) == ["Integrated", "Hold"] and out[1] == Hold(1, False, "operator pause")
    assert s.held() == "operator pause"
    was, out = s.resume()
    assert was == "operator pause" and kinds(out) == ["Issue"] and out[0].follows == TICKS  # sim: no time passed


def test_real_clock_resume_follows_the_newest_sample(cfg):
    s = stepper(cfg, sim_clock=False)
    s.on_sample(0, *sample(0))
    s.pause("estop", "e-stop: test")
    s.on_sample(TICKS, *sample(1))
    for k in range(TICKS + 1, TICKS + 50):
        s.on_sample(k, *sample(1))
    _was, out = s.resume()
    assert kinds(out) == ["Issue"] and out[0].follows == TICKS + 49


def test_resume_after_a_crash_goes_on_exactly_as_the_uninterrupted_stepper(cfg):
    """A PDTC that died after step 3 (command of step 4 sent, or not), restarted from its checkpoint."""
    lock = Interlock()
    ref = stepper(cfg, interlocked=True)
    ref_out = [ref.on_verdict(verdict(lock, n * TICKS, *sample(n))) for n in range(6)]
    ck = json.loads(json.dumps(ref_out[3][0].checkpoint))  # as the checkpoint file holds it
    assert ck["step"] == 3 and ck["follows_ns"] == 3 * TICKS

    # the command of step 4 reached the AC, its end not verified yet
    s = stepper(cfg, interlocked=True)
    s.restore(ck)
    assert s.advance() == [] and s.on_verdict(lock) == []  # waits for take_up
    at_ac = replace(verdict(lock, 3 * TICKS, *sample(3)), command_ns=3 * TICKS)
    in_progress, again = s.take_up(at_ac)
    assert in_progress and isinstance(again, Issue) and again.step == 4
    np.testing.assert_array_equal(again.d_next, ref_out[3][1].d_next)
    assert s.advance() == []
    out = s.on_verdict(verdict(at_ac, 4 * TICKS, *sample(4)))
    np.testing.assert_array_equal(out[0].state.d, ref_out[4][0].state.d)
    assert (out[1].step, out[1].follows) == (ref_out[4][1].step, ref_out[4][1].follows) == (5, 4 * TICKS)
    np.testing.assert_array_equal(out[1].d_next, ref_out[4][1].d_next)

    # ... and it was verified while no PDTC listened: the verdict carries the sample
    s = stepper(cfg, interlocked=True)
    s.restore(ck)
    seen = replace(verdict(lock, 4 * TICKS, *sample(4)), command_ns=3 * TICKS)
    assert s.take_up(seen)[0]
    out = s.advance()
    assert kinds(out) == ["Integrated", "Issue"] and out[0].step == 4
    np.testing.assert_array_equal(out[0].state.v, ref_out[4][0].state.v)

    # the command of step 4 never reached the AC: it is issued, following the same sample
    s = stepper(cfg, interlocked=True)
    s.restore(ck)
    before = replace(verdict(lock, 3 * TICKS, *sample(3)), command_ns=2 * TICKS)
    assert s.take_up(before) == (False, None)
    out = s.advance()
    assert kinds(out) == ["Issue"] and out[0].follows == 3 * TICKS and out[0].step == 4


# --------------------------------------------------------------------------- a client in the integrator's place

def client_stepper(cfg, interlocked=False, sim_clock=True):
    """The stepper of the OpenSees site (nodes/site_server.py): the client's displacements, its integrator."""
    from pdtm_ros.hil.generic_client_site import ClientIntegrator

    ag = assembly.make_motion(cfg).accel
    return PdtcStepper(ClientIntegrator(cfg.n_floors, 0.01), ag, cfg.n_floors, lambda k: k + TICKS, interlocked,
                       sim_clock, client=True)


def test_client_stepper_issues_the_clients_displacements_and_waits_for_each(cfg):
    s = client_stepper(cfg)
    out = s.on_sample(0, *sample(0))
    assert kinds(out) == ["Integrated"] and out[0].first and out[0].checkpoint is None  # no prediction, no command
    assert s.awaits_command() and s.held() is None  # waiting for the client is no operator-visible hold
    assert s.advance() == []
    d1 = np.array([1e-3, 2e-3])
    s.integrator.trial(d1, [0.1, 0.2], [1.0, 2.0])
    out = s.command(d1)
    assert kinds(out) == ["Issue"] and not s.awaits_command()
    assert out[0].step == 1 and out[0].follows == 0  # sim clock: it follows the sample integrated, however late
    np.testing.assert_array_equal(out[0].d_prev, np.zeros(2))
    np.testing.assert_array_equal(out[0].d_next, d1)
    with pytest.raises(RuntimeError, match="step 1 is in progress"):
        s.command(d1)  # one command per step
    x, f = sample(1)
    out = s.on_sample(TICKS, x, f)
    assert kinds(out) == ["Integrated"] and out[0].step == 1 and s.awaits_command()
    np.testing.assert_array_equal(out[0].state.d, d1)  # the PsD state is the client's, the force the measured one
    np.testing.assert_array_equal(out[0].state.r, f)
    np.testing.assert_array_equal(out[0].d_cmd, d1)
    np.testing.assert_array_equal(s.integrator.r, f)  # what the site answers the client's getForce with
    # the record does not end the test: the client does, past the record's steps too
    for n in range(2, s.steps + 3):
        d = d1 * n
        out = s.command(d)
        assert kinds(out) == ["Issue"] and out[0].follows == (n - 1) * TICKS
        np.testing.assert_array_equal(out[0].d_prev, d1 * (n - 1))
        out = s.on_sample(n * TICKS, *sample(n))
        assert kinds(out) == ["Integrated"] and out[0].step == n
    assert not s.done and s.step == s.steps + 2
    out = s.end("the client sent code 99 (die)")
    assert out == [Done(s.steps + 2, f"the client sent code 99 (die) after step {s.steps + 2}")] and s.done
    assert s.advance() == [] and not s.awaits_command()


def test_client_end_comes_after_the_step_in_progress(cfg):
    s = client_stepper(cfg)
    s.on_sample(0, *sample(0))
    s.command([1e-3, 2e-3])
    assert s.end("the client closed the connection") == []  # step 1 is in progress: it completes first
    assert s.on_sample(TICKS - 1, *sample(1)) == []
    out = s.on_sample(TICKS, *sample(1))
    assert kinds(out) == ["Integrated", "Done"] and out[0].step == 1
    assert out[1].why == "the client closed the connection after step 1"
    # before the start: the first sample is taken, then the test ends at step 0
    s = client_stepper(cfg)
    assert s.end("the client sent code 99 (die)") == []
    assert kinds(s.on_sample(0, *sample(0))) == ["Integrated", "Done"]


def test_client_command_during_an_operator_pause_waits_for_the_resume(cfg):
    s = client_stepper(cfg)
    s.on_sample(0, *sample(0))
    assert s.pause("operator", "operator pause") == [Hold(0, False, "operator pause")]
    assert s.command([1e-3, 2e-3]) == [Hold(0, False, "operator pause")]  # known, not issued while held
    assert not s.awaits_command()
    was, out = s.resume()
    assert was == "operator pause" and kinds(out) == ["Issue"] and out[0].follows == 0  # sim: no time passed


def test_client_real_clock_command_follows_the_newest_sample(cfg):
    s = client_stepper(cfg, sim_clock=False)
    s.on_sample(0, *sample(0))
    for k in range(1, 30):  # lab time goes on while the client computes
        assert s.on_sample(k, *sample(0)) == []
    out = s.command([1e-3, 2e-3])
    assert kinds(out) == ["Issue"] and out[0].follows == 29


def test_client_step_abandoned_at_a_trip_runs_again_after_the_reset_without_the_client(cfg):
    s = client_stepper(cfg, interlocked=True)
    lock = Interlock()
    s.on_verdict(verdict(lock, 0, *sample(0)))
    s.command([1e-3, 2e-3])
    out = s.on_verdict(verdict(lock, TICKS, *sample(1)))
    assert kinds(out) == ["Integrated"] and s.awaits_command()
    d2 = np.array([3e-3, 4e-3])
    issued = s.command(d2)[0]
    tripped = verdict(lock, TICKS, *sample(1))
    tripped = replace(tripped, armed=False, trips=1, detail="e-stop: test", resume_ns=-1)
    out = s.on_verdict(tripped)
    assert kinds(out) == ["Abandoned", "Hold"] and out[0] == Abandoned("step 2", 1)
    assert not s.awaits_command()  # the client's step 2 is not complete: its getForce waits
    reset = replace(tripped, armed=True, resume_ns=1000, detail="reset after: e-stop: test")
    out = s.on_verdict(reset)
    assert kinds(out) == ["Issue"] and out[0].step == 2 and out[0].follows == 1000
    np.testing.assert_array_equal(out[0].d_prev, issued.d_prev)
    np.testing.assert_array_equal(out[0].d_next, d2)
    out = s.on_verdict(verdict(reset, 1000 + TICKS, *sample(2)))
    assert kinds(out) == ["Integrated"] and out[0].step == 2 and s.awaits_command()


# --------------------------------------------------------------------------- the AC sequencer

@pytest.fixture
def seq(cfg):
    return AcSequencer(assembly.make_guard(cfg), assembly.make_schedule(cfg))


def test_sequencer_ramps_then_holds_and_waits_at_the_step_boundary(seq, cfg):
    sched = assembly.make_schedule(cfg)
    assert seq.target(0) is None  # no command yet
    d0, d1 = np.zeros(2), np.array([1e-3, 2e-3])
    out = seq.on_command(0, d0, d1)  # accepted: the interlock state says so
    assert kinds(out) == ["InterlockChanged"] and out[0].lock.command_ns == 0 == seq.lock.command_ns
    for j in range(TICKS):
        np.testing.assert_array_equal(seq.target(j), sched.command(d0, d1, j))
    np.testing.assert_array_equal(seq.target(sched.ramp_ticks), d1)  # the hold
    assert seq.target(TICKS) is None  # the step is over: the sample at TICKS ends it
    # a command stamped later than its start is taken when its tick comes
    d2 = 2 * d1
    seq.on_command(TICKS, d1, d2)
    np.testing.assert_array_equal(seq.target(TICKS), sched.command(d1, d2, 0))


def test_sequencer_verifies_each_step_end_once_and_trips_on_a_violation(seq):
    x, f = np.array([1e-3, 2e-3]), np.array([1e4, 1e4])
    d1 = x.copy()
    seq.on_command(0, np.zeros(2), d1)
    seq.target(0)
    out = seq.verify_step_end(TICKS, TICKS, x, f)
    assert kinds(out) == ["InterlockChanged"] and out[0].lock == seq.lock
    assert seq.lock.checked_ns == TICKS and seq.lock.checked_x == (1e-3, 2e-3) and seq.lock.checked_trips == 0
    np.testing.assert_array_equal(seq.guard.hold_position, d1)
    assert seq.verify_step_end(TICKS, TICKS, x, f) == []  # once per boundary, and no trip
    seq.on_command(TICKS, d1, 2 * d1)
    seq.target(TICKS)
    far = np.array([1e-3, 0.3])  # beyond the 0.2 m displacement limit on floor 2
    out = seq.verify_step_end(2 * TICKS, 2 * TICKS, far, f)
    assert kinds(out) == ["Tripped"]
    trip = out[0].trip
    assert trip.cause == "displacement" and trip.floor == 2 and out[0].lock == seq.lock
    assert not seq.lock.armed and seq.lock.trips == 1 and seq.lock.checked_ns == TICKS and not seq.commands
    assert seq.verify_step_end(2 * TICKS, 2 * TICKS, far, f) == []  # reported once
    assert seq.on_command(2 * TICKS, d1, d1) == [] and seq.ignored_commands == 1  # a tripped AC follows no command


def test_sequencer_ramps_to_hold_waits_for_reset_then_takes_commands_from_the_reset_on(seq, cfg):
    guard = seq.guard
    x, f = np.zeros(2), np.zeros(2)
    d1 = np.array([1e-3, 1.5e-3])  # (eq. (1) at x = 0: 45 mA, within the 80 mA limit)
    out = seq.on_sample(0, x, f, 0.0)
    assert kinds(out) == ["InterlockChanged"] and out[0].lock.checked_ns == 0  # the start verified (hold position: 0)
    out = seq.on_command(0, np.zeros(2), d1)
    assert kinds(out) == ["Current", "InterlockChanged"] and out[0].stamp == 0  # the waiting sample answered first
    for k in range(1, 100):
        out = seq.on_sample(k, x, f, 0.0)
        assert kinds(out) == ["Current"] and out[0].stamp == k
    out = seq.trip("estop", "e-stop: test", 100)
    assert kinds(out) == ["Tripped"] and out[0].trip.cause == "estop"
    held_from = guard.target.copy()
    ramp = guard.ramp.ramp_ticks
    held = 100 + ramp + seq.settle_ticks
    for k in range(100, held):
        assert kinds(seq.on_sample(k, x, f, 0.0)) == ["Current"]
    np.testing.assert_array_equal(guard.target, guard.hold_position)  # the target ramped to the hold position
    assert not np.array_equal(held_from, guard.hold_position)
    assert seq.on_sample(held, x, f, 0.0) == []  # held: the lockstep waits for a reset
    assert guard.reset_blockers(x, f) == []
    out = seq.reset([], 0.0)
    # cleared; the sample it resumes at is verified against the hold position
    assert kinds(out) == ["Rearmed", "InterlockChanged", "Answer"] and out[0].was == "e-stop: test" and out[-1].ok
    assert seq.lock.armed and seq.lock.resume_ns == held == seq.lock.checked_ns
    assert seq.on_command(held - 1, np.zeros(2), d1) == [] and seq.ignored_commands == 1  # sent before the reset
    out = seq.on_command(held, guard.hold_position, d1)
    assert kinds(out) == ["Current", "InterlockChanged"] and out[0].stamp == held  # accepted
    out = seq.on_command(held, d1, d1)  # too late: the AC is past its start
    assert kinds(out) == ["Tripped"] and out[0].trip.cause == "watchdog" and "stale command" in out[0].trip.detail


def test_reference_run_with_a_trip_ends_with_the_steps_completed_before_it(cfg):
    """run_realistic drives the stepper and the sequencer: a force limit below the test's peak trips it, the
    history keeps the steps verified before the trip, the servo record the hold after it."""
    from pdtm_ros.core.psd_test import run_realistic

    c = copy.deepcopy(cfg)
    c = c.replace(pdtc={"motion.duration": 0.3})
    c = c.replace(actuator_controller={"limits.displacement": [3e-5, 3e-5]})  # reached in step ~20
    test = assembly.make_test(c, "realistic")
    guard = assembly.make_guard(c, test.controller)
    hist = run_realistic(test, guard=guard)
    assert hist.trip is not None and hist.trip.cause == "displacement"
    done = len(hist.d) - 1
    assert 0 < done < test.steps
    assert np.all(np.abs(hist.x_meas[: done + 1]) <= 3e-5)
    # the tick that tripped is the hold's first; the hold runs its ramp and the step's hold ticks
    assert len(hist.servo["t"]) == hist.trip.tick + guard.ramp.ramp_ticks + test.schedule.hold_ticks
    np.testing.assert_array_equal(hist.servo["d_cmd"][-1], guard.hold_position)


def _answers(cfg, outside: bool) -> list:
    """The AC's answers to made-up DAQ samples that cross the displacement limit mid-step: every sample through
    the sequencer (``on_sample``, the Python path), or (``outside``) the ticks it hands out (``block``) answered
    with the core kernels and reported back (``answered``), as the compiled AC loop does; each step's command
    sent on its boundary's verdict, until the hold is done.  Returns (the answers, how many ticks were answered
    outside)."""
    from pdtm_ros.core.ac_sequencer import Current, Tripped
    from pdtm_ros.core.controller import ac_current
    from pdtm_ros.core.interlocks import checked_current
    from pdtm_ros.core.steps import step_command

    c = copy.deepcopy(cfg).replace(actuator_controller={"limits.displacement": [3e-4, 0.2]})
    g = assembly.make_guard(c)
    seq = AcSequencer(g, assembly.make_schedule(c))
    rate = np.array([1e-6, 2e-6])  # m per tick: floor 1 reaches its limit in the second step

    def sample(k):
        return k, rate * k, np.array([1e2, -5e1]) * (k % 7)

    out, answered_outside = [], 0

    def record(actions):
        out.extend((a.stamp, a.u) if isinstance(a, Current) else (a.trip.report(),) for a in actions
                   if isinstance(a, (Current, Tripped)))

    k = 0
    while k < 4 * TICKS:
        block = seq.block(k) if outside else None
        if block is None:
            record(seq.on_sample(*sample(k), 0.0))
            if seq.samples and g.trip is not None:
                break  # held: the lockstep waits for a reset
            if seq.samples:  # the step's end verified: the next command
                record(seq.on_command(k, seq.active[2] if seq.active else g.hold_position, rate * (k + TICKS)))
            k = seq.next_tick
            continue
        ticks, j0, d_from, d_to, frac, armed = block
        d, code, ran = np.zeros(2), 0, 0
        for j in range(ticks):
            _stamp, x, f = sample(k + j)
            step_command(d_from, d_to, frac, j0 + j, d)
            if armed:
                code = checked_current(g.gd, g.gf, x, f, d, g.u, g.lim)
                if code:
                    break
            else:
                ac_current(g.gd, g.gf, x, f, d, g.u)
            out.append((k + j, g.u.tolist()))
            ran += 1
        last = k + ran if code else k + ran - 1
        record(seq.answered(ran, d.copy(), sample(last) if last >= k else None, 0.0, code))
        answered_outside += ran
        k = seq.next_tick
    return out, answered_outside


def test_ticks_answered_outside_the_sequencer_are_its_own_answers(cfg):
    """The compiled AC loop's protocol (block / answered): the same currents, bit for bit, the same trip on the
    same sample mid-step, and the same hold as the sequencer answering every sample."""
    (python, none), (outside, ticks) = _answers(cfg, False), _answers(cfg, True)
    assert none == 0 and ticks > 2 * TICKS  # (all but the steps' first samples, in the hold too)
    trips = [a[0] for a in python if len(a) == 1]
    assert len(trips) == 1 and trips[0]["cause"] == "displacement" and int(trips[0]["tick"]) % TICKS, trips
    assert outside == python
