"""What the safety layer costs per servo tick: prints figures (not a test).

    .venv/bin/python bench/bench_safety.py [--n N] [--json FILE]

1. boundary validation of one JointState (names, lengths, finiteness, stamp, arrays out), against the
   bare array conversion the nodes did before; one JointTrajectory (per PsD step);
2. the AC's law per tick: ServoGuard.current (eq. 1 + the four limits in one compiled call) against
   the bare ActuatorController.current; the end-of-step verdict message (per step);
3. the reference run with and without the guard (servo ticks/s, interleaved, best of 5).
Best of 5 repeats of N calls each (the machine is shared: the minimum is the cost, the rest is noise).
"""
from __future__ import annotations

import argparse
import timeit
from pathlib import Path

import numpy as np
from benchjson import Figures, add_json_argument

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "two_story_qhyst.yaml"


def per_call_us(fn, n: int) -> float:
    return min(timeit.repeat(fn, number=n, repeat=5)) / n * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=50_000, help="calls per repeat")
    add_json_argument(ap)
    args = ap.parse_args()
    figs = Figures("bench_safety", args)
    n = args.n

    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    from pdtm_ros.params import assembly
    from pdtm_ros.params.config import load_config
    from pdtm_ros.core.psd_test import run_realistic
    from pdtm_ros.ros.message_checks import JointStateGate, Rejects, TrajectoryGate
    from pdtm_ros.ros.servo_time import TickClock
    from pdtm_ros.core.step_protocol import Interlock
    from pdtm_ros.ros.codecs import JointStateWire, encode_interlock

    names = ["floor_1", "floor_2"]
    clock = TickClock(1024.0)
    wire = JointStateWire(names, ("position", "effort"))
    raw = [wire.encode(clock.stamp_ns(k), position=[0.01, 0.02], effort=[1e5, 2e5]) for k in range(6 * n)]
    gate = JointStateGate("/daq/measurement", names, Rejects())
    it = iter(raw)
    accept = per_call_us(lambda: gate.accept(wire.decode(next(it))), n)
    it = iter(raw)
    bare = per_call_us(lambda: wire.decode(next(it)), n)
    print(f"JointState at the boundary (CDR bytes decoded, then checked): {accept:.2f} us per message (decoding "
          f"alone: {bare:.2f} us; validation adds {accept - bare:.2f} us)")
    figs.add("JointState at the boundary, decoded and checked", accept, "us/message", ("decoding alone", bare))

    trajs = []
    for k in range(6 * n):
        t = JointTrajectory(joint_names=names)
        t.header.stamp = clock.stamp(160 * k)
        t.points = [JointTrajectoryPoint(positions=[0.0, 0.0]), JointTrajectoryPoint(positions=[0.001, 0.002]),
                    JointTrajectoryPoint(positions=[0.001, 0.002])]
        trajs.append(t)
    tgate = TrajectoryGate("/pdtc/command", names, Rejects())
    it = iter(trajs)
    traj_us = per_call_us(lambda: tgate.accept(next(it)), n)
    print(f"JointTrajectory at the boundary: {traj_us:.2f} us per command (one per PsD step)")
    figs.add("JointTrajectory at the boundary", traj_us, "us/command")

    cfg = load_config(CONFIG)
    guard = assembly.make_guard(cfg)
    ctrl = assembly.make_controller(cfg)
    x, f, d = np.array([0.01, 0.02]), np.array([1e5, 2e5]), np.array([0.0101, 0.0202])
    guard.current(x, f, d)
    ctrl.current(x, f, d)
    g_us = per_call_us(lambda: guard.current(x, f, d, 7), n)
    c_us = per_call_us(lambda: ctrl.current(x, f, d), n)
    print(f"AC law per tick: ServoGuard.current {g_us:.2f} us, bare eq. (1) {c_us:.2f} us "
          f"(the interlock check adds {g_us - c_us:.2f} us)")
    figs.add("AC law per tick, ServoGuard.current", g_us, "us/tick", ("bare eq. (1)", c_us))
    lock = Interlock(checked_ns=123, checked_trips=0)
    stamp = clock.stamp(5)
    verdict_us = per_call_us(lambda: encode_interlock(lock, stamp), n // 10)
    print(f"end-of-step verdict message: {verdict_us:.1f} us per step (÷ 160 ticks)")
    figs.add("end-of-step verdict message", verdict_us, "us/step")

    cfg = cfg.replace(pdtc={"motion.duration": 5.0})
    walls = {"bare": np.inf, "guarded": np.inf}
    for _ in range(5):  # interleaved, best of 5 each
        for label in walls:
            test = assembly.make_test(cfg, "realistic")
            guard = assembly.make_guard(cfg, test.controller) if label == "guarded" else None
            t0 = timeit.default_timer()
            run_realistic(test, keep_servo=False, guard=guard)
            walls[label] = min(walls[label], timeit.default_timer() - t0)
    ticks = test.steps * test.schedule.ticks
    print(f"reference run, 5 s of El Centro ({ticks} ticks): bare {ticks / walls['bare']:,.0f} ticks/s, "
          f"guarded {ticks / walls['guarded']:,.0f} ticks/s "
          f"({(walls['guarded'] - walls['bare']) / ticks * 1e6:.2f} us per tick)")
    figs.add("reference run, 5 s of El Centro, guarded", ticks / walls["guarded"], "ticks/s",
             ("unguarded", ticks / walls["bare"]))
    figs.write(args.json)


if __name__ == "__main__":
    main()
