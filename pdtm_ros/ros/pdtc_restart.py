"""The PDTC's checkpoint and what a PDTC restarted after a crash needs (``pdtc.checkpoint``, ``pdtc.resume``).

After each completed step the PDTC rewrites its checkpoint (:mod:`pdtm_ros.io.checkpoint`): its stepper's
part, what it has published, and the step messages (``/pdtc/command``, ``/pdtc/state``) some reader has
not acknowledged yet.  Those go out reliable, but the recorder, niced and off the loop, may lag behind, and
a PDTC that dies would take them with it: :class:`PdtcRestart` keeps their bytes until both publishers
report every reader has acknowledged them, and the successor publishes them again, the same bytes (the AC
ignores a command it has, the recorder a message it holds).  When the successor goes on is the step
protocol's (:meth:`pdtm_ros.core.step_protocol.PdtcStepper.take_up`); :class:`Restartable` is the PDTC node's
part: it takes the checkpoint up at start, and goes on once it holds the AC's present interlock message (the
latched backlog delivered: BACKLOG_QUIET s without a new one).
"""
from __future__ import annotations

import time

import rclpy.duration
from rclpy.serialization import deserialize_message, serialize_message

from pdtm_ros.interfaces import STATUS_RUNNING, T_COMMAND
from pdtm_ros.io import checkpoint
from pdtm_ros.params.config import ConfigError

KEPT = 128  # unacknowledged step messages kept for a restart at most (64 steps)
NO_WAIT = rclpy.duration.Duration(seconds=0)
BACKLOG_QUIET = 0.5  # s without an interlock message: a resumed PDTC holds the AC's present one


class PdtcRestart:
    """The checkpoint file ``path`` (None: none kept, no restart) of the test ``fingerprint``;
    ``publishers``: {topic: (publisher, message class)} of the step messages."""

    def __init__(self, path: str | None, fingerprint: str, publishers: dict):
        self.path, self.fingerprint, self.publishers = path or None, fingerprint, publishers
        self.unacked: list[tuple[str, bytes]] = []  # (topic, CDR bytes) some reader has not acknowledged yet

    def keep(self, topic: str, msg) -> None:
        """A step message just published (as a message: rclpy's serialize_message pads a JointTrajectory
        otherwise than a byte publisher would); nothing without a checkpoint."""
        if self.path is not None:
            self.unacked.append((topic, serialize_message(msg)))

    def drop_acknowledged(self) -> None:
        if self.unacked and all(pub.wait_for_all_acked(timeout=NO_WAIT) for pub, _cls in self.publishers.values()):
            self.unacked.clear()
        del self.unacked[:-KEPT]

    def write(self, ck: dict, published: dict) -> None:
        """After a completed step: the stepper's checkpoint ``ck`` and the node's ``published`` counts."""
        if self.path is not None:
            checkpoint.write(self.path, self.fingerprint, **ck, published=published,
                             unacked=[(t, d.hex()) for t, d in self.unacked])

    def read(self, steps: int, interlocked: bool) -> dict:
        """The checkpoint to resume a test of ``steps`` steps from (ConfigError: none to resume from)."""
        if self.path is None:
            raise ConfigError("pdtc.resume: needs pdtc.checkpoint, the file to resume from")
        if not interlocked:
            raise ConfigError("pdtc.resume: needs the realistic AC (ac_mode realistic): without an AC nothing "
                              "keeps the end-of-step DAQ sample the restarted PDTC missed; rerun the ideal-AC test")
        try:
            ck = checkpoint.read(self.path, self.fingerprint)
        except checkpoint.CheckpointError as exc:
            raise ConfigError(f"pdtc.resume: {exc}") from None
        if ck["steps"] != steps or not 0 <= ck["step"] < steps:
            raise ConfigError(f"pdtc.resume: {self.path} is at step {ck['step']}/{ck['steps']}, this "
                              f"test has {steps} steps: nothing to resume")
        return ck

    def resend(self, ck: dict) -> None:
        """Restarted: what the predecessor had not seen acknowledged (its checkpoint's), not counted again."""
        for topic, data in ck["unacked"]:
            pub, cls = self.publishers[topic]
            pub.publish(deserialize_message(bytes.fromhex(data), cls))


class Restartable:
    """Mixin of the PDTC node (before LabNode in the bases): its checkpoint, and the take-up after a crash."""

    def init_restart(self, p: dict, publishers: dict) -> None:
        """``p``: the node's parameters (``checkpoint``, ``resume``); ``publishers``: of its step messages."""
        self.restart = PdtcRestart(p["checkpoint"], checkpoint.fingerprint_of(self.cfg.shared, p), publishers)
        self._lock_heard = 0.0  # monotonic s of the last interlock message
        if p["resume"]:
            ck = self.restart.read(self.steps, self.interlocked)
            self.stepper.restore(ck)
            self.published = {k: int(v) for k, v in ck["published"].items()}
            self.create_timer(0.1, self._resume_when_known)

    def send_kept(self, pub, msg, topic: str) -> None:
        """Publish a step message and, with a checkpoint, keep it until every reader acknowledged it."""
        self.send(pub, msg, topic)
        self.restart.keep(topic, msg)

    def _resume_when_known(self) -> None:
        """Resumed: once the AC's present interlock message is in, go on from the checkpoint."""
        st = self.stepper
        ck, lock = st.resumed, st.lock
        if ck is None or not self.up or lock is None or time.monotonic() - self._lock_heard < BACKLOG_QUIET:
            return  # (not before start(): a re-sent message must find every reader matched)
        self.take_daq()
        if not self.sim and not st.recent:
            return  # real clock: the next command follows the newest DAQ sample
        self.restart.resend(ck)
        in_progress, again = st.take_up(lock)
        if in_progress:  # the predecessor's command reached the AC: the step is in progress
            self.published[T_COMMAND] = self.published.get(T_COMMAND, 0) + 1
            if again is not None:  # as it was sent (the recorder may not have had it)
                self.pub_cmd.publish(self.command_msg(again))
            how = f"step {st.step + 1} was in progress"
        else:
            how = f"step {st.step + 1} was not commanded yet"
        self.t_wall0 = time.monotonic()
        self.heartbeats.arm()
        self.get_logger().info(f"resumed from {self.restart.path} after step {st.step}/{self.steps} ({how})")
        self.publish_status(STATUS_RUNNING, f"resumed after step {st.step}/{self.steps}: {how}")
        self.act(st.advance())
