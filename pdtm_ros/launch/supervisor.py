"""Watching a started rig: the launcher's own small ROS node (:class:`RigWatcher`: the PDTC's status, the
nodes' reports, the interlock) and the :class:`RigSupervisor` that tells the operator what happens and decides
how the run ends (done, failed, interrupted), a dead PDTC waiting for ``pdtm rig --resume`` (:mod:`.resume`)."""
from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass

from pdtm_ros.hil.generic_client_site import SITE_READY
from pdtm_ros.interfaces import LATE_TICKS
from pdtm_ros.launch.processes import RigRun
from pdtm_ros.launch.resume import CHECKPOINT_FILE


class RigWatcher:
    """A small ROS node in the launcher: the PDTC's status and the nodes' diagnostics for progress."""

    def __init__(self, env: dict):
        for key in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID", "FASTRTPS_DEFAULT_PROFILES_FILE",
                    "FASTDDS_DEFAULT_PROFILES_FILE"):
            if key in env:
                os.environ[key] = env[key]
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.experimental import EventsExecutor

        from pdtm_ros.interfaces import T_DIAGNOSTICS, T_INTERLOCK, T_STATUS
        from pdtm_ros.ros.codecs import decode_interlock, decode_test_status
        from pdtm_ros.ros.qos import LATCHED_QOS, STEP_QOS

        self.rclpy = rclpy
        self._decode_status, self._decode_interlock = decode_test_status, decode_interlock
        rclpy.init(args=[], signal_handler_options=rclpy.SignalHandlerOptions.NO)
        self.node = rclpy.create_node("pdtm_rig_watcher")
        self.status = "starting"
        self.detail = ""
        self.step = 0
        self.steps = 0
        self.reports: dict[str, dict[str, str]] = {}
        self.events: list[str] = []  # trips, resets, pauses: told to the operator as they happen
        self._interlock = "armed"
        self.site_ready = False  # pdtm site: the site_server said it can take the client's first step
        # the test phase (start-up and shut-down apart): (monotonic s, step) of the PDTC's first status after a
        # completed step, and monotonic s of its 'done'
        self.first_step: tuple[float, int] | None = None
        self.done_at: float | None = None
        self.node.create_subscription(DiagnosticArray, T_STATUS, self._on_status, LATCHED_QOS)
        self.node.create_subscription(DiagnosticArray, T_DIAGNOSTICS, self._on_diag, STEP_QOS)
        self.node.create_subscription(DiagnosticArray, T_INTERLOCK, self._on_interlock, LATCHED_QOS)
        self.executor = EventsExecutor()
        self.executor.add_node(self.node)

    def _on_status(self, msg) -> None:
        st = self._decode_status(msg)
        if st.status == "paused" or self.status == "paused" and st.status != "paused":
            self.events.append(f"PDTC {st.status}: {st.detail}")
        self.status = st.status
        self.step, self.steps = st.step, st.steps
        if self.first_step is None and self.step >= 1:
            self.first_step = (time.monotonic(), self.step)
        if st.status == "done" and self.done_at is None:
            self.done_at = time.monotonic()
        self.detail = st.detail
        self.site_ready = self.site_ready or self.detail == SITE_READY

    def _on_interlock(self, msg) -> None:
        lock = self._decode_interlock(msg)
        if lock is None:
            return
        state = "armed" if lock.armed else "tripped"
        if state != self._interlock:
            self.events.append(f"INTERLOCK TRIPPED: {lock.detail}" if state == "tripped"
                               else f"interlock {lock.detail}")
        self._interlock = state

    def _on_diag(self, msg) -> None:
        for st in msg.status:
            self.reports[st.name] = {kv.key: kv.value for kv in st.values}

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=max(0.0, min(0.05, end - time.monotonic())))

    def close(self) -> None:
        self.node.destroy_node()
        self.rclpy.shutdown()


@dataclass
class Outcome:
    """How a rig run ended: ``kind`` 'done' (the PDTC finished its last step), 'failed' or 'interrupted'."""

    kind: str
    reason: str | None = None


