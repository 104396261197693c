"""The servo loop's timing figures and its stall rule, without ROS: a fixed-size duration record
(whole-test percentiles with constant memory), the real-clock plant's catch-up window, the lab device's
loop that never re-bases, and the sim clock's lockstep (core/servo_driver.py)."""
from __future__ import annotations

import numpy as np
import pytest

from pdtm_ros.core import servo_driver as timing
from pdtm_ros.core.servo_driver import CATCH_UP_PERIODS, DeadlineLoop, Durations, Lockstep, OutOfStep


def test_durations_percentiles_are_within_one_bin_of_the_exact_ones_in_constant_memory():
    rng = np.random.default_rng(7)
    x = np.concatenate([rng.lognormal(np.log(4e-4), 0.8, 50_000), np.zeros(5_000), [3.2]])
    d = Durations()
    size = len(d.counts)
    for v in x:
        d.add(float(v))
    assert len(d.counts) == size and d.n == len(x)
    for q in (50, 90, 99, 99.9):
        assert d.percentile(q) == pytest.approx(np.percentile(x, q), rel=0.011)
    assert d.percentile(1) == 0.0  # the zeros (ticks on time)
    assert d.max == 3.2 and d.percentile(100) == 3.2
    assert d.mean() == pytest.approx(x.mean(), rel=1e-12)
    assert Durations().percentile(99) == 0.0 and Durations().mean() == 0.0


def _plant_loop(monkeypatch, rate: float, stall_s: float, **options) -> DeadlineLoop:
    """A free-running loop at ``rate`` Hz on a fake monotonic clock that runs 10 ticks, stalls for
    ``stall_s`` s, then polls until it is on its deadline again."""
    clock = [100.0]
    monkeypatch.setattr(timing.time, "monotonic", lambda: clock[0])
    ran: list[int] = []
    loop = DeadlineLoop(1.0 / rate, ran.append, **options)
    loop.start(0)
    for _ in range(10):
        loop.poll()
        clock[0] += loop.h
    clock[0] += stall_s
    loop.poll()
    assert ran == list(range(len(ran)))  # every tick run once, in order
    return loop


@pytest.mark.parametrize("rate", [1024.0, 2048.0])
def test_a_stall_within_the_catch_up_window_is_caught_up_tick_by_tick(monkeypatch, rate):
    loop = _plant_loop(monkeypatch, rate, (CATCH_UP_PERIODS - 0.5) / rate)
    rep = loop.report()
    assert rep["stalls past the catch-up window"] == 0 and rep["lab time lost to stalls s"] == 0.0
    assert loop.k == 11 + 3  # the ticks of the stall, run back to back
    assert rep["late ticks"] > 0


@pytest.mark.parametrize("rate", [1024.0, 2048.0])
def test_a_stall_past_the_window_moves_the_grid_on_and_reports_the_lab_time_lost(monkeypatch, rate):
    loop = _plant_loop(monkeypatch, rate, 0.1)
    rep = loop.report()
    assert rep["stalls past the catch-up window"] == 1
    assert rep["lab time lost to stalls s"] == pytest.approx(0.1, abs=1.0 / rate)
    assert loop.k == 11  # one tick on the new grid, not a burst of 0.1 s on one held valve current
    assert loop.stamp_ns(loop.k) == round((loop.k + loop.shift) * 1e9 / rate)  # the DAQ stamps stay on the grid


@pytest.mark.parametrize("rate", [1024.0, 2048.0])
def test_the_lab_devices_loop_never_re_bases_it_catches_up_every_tick(monkeypatch, rate):
    """The lab device's option (hil/device.py): no catch-up window; the ticks of a long stall all run, back
    to back, each late one counted, and the grid stays where it was."""
    loop = _plant_loop(monkeypatch, rate, 0.1, rebase_after=None)
    rep = loop.report()
    assert rep["stalls past the catch-up window"] == 0 and loop.shift == 0
    assert loop.k == 11 + int(0.1 * rate)  # every tick of the stall run
    assert rep["late ticks"] >= int(0.1 * rate) - 1


def _costly_loop(monkeypatch, cost_periods: float, behind_periods: int, **options):
    """A free-running 2048 Hz loop on a fake clock whose every tick takes ``cost_periods`` periods of the loop
    thread's CPU (and of wall time), polled once ``behind_periods`` periods after its start."""
    clock, cpu, ran = [100.0], [5.0], []
    monkeypatch.setattr(timing.time, "monotonic", lambda: clock[0])
    monkeypatch.setattr(timing.time, "thread_time", lambda: cpu[0])
    loop = DeadlineLoop(1.0 / 2048, None, rebase_after=None, **options)

    def tick(k):
        ran.append(k)
        clock[0] += cost_periods * loop.h
        cpu[0] += cost_periods * loop.h
    loop.fn = tick
    loop.start(0)
    clock[0] += behind_periods * loop.h
    loop.poll()
    return loop, ran, clock


