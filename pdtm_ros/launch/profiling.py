"""Where each node process's CPU goes in the test phase, by thread (the launcher samples /proc while the test runs)."""
from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

from pdtm_ros.platform.scheduling import thread_usage, usage_by_kind

if TYPE_CHECKING:
    from pdtm_ros.launch.processes import NodeProcess


class PhaseThreads:
    """Where each node process's CPU goes in the test phase: every ``EVERY`` s from the PDTC's first completed
    step to its ``done`` (:meth:`sample`, from the supervisor's poll), each thread's CPU time and context
    switches (/proc, :func:`pdtm_ros.platform.scheduling.thread_usage`); :meth:`report` gives, per process, what
    its threads used between its first and its last sample, by thread kind (``main``: the executor, the
    nodes' Python and their synchronous DDS writes; ``dds.shm.#``, ``dds.ev.#``, ...: Fast DDS's threads),
    and that window's servo ticks.  A process started again (a resumed PDTC) counts from its new start.  The
    first call after the phase has ended (at ``ended_at``, monotonic s) samples once more, stamped at the
    phase's end (the supervisor calls it in the poll that saw the end), so that a phase shorter than ``EVERY``
    (a fast machine, a short motion) still has its window, and every window lies within the phase."""

    EVERY = 0.5  # s between samples (~50 small /proc reads each)

    def __init__(self):
        self.first: dict[str, tuple[float, int, dict]] = {}  # process -> (monotonic s, pid, thread_usage)
        self.last: dict[str, tuple[float, dict]] = {}  # process -> (monotonic s, thread_usage), of first's pid
        self.next_at = 0.0
        self.ended = False  # the phase's last sample is taken

    def sample(self, procs: dict[str, "NodeProcess"], in_phase: bool, ended_at: float | None = None) -> None:
        now = time.monotonic()
        if not in_phase:
            if self.first and not self.ended and ended_at is not None:  # the phase has just ended: its last sample
                self.ended = True
                self._take(procs, min(now, ended_at))
            return
        if now < self.next_at:
            return
        self.next_at = now + self.EVERY
        self._take(procs, now)

    def _take(self, procs: dict[str, "NodeProcess"], now: float) -> None:
        for name, p in procs.items():
            use = thread_usage(p.popen.pid) if p.alive() else {}
            if not use:
                continue
            if name not in self.first or self.first[name][1] != p.popen.pid:
                self.first[name] = (now, p.popen.pid, use)
            self.last[name] = (now, use)

    def report(self, ticks_per_s: float | None) -> dict:
        """process -> {``window_s``, ``servo_ticks`` (the window's, at the test phase's rate; realistic AC),
        ``threads``: kind -> {``cpu_s``, ``voluntary_switches``, ``involuntary_switches``}}; processes sampled
        once or not at all are left out."""
        out = {}
        for name, (t0, _pid, before) in self.first.items():
            t1, after = self.last[name]
            if t1 <= t0:
                continue
            entry = {"window_s": math.floor((t1 - t0) * 1000) / 1000}  # (ms, down: within the phase)
            if ticks_per_s:
                entry["servo_ticks"] = round((t1 - t0) * ticks_per_s)
            entry["threads"] = usage_by_kind(before, after)
            out[name] = entry
        return out
