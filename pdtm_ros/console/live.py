"""The console's ROS node: what a running rig shows, sampled for a browser.

It is off the servo loop: it reads the DAQ and valve-current streams from the recorder's decimated copies
(``/pdtm/live/...``, every :attr:`LiveRig.decimate`-th tick: :mod:`.feed`), so it adds no reader to any
servo topic; only in a rig without a recorder does it read the servo topics themselves, and then says so
(its log, the page) and what it costs.  Its readers are best effort (a slow console never holds a sim-clock
lockstep back nor the recorder: it loses samples instead, and counts them) and are not woken per message —
it takes their batches :data:`FRAME_RATE` times a second while a browser watches (:data:`IDLE_FRAME_RATE`
without one: the frames then only keep the backlog a joining browser gets and the HTTP state), as the recorder does
(:class:`~pdtm_ros.ros.publishing.PolledReader`), decodes every :attr:`LiveRig.decimate`-th servo tick only,
and hands one frame per batch to the web server.  It publishes nothing, beats no heartbeat (no controller
watches it) and takes no part in the ready handshake.  The command of each tick is rebuilt from
``/pdtc/command`` with the core's StepSchedule, as ``pdtm analyze`` does (exact with the sim clock; with the
real clock the AC starts a command at the first sample after it arrives, so the shown ramp may lead by a
few ticks).
"""
from __future__ import annotations

import math
import os
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

FRAME_RATE = 30.0  # frames/s to the browser
IDLE_FRAME_RATE = 2.0  # frames/s made with no browser connected (the backlog, /api/state)


def console_config(run: Path):
    """The test's parameters of the rig writing to ``run`` (its params.yaml)."""
    from pdtm_ros.params.config import ConfigError, parse_params

    path = Path(run) / "params.yaml"
    if not path.is_file():
        raise ConfigError(f"{run}: no params.yaml there; give the output directory of a `pdtm rig`")
    return parse_params(path.read_text(), str(path))


