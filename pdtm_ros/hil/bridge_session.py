"""The ``hardware_bridge`` node's end of a session with a lab device: the link's side that needs no ROS.

ROS-free, as the device (:mod:`pdtm_ros.hil.device`) is: connecting and the HELLO / WELCOME handshake
(the device's servo rate and clock must be the rig's), a frame sent and its answer awaited (resent over
UDP every ``resend_every`` s; the tick is the sequence number and the device answers a resend from its
cache), the sim clock's exchange of a CURRENT for the DAQ sample that answers it, the real clock's reader
thread of the device's samples with the round trip of each current applied, and the STOP / REPORT at the
end.  It counts what the node reports (resends, duplicates, frames rejected, round trips); the node
(:mod:`pdtm_ros.nodes.hardware_bridge`) turns frames into ROS messages and back.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from typing import Callable

from pdtm_ros.hil.link import (CLOCKS, REPORT_FIELDS, Frame, FrameError, LinkError, MsgType, connect, encode,
                               expect_values)
from pdtm_ros.params.config import ConfigError

STAMPS_KEPT = 4096  # real clock: DAQ stamps remembered to map a current's stamp back to the device's tick


class BridgeSession:
    """One session with the device at ``kind://host:port``; ``log`` takes a warning line."""

    def __init__(self, kind: str, host: str, port: int, log: Callable[[str], None]):
        self.kind, self.host, self.port, self.log = kind, host, port, log
        self.udp = kind == "udp"
        self.where = f"{kind}://{host}:{port}"
        self.link = None
        self.resends = self.duplicates = self.rejected = 0
        self.rtt: list[float] = []  # s, per tick
        self.next_current = -1  # sim: the tick of the next current due from the AC
        self.report: dict[str, float] = {}  # the device's final figures (REPORT_FIELDS)
        # real clock: DAQ stamp (ns) -> tick, (tick, time sent) of the currents not yet seen applied, the reader
        self.stamp_tick: dict[int, int] = {}
        self._stamps: deque = deque()
        self.sent_at: deque = deque()
        self.reader: threading.Thread | None = None
        self.reader_error: str | None = None
        self._closing = False
        self._report_in = threading.Event()

    # -- start-up ------------------------------------------------------------------------------------
    def open(self, rate: float, clock: str, floors: int, timeout: float, drop_every: int,
             interrupt: Callable[[], None]) -> tuple[int, bool]:
        """Connect and exchange HELLO / WELCOME; (floors, whether the DAQ carries the true state).  LinkError,
        FrameError or OSError if the link fails; ConfigError if the device runs another rate or clock, or
        (``floors`` not 0) another floor count."""
        self.link = connect(self.kind, self.host, self.port, timeout, drop_every)
        hello = encode(MsgType.HELLO, values=(rate, CLOCKS.index(clock), floors))
        welcome = self.request(hello, lambda f: f.type == MsgType.WELCOME, timeout, "WELCOME", 0.5, interrupt)
        d_rate, d_clock, d_floors, truth = expect_values(welcome, 4, "servo_rate_hz, clock, floors, truth")
        where = f"the device at {self.where}"
        if d_rate != rate or CLOCKS[int(d_clock)] != clock:
            raise ConfigError(f"hardware_bridge: {where} runs {d_rate:g} Hz, {CLOCKS[int(d_clock)]} clock; this rig "
                              f"runs {rate:g} Hz, {clock} clock: give both the same servo_rate_hz and clock_mode")
        if floors and d_floors != floors:
            raise ConfigError(f"hardware_bridge.floors: {floors}, but {where} has {d_floors:g} floors")
        return int(d_floors), bool(truth)

    def request(self, data: bytes, done, timeout: float, what: str, resend_every: float,
                interrupt: Callable[[], None] | None = None) -> Frame:
        """Send ``data`` and wait for the first frame that satisfies ``done`` (frames before it are
        skipped); over UDP resend every ``resend_every`` s.  LinkError after ``timeout`` s; ``interrupt()``
        is called while it waits (it raises to give up: the node told to stop)."""
        self.link.send_bytes(data)
        deadline = time.monotonic() + timeout
        wait = resend_every if self.udp else 0.1
        while True:
            try:
                frame = self.link.recv(wait)
            except FrameError as exc:
                if not self.udp:
                    raise
                self.rejected += 1
                self.log(f"rejected a datagram from the device: {exc}")
                continue
            if frame is not None and done(frame):
                return frame
            if frame is not None:
                self.duplicates += 1
                continue
            if interrupt is not None:
                interrupt()
            if time.monotonic() > deadline:
                raise LinkError(f"no {what} from the device within {timeout:g} s")
            if self.udp:
                self.link.send_bytes(data)
                self.resends += 1

    # -- sim clock: lockstep -------------------------------------------------------------------------
    def exchange(self, data: bytes, tick: int, timeout: float, resend_every: float, interrupt) -> Frame:
        """Sim: send a frame, return the DAQ sample ``tick`` that answers it."""
        try:
            frame = self.request(data, lambda f: f.type == MsgType.DAQ and f.tick >= tick, timeout,
                                 f"DAQ sample {tick}", resend_every, interrupt)
        except (LinkError, FrameError, OSError) as exc:
            raise LinkError(f"link to the device at {self.where} at tick {tick}: {exc}") from None
        if frame.tick != tick:
            raise LinkError(f"the device sent DAQ sample {frame.tick} while {tick} was due")
        return frame

    def forward(self, k: int, u, timeout: float, resend_every: float, interrupt, on_answer) -> None:
        """Sim: the current of sample k to the device, then its answer, sample k+2, to ``on_answer(frame)``
        (within the round trip counted)."""
        t0 = time.perf_counter()
        on_answer(self.exchange(encode(MsgType.CURRENT, k, -1, u), k + 2, timeout, resend_every, interrupt))
        self.rtt.append(time.perf_counter() - t0)
        self.next_current = k + 1

    # -- real clock: the device's samples as they come -------------------------------------------------
    def start_reader(self, on_sample: Callable[[int, Frame], None], now_ns: Callable[[], int],
                     link_timeout: float) -> None:
        """START the device's loop; a reader thread hands every DAQ sample to ``on_sample(stamp_ns, frame)``,
        stamped ``now_ns()`` on arrival; a link failure is kept in ``reader_error``."""
        self.reader = threading.Thread(target=self._read_samples, args=(on_sample, now_ns, link_timeout),
                                       name="hardware_bridge-reader", daemon=True)
        self.reader.start()
        self.link.send_bytes(encode(MsgType.START))

    def send_current(self, stamp_ns: int, u) -> None:
        """Real: the AC's current for the sample stamped ``stamp_ns`` (one older than the map keeps: dropped)."""
        k = self.stamp_tick.get(stamp_ns)
        if k is None:
            return
        self.sent_at.append((k, time.perf_counter()))
        self.link.send(MsgType.CURRENT, k, -1, u)

    def _read_samples(self, on_sample, now_ns, link_timeout: float) -> None:
        last = time.monotonic()
        try:
            while not self._closing:
                try:
                    frame = self.link.recv(0.1)
                except FrameError:
                    if not self.udp:
                        raise
                    self.rejected += 1
                    continue
                now = time.monotonic()
                if frame is None:
                    if now - last > link_timeout:
                        raise LinkError(f"no DAQ sample from the device for {link_timeout:g} s")
                    continue
                last = now
                if frame.type == MsgType.REPORT:
                    self.take_report(frame)
                    return
                if frame.type != MsgType.DAQ:
                    continue
                while self.sent_at and self.sent_at[0][0] <= frame.ack:
                    k, sent = self.sent_at.popleft()
                    if k == frame.ack:  # the current the device applied (older ones it never took)
                        self.rtt.append(time.perf_counter() - sent)
                ns = now_ns()
                self.stamp_tick[ns] = frame.tick
                self._stamps.append(ns)
                if len(self._stamps) > STAMPS_KEPT:
                    self.stamp_tick.pop(self._stamps.popleft(), None)
                on_sample(ns, frame)
        except (LinkError, FrameError, OSError) as exc:
            if not self._closing:
                self.reader_error = f"link to the device at {self.where}: {exc}"

    # -- shut-down -------------------------------------------------------------------------------------
    def take_report(self, frame: Frame) -> None:
        self.report = dict(zip(REPORT_FIELDS, (float(v) for v in frame.values)))
        self._report_in.set()

    def close(self) -> None:
        """STOP to the device and its REPORT in (``report``), then the link closed; what went wrong logged."""
        if self.link is None:
            return
        try:
            stop = encode(MsgType.STOP)
            if self.reader is not None and self.reader.is_alive():
                self.link.send_bytes(stop)
                if self.link.stream:
                    self._report_in.wait(2.0)
                else:  # a UDP STOP or REPORT may be lost: STOP again every 0.2 s until the REPORT is in
                    deadline = time.monotonic() + 2.0
                    while not self._report_in.wait(0.2) and time.monotonic() < deadline:
                        self.link.send_bytes(stop)
                if not self._report_in.is_set():
                    self.log("no final report from the device within 2 s")
            else:
                self.take_report(self.request(stop, lambda f: f.type == MsgType.REPORT, 2.0, "REPORT", 0.2))
        except (LinkError, FrameError, OSError) as exc:
            self.log(f"no final report from the device: {exc}")
        self._closing = True
        if self.reader is not None:
            self.reader.join(1.0)
        self.link.close()
