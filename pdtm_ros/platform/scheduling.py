"""Opt-in real-time settings for a node process with a servo loop (no ROS imports: the launcher checks them).

``PDTM_RT=fifo:50,mlock,cpus:1 pdtm rig --clock real ...``: every node process that runs a real-clock servo
loop (the AC, the plant) puts its servo loop's thread under SCHED_FIFO at that priority, locks its memory
(mlockall) and pins the thread to those CPUs; the recorder and the PDTC are left alone, so the recorder
stays fed.  The loop thread alone, never the rest of the process: on a machine the loops nearly fill (2
cores at 2048 Hz), real-time DDS and executor threads leave the PDTC and the recorder too little time, and
the AC's watchdogs trip.  ``all`` gives the settings to every thread of the process instead (the loop
sleeps until a DDS thread of the process, Fast DDS's shared-memory or UDP receiver, hands it its sample,
and a normal-priority receiver waits behind every other process): for a machine with cores to spare.
Needs CAP_SYS_NICE / CAP_IPC_LOCK (root, or ``ulimit -r`` / ``-l``); what the OS refuses is logged and
skipped.  On a 2-core machine shared with other work a SCHED_FIFO loop can starve everything else on its
core: pin the two loops to different CPUs or leave this off.

What a process's threads use (:func:`thread_usage`: CPU time and context switches of each, from /proc) is read
here too: the launcher reports it for the test phase (``result.json`` ``test_phase_threads``), the DDS
benchmark for its round trips.
"""
from __future__ import annotations

import os
import re
from collections import Counter
from pathlib import Path

RT_ENV = "PDTM_RT"  # opt-in real-time settings of a node process with a servo loop, e.g. "fifo:50,mlock,cpus:1"


def realtime_options(spec: str) -> dict:
    """Parse ``PDTM_RT``: comma-separated ``fifo:PRIORITY`` (SCHED_FIFO, 1-99), ``mlock`` (mlockall: no page
    faults in the loop), ``cpus:A[+B...]`` (CPU affinity), ``all`` (every thread of the process, not the loop
    thread alone), ``loop`` (the loop thread alone: the default, accepted as written).  ValueError names a
    bad item."""
    opts: dict = {}
    for item in (i.strip() for i in spec.split(",") if i.strip()):
        key, _, value = item.partition(":")
        if key == "fifo" and value.isdigit() and 1 <= int(value) <= 99:
            opts["fifo"] = int(value)
        elif key in ("mlock", "loop", "all") and not value:
            opts[key] = True
        elif key == "cpus" and value and all(c.isdigit() for c in value.split("+")):
            opts["cpus"] = {int(c) for c in value.split("+")}
        else:
            raise ValueError(f"{RT_ENV}: {item!r}: use fifo:PRIORITY (1-99), mlock, cpus:A+B, all, loop")
    if opts.get("all") and opts.get("loop"):
        raise ValueError(f"{RT_ENV}: 'all' (every thread of the process) and 'loop' (its loop thread alone) "
                         "contradict each other: keep one")
    return opts


def process_threads() -> list[int]:
    """The ids of this process's threads now (Linux: /proc/self/task)."""
    return sorted(int(tid) for tid in os.listdir("/proc/self/task"))


def thread_kind(comm: str, main: bool) -> str:
    """A thread's kind: ``main`` for a process's main thread (rclpy's executor, the nodes' Python and their
    synchronous DDS writes), else its name with digits as # (``dds.shm.#``: Fast DDS's shared-memory
    receiver, ``dds.ev.#``: its event thread, ``dds.udp.#``, ``dds.asyn.#.#``, ``python``: another Python
    thread)."""
    return "main" if main else re.sub(r"\d+", "#", comm)


