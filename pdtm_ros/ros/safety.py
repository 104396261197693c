"""Safety plumbing of the controller nodes: heartbeats, watchdogs, operator services.

The safety topics (``/pdtm/interlock``, ``/pdtm/estop``, ``/pdtm/heartbeat``) and the operator services
(``/pdtm/reset``, ``/pdtm/pause``, ``/pdtm/resume``), with their types, QoS and rates, are in the
contract's tables, docs/hardware.md ("Topics", "Services"; checked by test/test_contract.py).

Operator authorization: the three services carry the rig's operator token (a random per-run secret the
launcher writes to ``RUN/operator_token``, mode 0600, and names to every node in ``PDTM_OPERATOR_TOKEN_FILE``)
in the request's one string field; ``diagnostic_msgs/srv/AddDiagnostics`` is the carrier because it is the
standard service with exactly that shape (``string load_namespace`` → ``bool success``, ``string message``)
and ROS wheels cannot build a custom one.  A request without the token is answered ``success = false``,
"not authorized: ...", counted (``operator requests refused`` in the node's ``/diagnostics``) and logged.
An e-stop (a topic) needs no token: anyone may stop a test.  The lifecycle transitions that change the test
(activate, deactivate, cleanup) carry the token in their request's label and are checked, counted and
reported the same way (:func:`guard_transitions`, :func:`authorize`).

The interlock's state is :class:`pdtm_ros.core.step_protocol.Interlock`; its message form, with what it tells
the PDTC (which steps are complete; after a crash, whether the last command reached the AC), is
:mod:`pdtm_ros.ros.codecs`'s.
"""
from __future__ import annotations

import hmac
import os
import time
from typing import Callable

from diagnostic_msgs.srv import AddDiagnostics
from std_msgs.msg import String

from pdtm_ros.ros.message_checks import Rejects
from pdtm_ros.interfaces import LAB_NODES, T_HEARTBEAT, TOKEN_ENV
from pdtm_ros.ros.qos import STEP_QOS

OperatorRequest = AddDiagnostics  # the operator services' type: request ``load_namespace`` = the operator token


class HeartbeatMonitor:
    """The last heartbeat (monotonic s) of each watched node; :meth:`silent` lists those that stopped.
    ``peers`` empty: when :meth:`arm` is called (the test starts), every other node heard from by then and
    every node at the other end of the ``graph`` topics (``(published topics, subscribed topics)``: the nodes
    that publish what this node reads, those that read what it publishes; by then the graph has them all,
    the building starts tick 0 only when every node is ready, but on a loaded machine a peer's first
    heartbeat may still be on its way), but the recorder, which is off the loop and runs at a low priority.
    A peer not heard from yet counts from the arming."""

    def __init__(self, node, peers, timeout: float, unwatched=(),
                 graph: tuple[tuple[str, ...], tuple[str, ...]] = ((), ())):
        self.node = node
        self.timeout = float(timeout)
        self.own = node.get_name()
        self.unwatched = {self.own, "recorder", *unwatched}  # not watched when the peers are automatic
        self.auto = not peers
        self.graph = graph
        self.peers = set(peers)
        self.seen: dict[str, float] = {}
        self.armed_at: float | None = None
        self.longest = 0.0  # the longest silence of a watched peer seen at a check, s
        node.create_subscription(String, T_HEARTBEAT, self._beat, STEP_QOS)

    def _beat(self, msg: String) -> None:
        self.seen[msg.data] = time.monotonic()

    def arm(self) -> None:
        """Start watching (the test is under way); a peer not heard from yet counts from now."""
        if self.armed_at is None:
            self.armed_at = time.monotonic()
            if self.auto:
                self.peers = (set(self.seen) | self._graph_peers()) - self.unwatched

    def _graph_peers(self) -> set[str]:
        """The lab's nodes at the other end of the ``graph`` topics now (the ROS graph; a live view or a probe
        reading a servo topic is not a peer)."""
        reads, writes = self.graph
        infos = [i for t in reads for i in self.node.get_publishers_info_by_topic(t)]
        infos += [i for t in writes for i in self.node.get_subscriptions_info_by_topic(t)]
        return {i.node_name for i in infos} & set(LAB_NODES)

    def forget(self, name: str) -> None:
        self.peers.discard(name)

    def silent(self) -> list[tuple[str, float]]:
        """(node, s since its last heartbeat) of every watched node silent for longer than the timeout."""
        if self.armed_at is None:
            return []
        now = time.monotonic()
        ages = [(p, now - self.seen.get(p, self.armed_at)) for p in sorted(self.peers)]
        self.longest = max([self.longest] + [age for _p, age in ages])
        return [(p, age) for p, age in ages if age > self.timeout]

    def describe(self, silent: list[tuple[str, float]]) -> str:
        return ", ".join(f"no heartbeat from {p} for {age:.2f} s (limit {self.timeout:g} s)" for p, age in silent)

    def overdue(self) -> tuple[float, str] | None:
        """(s the longest silence is past the timeout, what) of the silent watched nodes, or None."""
        silent = self.silent()
        if not silent:
            return None
        return max(age for _p, age in silent) - self.timeout, self.describe(silent)


