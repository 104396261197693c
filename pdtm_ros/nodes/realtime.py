"""Opt-in real-time settings for a node process with a servo loop (no ROS imports: the launcher checks them).

``PDTM_RT=fifo:50,mlock,cpus:1 pdtm rig --clock real ...``: every node process that runs a real-clock servo
loop (the AC, the plant) puts its loop thread under SCHED_FIFO at that priority, locks its memory
(mlockall) and pins the thread to those CPUs; the recorder and the PDTC are left alone, so the recorder
stays fed.  Needs CAP_SYS_NICE / CAP_IPC_LOCK (root, or ``ulimit -r`` / ``-l``); what the OS refuses is
logged and skipped.  On a 2-core machine shared with other work a SCHED_FIFO loop can starve everything
else on its core: pin the two loops to different CPUs or leave this off.
"""
from __future__ import annotations

RT_ENV = "PDTM_RT"  # opt-in real-time settings of a node process with a servo loop, e.g. "fifo:50,mlock,cpus:1"


def realtime_options(spec: str) -> dict:
    """Parse ``PDTM_RT``: comma-separated ``fifo:PRIORITY`` (SCHED_FIFO, 1-99), ``mlock`` (mlockall: no page
    faults in the loop), ``cpus:A[+B...]`` (CPU affinity).  ValueError names a bad item."""
    opts: dict = {}
    for item in (i.strip() for i in spec.split(",") if i.strip()):
        key, _, value = item.partition(":")
        if key == "fifo" and value.isdigit() and 1 <= int(value) <= 99:
            opts["fifo"] = int(value)
        elif key == "mlock" and not value:
            opts["mlock"] = True
        elif key == "cpus" and value and all(c.isdigit() for c in value.split("+")):
            opts["cpus"] = {int(c) for c in value.split("+")}
        else:
            raise ValueError(f"{RT_ENV}: {item!r}: use fifo:PRIORITY (1-99), mlock, cpus:A+B")
    return opts


def apply_realtime(opts: dict, log) -> list[str]:
    """Apply the options to the calling thread (the node's loop thread) and the process (mlockall); what the
    OS refuses (no CAP_SYS_NICE / CAP_IPC_LOCK, a container's limits) is logged with ``log`` and skipped.
    Returns what was applied."""
    import ctypes
    import os

    done = []
    if "cpus" in opts:
        try:
            os.sched_setaffinity(0, opts["cpus"])
            done.append(f"cpus {sorted(opts['cpus'])}")
        except OSError as exc:
            log(f"{RT_ENV}: CPU affinity {sorted(opts['cpus'])} refused: {exc}")
    if opts.get("mlock"):
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        if libc.mlockall(3) == 0:  # MCL_CURRENT | MCL_FUTURE
            done.append("mlockall")
        else:
            log(f"{RT_ENV}: mlockall refused: {os.strerror(ctypes.get_errno())}")
    if "fifo" in opts:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(opts["fifo"]))
            done.append(f"SCHED_FIFO {opts['fifo']}")
        except OSError as exc:
            log(f"{RT_ENV}: SCHED_FIFO {opts['fifo']} refused: {exc}")
    return done
