"""A rig run's result: result.json from the bag (the fields of `pdtm simulate`), the nodes' figures
(read from their reports through the tables of :mod:`pdtm_ros.interfaces`), timing and where the CPU went."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from pdtm_ros.interfaces import (AC_FIGURES, BRIDGE_FIGURES, PLANT_FIGURES, SITE_CLIENT_END, SITE_CLIENT_MESSAGES,
                                 SITE_FIGURES, STROKE_EXCEEDED_TICKS, VALVE_SATURATED_TICKS, figures)
from pdtm_ros.launch.resume import LAUNCHER_FILE
from pdtm_ros.params.config import LabConfig


def finish(out: Path, result: dict) -> None:
    """result.json, then the launcher's pid file goes (pdtm rig --resume waits for that order)."""
    from pdtm_ros.records.results import write_outputs

    write_outputs(out, result)
    (out / LAUNCHER_FILE).unlink(missing_ok=True)


def run_result(run, spec, wall: float, test_wall: float, reports: dict, phase) -> tuple[int, dict]:
    """(exit code, result) of a rig run that has stopped (:class:`~.processes.RigRun` ``run`` of
    :class:`~.spec.RigSpec` ``spec``): the aborted one's reason, or the whole result; written to OUT."""
    placement = {ns: {"address": h.address, "nodes": h.nodes, "dds_profile": str(h.profile)}
                 for ns, h in run.hosts.items()}
    extra = {"hosts": placement} if placement else {}
    if run.lifecycle:  # the launcher's drive of the nodes' lifecycle (launch/bringup.py), in its order
        extra["lifecycle"] = run.lifecycle
    if run.shm_removed:  # (a killed node's, a PDTC that died and was resumed, or another rig's dead process)
        extra["dead_shm_removed"] = run.shm_removed
    if run.refused or run.failure or run.interrupted:
        result = {"status": "aborted", "reason": run.refused or run.failure or run.interrupted, "ac": spec.ac,
                  "clock": spec.clock, "bag": str(run.bag_path), "wall_time_s": wall, "node_reports": reports,
                  **extra}
        finish(spec.out, result)
        return (2 if run.refused else 1), result  # (a refusal: what the user gave was wrong, as a bad parameter)
    result = rig_result(run.cfg, run.bag_path, spec.ac, spec.clock, wall, reports, phase, site=spec.site is not None)
    result["compose"] = spec.compose
    result["processes"] = {name: list(p.nodes) for name, p in run.procs.items()}
    result["cpu_share"] = cpu_shares(run, reports, test_wall)
    result["test_phase_threads"] = run.threads.report(result.get("test_phase_ticks_per_s"))
    if run.pdtc_restarts:
        result["pdtc_restarts"] = run.pdtc_restarts
    result.update(extra)
    if result["status"] != "completed":
        result["reason"] = f"the bag says {result.get('bag_status')!r}: {custom_reason(run.bag_path)}"
    finish(spec.out, result)
    return (0 if result["status"] == "completed" else 1), result


def cpu_shares(run, reports: dict, test_wall: float) -> dict[str, float]:
    """CPU time of each node process over the rig's wall time (1.0: one core): read from /proc at the end,
    or, for a process that had exited by then (the PDTC, once its test is done), the later of its nodes'
    last report (PROCESS_CPU) and the launcher's last look at /proc (every 0.1 s, NodeProcess.sample_cpu:
    the report may not have reached the launcher).  A restarted PDTC's: its own, not its dead predecessor's."""
    from pdtm_ros.ros.lab_node import PROCESS_CPU

    shares = {}
    for name, p in run.procs.items():
        cpu = run.cpu.get(name)
        if cpu is None:
            reported = [float(reports[n][PROCESS_CPU]) for n in p.nodes if PROCESS_CPU in reports.get(n, {})]
            cpu = max(reported + ([p.cpu_seen] if p.cpu_seen else []), default=None)
        if cpu is not None:
            shares[name] = cpu / test_wall
    return shares


def custom_reason(bag: Path) -> str:
    from pdtm_ros.io.bag import custom_data

    return custom_data(bag).get("pdtm.reason", "no reason recorded")



def rig_result(cfg: LabConfig, bag: Path, ac: str, clock: str, wall: float, reports: dict,
               phase: tuple[float, int] | None = None, site: bool = False) -> dict:
    """result.json of a rig run: the fields of `pdtm simulate`, from the bag, plus timing figures.
    ``phase``: (wall s, first step) of the test phase as the launcher saw it, from the PDTC's first status
    after a completed step to its 'done' (start-up and shut-down apart).  ``site``: a pdtm site run (the
    client decided how many steps ran; ``site``: how the client ended, its messages)."""
    from pdtm_ros.params import assembly
    from pdtm_ros.io.bag import custom_data
    from pdtm_ros.records.history import history_from_bag
    from pdtm_ros.records.results import summarise

    test = assembly.make_test(cfg, ac)
    hist = history_from_bag(bag, cfg.n_floors, test.servo_rate_hz)
    if ac == "realistic":
        rep = reports.get("hydraulic_actuators") or reports.get("hardware_bridge", {})
        test.actuators.saturated_ticks = int(rep.get(VALVE_SATURATED_TICKS, 0))
        test.actuators.stroke_exceeded = int(rep.get(STROKE_EXCEEDED_TICKS, 0))
    result = summarise(test, hist, ac, wall, cfg)
    if site:
        _site_fields(result, test, len(hist.d) - 1, reports.get("pdtc", {}))
    meta = custom_data(bag)
    result.update({
        "clock": clock,
        "bag": str(bag),
        "bag_status": meta.get("pdtm.status"),
        "dropped_messages": meta.get("pdtm.dropped"),
        "node_reports": reports,
    })
    if ac == "realistic":
        ticks = result["steps"] * test.schedule.ticks
        result["ticks_per_s"] = ticks / wall if wall > 0 else None
        if phase is not None and phase[0] > 0:
            result["test_phase_s"] = phase[0]
            result["test_phase_ticks_per_s"] = (test.steps - phase[1]) * test.schedule.ticks / phase[0]
        result.update(figures(reports.get("building", {}), PLANT_FIGURES))
        result.update(figures(reports.get("actuator_controller", {}), AC_FIGURES))
        bridge = reports.get("hardware_bridge")
        if bridge is not None:
            result["bridge"] = {"link": bridge.get("link"), **figures(bridge, BRIDGE_FIGURES)}
    if result["status"] == "completed" and meta.get("pdtm.status") != "completed":
        result["status"] = "aborted"
    if np.isnan(result["peak_displacement"]).any():
        result["status"] = "aborted"
    return result


def _site_fields(result: dict, test, steps: int, report: dict) -> None:
    """A pdtm site run's result: the steps the client ran, how it ended, its messages by kind."""
    result["steps"] = steps
    result["integrator"] = "opensees_generic_client"
    if "servo_ticks" in result:
        ticks = steps * test.schedule.ticks
        result.update(servo_ticks=ticks, lab_time_s=ticks / test.servo_rate_hz)
    result["site"] = {"client_end": report.get(SITE_CLIENT_END, ""),
                      "messages": {k[len(SITE_CLIENT_MESSAGES):]: int(v) for k, v in report.items()
                                   if k.startswith(SITE_CLIENT_MESSAGES) and k != SITE_CLIENT_END},
                      **figures(report, SITE_FIGURES)}