def test_a_loop_that_falls_behind_yields_when_its_cpu_budget_is_spent(monkeypatch):
    """Ticks that cost 0.9 of a period each, 40 periods behind: the poll runs ticks until they have taken more
    than BUDGET_SHARE of the window's BUDGET_WINDOW_S of CPU, then returns and the loop sleeps to the
    window's end, however many ticks are still due (a SCHED_FIFO loop must not hold its core); the next
    window gets a new budget."""
    loop, ran, clock = _costly_loop(monkeypatch, 0.9, 40)
    cost = 0.9 * loop.h
    spent = int(timing.BUDGET_SHARE * timing.BUDGET_WINDOW_S / cost) + 1  # the first tick past the budget
    assert ran == list(range(spent)) and loop.throttled == 1
    assert loop.time_to_next() == pytest.approx(timing.BUDGET_WINDOW_S - spent * cost, abs=1e-12)
    loop.poll()  # (woken before the window's end by another event: still asleep)
    assert len(ran) == spent
    clock[0] = loop.resume_at  # the window is over
    loop.poll()
    assert ran == list(range(2 * spent)) and loop.throttled == 2
    assert loop.report()["windows over the CPU budget"] == 2


def test_a_loop_within_its_budget_catches_up_every_due_tick(monkeypatch):
    """Ticks of 0.1 period: the ticks a short stall left due all run in one poll, no window cut short."""
    loop, ran, _clock = _costly_loop(monkeypatch, 0.1, 3)
    assert loop.k == len(ran) == 4 and loop.throttled == 0  # ticks 0-3 due at 3 periods; tick 4 at 3.4 not yet
    assert 0 < loop.time_to_next() <= loop.h  # back on its deadlines


def test_a_stop_ends_a_poll_between_two_ticks(monkeypatch):
    clock, ran = [100.0], []
    monkeypatch.setattr(timing.time, "monotonic", lambda: clock[0])
    loop = DeadlineLoop(1.0 / 1024, lambda k: ran.append(k), stopped=lambda: len(ran) >= 3)
    loop.start(0)
    clock[0] += 3 * loop.h  # ticks 0-3 due (within the catch-up window)
    loop.poll()
    assert ran == [0, 1, 2] and loop.k == 3


def test_the_lockstep_runs_each_tick_when_its_inputs_are_in_and_refuses_one_out_of_order():
    ran = []
    step = Lockstep(1024.0, lambda k: ran.append(k) or True)
    assert not step.running and step.time_to_next() == float("inf") and step.report() == {}
    assert step.inputs_in(0) is True and step.inputs_in(1) is True and ran == [0, 1]
    with pytest.raises(OutOfStep) as exc:
        step.inputs_in(3)
    assert (exc.value.k, exc.value.due) == (3, 2) and ran == [0, 1]
    assert step.stamp_ns(1024) == 1_000_000_000 and step.stamp_ns(3) == round(3e9 / 1024)
    jumps = Lockstep(1024.0, ran.append, in_order=False)  # (an ideal AC's step ends)
    jumps.inputs_in(160)
    assert ran[-1] == 160


def test_a_tick_waiting_for_its_inputs_sleeps_until_an_event_and_is_counted_once(monkeypatch):
    """The plant's tick k needs the actuator forces at x_k: until they are in, the spin loop must sleep on
    its messages (time_to_next inf), not poll at full speed, and the tick counts once however often it is
    tried."""
    clock = [100.0]
    monkeypatch.setattr(timing.time, "monotonic", lambda: clock[0])
    inputs_in, ran = [True], []

    def tick(k):
        if not inputs_in[0]:
            return False
        ran.append(k)
    loop = DeadlineLoop(1.0 / 1024, tick)
    loop.start(0)
    loop.poll()
    assert ran == [0] and 0 < loop.time_to_next() <= loop.h
    inputs_in[0] = False
    clock[0] += loop.h
    for _ in range(5):  # the events that woke the spin loop brought other messages
        loop.poll()
        assert loop.time_to_next() == float("inf")
    assert ran == [0] and loop.waited == 1
    inputs_in[0] = True  # the forces came
    clock[0] += 0.2 * loop.h
    loop.poll()
    assert ran == [0, 1] and loop.waited == 1 and not loop.waiting
    assert 0 < loop.time_to_next() <= loop.h  # back on its deadlines