class RigSupervisor:
    """Watches a started rig (a :class:`RigRun` and the launcher's :class:`RigWatcher`): each :meth:`poll` spins
    the watcher for 0.1 s, tells the operator what happened and returns None while the test goes on, or
    the :class:`Outcome` that ends it.  A dead PDTC that can resume (see the module doc) is not an end: the
    supervisor waits ``pdtc_wait`` s for ``pdtm rig --resume`` (``resume_asked``, set by SIGUSR1)."""

    def __init__(self, run: "RigRun", watcher, stop_signal: list, resume_asked: list, quiet: bool = False,
                 timeout: float | None = None, pdtc_wait: float = 600.0, hold_timeout: float | None = None,
                 t0: float | None = None, news=None, on_ready=None):
        from tqdm import tqdm

        self.run, self.watcher = run, watcher
        self.stop_signal, self.resume_asked = stop_signal, resume_asked
        self.timeout, self.pdtc_wait, self.hold_timeout = timeout, pdtc_wait, hold_timeout
        self.bar = tqdm(total=None, unit="step", desc=f"rig ({run.clock} clock, {run.ac} AC)", disable=quiet,
                        mininterval=0.5)
        self.t0 = time.monotonic() if t0 is None else t0  # (monotonic s) the timeout counts from here
        self.last = 0
        self.held_since: float | None = None  # monotonic s since the PDTC holds (paused)
        self.news = news  # () -> lines to tell (the console's and Foxglove bridge's)
        self.on_ready = on_ready  # pdtm site: called once the site can take its client's first step

    def say(self, text: str) -> None:
        self.bar.write(f"pdtm rig: {text}", file=sys.stderr)

    def sample(self, spin: float = 0.01) -> None:
        """Spin the watcher ``spin`` s and take what the result needs of the processes now (their CPU, the
        threads in the test phase); also between the launcher's requests of the bring-up (launch/bringup.py)."""
        self.watcher.spin(spin)
        for p in self.run.procs.values():
            p.sample_cpu()
        w = self.watcher
        self.run.threads.sample(self.run.procs, w.first_step is not None and w.done_at is None, w.done_at)

    def poll(self) -> Outcome | None:
        self.sample(0.1)
        self._progress()
        if self.on_ready is not None and self.watcher.site_ready:
            self.on_ready()
            self.on_ready = None
        for check in (self._interrupted, self._pdtc_done, self._dead_or_lost, self._held_too_long, self._timed_out):
            outcome = check()
            if outcome is not None:
                return outcome
        return None

    def close(self) -> None:
        self.bar.close()

    def _progress(self) -> None:
        w = self.watcher
        for note in self.news() if self.news else ():
            self.say(note)
        for event in w.events:
            self.say(f"{event} (operator commands: pdtm status|reset|resume {self.run.out})")
        w.events.clear()
        if w.steps and self.bar.total is None:
            self.bar.total = w.steps
        if w.step != self.last:
            self.bar.update(w.step - self.last)
            self.last = w.step
            late = late_ticks(w.reports)
            if late is not None:
                self.bar.set_postfix(late_ticks=late)

    def _interrupted(self) -> Outcome | None:
        return Outcome("interrupted", f"launcher received {self.stop_signal[0]}") if self.stop_signal else None

    def _pdtc_done(self) -> Outcome | None:
        # the PDTC exits by itself, with code 0, only when its last step is done
        return Outcome("done") if self.run.process_of(self.run.controller).popen.poll() == 0 else None

    def _dead_or_lost(self) -> Outcome | None:
        run, step = self.run, self.watcher.step
        dead = run.dead_node()
        if dead is not None and dead.name == "pdtc" and run.resumable():
            self.say(f"{run.lose_pdtc(step)} (within {self.pdtc_wait:.0f} s)")
            dead = None
        outcome = None
        if run.pdtc_lost is not None:
            if self.resume_asked:
                self.say(f"restarting the PDTC from {run.out / CHECKPOINT_FILE}")
                run.restart_pdtc()
            elif time.monotonic() - run.pdtc_lost > self.pdtc_wait:
                outcome = Outcome("failed", f"node 'pdtc' died at step {step} and was not resumed within "
                                            f"{self.pdtc_wait:.0f} s (pdtm rig --resume {run.out})")
        self.resume_asked.clear()
        if outcome is None and dead is not None and run.controller == "site_server" \
                and "site_server" in dead.nodes and self.watcher.status == "aborted":
            self.watcher.spin(0.2)
            outcome = Outcome("failed", self.watcher.detail)  # the site refused its client: the one-line reason
        if outcome is None and dead is not None:
            outcome = Outcome("failed", f"{dead.describe()} died (exit code {dead.popen.returncode}) at step "
                                        f"{step}; last lines of {dead.log_path}:\n{dead.tail()}")
        return outcome

    def _held_too_long(self) -> Outcome | None:
        w = self.watcher
        self.held_since = (self.held_since or time.monotonic()) if w.status == "paused" else None
        if self.hold_timeout is not None and self.held_since is not None and \
                time.monotonic() - self.held_since > self.hold_timeout:
            return Outcome("failed", f"the PDTC held for {self.hold_timeout:.0f} s at step {w.step} and nobody let "
                                     f"it go on ({w.detail})")
        return None

    def _timed_out(self) -> Outcome | None:
        if self.timeout is not None and time.monotonic() - self.t0 > self.timeout:
            return Outcome("failed", f"rig timed out after {self.timeout:.0f} s at step {self.watcher.step}")
        return None


def late_ticks(reports: dict) -> int | None:
    """The late servo ticks of every node's report (None: no node counts them)."""
    vals = [int(r[LATE_TICKS]) for r in reports.values() if LATE_TICKS in r]
    return sum(vals) if vals else None


def make_watcher(run: RigRun):
    """The launcher's watcher, on the recorder's host (the lab's console) in a multi-host rig."""
    host = run.host_of("recorder")
    if host is None:
        return RigWatcher(run.env)
    from pdtm_ros.launch.multihost import NetnsWatcher

    return NetnsWatcher(lambda: RigWatcher(host.env(run.env)), host.netns)