def stat_cpu_seconds(stat: str) -> float:
    """User + system CPU time (s) in the text of a /proc ``stat`` file (a process's or a thread's)."""
    fields = stat[stat.rindex(")") + 2:].split()  # (after the command name, which may hold spaces)
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def thread_usage(pid: int | str = "self") -> dict[int, tuple[str, float, int, int]]:
    """Each thread of process ``pid`` now (Linux /proc): thread id -> (kind, user + system CPU s, voluntary and
    involuntary context switches).  A thread (or the process) gone meanwhile is passed over."""
    task = Path(f"/proc/{pid}/task")
    main = os.getpid() if pid == "self" else int(pid)  # (the main thread's id is the process's)
    try:
        tids = sorted(int(t) for t in os.listdir(task))
    except OSError:
        return {}
    out = {}
    for tid in tids:
        try:
            stat = (task / str(tid) / "stat").read_text()
            status = (task / str(tid) / "status").read_text()
        except OSError:
            continue
        switches = [int(re.search(rf"^{k}_ctxt_switches:\s+(\d+)", status, re.M).group(1))
                    for k in ("voluntary", "nonvoluntary")]
        comm = stat[stat.index("(") + 1:stat.rindex(")")]
        out[tid] = (thread_kind(comm, tid == main), stat_cpu_seconds(stat), *switches)
    return out


def usage_by_kind(before: dict, after: dict) -> dict[str, dict[str, float]]:
    """What the threads of a process used between two :func:`thread_usage` samples, summed by kind:
    kind -> {``cpu_s``, ``voluntary_switches``, ``involuntary_switches``}.  A thread born in between counts
    from zero; one that ended in between is not in ``after`` and is left out."""
    out: dict[str, dict[str, float]] = {}
    for tid, (kind, cpu, vol, invol) in after.items():
        _k, cpu0, vol0, invol0 = before.get(tid, (kind, 0.0, 0, 0))
        use = out.setdefault(kind, {"cpu_s": 0.0, "voluntary_switches": 0, "involuntary_switches": 0})
        use["cpu_s"] = round(use["cpu_s"] + cpu - cpu0, 3)
        use["voluntary_switches"] += vol - vol0
        use["involuntary_switches"] += invol - invol0
    return out


def thread_switches() -> Counter:
    """Voluntary context switches of this process's threads so far, by kind (:func:`thread_kind`)."""
    out: Counter = Counter()
    for kind, _cpu, vol, _invol in thread_usage().values():
        out[kind] += vol
    return out


def apply_realtime(opts: dict, log, threads: list[int] | None = None) -> list[str]:
    """Apply the options to ``threads`` (thread ids; None: the calling thread) and the process (mlockall);
    what the OS refuses (no CAP_SYS_NICE / CAP_IPC_LOCK, a container's limits) is logged with ``log`` and
    skipped.  A thread gone meanwhile is passed over.  Returns what was applied."""
    import ctypes

    tids = [0] if threads is None else threads
    of = "" if threads is None else f" ({len(tids)} threads)"

    def each(call, what: str) -> bool:
        """``call(tid)`` for every thread; False (logged) if the OS refused it."""
        for tid in tids:
            try:
                call(tid)
            except ProcessLookupError:
                continue  # (the thread ended)
            except OSError as exc:
                log(f"{RT_ENV}: {what} refused: {exc}")
                return False
        return True

    done = []
    if "cpus" in opts and each(lambda tid: os.sched_setaffinity(tid, opts["cpus"]),
                               f"CPU affinity {sorted(opts['cpus'])}"):
        done.append(f"cpus {sorted(opts['cpus'])}{of}")
    if opts.get("mlock"):
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        if libc.mlockall(3) == 0:  # MCL_CURRENT | MCL_FUTURE
            done.append("mlockall")
        else:
            log(f"{RT_ENV}: mlockall refused: {os.strerror(ctypes.get_errno())}")
    if "fifo" in opts and each(lambda tid: os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(opts["fifo"])),
                               f"SCHED_FIFO {opts['fifo']}"):
        done.append(f"SCHED_FIFO {opts['fifo']}{of}")
    return done