def test_pdtm_rt_options_parse_and_refuse_what_is_not_one():
    from pdtm_ros.platform.scheduling import realtime_options

    assert realtime_options("fifo:50, mlock,cpus:0+1,loop") == {"fifo": 50, "mlock": True, "cpus": {0, 1},
                                                                "loop": True}
    assert realtime_options("fifo:50,all") == {"fifo": 50, "all": True}
    assert realtime_options("") == {}
    for bad in ("fifo:0", "fifo:100", "fifo", "cpus:", "loop:1", "all:2", "rr:5"):
        with pytest.raises(ValueError, match="use fifo:PRIORITY"):
            realtime_options(bad)
    with pytest.raises(ValueError, match="'all' .* and 'loop' .* contradict"):
        realtime_options("fifo:50,all,loop")


def _may_set_fifo(tid: int) -> bool:
    """Whether the OS lets this process put thread ``tid`` under SCHED_FIFO 10 (tried, then undone)."""
    import os

    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(10))
    except PermissionError:
        return False
    os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
    return True


def test_pdtm_rt_puts_every_thread_it_is_given_under_sched_fifo():
    """The settings go to every thread named (a node process's loop thread and its DDS threads), here those
    of a child process with three threads; where the OS refuses (no CAP_SYS_NICE) that is logged, nothing
    claimed."""
    import os
    import subprocess
    import sys

    from pdtm_ros.platform.scheduling import apply_realtime

    child = subprocess.Popen([sys.executable, "-c", "import threading, time\n"
                              "for _ in range(2): threading.Thread(target=time.sleep, args=(30,), daemon=True).start()\n"
                              "print('up', flush=True); time.sleep(30)"], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "up"
        tids = sorted(int(t) for t in os.listdir(f"/proc/{child.pid}/task"))
        assert len(tids) == 3
        may = _may_set_fifo(tids[0])  # what the OS allows this process, asked directly
        logged: list[str] = []
        done = apply_realtime({"fifo": 10}, logged.append, tids)
        assert [os.sched_getscheduler(t) == os.SCHED_FIFO for t in tids] == [may] * 3
        if may:
            assert done == ["SCHED_FIFO 10 (3 threads)"] and not logged
        else:  # (no CAP_SYS_NICE, no RLIMIT_RTPRIO): refused, logged, nothing claimed
            assert done == [] and len(logged) == 1 and "SCHED_FIFO 10 refused" in logged[0], logged
    finally:
        child.kill()
        child.wait()


THREADED_CHILD = """
import threading, time
done = threading.Event()
def named(name, work):
    with open(f"/proc/self/task/{threading.get_native_id()}/comm", "w") as f:
        f.write(name)
    end = time.thread_time() + work  # (this thread's own CPU time)
    while time.thread_time() < end:
        pass
    done.set()
    time.sleep(30)
threading.Thread(target=named, args=("dds.shm.7411", 0.0), daemon=True).start()
done.wait()
print("up", flush=True)
input()
done.clear()
threading.Thread(target=named, args=("dds.ev.3", 0.3), daemon=True).start()
done.wait()
print("busy", flush=True)
time.sleep(30)
"""


def test_thread_usage_reads_each_threads_cpu_and_switches_by_kind():
    """The launcher's test-phase profile (launch/profiling.PhaseThreads) reads another process's threads from
    /proc: the main thread is `main`, the others their name with digits as #; between two samples a thread
    born in between counts from zero, and the CPU lands on the thread that used it."""
    import subprocess
    import sys

    from pdtm_ros.platform.scheduling import thread_usage, usage_by_kind

    child = subprocess.Popen([sys.executable, "-c", THREADED_CHILD], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             text=True)
    try:
        assert child.stdout.readline().strip() == "up"
        before = thread_usage(child.pid)
        assert sorted(kind for kind, *_ in before.values()) == ["dds.shm.#", "main"]
        assert all(cpu >= 0 and vol >= 0 and invol >= 0 for _k, cpu, vol, invol in before.values())
        child.stdin.write("\n")
        child.stdin.flush()
        assert child.stdout.readline().strip() == "busy"
        use = usage_by_kind(before, thread_usage(child.pid))
        assert set(use) == {"main", "dds.shm.#", "dds.ev.#"}
        assert use["dds.ev.#"]["cpu_s"] >= 0.28  # its 0.3 s of work (clock ticks of 10 ms), counted from its birth
        assert use["dds.shm.#"]["cpu_s"] <= 0.05 and use["main"]["cpu_s"] <= 0.05
        assert use["main"]["voluntary_switches"] >= 1  # (it slept in between)
    finally:
        child.kill()
        child.wait()
    assert thread_usage(child.pid) == {}  # a process gone: nothing, no error
