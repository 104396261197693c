"""The console of a finished run or a bag: the whole record at once, for the page's time slider.

Read with ``pdtm analyze``'s loader (:func:`pdtm_ros.analysis.analyze.load_run`: a rig output, a bag or a
`pdtm simulate` output): the per-step history and, where the run has them (sim-clock rig bags, realistic-AC
simulate runs), the servo-rate series; the bag's interlock and PDTC status messages become events in lab
time.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

MAX_POINTS = 40_000  # servo ticks sent to the browser at most (decimated evenly)


def _columns(a: np.ndarray) -> list[list]:
    return [[None if not math.isfinite(v) else float(v) for v in a[:, i]] for i in range(a.shape[1])]


def load_record(path: Path) -> dict:
    """The ``record`` message the page draws: the servo series (lab time; per step only, in earthquake time,
    where the run has none) and the interlock and status events."""
    from pdtm_ros.analysis.analyze import load_run
    from pdtm_ros.io.bag import BagError, find_bag

    path = Path(path)
    try:
        run = load_run(path)
    except (BagError, OSError, KeyError) as exc:
        from pdtm_ros.params.config import ConfigError
        raise ConfigError(f"{path}: cannot open as a record ({exc})") from None
    h = run.hist
    n = h.d.shape[1]
    servo = {}
    if run.servo is not None:
        s = run.servo
        every = max(1, math.ceil(len(s["t"]) / MAX_POINTS))
        pick = slice(None, None, every)
        f = s.get("f_meas")
        servo = {"t": s["t"][pick].tolist(), "d": _columns(s["d_cmd"][pick]), "x": _columns(s["x_meas"][pick]),
                 "f": _columns(f[pick]) if f is not None else [[None] * len(s["t"][pick])] * n,
                 "u": _columns(s["u"][pick])}
    else:  # per step only (ideal AC): the end-of-hold samples
        servo = {"t": h.t.tolist(), "d": _columns(h.d_cmd), "x": _columns(h.x_meas), "f": _columns(h.f_meas),
                 "u": [[None] * len(h.t)] * n}
    bag = find_bag(path)
    events = _events(bag) if bag is not None and run.servo is not None else []  # (in the servo series' lab time)
    return {"type": "record", "name": run.name, "floors": n, "time": "lab" if run.servo is not None else "earthquake",
            "steps": len(h.t) - 1, "servo": servo, "events": events,
            "duration": max(([float(servo["t"][-1])] if servo["t"] else [0.0]) + [e["t"] for e in events[-1:]])}


def _events(bag: Path) -> list[dict]:
    """The bag's interlock changes and PDTC status messages, each at its lab time (the bag's time stamp:
    sim clock, the newest tick recorded before it; real clock, from the first message on)."""
    from pdtm_ros.io.bag import deserialize, read_messages
    from pdtm_ros.ros.codecs import decode_interlock, decode_test_status

    out, t0 = [], None
    for topic, t_ns, raw in read_messages(bag, ["/pdtm/interlock", "/pdtc/status"]):
        msg = deserialize(raw, "diagnostic_msgs/msg/DiagnosticArray")
        t0 = t_ns if t0 is None else t0
        when = t_ns * 1e-9 if t0 < 10**15 else (t_ns - t0) * 1e-9  # (a real-clock bag is stamped by the wall clock)
        if topic == "/pdtm/interlock":
            lock = decode_interlock(msg)
            if lock is not None:
                out.append({"t": when, "kind": "interlock", "state": "armed" if lock.armed else "tripped",
                            "trips": lock.trips, "detail": lock.detail, "trip": lock.trip})
        else:
            st = decode_test_status(msg)
            out.append({"t": when, "kind": "status", "status": st.status, "step": st.step, "steps": st.steps,
                        "detail": st.detail})
    return out
