"""The base of the lab's nodes: a managed (lifecycle) node with validated parameters, heartbeat, status on
/diagnostics, a stoppable spin.

Nodes are thin adapters: they turn messages into numpy arrays, call the core (:mod:`pdtm_ros.core`) exactly
as the single-process reference does, and turn the results back into messages.  A node runs alone in its
process (:func:`pdtm_ros.ros.runner.run_node`) or with others in a container (``lab_container``).

Every lab node is a ROS 2 managed node (rclpy's ``LifecycleNodeMixin``: the standard ``~/change_state``,
``~/get_state`` ... services and ``~/transition_event``; docs/lifecycle-design.md).  The transitions' logic is
here, once; a node fills hooks: :meth:`LabNode.configure` (its models, buffers, endpoints; a ConfigError
is a refusal: FAILURE with the reason, the node stays unconfigured), :meth:`LabNode.start` (its start-up
checks, a generator: the activation, advanced by the spin loop outside every callback; each ``yield`` gives
the s to spin before the next look), :meth:`LabNode.hold` / :meth:`LabNode.go_on` (deactivate, activate
again) and :meth:`LabNode.release` (cleanup: what configure made beyond its ROS entities, which the base
records and destroys itself).  Driven by itself (``PDTM_LIFECYCLE`` unset or ``self``) a node is
configured when it is made, as before managed nodes, and the runner activates it.
"""
from __future__ import annotations

import array
import gc
import os
import time
import traceback
from typing import Callable, Iterator

import numpy as np
import rclpy.duration
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.lifecycle import LifecycleNodeMixin, TransitionCallbackReturn
from rclpy.node import Node
from std_msgs.msg import String

from pdtm_ros.core.faults import FaultPlan
from pdtm_ros.core.servo_driver import DeadlineLoop, Lockstep, driver_for
from pdtm_ros.params.assembly import make_fault_plan
from pdtm_ros.interfaces import (HEARTBEAT_PERIOD, LIFECYCLE_DRIVES, LIFECYCLE_ENV, T_DIAGNOSTICS, T_HEARTBEAT,
                                 T_READY, floor_names, faultable_topics, recorder_reads)
from pdtm_ros.ros.node_log import NodeLogger
from pdtm_ros.ros.publishing import LifecycleBytesPublisher, PeerError, Publishing
from pdtm_ros.ros.qos import LATCHED_QOS, STEP_QOS, servo_qos
from pdtm_ros.ros.safety import OperatorAuthority, guard_transitions
from pdtm_ros.ros.servo_time import TickClock
from pdtm_ros.params.config import ConfigError, LabConfig, node_config

SUCCESS, FAILURE, ERROR = (TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE,
                           TransitionCallbackReturn.ERROR)


def lifecycle_drive() -> str:
    """Who drives the lab nodes' transitions in this process: ``self`` (the runner) or ``external`` (the
    launcher or the operator, by the standard services); ConfigError for another value of PDTM_LIFECYCLE."""
    drive = os.environ.get(LIFECYCLE_ENV, "") or "self"
    if drive not in LIFECYCLE_DRIVES:
        raise ConfigError(f"{LIFECYCLE_ENV}={drive!r}: choose {' or '.join(LIFECYCLE_DRIVES)} (unset: self)")
    return drive


class Stopped(Exception):
    """Raised inside the spin loop to end a node cleanly."""


PROCESS_CPU = "process CPU s"  # a node's figure: user + system CPU time of its process, every thread, s
SERVO_LOOP = "servo loop"  # a node's figure: the compiled loop that runs its servo ticks (ros/compiled), if one does

# what configure makes on the node that cleanup destroys: rclpy's lists of the node's entities (and the raw
# readers no executor sees, publishing.PolledReader; the compiled loops' subscriptions, LabNode.servo_subscription)
ENTITY_KINDS = ("publishers", "subscriptions", "timers", "services", "clients", "guards", "waitables",
                "polled_readers", "loop_subscriptions")