class WatchdogTimer:
    """Runs ``check`` every ``period`` s.  After the node itself was held up (more than three periods
    since the last run) one run is skipped, so that what arrived meanwhile is handled first and the
    node's own stall never reads as a silent peer; never two in a row, so that a node that is late all
    the time (a loaded machine) still checks every other run.  The node's stalls are counted and one
    longer than ``STALL_NOTE`` s goes on its log: a trip soon after one was judged on late data."""

    STALL_NOTE = 0.5  # s

    def __init__(self, node, period: float, check: Callable[[], None]):
        self.node, self.period, self.check = node, float(period), check
        self.last: float | None = None
        self.skipped = False
        self.stalls = 0  # runs more than three periods after the one before
        self.longest = 0.0  # the longest time between two runs, s
        node.create_timer(self.period, self._run)

    def _run(self) -> None:
        now = time.monotonic()
        gap = 0.0 if self.last is None else now - self.last
        self.last = now
        self.longest = max(self.longest, gap)
        late = gap > 3 * self.period
        self.stalls += int(late)
        if late and not self.skipped:
            self.skipped = True
            if gap > self.STALL_NOTE:
                self.node.get_logger().warning(
                    f"{self.node.get_name()} stood still {gap:.2f} s (its watchdogs check every {self.period:g} s; "
                    "a busy or stalled machine): they judge once what arrived meanwhile is handled")
            return
        self.skipped = False
        self.check()

    def figures(self) -> dict:
        return {"watchdog stalls": self.stalls, "longest watchdog gap s": self.longest}


class OperatorAuthority:
    """Who may pause, resume and reset: a request carrying the rig's operator token (the file named by
    ``PDTM_OPERATOR_TOKEN_FILE``, read once at start).  A node started without it authorizes nobody."""

    def __init__(self, node):
        self.node = node
        self.refused = 0  # requests answered "not authorized"
        path = os.environ.get(TOKEN_ENV, "")
        self.token: bytes | None = None
        self.missing = ""
        if not path:
            self.missing = (f"this node was started without {TOKEN_ENV} (pdtm rig sets it): set it to the rig's "
                            "operator token file and restart the node")
        else:
            try:
                self.token = open(path, "rb").read().strip() or None
            except OSError as exc:
                self.missing = f"this node could not read its operator token file {path} ({exc.strerror})"
            if self.token is None and not self.missing:
                self.missing = f"the operator token file {path} is empty"

    def refusal(self, token: str) -> str | None:
        """None if ``token`` is the rig's, else why not (no token value ever goes into the answer)."""
        if self.token is None:
            return self.missing
        if not token:
            return "the request carries no operator token (pdtm reads it from RUN/operator_token)"
        if not hmac.compare_digest(token.encode(), self.token):
            return "the request's operator token is not this rig's"
        return None


def authorize(node, authority: OperatorAuthority, name: str, token: str, figures=None) -> str | None:
    """None if ``token`` authorizes the request ``name`` (an operator service, or a lifecycle transition); else
    the answer's message "NAME not authorized: why", the refusal counted (``authority.refused``), logged and on
    ``node``'s /diagnostics at once (with ``figures()``, the node's figures by default)."""
    why = authority.refusal(token)
    if why is None:
        return None
    authority.refused += 1
    node.get_logger().warning(f"refused {name} (#{authority.refused}): not authorized: {why}")
    node.diagnostics(1, f"refused {name}: not authorized", {**(figures or node.figures)(), "detail": why})
    return f"{name} not authorized: {why}"


REQUEST_ID_SEP = "\n"  # the operator's client sends "TOKEN\nREQUEST-ID": a request sent again gets its first answer
ANSWERS_KEPT = 64  # answers remembered by request id, per service


def split_request(field: str) -> tuple[str, str | None]:
    """(token, request id or None) of an operator request's ``load_namespace``."""
    token, sep, request_id = field.rpartition(REQUEST_ID_SEP)
    return (token, request_id or None) if sep else (field, None)


