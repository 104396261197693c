"""Emulated lab device: the plant behind the hardware link, as a real servo controller would be reached.

A plain Python process, no ROS: the hydraulic actuators, the specimen and its
instruments (:mod:`pdtm_ros.core`, the same calls as the reference run's
servo tick, steps 1, 3, 4, 5) behind a socket that speaks :mod:`pdtm_ros.hil.link`
to the ``hardware_bridge`` node::

    python -m pdtm_ros.hil.device --params-file FILE [--link tcp|udp] [--port P]

(``pdtm rig --plant bridge`` starts it on a socket it binds itself.)  It
serves one bridge session and exits: 0 after the bridge's STOP (or SIGINT /
SIGTERM), 1 if the link fails, 2 for bad parameters.

Sim clock (lockstep): START is answered by DAQ sample 0; CURRENT k (the AC's
answer to sample k, or k = -1 with zero currents before its first one) drives
the plant from tick k+1 to k+2 and is answered by DAQ sample k+2.  A CURRENT
that comes again (a UDP resend) is answered again from a cache, never applied
twice.  Real clock: after START the device samples and steps on its own
servo-rate deadlines (the servo driver's deadline loop, :class:`pdtm_ros.core.servo_driver.DeadlineLoop`:
never skipping, never re-basing, late ticks counted), holding the newest
current it has (zero-order hold), and sends every DAQ sample unasked; it waits
(counted) rather than run more than ``hardware_bridge.current_lag_max`` (s, at the
servo rate a number of ticks) ahead of the newest current, so it never runs open-loop through a stall of the controllers.
"""
from __future__ import annotations

import argparse
import signal
import socket
import sys
import time

import numpy as np

from pdtm_ros.core.servo_driver import DeadlineLoop
from pdtm_ros.params import assembly
from pdtm_ros.params.config import ConfigError, LabConfig, load_config
from pdtm_ros.hil.link import (CLOCKS, REPORT_FIELDS, FrameError, Link, LinkError, MsgType, accept, expect_values,
                   listener)

STOP_LINGER = 0.5  # s of quiet from the bridge after which a UDP device that has sent its REPORT exits


class DevicePlant:
    """The lab's emulated plant (:class:`pdtm_ros.core.plant.EmulatedPlant`: actuators + specimen +
    instruments, SI units) with the fault plan's sensor and actuator faults (``/**.fault_plan``) applied as
    the emulated plant's nodes do, and the DAQ payload the link carries."""

    def __init__(self, cfg: LabConfig):
        from pdtm_ros.core.building import SpecimenDynamics
        from pdtm_ros.core.plant import EmulatedPlant

        self.h = h = 1.0 / cfg.shared["servo_rate_hz"]
        self.n = cfg.n_floors
        plan = assembly.make_fault_plan(cfg, self.n)
        self.plant = EmulatedPlant.build(SpecimenDynamics(assembly.make_building(cfg), h),
                                         assembly.make_actuators(cfg), assembly.make_instruments(cfg), plan)
        self.actuators = self.plant.actuators.model
        self.payload = np.empty(5 * self.n)

    @property
    def ticks(self) -> int:
        return self.plant.ticks

    def warm_up(self) -> None:
        """Run the compiled kernels once on throw-away copies, so tick 0 does not pay for loading them."""
        from pdtm_ros.core.warm_up import warm_up

        sp = self.plant.specimen
        warm_up(self.n, self.h, sp.dynamics, self.actuators, sp.instruments)

    def sample(self) -> np.ndarray:
        """Step 1 of the tick: the DAQ sample (x_meas m, f_meas N) and the true state (x m, v m/s, F(x) N),
        as one DAQ payload (reused: send it before the next call)."""
        n, sp = self.n, self.plant.specimen.dynamics
        x_m, f_m = self.plant.sample()
        out = self.payload
        out[:n], out[n:2 * n] = x_m, f_m
        out[2 * n:3 * n], out[3 * n:4 * n], out[4 * n:] = sp.x, sp.v, sp.restoring
        return out

    def step(self, u: np.ndarray) -> None:
        """Steps 3-5: one servo tick with the valve currents u (A) held."""
        self.plant.step(u)