class LabNode(Publishing, LifecycleNodeMixin, Node):
    """Base of the rig nodes: a managed node (the transitions, once, for every node), validated parameters,
    status on /diagnostics, a stoppable spin loop."""

    section = ""

    def __init__(self, name: str):
        Node.__init__(self, name, automatically_declare_parameters_from_overrides=True)
        LifecycleNodeMixin.__init__(self)
        self._logger = NodeLogger(self.get_logger().name)  # (rclpy's looks up its caller on every message: ros/node_log.py)
        self.stop_reason: str | None = None
        self.failed = False
        self.configured = False  # on_configure succeeded (and no cleanup since)
        self.refusal: str | None = None  # why the last transition was refused or failed, for the operator
        self.activation: Iterator | None = None  # the pending activation (start()'s steps), the spin loop's to advance
        self.activated = False  # an activation ran to its end: the node announced itself ready
        self.when_configured: Callable[[], None] | None = None  # the process's, once configure() succeeded (runner)
        self.assembled: str | None = None  # what its container built on the nodes' endpoints (runner.assemble)
        self.when_released: Callable[[], None] | None = None  # the process's, at cleanup (runner: a lone node's loop)
        self.loop_subscriptions: list = []  # a compiled loop's, not in rclpy's lists (servo_subscription)
        self._made: dict[str, list] | None = None  # the entities configure made, until cleanup destroys them
        self._configure_error: Exception | None = None  # an error (not a refusal) of the last configure
        self.loop: Lockstep | DeadlineLoop | None = None  # a servo role's driver (servo_driver), the spin loop's to poll
        self.compiled = None  # the compiled servo loop that runs this node's ticks (ros/compiled), if one does
        self.fault_plan = FaultPlan([])  # (configure loads the plan's)
        self.peer_timeout = 0.0  # (configure: the parameter's)
        self.t_start = time.monotonic()
        self._init_publishing()
        self._diag_pub = self.create_publisher(DiagnosticArray, T_DIAGNOSTICS, STEP_QOS)
        self._ready_pub = self.create_publisher(String, T_READY, LATCHED_QOS)
        beat, beat_pub = String(data=name), self.create_publisher(String, T_HEARTBEAT, STEP_QOS)
        self._beat = lambda: self._timed_publish(beat_pub, beat, T_HEARTBEAT)
        self.create_timer(HEARTBEAT_PERIOD, self._beat)  # the watchdogs' sign of life
        self.authority = OperatorAuthority(self)  # who may reset, pause, resume, and change the node's state
        guard_transitions(self, self.authority)
        if lifecycle_drive() == "self":  # made = configured, as before managed nodes; a refusal raises
            self.bring_up_step("configure")

    # -- the managed node's transitions (rclpy calls them, from ~/change_state or trigger_*) --------------------
    def _configure_base(self) -> None:
        """What every node configures: its parameters validated (their values now: the params file's, /** and
        its own section, or as set since, e.g. by ``ros2 param set`` before a configure after a cleanup; not
        rclpy's built-ins), the clock mode, the tick clock, the servo QoS, the fault plan."""
        params = {name: list(p.value) if isinstance(p.value, array.array) else p.value  # (one set by the service)
                  for name, p in self._parameters.items()
                  if name not in ("use_sim_time", "start_type_description_service")}
        self.cfg: LabConfig = node_config(self.section, params, f"node {self.get_name()} parameters")
        self.n = self.cfg.n_floors  # 0 for the recorder, which needs no floor count
        self.names = floor_names(self.n)
        self.sim = self.cfg.shared["clock_mode"] == "sim"
        self.ticks = TickClock(self.cfg.shared["servo_rate_hz"])
        self.servo_qos = servo_qos(self.sim)
        self.peer_timeout = float(self.cfg.shared["peer_timeout"])
        self.fault_plan = self._load_fault_plan()

    def configure(self) -> None:
        """The node's own configuration (models, buffers, endpoints, checks): raise ConfigError to refuse.
        Its publishers of a servo stream are :meth:`create_servo_publisher`'s."""

    def create_servo_publisher(self, msg_type, topic: str, qos):
        """A publisher of a per-tick servo stream of the plant: a lifecycle publisher (the node's managed
        entity, :class:`~pdtm_ros.ros.publishing.LifecycleBytesPublisher`), so that the node publishes nothing
        on it unless it is active; the same topic, type and QoS as a plain one (the graph does not change)."""
        pub = self.create_publisher(msg_type, topic, qos, publisher_class=LifecycleBytesPublisher)
        self.add_managed_entity(pub)
        return pub

    def on_configure(self, state) -> TransitionCallbackReturn:
        """unconfigured -> inactive: :meth:`_configure_base`, then :meth:`configure`; the entities they made
        are recorded, for cleanup to destroy.  A ConfigError answers FAILURE, any other error ERROR
        (ErrorProcessing, then unconfigured); either way the reason goes on the log and on /diagnostics, what
        was made so far is destroyed and the node is unconfigured, as it was (it may be configured again)."""
        self._configure_error = None
        if self.stop_reason is not None:
            return self._refuse("configure", f"the node is stopping ({self.stop_reason})")
        if self._made is not None:
            return self._refuse("configure", "this node still holds what its last configure made (it failed and "
                                             "went through ErrorProcessing, which releases nothing); start it again")
        before = self._entities()
        try:
            self._configure_base()
            self.configure()
            self.configured = True
            self._made = self._entities_since(before)
            if self.when_configured is not None:
                self.when_configured()  # (the process's: its nodes' hand-off and compiled loop, once all are)
        except Exception as exc:  # noqa: BLE001 - rclpy would swallow it: the reason must reach the operator
            self.configured, self._made = False, None
            self._destroy(self._entities_since(before))
            if isinstance(exc, ConfigError):
                return self._refuse("configure", str(exc))
            self.get_logger().error("".join(traceback.format_exception(exc)))
            self._configure_error = exc
            return self._refuse("configure", f"{type(exc).__name__}: {exc}", ERROR)
        self.refusal = None
        return super().on_configure(state)

    def _entities(self) -> dict[str, list]:
        """The node's entities now, by kind (ENTITY_KINDS)."""
        return {kind: list(getattr(self, kind, ())) for kind in ENTITY_KINDS}

    def _entities_since(self, before: dict[str, list]) -> dict[str, list]:
        """The entities the node has now that it did not have in ``before`` (an :meth:`_entities`)."""
        now, made = self._entities(), {}
        for kind in ENTITY_KINDS:
            had = {id(e) for e in before[kind]}
            made[kind] = [e for e in now[kind] if id(e) not in had]
        return made

    def _destroy(self, made: dict[str, list]) -> None:
        """Destroy the entities ``made`` (by kind), through rclpy's ``destroy_*`` (the executor drops them at
        its next update); a lifecycle publisher leaves the node's managed entities first."""
        for sub in made["loop_subscriptions"]:  # (first: their event handlers leave the waitables with them)
            from pdtm_ros.ros.rcl_direct import destroy_loop_subscription

            destroy_loop_subscription(self, sub)
            self.loop_subscriptions.remove(sub)
        for pub in made["publishers"]:
            self._managed_entities.discard(pub)
            self.destroy_publisher(pub)
        for sub in made["subscriptions"]:
            self.destroy_subscription(sub)
        for timer in made["timers"]:
            self.destroy_timer(timer)
        for service in made["services"]:
            self.destroy_service(service)
        for client in made["clients"]:
            self.destroy_client(client)
        for guard in made["guards"]:
            self.destroy_guard_condition(guard)
        live = list(self.waitables)  # (a destroyed publisher's or subscription's event handlers went with it)
        for waitable in made["waitables"]:
            if any(waitable is w for w in live):
                self.remove_waitable(waitable)
        for reader in made["polled_readers"]:
            reader.destroy()
            self.polled_readers.remove(reader)

    def on_activate(self, state) -> TransitionCallbackReturn:
        """inactive -> active: the managed entities on, and the first time :meth:`start` becomes the pending
        activation (it never waits here, inside a service callback: the spin loop advances it); after a
        deactivate, the node's :meth:`go_on` (the AC takes commands again, the PDTC resumes)."""
        if self.stop_reason is not None:
            return self._refuse("activate", f"the node is stopping ({self.stop_reason})")
        if self.activated:
            why = self.go_on()
            if why is not None:
                return self._refuse("activate", why)
        else:
            self.activation = self._activation()
        return super().on_activate(state)

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        """active -> inactive: the node's :meth:`hold` (the AC holds the last target with the loop closed, the
        PDTC holds after the step in progress); refused, with the reason, by a node that has no hold or while
        its start-up checks run.  A failed node's is the way to ErrorProcessing (:meth:`error_processing`)."""
        if self.failed:
            return ERROR
        if not self.activated:
            return self._refuse("deactivate", "its start-up checks are still running; wait until the test is "
                                              "under way, or shut it down")
        why = self.hold()
        if why is not None:
            return self._refuse("deactivate", why)
        return super().on_deactivate(state)

    def hold(self) -> str | None:
        """Deactivate: hold (None) or why not.  A node without a hold of its own refuses."""
        return (f"{self.get_name()} has no hold of its own; deactivate the pdtc (it holds after the step in "
                "progress) and the actuator_controller (it holds the specimen)")

    def go_on(self) -> str | None:
        """Activate after a deactivate: go on from the hold (None) or why not."""
        return None

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        """inactive -> unconfigured: release what configure made: the node's :meth:`release` (what it holds
        beyond its ROS entities), then every entity configure made is destroyed and the node is as it was
        made; configured again, it is the node a first configure gives.  Only before the test started on the
        node (never activated): after that it holds a test in progress (the AC holds the specimen with its
        servo loop closed, the PDTC a step, the recorder the test's bag) and releasing it would drop that
        test, so it is refused, with the reason; refused too on a container's node once its process built on
        its endpoints (``assembled``), and by a node whose :meth:`release` says why not; what the process built
        on a node alone in it (the AC's compiled loop) is released with it (``when_released``).  A failed
        node's cleanup is the way to ErrorProcessing (:meth:`error_processing`)."""
        if self.failed:
            return ERROR
        name = self.get_name()
        if self.activated:
            return self._refuse("cleanup", f"the test has started on {name} (it was activated), and it holds the "
                                           "test in progress (the actuator_controller holds the specimen with its "
                                           "servo loop closed, the pdtc its step, the recorder the test's bag): "
                                           "releasing it would drop the test; activate it to go on, or shut it "
                                           f"down to end the test (pdtm lifecycle RUN {name} shutdown)")
        if self.assembled is not None:
            return self._refuse("cleanup", f"{name} runs in a container that built {self.assembled} on its "
                                           "nodes' endpoints when the last of them was configured, which cleanup "
                                           f"does not undo; to configure {name} anew, shut the container's nodes "
                                           f"down (pdtm lifecycle RUN {name} shutdown) and start them again, or "
                                           "run it in a process of its own (pdtm rig --compose none)")
        why = self.release()
        if why is not None:
            return self._refuse("cleanup", why)
        if self.when_released is not None:
            self.when_released()  # (a lone node's compiled loop, never started: closed before its endpoints go)
        made, self._made = self._made or {kind: [] for kind in ENTITY_KINDS}, None
        self._destroy(made)
        self.configured = False
        self.loop, self.compiled, self.activation = None, None, None
        self.fault_plan = FaultPlan([])
        self._init_publishing()  # (counts and injected faults: the next configure's, from nothing)
        self.refusal = None
        self.get_logger().info("cleaned up: what configure made is released; the node is unconfigured")
        return super().on_cleanup(state)

    def release(self) -> str | None:
        """Cleanup, before the node's entities are destroyed: release what configure made beyond them (the
        recorder closes its bag as aborted) and return None, or return why this node cannot be cleaned up,
        having released nothing."""
        return None

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        """Any state -> finalized: the node's usual stop (its final report; the process then exits 0)."""
        self.stop(f"lifecycle shutdown from {state.label}")
        return super().on_shutdown(state)

    def on_error(self, state) -> TransitionCallbackReturn:
        """ErrorProcessing -> unconfigured: what failed is on the log already; /diagnostics says it once more
        with the node's figures (the AC's: the interlock's trip cause, if it tripped)."""
        why = self.stop_reason if self.failed else self.refusal
        self.diagnostics(2, f"error processing: {why}", {**self.report_figures(), "error": why})
        self.configured = False
        for entity in self._managed_entities:  # (unconfigured: its lifecycle publishers publish nothing)
            entity.on_deactivate(state)
        return SUCCESS

    def error_processing(self) -> None:
        """A node that failed while configured (an error in its servo loop or a callback, a peer missing at
        its activation, a compiled loop that ended by itself) takes the standard way to unconfigured:
        ErrorProcessing by the transition out of its state (deactivate from active, cleanup from inactive,
        which answer ERROR once it failed), then :meth:`on_error`.  From the spin loop, outside callbacks."""
        state = self.state_label()
        trigger = {"active": self.trigger_deactivate, "inactive": self.trigger_cleanup}.get(state)
        if trigger is not None:
            try:
                trigger()
            except Exception as exc:  # noqa: BLE001 - the node stops all the same; say why it did not go there
                self.get_logger().error(f"error processing from {state} failed: {type(exc).__name__}: {exc}")

    def _refuse(self, transition: str, why: str, code=FAILURE) -> TransitionCallbackReturn:
        self.refusal = f"{transition} refused: {why}"
        self.get_logger().error(self.refusal)
        self.diagnostics(2, self.refusal, {**self.report_figures(), "refusal": why})
        return code

    def bring_up_step(self, transition: str) -> None:
        """Take ``transition`` (configure | activate) on this node's own account, outside every callback: a
        refusal raises ConfigError with the reason (exit 2), an error in configure itself raises that error."""
        got = getattr(self, f"trigger_{transition}")()
        if got == SUCCESS:
            return
        error = getattr(self, "_configure_error", None)
        if error is not None:
            raise error
        raise ConfigError(self.refusal or f"{self.get_name()}: {transition} failed")

    def _activation(self) -> Iterator[float]:
        """The activation: :meth:`start`'s steps, then the node is ready (the handshake's /pdtm/ready)."""
        yield from self.start() or ()
        self.t_start = time.monotonic()
        gc.freeze()  # what start-up built (rclpy, numba, the models) is never scanned again by the collector
        self.activated = True
        self.announce_ready()

    def advance_activation(self) -> float | None:
        """One step of the pending activation (the spin loop's, never inside a callback): s to spin before
        the next step, or None once no activation is pending."""
        if self.activation is None:
            return None
        try:
            return next(self.activation)
        except StopIteration:
            self.activation = None
            return None

    def state_label(self) -> str:
        """The lifecycle state's label now (unconfigured, inactive, active, finalized, or a transition's)."""
        return self._state_machine.current_state[1]

    def report_figures(self) -> dict:
        """The node's figures once configured (:meth:`figures`), else the base's (what exists before)."""
        return self.figures() if self.configured else LabNode.figures(self)

    def _load_fault_plan(self) -> FaultPlan:
        path = self.cfg.shared["fault_plan"]
        if not path or self.n == 0:  # the recorder injects nothing
            return FaultPlan([])
        # (the bridge learns n from its parameters)
        return make_fault_plan(self.cfg, self.n, faultable_topics(self.cfg), path)

    def servo_subscription(self, msg_type, topic: str, callback):
        """A servo topic's subscription of CDR bytes: the executor's, calling ``callback(data)``, or, when
        ``PDTM_SERVO=compiled`` (the launcher sets it only where a compiled loop runs the process's nodes), the
        compiled loop's alone (:func:`pdtm_ros.ros.rcl_direct.create_loop_subscription`: the same topic, type
        and QoS in the graph, never taken from by the executor; not in rclpy's lists, so in
        ``loop_subscriptions``, which cleanup destroys with the node's other entities)."""
        from pdtm_ros.ros.compiled import servo_path

        if servo_path() == "compiled":
            from pdtm_ros.ros.rcl_direct import create_loop_subscription

            sub = create_loop_subscription(self, msg_type, topic, self.servo_qos)
            self.loop_subscriptions.append(sub)
            return sub
        return self.create_subscription(msg_type, topic, callback, self.servo_qos, raw=True)

    def recorder_reads(self, topic: str) -> int:
        """1 if the rig's recorder reads ``topic`` (a reader to wait for), else 0 (interfaces.recorder_reads)."""
        return recorder_reads(self.cfg, topic)

    def lab_time(self) -> float:
        """s since this node started its test (real clock: the lab time fault windows refer to)."""
        return time.monotonic() - self.t_start

    def servo_driver(self, tick=None, **options) -> Lockstep | DeadlineLoop:
        """This node's servo loop in its clock mode, chosen here once: the lockstep (sim) or the deadline loop
        (real, ``options`` of :class:`~pdtm_ros.core.servo_driver.DeadlineLoop`), calling ``tick(k)``; a stop
        ends a real-clock poll between two ticks."""
        return driver_for(self.cfg.shared["clock_mode"], self.ticks.rate, tick,
                          stopped=lambda: self.stop_reason is not None, **options)

    def start(self) -> Iterator[float]:
        """The node's start-up checks, a generator (the activation; :meth:`advance_activation`): ``yield s`` to
        be looked at again after s of spinning; subclasses wait for their peers here (``yield from
        self.wait_for_peers(...)``).  When it ends the node announces itself ready."""
        yield from ()

    def attend(self) -> float:
        """The work of :meth:`Publishing.attend`; and a compiled servo loop that ended by itself ends the
        node with its reason."""
        if self.compiled is not None and self.stop_reason is None and (why := self.compiled.failure()):
            self.abort(why)
        return super().attend()

    def shutdown(self) -> None:
        """Publish the final report on /diagnostics (what was published, timing figures) and make sure
        the readers have it before the node goes away (a compiled servo loop stopped first)."""
        if self.compiled is not None:
            self.compiled.stop()
        deadline = time.monotonic() + 3.0  # first let the readers (the recorder) take what is still in flight
        for pub in self.publishers:
            if pub is not self._diag_pub and time.monotonic() < deadline:
                left = rclpy.duration.Duration(seconds=max(deadline - time.monotonic(), 0.0))
                if not pub.wait_for_all_acked(timeout=left):
                    self.get_logger().warning(f"{pub.topic_name}: not acknowledged by every reader within 3 s")
        level = 2 if self.failed else 0
        self.diagnostics(level, f"stopped: {self.stop_reason}", self.report_figures())
        if not self._diag_pub.wait_for_all_acked(timeout=rclpy.duration.Duration(seconds=0.5)):
            # usual when a reader has already left (nodes stop one after the other); the recorder,
            # which stops last, compares the counts and reports any message it did not get
            self.get_logger().debug("final diagnostics not acknowledged by every reader within 0.5 s")

    def announce_ready(self) -> None:
        self._ready_pub.publish(String(data=self.get_name()))

    def now_stamp(self) -> Time:
        return self.get_clock().now().to_msg()

    def now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def abort(self, reason: str) -> None:
        """Stop with an error (non-zero exit), saying why on the log and on /diagnostics."""
        self.get_logger().error(reason)
        self.failed = True
        self.stop(reason)

    def wait_until(self, predicate: Callable[[], bool], timeout: float, describe: Callable[[], str]) -> Iterator[float]:
        """Steps of an activation until ``predicate()`` (PeerError after ``timeout`` s, saying ``describe()``)."""
        deadline = time.monotonic() + timeout
        while not predicate():
            if self.stop_reason is not None:
                raise Stopped(self.stop_reason)
            if time.monotonic() > deadline:
                raise PeerError(f"{self.get_name()}: {describe()} after {timeout:.0f} s; start every rig node "
                                "(pdtm rig starts them all) with the same ROS_DOMAIN_ID")
            yield 0.02

    def params(self) -> dict:
        return self.cfg.node(self.section)

    def diagnostics(self, level: int, message: str, values: dict) -> None:
        values = {**values, "operator requests refused": self.authority.refused}
        st = DiagnosticStatus(level=bytes([level]), name=self.get_name(), message=message,
                              hardware_id="pdtm_ros")
        st.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [st]
        self._diag_pub.publish(arr)

    def figures(self) -> dict:
        """Figures so far, for /diagnostics (counts of what was published, timing): every second while
        the node runs, and once more when it stops."""
        if self.compiled is not None:
            self.compiled.sync()
        figures = self.publishing_figures()
        figures[PROCESS_CPU] = round(time.process_time(), 3)  # (a container's nodes: their process's, each)
        if self.compiled is not None:
            figures[SERVO_LOOP] = self.compiled.name
        return figures

    def stop(self, reason: str) -> None:
        self.stop_reason = reason

    def wait_for_peers(self, publishers, subscriptions, timeout: float) -> Iterator[float]:
        """Steps of an activation until every (publisher, wanted subscriber count) and (subscription, wanted publisher count)
        is matched; ConfigError-style message naming what is missing after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        next_note = time.monotonic() + 10.0
        while True:
            missing = [f"{p.topic_name} (subscribers {subscribers(p)}/{n})" for p, n in publishers if subscribers(p) < n]
            missing += [f"{s.topic_name} (publishers {self.count_publishers(s.topic_name)}/{n})"
                        for s, n in subscriptions if self.count_publishers(s.topic_name) < n]
            if not missing:
                return
            if time.monotonic() > next_note:
                self.get_logger().info(f"waiting for peers: {', '.join(missing)}")
                next_note += 10.0
            if self.stop_reason is not None:
                raise Stopped(self.stop_reason)
            if time.monotonic() > deadline:
                raise PeerError(f"{self.get_name()}: peers missing after {timeout:.0f} s: {', '.join(missing)}; "
                                "start the other rig nodes (pdtm rig starts them all) with the same "
                                "ROS_DOMAIN_ID and ROS_AUTOMATIC_DISCOVERY_RANGE")
            yield 0.05

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end and self.stop_reason is None:
            self.executor_.spin_once(timeout_sec=min(0.01, max(end - time.monotonic(), 0.0)))


def subscribers(pub) -> int:
    """Subscriptions a publisher reaches: those DDS matched, and its container siblings' (ros/intra_process.py)."""
    return pub.get_subscription_count() + len(getattr(pub, "local_readers", ()))


def as_array(values) -> np.ndarray:
    return np.asarray(values, dtype=float)