def operator_service(node, name: str, handler: Callable[[], tuple[bool, str]], authority: OperatorAuthority):
    """An operator service (:data:`OperatorRequest`) whose answer is ``handler() -> (success, message)`` for a
    request with the operator token; any other is refused "not authorized: ...", counted and logged.

    A request that carries a request id (``split_request``) and was answered already gets that answer again,
    and nothing runs or is counted twice: a client whose answer DDS lost sends the same request again (a
    server may answer before it has matched the client's reply reader; under load that took longer than
    rmw_fastrtps waits for it, and the answer was gone)."""
    answers = Answers()

    def serve(request, response):
        token, request_id = split_request(request.load_namespace)

        def answer():
            refused = authorize(node, authority, name, token)
            return handler() if refused is None else (False, refused)

        response.success, response.message = answers.once(request_id, answer)
        return response

    return node.create_service(OperatorRequest, name, serve)


class Answers:
    """The answers of an operator service by request id (the last ANSWERS_KEPT): a request sent again is
    answered as the first time, and nothing runs or is counted twice."""

    def __init__(self):
        self.answered: dict[str, tuple] = {}

    def once(self, request_id: str | None, answer: Callable[[], tuple]) -> tuple:
        if request_id is not None and request_id in self.answered:
            return self.answered[request_id]
        got = answer()
        if request_id is not None:
            self.answered[request_id] = got
            while len(self.answered) > ANSWERS_KEPT:
                self.answered.pop(next(iter(self.answered)))
        return got


def transition_request(label: str) -> tuple[str, str, str | None]:
    """(transition label, token, request id or None) of a lifecycle ``ChangeState`` request's
    ``transition.label``: ``"activate\nTOKEN\nREQUEST-ID"`` from pdtm's operator; a standard client's label
    (or an empty one: it names the transition by id) carries no token."""
    name, sep, rest = label.partition(REQUEST_ID_SEP)
    return (name, *split_request(rest)) if sep else (name, "", None)


def guard_transitions(node, authority: OperatorAuthority) -> None:
    """Put the operator token in front of ``node``'s standard ``~/change_state`` (rclpy's lifecycle service):
    the transitions that change the test (interfaces.TOKEN_TRANSITIONS) need the rig's token in the request's
    label (:func:`transition_request`), checked, counted and reported by ``authority`` as the operator
    services' requests are; the others (configure, shutdown) need none, as an e-stop.  A request sent again
    with the same request id gets its first answer (:class:`Answers`)."""
    from pdtm_ros.interfaces import TOKEN_TRANSITIONS

    service = node._service_change_state
    standard = service.callback  # rclpy's: the transition by label or id, and its callbacks
    graph = {t[0]: t[1] for t in node._state_machine.transition_graph}  # transition id -> label
    answers = Answers()

    def serve(request, response):
        name, token, request_id = transition_request(request.transition.label)

        def answer() -> tuple[bool]:
            transition = name or graph.get(request.transition.id, "")
            if transition in TOKEN_TRANSITIONS and authorize(node, authority, f"{node.get_name()} {transition}", token,
                                                             node.report_figures):
                return (False,)
            request.transition.label = name
            return (bool(standard(request, response).success),)

        (response.success,) = answers.once(request_id, answer)
        return response

    service.callback = serve


class SafetyReporting:
    """Mixin for the controller nodes (before LabNode in the bases): malformed messages refused at the
    boundary are counted (``self.rejects``) and reported; the periodic "running" diagnostics say why
    while the test stands still (:meth:`trouble`: ERROR for a trip or a watchdog, WARN for an operator
    pause), and take level WARN once anything was refused."""

    def init_rejects(self) -> Rejects:
        self.rejects = Rejects(self._first_reject)
        return self.rejects

    def operator_services(self, handlers: dict[str, Callable[[], tuple[bool, str]]]) -> None:
        """The operator services this node offers ({service name: handler}), behind the node's operator token
        (``self.authority``, LabNode's: the same that guards its lifecycle transitions)."""
        for name, handler in handlers.items():
            operator_service(self, name, handler, self.authority)

    def _first_reject(self, topic: str, reason: str, detail: str) -> None:
        self.get_logger().warning(f"rejected a message on {topic} ({reason}): {detail}; further ones are counted")
        self.diagnostics(1, f"rejected {topic}: {reason}", {"detail": detail, **self.rejects.figures()})

    def trouble(self) -> tuple[int, str] | None:
        """(level, message) while the test stands still (tripped, paused), or None."""
        return None

    def diagnostics(self, level: int, message: str, values: dict) -> None:
        if message == "running":
            held = self.trouble()
            if held:
                level, message = max(level, held[0]), held[1]
            elif self.rejects.total:
                level, message = max(level, 1), "running; malformed messages rejected"
        super().diagnostics(level, message, values)
