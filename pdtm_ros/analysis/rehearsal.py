"""`pdtm rehearse`: a test on the rig under a fault plan, and what the lab's safety made of it.

The rig runs with the plan (core/faults.py) given to every node; afterwards
the bag says which interlocks fired, when (s of lab time since the first PsD
command) and why, and whether the test completed.  Written next to the bag:
``rehearsal.json``, ``rehearsal.md`` (the table) and ``rehearsal.png``
(per floor: PDTC displacement and measured displacement per step, fault
windows shaded, trips marked).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pdtm_ros.io.bag import BagError, bag_metadata, custom_data, deserialize, find_bag, read_messages
from pdtm_ros.params.config import LabConfig
from pdtm_ros.core.faults import FaultPlan
from pdtm_ros.interfaces import (LATE_TICKS, STROKE_EXCEEDED_TICKS, T_COMMAND, T_DIAGNOSTICS, T_INTERLOCK, T_STATUS,
                                 VALVE_SATURATED_TICKS, faultable_topics)
from pdtm_ros.params.assembly import make_fault_plan

ERROR = 2


def load_plan(cfg: LabConfig, path: str, clock: str, ac: str) -> FaultPlan:
    """The fault plan, checked against this rig (its signal paths, floors, clock) before anything starts."""
    rig = cfg.with_overrides(clock_mode=clock, ac_mode=ac)
    return make_fault_plan(rig, cfg.n_floors, faultable_topics(rig), path)


def events_from_bag(bag: Path) -> tuple[list[dict], list[dict]]:
    """(interlock / error events, PDTC status changes) from a rig bag; times in s since the first PsD
    command."""
    meta = bag_metadata(bag)
    present = {t["topic_metadata"]["name"]: t["topic_metadata"]["type"] for t in meta["topics_with_message_count"]}
    wanted = [t for t in (T_COMMAND, T_STATUS, T_DIAGNOSTICS, T_INTERLOCK) if t in present]
    t0 = None
    events, statuses, seen = [], [], set()
    for topic, t, raw in read_messages(bag, wanted):
        if topic == T_COMMAND:
            t0 = t if t0 is None else t0
            continue
        msg = deserialize(raw, present[topic])
        when = (t - t0) * 1e-9 if t0 is not None else 0.0
        for st in msg.status:
            values = {kv.key: kv.value for kv in st.values}
            if topic == T_STATUS:
                if not statuses or statuses[-1]["status"] != st.message:
                    statuses.append({"t_s": when, "status": st.message, "step": int(values.get("step", 0)),
                                     "detail": values.get("detail", "")})
            elif _level(st) >= ERROR or topic == T_INTERLOCK:
                key = (st.name, st.message)
                if key in seen:
                    continue
                seen.add(key)
                events.append({"t_s": when, "node": st.name, "cause": st.message, "topic": topic,
                               "values": {k: v for k, v in values.items() if not k.startswith("published ")}})
    return events, statuses


def _level(status) -> int:
    """DiagnosticStatus.level (a ROS ``byte``: int or bytes depending on the reader)."""
    return status.level if isinstance(status.level, int) else status.level[0]


def report(out: Path, plan: FaultPlan, result: dict, cfg: LabConfig) -> dict:
    """rehearsal.json / .md / .png for a rig run of ``cfg`` in ``out`` under ``plan`` (completed or not)."""
    from pdtm_ros.params.assembly import make_motion

    bag = find_bag(out)
    if bag is None:
        raise BagError(f"{out}: no bag to report on")
    events, statuses = events_from_bag(bag)
    final = statuses[-1] if statuses else {"status": "unknown", "step": 0, "detail": "no status from the pdtc"}
    reports = result.get("node_reports", {})
    effects = {f"{node}: {k}": v for node, rep in reports.items() for k, v in rep.items()
               if k.startswith("fault-dropped") or k in (VALVE_SATURATED_TICKS, STROKE_EXCEEDED_TICKS, LATE_TICKS,
                                                          "ticks waiting for actuator forces")
               and str(v) not in ("0", "0.0")}
    rehearsal = {
        "faults": [f.describe() for f in plan.faults],
        "interlocks": events,
        "status_changes": statuses,
        "completed": final["status"] == "done" and result.get("status") == "completed",
        "steps_completed": final["step"],
        "steps": make_motion(cfg).npts - 1,  # (an aborted result does not say)
        "outcome": final["detail"] or final["status"],
        "fault_effects": effects,
        "bag": str(bag),
        "bag_status": custom_data(bag).get("pdtm.status"),
    }
    (out / "rehearsal.json").write_text(json.dumps(rehearsal, indent=2, default=str))
    (out / "rehearsal.md").write_text(_markdown(rehearsal))
    _plot(out / "rehearsal.png", bag, cfg, plan, events)
    return rehearsal


def _markdown(r: dict) -> str:
    lines = ["# Rehearsal", "", f"Test {'COMPLETED' if r['completed'] else 'DID NOT COMPLETE'}: "
             f"{r['steps_completed']} of {r['steps']} PsD steps; {r['outcome']}.", "", "## Faults injected", ""]
    lines += [f"- {f}" for f in r["faults"]] or ["- none"]
    lines += ["", "## Interlocks and errors", "", "| t (s) | node | cause |", "|---|---|---|"]
    lines += [f"| {e['t_s']:.3f} | {e['node']} | {e['cause']} |" for e in r["interlocks"]] or ["| – | – | none fired |"]
    if r["fault_effects"]:
        lines += ["", "## Effects counted by the nodes", ""] + [f"- {k}: {v}" for k, v in r["fault_effects"].items()]
    return "\n".join(lines) + "\n"


def _plot(path: Path, bag: Path, cfg: LabConfig, plan: FaultPlan, events: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pdtm_ros.records.history import history_from_bag

    from pdtm_ros.params.assembly import make_schedule

    n, rate = cfg.n_floors, cfg.shared["servo_rate_hz"]  # (from the config: an aborted result has no figures)
    hist = history_from_bag(bag, n, rate)
    step_lab_s = make_schedule(cfg).ticks / rate
    t_lab = np.arange(len(hist.d)) * step_lab_s
    fig, axes = plt.subplots(n, 1, figsize=(10, 2.6 * n), sharex=True, squeeze=False)
    for i, ax in enumerate(axes[:, 0]):
        ax.plot(t_lab, hist.d[:, i] * 1e3, label="PDTC displacement d")
        ax.plot(t_lab, hist.x_meas[:, i] * 1e3, "--", label="measured (end of hold)")
        for f in plan.faults:
            if f.kind in ("sensor", "actuator") and f.floor != i:
                continue  # a floor's own faults, and the signal-path faults on every floor
            ax.axvspan(f.start, min(f.end, t_lab[-1] if len(t_lab) else f.start),
                       color="orange" if f.kind in ("sensor", "actuator") else "grey", alpha=0.15)
        for e in events:
            ax.axvline(e["t_s"], color="red", lw=1)
        ax.set_ylabel(f"floor {i + 1} (mm)")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[0, 0].set_title("rehearsal: sensor/actuator faults orange, signal-path faults grey, interlocks / errors red")
    axes[-1, 0].set_xlabel("lab time (s)")
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def rehearse_command(cfg, opts, out: Path) -> int:
    """`pdtm rehearse` with its options ``opts``: the rig under the fault plan, then the report, told."""
    import sys

    from pdtm_ros.launch.rig import RigSpec, run_rig

    plan = load_plan(cfg, opts.faults, opts.clock, opts.ac)
    cfg = cfg.replace(fault_plan=str(Path(opts.faults).resolve()))
    code, result = run_rig(RigSpec(cfg, out, opts.ac, opts.clock, quiet=opts.quiet, timeout=opts.timeout,
                                   hold_timeout=opts.hold_timeout, servo=opts.servo))
    if not find_bag_in(out):
        print(f"pdtm rehearse: ABORTED before a bag was written: {result.get('reason')}", file=sys.stderr)
        return code or 1
    r = report(out, plan, result, cfg)
    print(f"pdtm rehearse: {len(plan.faults)} faults; test {'completed' if r['completed'] else 'DID NOT COMPLETE'} "
          f"({r['steps_completed']}/{r['steps']} steps: {r['outcome']})")
    for e in r["interlocks"]:
        print(f"  t = {e['t_s']:8.3f} s  {e['node']}: {e['cause']}")
    if not r["interlocks"]:
        print("  no interlock fired")
    print(f"pdtm rehearse: report in {out / 'rehearsal.md'} (+ .json, .png); bag in {out / 'bag'}")
    return 0 if r["completed"] else 1


def find_bag_in(out: Path) -> bool:
    from pdtm_ros.io.bag import find_bag

    bag = find_bag(out)
    return bag is not None and (bag / "metadata.yaml").is_file()