class LiveRig:
    """The console node of the rig in ``run`` and its frames (``on_frame(dict)`` called in its thread;
    ``watched()``: whether a browser is connected, which sets the frame rate)."""

    def __init__(self, run: Path, domain: str, on_frame, watched=lambda: True):
        from pdtm_ros.interfaces import live_decimation
        from pdtm_ros.ros.servo_time import TickClock
        from pdtm_ros.params.assembly import make_schedule

        self.run, self.domain, self.on_frame, self.watched = Path(run), domain, on_frame, watched
        self.cfg = console_config(run)
        self.n = self.cfg.n_floors
        self.ticks = TickClock(float(self.cfg.shared["servo_rate_hz"]))
        self.rate = self.ticks.rate
        self.sim = self.cfg.shared["clock_mode"] == "sim"
        self.realistic = self.cfg.shared["ac_mode"] == "realistic"
        self.sched = make_schedule(self.cfg)
        self.decimate = live_decimation(self.rate)  # the charts show every decimate-th tick
        self.feed_note = ""  # where the servo samples come from and what that costs (feed.ServoFeed.note)
        self.stop_event = threading.Event()
        self.thread: threading.Thread | None = None
        self.ready = threading.Event()
        self.error: str | None = None
        # state (the ROS thread writes, a frame copies)
        self.starts: list = []  # (start tick, d_n, d_{n+1}) of every command, sorted
        self.x: dict[int, tuple] = {}  # tick -> (x, f) of DAQ samples kept, waiting for the current
        self.u: dict[int, np.ndarray] = {}
        self.newest_tick = -1
        self.first_tick: int | None = None
        self.status = {"status": "starting", "step": 0, "steps": 0, "detail": ""}
        self.progress: deque = deque(maxlen=200)  # (monotonic s, step)
        self.interlock: dict = {}
        self.heartbeats: dict[str, float] = {}
        self.reports: dict[str, dict] = {}
        self.skipped = 0  # shown samples the best-effort readers lost (gaps in the shown ticks)
        self._last_tick: dict[str, int] = {}
        self.frames = 0

    # -- the thread ---------------------------------------------------------------------------------
    def start(self) -> None:
        self.thread = threading.Thread(target=self._run, name="console-ros", daemon=True)
        self.thread.start()
        if not self.ready.wait(30.0) or self.error:
            raise RuntimeError(self.error or "the console's ROS node did not start within 30 s")

    def stop(self) -> None:
        self.stop_event.set()
        if self.thread is not None:
            self.thread.join(10.0)

    def _run(self) -> None:
        try:
            self._setup()
        except Exception as exc:  # reported by start()
            self.error = f"the console's ROS node failed to start: {exc}"
            self.ready.set()
            return
        self.ready.set()
        last = time.monotonic()  # the grid time of the last frame
        try:
            while not self.stop_event.is_set():
                period = 1.0 / (FRAME_RATE if self.watched() else IDLE_FRAME_RATE)
                due = last + period
                # (woken at least FRAME_RATE times a second, so a browser that joins gets frames at once)
                self.executor.spin_once(timeout_sec=max(0.0, min(due - time.monotonic(), 1.0 / FRAME_RATE)))
                now = time.monotonic()
                if now >= due:
                    last = due if now - due < period else now
                    self.take_batch()
                    self.on_frame(self.frame())
        finally:
            self.feed.destroy()
            self.node.destroy_node()
            self.rclpy.shutdown()

    def _setup(self) -> None:
        from pdtm_ros.platform.dds import keep_dds_local

        os.environ["ROS_DOMAIN_ID"] = self.domain
        keep_dds_local()
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.experimental import EventsExecutor
        from sensor_msgs.msg import JointState
        from std_msgs.msg import String
        from trajectory_msgs.msg import JointTrajectory

        from pdtm_ros.interfaces import (T_COMMAND, T_CURRENT, T_DAQ, T_DIAGNOSTICS, T_HEARTBEAT, T_INTERLOCK, T_STATUS, floor_names)

        from pdtm_ros.console.feed import ServoFeed
        from pdtm_ros.ros.qos import LATCHED_QOS, STEP_QOS
        from pdtm_ros.ros.codecs import JointStateWire

        self.rclpy = rclpy
        rclpy.init(args=[], signal_handler_options=rclpy.SignalHandlerOptions.NO)
        self.node = rclpy.create_node("console", start_parameter_services=False)
        names = floor_names(self.n)
        self.daq_wire = JointStateWire(names, ("position", "effort"))
        self.cur_wire = JointStateWire(names, ("effort",))
        self.feed = ServoFeed(self.node, self.cfg, {T_DAQ: JointState, **({T_CURRENT: JointState} if self.realistic else {})})
        self.feed_note = self.feed.note()
        self.feed.announce("pdtm console")
        n = self.node
        n.create_subscription(JointTrajectory, T_COMMAND, self._on_command, LATCHED_QOS)
        n.create_subscription(DiagnosticArray, T_STATUS, self._on_status, LATCHED_QOS)
        n.create_subscription(DiagnosticArray, T_INTERLOCK, self._on_interlock, LATCHED_QOS)
        n.create_subscription(DiagnosticArray, T_DIAGNOSTICS, self._on_diag, STEP_QOS)
        n.create_subscription(String, T_HEARTBEAT, self._on_beat, STEP_QOS)
        self.executor = EventsExecutor()
        self.executor.add_node(n)

    # -- callbacks -------------------------------------------------------------------------------
    def _on_command(self, msg) -> None:
        from pdtm_ros.analysis.analyze import command_start

        start = command_start(msg, self.ticks.tick_of)
        if not any(s[0] == start[0] for s in self.starts):  # (a restarted PDTC re-sends its last command)
            self.starts.append(start)
            self.starts.sort(key=lambda s: s[0])

    def _on_status(self, msg) -> None:
        from pdtm_ros.ros.codecs import decode_test_status

        st = decode_test_status(msg)
        self.status = {"status": st.status, "step": st.step, "steps": st.steps, "detail": st.detail}
        self.progress.append((time.monotonic(), st.step))

    def _on_interlock(self, msg) -> None:
        from pdtm_ros.ros.codecs import decode_interlock

        lock = decode_interlock(msg)
        if lock is not None:
            self.interlock = {"state": "armed" if lock.armed else "tripped", "trips": lock.trips,
                              "detail": lock.detail, "trip": lock.trip}

    def _on_diag(self, msg) -> None:
        for st in msg.status:
            vals = {kv.key: kv.value for kv in st.values}
            self.reports[st.name] = {"level": st.level[0] if isinstance(st.level, bytes) else int(st.level),
                                     "message": st.message, "values": vals, "at": time.monotonic()}

    def _on_beat(self, msg) -> None:
        self.heartbeats[msg.data] = time.monotonic()

    # -- batches and frames ------------------------------------------------------------------------
    def take_batch(self) -> None:
        """Take what waits in the servo readers; keep every ``decimate``-th tick (decoded only those)."""
        from pdtm_ros.interfaces import T_DAQ
        from pdtm_ros.io.bag import stamp_ns

        every = self.decimate
        for topic in self.feed.readers:
            daq = topic == T_DAQ
            last = self._last_tick.get(topic)
            for data, _info in self.feed.take(topic):
                k = self.ticks.tick_of_ns(stamp_ns(data))
                if self.first_tick is None:
                    self.first_tick = 0 if self.sim else k  # real clock: lab time from the first sample seen
                if last is not None and k > last:
                    self.skipped += (k - 1) // every - last // every  # shown ticks between last and k
                last = k if last is None else max(last, k)
                if k % self.decimate:
                    continue
                if daq:
                    s = self.daq_wire.decode(data)
                    self.x[k] = (s.position, s.effort)
                    self.newest_tick = max(self.newest_tick, k)
                else:
                    self.u[k] = self.cur_wire.decode(data).effort
            if last is not None:
                self._last_tick[topic] = last

    def _series(self) -> dict:
        """The decimated ticks complete since the last frame: t, d, x, f, u (per floor lists)."""
        from pdtm_ros.analysis.analyze import commands_at

        if self.realistic:
            ks = sorted(k for k in self.x if k in self.u)
        else:
            ks = sorted(self.x)
        if not ks:
            return {}
        # a DAQ sample whose current never came (lost) is dropped once newer ones are complete
        for k in [k for k in self.x if k < ks[-1] and k not in self.u] if self.realistic else []:
            del self.x[k]
        for k in [k for k in self.u if k < ks[-1] and k not in self.x]:
            del self.u[k]
        ks_arr = np.array(ks)
        d = commands_at(self.starts, ks_arr, self.sched, self.n) if self.starts else np.full((len(ks), self.n), np.nan)
        x = np.array([self.x.pop(k)[0:2] for k in ks])  # (len, 2, n)
        u = np.array([self.u.pop(k) for k in ks]) if self.realistic else np.full((len(ks), self.n), np.nan)
        return {"t": ((ks_arr - self.first_tick) / self.rate).tolist(), "d": _columns(d), "x": _columns(x[:, 0]),
                "f": _columns(x[:, 1]), "u": _columns(u)}

    def eta(self) -> float | None:
        """s of wall time to the end of the test at the pace of the last ~10 s of steps."""
        st = self.status
        if st["status"] != "running" or not st["steps"] or len(self.progress) < 2:
            return None
        now = time.monotonic()
        recent = [(t, s) for t, s in self.progress if now - t < 10.0]
        if len(recent) < 2 or recent[-1][1] <= recent[0][1]:
            return None
        pace = (recent[-1][1] - recent[0][1]) / (recent[-1][0] - recent[0][0])
        return (st["steps"] - st["step"]) / pace

    def frame(self) -> dict:
        self.frames += 1
        now = time.monotonic()
        nodes = {}
        for name in sorted(set(self.heartbeats) | set(self.reports)):
            rep = self.reports.get(name, {})
            vals = rep.get("values", {})
            beat = self.heartbeats.get(name)
            nodes[name] = {"heartbeat_age_s": None if beat is None else round(now - beat, 2),
                           "level": rep.get("level"), "message": rep.get("message", ""),
                           "watchdog": {k: _short(vals[k]) for k in vals if "watchdog" in k or "longest" in k and "gap" in k}}
        counts = {f"{name}: {k}": v for name, rep in sorted(self.reports.items())
                  for k, v in rep.get("values", {}).items()
                  if k.startswith(("rejected", "fault-dropped", "dropped", "publishes blocked", "operator requests"))}
        counts["console: shown samples lost (best effort)"] = self.skipped
        lab_time = None if self.newest_tick < 0 else (self.newest_tick - self.first_tick) / self.rate
        eta = self.eta()
        return {"type": "frame", "servo": self._series(), **self.status, "lab_time": lab_time,
                "eta_s": None if eta is None or not math.isfinite(eta) else round(eta, 1),
                "interlock": self.interlock, "nodes": nodes, "counts": counts,
                "feed": {"note": self.feed_note, "direct": bool(self.feed.direct)}}


def _short(value: str) -> str:
    """A diagnostics figure for the page: floats to 3 significant digits."""
    try:
        return f"{float(value):.3g}" if "." in value or "e" in value else value
    except ValueError:
        return value


def _columns(a: np.ndarray) -> list[list]:
    """Per floor lists of a (ticks x floors) array, NaN as None (JSON)."""
    return [[None if not math.isfinite(v) else float(v) for v in a[:, i]] for i in range(a.shape[1])]