class Device:
    """One bridge session over ``link``: handshake, then the sim lockstep or the real-time loop."""

    def __init__(self, cfg: LabConfig, link: Link, plant: DevicePlant, log=print):
        self.cfg, self.link, self.plant, self.log = cfg, link, plant, log
        self.rate = cfg.shared["servo_rate_hz"]
        self.clock = cfg.shared["clock_mode"]
        self.link_timeout = cfg.sections["hardware_bridge"]["link_timeout"]
        self.n = self.plant.n
        self.rejected = 0
        self.resent = 0
        self.hold = assembly.valve_hold(cfg, "hardware_bridge")  # real clock
        # real clock: every tick caught up, none skipped, the grid never moved (the hold waits instead of an open
        # loop); in sim it never starts (no late ticks)
        self.loop = DeadlineLoop(1.0 / self.rate, self.tick, rebase_after=None, stopped=lambda: self.stopping)
        self.stopping = False  # set by SIGINT / SIGTERM

    def report(self) -> list[float]:
        acts = self.plant.actuators
        return [self.plant.ticks, acts.saturated_ticks, acts.stroke_exceeded, self.loop.late, self.hold.waits,
                self.rejected, self.resent, self.link.dropped]

    def next_frame(self, timeout: float | None):
        """The next well-formed frame (None on timeout). Over UDP a malformed datagram is logged,
        counted and dropped; over TCP it ends the session (FrameError)."""
        while True:
            try:
                return self.link.recv(timeout)
            except FrameError as exc:
                self.rejected += 1
                if self.link.stream:
                    raise
                self.log(f"lab_device: rejected a datagram: {exc}")

    def run(self) -> int:
        frame = None
        while frame is None or frame.type != MsgType.HELLO:
            if self.stopping:
                return 0
            frame = self.next_frame(0.2)
        self.welcome(frame)
        while True:
            frame = self.next_frame(0.2)
            if self.stopping:
                return 0
            if frame is None:
                continue
            if frame.type == MsgType.HELLO:  # a UDP resend: our WELCOME was lost
                self.welcome(frame)
            elif frame.type == MsgType.START:
                break
            elif frame.type == MsgType.STOP:
                return self.stop()
            else:
                raise LinkError(f"{frame.type.name} frame before START")
        self.log(f"lab_device: START ({self.clock} clock, {self.n} floors, {self.rate:g} Hz)")
        return self.lockstep() if self.clock == "sim" else self.realtime()

    def welcome(self, hello) -> None:
        rate, clock, floors = expect_values(hello, 3, "servo_rate_hz, clock, floors")
        self.link.send(MsgType.WELCOME, values=(self.rate, CLOCKS.index(self.clock), self.n, 1.0))
        if rate != self.rate or CLOCKS[int(clock)] != self.clock or floors not in (0, self.n):
            self.log(f"lab_device: the bridge wants {rate:g} Hz, {CLOCKS[int(clock)]} clock, {floors:g} floors; "
                     f"this device runs {self.rate:g} Hz, {self.clock} clock, {self.n} floors")

    def stop(self) -> int:
        """STOP: send the REPORT.  Over UDP it may be lost (or dropped on purpose, ``drop_every``): the
        bridge sends STOP again until it has the REPORT, so the device answers each further STOP with it
        and leaves once the bridge has been quiet for ``STOP_LINGER`` s."""
        values = self.report()
        self.link.send(MsgType.REPORT, values=values)
        report = self.link.last_sent
        self.log("lab_device: STOP: " + ", ".join(f"{k} {v:g}" for k, v in zip(REPORT_FIELDS, values)))
        while not self.link.stream and not self.stopping:
            frame = self.next_frame(STOP_LINGER)
            if frame is None:
                break
            if frame.type == MsgType.STOP:
                self.link.send_bytes(report)
        return 0

    # -- sim clock: one DAQ sample per CURRENT ---------------------------------------------------
    def lockstep(self) -> int:
        plant, link = self.plant, self.link
        link.send(MsgType.DAQ, 0, -1, plant.sample())
        replies = {-2: link.last_sent}  # answer of each CURRENT tick (START = -2), for resends
        expected = -1  # the next CURRENT to apply
        last = time.monotonic()
        while True:
            frame = self.next_frame(0.2)
            if self.stopping:
                return 0
            if frame is None:
                if time.monotonic() - last > self.link_timeout:
                    raise LinkError(f"no frame from the bridge for {self.link_timeout:g} s (CURRENT {expected} due)")
                continue
            last = time.monotonic()
            kind = frame.type
            if kind == MsgType.CURRENT and frame.tick == expected:
                u = expect_values(frame, self.n, "one valve current per floor, A")
                plant.step(u)
                link.send(MsgType.DAQ, expected + 2, expected, plant.sample())
                replies[expected] = link.last_sent
                replies.pop(expected - 8, None)
                expected += 1
            elif kind in (MsgType.CURRENT, MsgType.START) and not link.stream:
                key = frame.tick if kind == MsgType.CURRENT else -2
                if key not in replies:
                    raise LinkError(f"CURRENT {frame.tick} while {expected} was due")
                link.send_bytes(replies[key])  # a resend: its answer was lost
                self.resent += 1
            elif kind == MsgType.STOP:
                return self.stop()
            else:
                raise LinkError(f"{kind.name} frame (tick {frame.tick}) while CURRENT {expected} was due")

    # -- real clock: the device's own servo-rate deadlines ---------------------------------------
    def realtime(self) -> int:
        """Tick k at ``t0 + k h`` (:meth:`tick`, run by the deadline loop), the bridge's frames read while
        no tick is due."""
        loop, last = self.loop, time.monotonic()
        loop.start()
        while not self.stopping:
            loop.poll()
            held = self.hold.deadline()  # (a tick waiting for a fresher current: until it gives up)
            wait = loop.time_to_next() if held is None else held - time.monotonic()
            frame = self.next_frame(max(wait, 0.0))
            if frame is None:
                if time.monotonic() - last > self.link_timeout:
                    raise LinkError(f"no frame from the bridge for {self.link_timeout:g} s (tick {loop.k})")
                continue
            last = time.monotonic()
            if self.take_realtime(frame, loop.k):
                return self.stop()
        return 0

    def tick(self, k: int) -> bool:
        """Real clock, tick k: advance with the newest current held, sample, send DAQ k.  The emulated
        plant never runs open-loop through a stall of the controllers: a tick whose newest current answers
        a sample more than ``current_lag_max`` (in ticks) older than the last one sent waits for a fresher
        current (False: counted, :class:`pdtm_ros.core.plant.ValveHold`), so the lab time then runs slower
        than the wall clock."""
        hold = self.hold
        if k > 0:  # (tick k ends the interval k-1)
            if not hold.ready(k - 1, self.loop.now):
                return False
            self.plant.step(hold.u)
        self.link.send(MsgType.DAQ, k, hold.answered, self.plant.sample())
        return True

    def take_realtime(self, frame, k: int) -> bool:
        """Real clock: a frame from the bridge; True if it is STOP."""
        if frame.type == MsgType.CURRENT:
            self.hold.take(frame.tick, expect_values(frame, self.n, "one valve current per floor, A"))
        elif frame.type == MsgType.STOP:
            return True
        elif frame.type not in (MsgType.START, MsgType.HELLO):
            raise LinkError(f"{frame.type.name} frame at tick {k}")
        return False


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="lab_device", description=__doc__.splitlines()[0])
    ap.add_argument("--params-file", required=True, help="the test's params file (building, hydraulic_actuators, "
                    "hardware_bridge sections and the shared keys)")
    ap.add_argument("--link", choices=("tcp", "udp"), help="default: hardware_bridge.link of the params file")
    ap.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    ap.add_argument("--port", type=int, help="port to listen on (default: hardware_bridge.port)")
    ap.add_argument("--listen-fd", type=int, help="an already bound socket to serve on (what pdtm rig passes)")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.params_file)
        if cfg.shared["clock_mode"] == "real":
            assembly.check_valve_hold(cfg, "hardware_bridge")
        hb = cfg.sections["hardware_bridge"]
        kind = args.link or hb["link"]
        if args.listen_fd is not None:
            sock = socket.socket(fileno=args.listen_fd)
            want = socket.SOCK_STREAM if kind == "tcp" else socket.SOCK_DGRAM
            if sock.type != want:
                raise ConfigError(f"--listen-fd {args.listen_fd}: not a {kind} socket")
        else:
            port = hb["port"] if args.port is None else args.port
            if not port:
                raise ConfigError(f"{args.params_file}: hardware_bridge.port: 0; give the port to listen on "
                                  "(--port P or hardware_bridge.port)")
            sock = listener(kind, args.host, port)
        plant = DevicePlant(cfg)
        plant.warm_up()
    except (ConfigError, OSError) as exc:
        print(f"lab_device: error: {exc}", file=sys.stderr)
        return 2
    log = lambda msg: print(msg, flush=True)  # noqa: E731
    host, port = sock.getsockname()[:2]
    log(f"lab_device: {kind}://{host}:{port}, {cfg.shared['clock_mode']} clock, waiting for the bridge")
    stopping = []

    def on_signal(signum, _frame):
        stopping.append(signal.Signals(signum).name)
        if device is not None:
            device.stopping = True

    device = None
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    link = None
    try:
        while link is None and not stopping:
            link = accept(sock, kind, 0.2, drop_every=hb["drop_every"])
        if link is None:
            return 0
        device = Device(cfg, link, plant, log)
        device.stopping = bool(stopping)
        code = device.run()
        if stopping:
            log(f"lab_device: stopped by {stopping[0]}")
        return code
    except FrameError as exc:
        print(f"lab_device: error: frame from the bridge rejected: {exc}", file=sys.stderr)
        return 1
    except (LinkError, OSError) as exc:
        print(f"lab_device: error: link to the bridge failed: {exc}", file=sys.stderr)
        return 1
    finally:
        if link is not None:
            link.close()
        sock.close()


if __name__ == "__main__":
    raise SystemExit(main())
