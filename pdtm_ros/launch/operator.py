"""The operator's commands for a running rig: ``pdtm pause | resume | reset | estop | status | lifecycle``.

Each is a small rclpy client in the rig's DDS domain (read from ``OUT/ros_domain_id``, which
``pdtm rig`` writes, or given with ``--domain`` / ``ROS_DOMAIN_ID``), with the rig's conventions:
localhost discovery and the loopback-only Fast DDS profile unless the user set them.  Pause, resume and
reset carry the rig's operator token (``OUT/operator_token``, see :mod:`pdtm_ros.ros.safety`), and so do the
lifecycle transitions that change the test (activate, deactivate, cleanup); an e-stop and a status need none.
"""
from __future__ import annotations

import os
import secrets
import time
import uuid
from pathlib import Path

from pdtm_ros.params.config import ConfigError

DOMAIN_FILE = "ros_domain_id"
RESEND = 2.0  # s without an answer before an operator request is sent again (the same request)


def write_token(out: Path) -> Path:
    """A fresh random operator token for the rig writing to ``out``: ``out/operator_token``, mode 0600,
    written under a temporary name (created 0600) and renamed."""
    from pdtm_ros.interfaces import TOKEN_FILE

    path = Path(out) / TOKEN_FILE
    tmp = path.with_name(path.name + ".partial")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(secrets.token_urlsafe(32) + "\n")
    os.replace(tmp, path)
    return path.resolve()


def operator_token(run: str | None) -> str:
    """The operator token of the rig RUN (``RUN/operator_token``), else the file ``PDTM_OPERATOR_TOKEN_FILE``
    names (as the rig's own processes have it)."""
    from pdtm_ros.interfaces import TOKEN_ENV, TOKEN_FILE

    if run:
        path = Path(run) / TOKEN_FILE
    elif os.environ.get(TOKEN_ENV):
        path = Path(os.environ[TOKEN_ENV])
    else:
        raise ConfigError(f"pause, resume and reset need the rig's operator token: give the rig's output directory "
                          f"RUN (pdtm rig writes RUN/{TOKEN_FILE}) or set {TOKEN_ENV} to that file")
    try:
        token = path.read_text().strip()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the operator token ({exc.strerror}); the rig writes it at start "
                          "and only its user may read it") from None
    if not token:
        raise ConfigError(f"{path}: empty; it should hold the rig's operator token")
    return token


class OperatorError(RuntimeError):
    """The rig did not answer, or refused."""


def rig_domain(run: str | None, domain: int | None) -> str:
    """The ROS_DOMAIN_ID of the rig to talk to."""
    if domain is not None:
        if not 0 <= domain <= 232:
            raise ConfigError(f"--domain {domain}: a ROS_DOMAIN_ID lies in 0..232")
        return str(domain)
    if run:
        path = Path(run) / DOMAIN_FILE
        if not path.is_file():
            raise ConfigError(f"{run}: no {DOMAIN_FILE} file there; give the output directory of a running "
                              "`pdtm rig` (or --domain N)")
        return path.read_text().strip()
    if os.environ.get("ROS_DOMAIN_ID"):
        return os.environ["ROS_DOMAIN_ID"]
    raise ConfigError("which rig? give its output directory (pdtm rig writes OUT/ros_domain_id), "
                      "--domain N, or set ROS_DOMAIN_ID")


class Operator:
    """One rclpy node in the rig's domain for the operator's requests."""

    def __init__(self, domain: str, timeout: float = 10.0):
        from pdtm_ros.platform.dds import (LOCALHOST_PROFILE, PROFILE_VARS, keep_dds_local, udp_only_profile,
                                        use_derived_profile)

        os.environ["ROS_DOMAIN_ID"] = domain
        keep_dds_local()
        import rclpy
        from rclpy.experimental import EventsExecutor

        self.rclpy = rclpy
        self.domain, self.timeout = domain, timeout
        self.owns_rclpy = not rclpy.ok()  # (in a process that already runs rclpy, e.g. the console: its own node)
        profile = None
        if self.owns_rclpy and os.environ.get(PROFILE_VARS[0]) == str(LOCALHOST_PROFILE):
            # this process's participant over UDP loopback only (platform/dds.udp_only_profile: no shared-memory
            # port a killed node left); the file goes once the participant has read it
            profile = use_derived_profile(os.environ, udp_only_profile, "pdtm-operator-")
        try:
            if self.owns_rclpy:
                rclpy.init(args=[], signal_handler_options=rclpy.SignalHandlerOptions.NO)
            self.node = rclpy.create_node(f"pdtm_operator_{os.getpid()}_{id(self) & 0xffff:x}")
        finally:
            if profile is not None:
                profile.unlink(missing_ok=True)
                for var in PROFILE_VARS:
                    os.environ[var] = str(LOCALHOST_PROFILE)
        self.executor = EventsExecutor()
        self.executor.add_node(self.node)
        self._clients: dict = {}  # service name -> client (lifecycle_client)
        self.meanwhile = None  # () -> None: what the process does too while it waits (the launcher's watcher)
        self._diagnostics: dict | None = None  # node -> its /diagnostics statuses (heard)

    def close(self) -> None:
        self.node.destroy_node()
        if self.owns_rclpy:
            self.rclpy.shutdown()

    def act(self, command: str, token: str | None = None, reason: str = "") -> tuple[bool, str]:
        """One operator command, as `pdtm COMMAND` does it (and the console's buttons): ``status``, ``estop``
        (``reason``), or ``pause`` / ``resume`` / ``reset`` with the operator ``token``.  (success, message);
        OperatorError when the rig does not answer."""
        from pdtm_ros.interfaces import S_PAUSE, S_RESET, S_RESUME

        if command == "status":
            return True, "\n".join(self.status())
        if command == "estop":
            return True, self.estop(reason)
        return self.call({"pause": S_PAUSE, "resume": S_RESUME, "reset": S_RESET}[command], token or "")

    def spin_until(self, done, seconds: float) -> bool:
        end = time.monotonic() + seconds
        while not done():
            if time.monotonic() > end:
                return False
            self.executor.spin_once(timeout_sec=0.05)
            if self.meanwhile is not None:
                self.meanwhile()
        return True

    def call(self, service: str, token: str) -> tuple[bool, str]:
        """Call an operator service of the rig with the operator token: (success, message)."""
        from pdtm_ros.ros.safety import REQUEST_ID_SEP, OperatorRequest

        client = self.node.create_client(OperatorRequest, service)
        if not self.spin_until(client.service_is_ready, self.timeout):
            raise OperatorError(f"nothing answers {service} on ROS_DOMAIN_ID {self.domain} within {self.timeout:g} s: "
                                "is the rig running (and, for reset, with the realistic AC)?")
        res = self.request(client, service,
                           OperatorRequest.Request(load_namespace=f"{token}{REQUEST_ID_SEP}{uuid.uuid4().hex}"))
        return res.success, res.message

    def request(self, client, service: str, request, gone=None):
        """``request``'s answer from ``client``'s service (ready): the same request (its token and request id)
        again every RESEND s until one is answered: DDS may lose an answer (ros/safety.operator_service), and
        the rig answers a request sent again as it did the first.  None once ``gone()`` (the server's process
        ended: a shutdown's answer may go with it)."""
        return self.requests([(client, service, request, gone)])[0]

    def requests(self, calls: list) -> list:
        """:meth:`request` of each of ``calls`` [(client, service, request, gone)], all sent before any answer
        is awaited (their servers work on them side by side): the answers, in the order of ``calls``."""
        futures: list[list] = [[] for _ in calls]

        def answer(i):
            return next((f.result() for f in futures[i] if f.done()), None)

        def settled(i):
            gone = calls[i][3]
            return answer(i) is not None or (gone is not None and gone())

        end = time.monotonic() + self.timeout
        while not all(settled(i) for i in range(len(calls))):
            if time.monotonic() > end:
                late = ", ".join(calls[i][1] for i in range(len(calls)) if not settled(i))
                raise OperatorError(f"{late} did not answer within {self.timeout:g} s")
            for i, (client, _service, request, _gone) in enumerate(calls):
                if not settled(i):
                    futures[i].append(client.call_async(request))
            self.spin_until(lambda: all(settled(i) for i in range(len(calls))),
                            min(RESEND, max(end - time.monotonic(), 0.0)))
        return [answer(i) for i in range(len(calls))]

    # -- managed nodes: the standard lifecycle services (docs/lifecycle-design.md) ----------------------------
    def lifecycle_client(self, srv_type, node: str, name: str, gone=None):
        """A ready client of ``node``'s lifecycle service ``name`` (made once); NodeMissing if nothing answers
        in time, or once ``gone()``."""
        from pdtm_ros.interfaces import lifecycle_name

        service = lifecycle_name(node, name)
        client = self._clients.get(service)
        if client is None:
            client = self._clients[service] = self.node.create_client(srv_type, service)
        if not self.spin_until(lambda: client.service_is_ready() or (gone is not None and gone()), self.timeout) \
                or not client.service_is_ready():
            raise NodeMissing(f"no node '{node}' answers {service} on ROS_DOMAIN_ID {self.domain} within "
                              f"{self.timeout:g} s: is the rig running it? (pdtm lifecycle RUN lists the lab's "
                              "nodes there and their states)")
        return client

    def lifecycle_state(self, node: str, gone=None) -> str:
        """``node``'s state now (its ~/get_state); ``finalized`` once ``gone()`` (its process ended meanwhile,
        e.g. a short test over before the answer: it has left the graph)."""
        from lifecycle_msgs.srv import GetState

        try:
            client = self.lifecycle_client(GetState, node, "get_state", gone)
        except NodeMissing:
            if gone is not None and gone():
                return "finalized"
            raise
        got = self.request(client, f"/{node}/get_state", GetState.Request(), gone)
        return "finalized" if got is None else got.current_state.label

    def lifecycle_states(self, expected: list[str] = ()) -> list[tuple[str, str]]:
        """(node, state) of every lab node in the rig's graph, once the ``expected`` ones (ROS names) are
        there too (within the timeout); NodeMissing if there is none."""
        from pdtm_ros.interfaces import LAB_NODES

        def present():
            return [n for n in LAB_NODES if n in {name for name, _ns in self.node.get_node_names_and_namespaces()}]

        if not self.spin_until(lambda: bool(present()), self.timeout):
            raise NodeMissing(f"no lab node on ROS_DOMAIN_ID {self.domain} within {self.timeout:g} s: is the rig "
                              "running? (pdtm rig writes RUN/ros_domain_id)")
        self.spin_until(lambda: set(expected) <= set(present()), self.timeout)  # (the rest of the graph)
        self.spin_until(lambda: False, 0.5)
        return [(n, self.lifecycle_state(n)) for n in present()]

    def heard(self, node: str) -> list:
        """``node``'s /diagnostics statuses heard so far (one reader for every node, made at the first call)."""
        if self._diagnostics is None:
            from diagnostic_msgs.msg import DiagnosticArray

            from pdtm_ros.interfaces import T_DIAGNOSTICS
            from pdtm_ros.ros.qos import STEP_QOS

            self._diagnostics = {}
            self.node.create_subscription(DiagnosticArray, T_DIAGNOSTICS, lambda m: [
                self._diagnostics.setdefault(st.name, []).append(st) for st in m.status], STEP_QOS)
        return self._diagnostics.setdefault(node, [])

    def lifecycle(self, node: str, transition: str, token: str | None, gone=None) -> tuple[bool, str]:
        """Ask ``node`` for ``transition`` by its ~/change_state (``token``: the operator's, in the request's
        label with a request id, for the transitions that need it; the launcher gives it for every one):
        (success, one line: the state it is in now, or why it refused: the node's reason from its
        /diagnostics).  ``gone()``: the node's process ended (a shutdown's answer may go with it)."""
        ok, line, _state = self.lifecycle_all([(node, gone)], transition, token)[0]
        return ok, line

    def lifecycle_all(self, nodes: list, transition: str, token: str | None) -> list[tuple[bool, str, str]]:
        """:meth:`lifecycle` of each of ``nodes`` [(node, gone)], every request sent before any answer is
        awaited (the nodes' processes take the transition side by side): (success, the line, the state the
        node is in after it, by its get_state), in the order of ``nodes``."""
        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState

        from pdtm_ros.ros.safety import REQUEST_ID_SEP

        heard = [self.heard(node) for node, _gone in nodes]  # each node's reason when it refuses
        clients = [self.lifecycle_client(ChangeState, node, "change_state", gone) for node, gone in nodes]
        self.spin_until(lambda: all(heard), self.timeout)  # (their reports reach this reader: a refusal will too)
        before = [len(h) for h in heard]

        def request():
            label = f"{transition}{REQUEST_ID_SEP}{token}{REQUEST_ID_SEP}{uuid.uuid4().hex}" if token else transition
            return ChangeState.Request(transition=Transition(label=label))

        answers = self.requests([(client, f"/{node}/change_state", request(), gone)
                                 for client, (node, gone) in zip(clients, nodes)])
        out = []
        for (node, gone), got, said, n0 in zip(nodes, answers, heard, before):
            ok = got is None and transition == "shutdown" or got is not None and got.success

            def reason(said=said, n0=n0):
                return next((st.message for st in said[n0:] if "refused" in st.message), None)

            if not ok:
                self.spin_until(lambda: reason() is not None, self.timeout)
            if ok and transition == "shutdown":  # (finalized, the node stops and leaves the graph)
                out.append((True, f"{node}: shutdown done; {node} stops", "finalized"))
                continue
            state = self.lifecycle_state(node, gone)
            out.append((True, f"{node}: {transition} done; {node} is {state}", state) if ok else
                       (False, f"{node}: {reason() or transition + ' refused'}; {node} is {state}", state))
        return out

    def latched(self, topic: str, settle: float = 0.3) -> list:
        """The messages a latched DiagnosticArray topic holds: its history arrives as one burst once the
        first message is in, so collect for ``settle`` s more; empty if no writer turns up in time."""
        from diagnostic_msgs.msg import DiagnosticArray

        from pdtm_ros.ros.qos import LATCHED_QOS

        got: list = []
        sub = self.node.create_subscription(DiagnosticArray, topic, got.append, LATCHED_QOS)
        end = time.monotonic() + self.timeout
        if self.spin_until(lambda: self.node.count_publishers(topic) > 0, self.timeout) and \
                self.spin_until(lambda: bool(got), max(end - time.monotonic(), 0.0)):
            self.spin_until(lambda: False, settle)
        self.node.destroy_subscription(sub)
        return got

    def status(self) -> list[str]:
        """Lines: the PDTC's test status and the AC's interlock, as the rig has them now."""
        from pdtm_ros.interfaces import T_INTERLOCK, T_STATUS
        from pdtm_ros.ros.codecs import decode_interlock, decode_test_status

        lines = []
        status = self.latched(T_STATUS)
        if status:
            st = decode_test_status(status[-1])
            lines.append(f"pdtc: {st.status}, step {st.step}/{st.steps}: {st.detail}")
        else:
            raise OperatorError(f"no PDTC status on ROS_DOMAIN_ID {self.domain} within {self.timeout:g} s: "
                                "is the rig running?")
        locks = [s for s in (decode_interlock(m) for m in self.latched(T_INTERLOCK)) if s]
        if locks:
            lock = locks[-1]
            lines.append(f"interlock: {'armed' if lock.armed else 'TRIPPED'}, {lock.trips} trip(s)"
                         + (f": {lock.detail}" if lock.detail else ""))
        return lines

    def estop(self, reason: str) -> str:
        """Send an e-stop on /pdtm/estop and wait for the interlock (ideal AC: the PDTC) to confirm it."""
        from diagnostic_msgs.msg import DiagnosticArray
        from std_msgs.msg import String

        from pdtm_ros.interfaces import T_ESTOP, T_INTERLOCK, T_STATUS
        from pdtm_ros.ros.codecs import decode_interlock, decode_test_status
        from pdtm_ros.ros.qos import LATCHED_QOS, STEP_QOS

        locks: list = []  # the interlock's states in order (the latched history first)
        paused: list[str] = []

        def on_status(msg):
            st = decode_test_status(msg)
            if st.status == "paused" and "e-stop" in st.detail:
                paused.append(st.detail)

        pub = self.node.create_publisher(String, T_ESTOP, STEP_QOS)
        self.node.create_subscription(DiagnosticArray, T_INTERLOCK,
                                      lambda m: locks.append(decode_interlock(m)), LATCHED_QOS)
        self.node.create_subscription(DiagnosticArray, T_STATUS, on_status, LATCHED_QOS)
        def heard_by_a_controller() -> bool:  # (the recorder listens too; the e-stop is for the AC / PDTC)
            return any(i.node_name in ("actuator_controller", "pdtc")
                       for i in self.node.get_subscriptions_info_by_topic(T_ESTOP))

        if not self.spin_until(heard_by_a_controller, self.timeout):
            raise OperatorError(f"no controller (actuator_controller, pdtc) listens on {T_ESTOP} on ROS_DOMAIN_ID "
                                f"{self.domain} within {self.timeout:g} s: is the rig running?")
        self.spin_until(lambda: False, 0.5)  # the latched history first
        before = locks[-1] if locks else None
        paused.clear()
        pub.publish(String(data=reason))
        readers = pub.get_subscription_count()

        def confirmed() -> bool:
            if paused:
                return True
            last = locks[-1] if locks else None
            return last is not None and not last.armed and (before is None or not before.armed
                                                            or last.trips > before.trips)

        if not self.spin_until(confirmed, self.timeout):
            gone = "" if heard_by_a_controller() else \
                "; the rig's controllers have left the graph meanwhile: did its test end (pdtm status, result.json)?"
            raise OperatorError(f"e-stop sent to {readers} node(s) but nothing confirmed it within "
                                f"{self.timeout:g} s{gone}")
        if paused:
            return f"the PDTC holds: {paused[-1]}"
        return f"interlock tripped: {locks[-1].detail}"


class NodeMissing(OperatorError):
    """The node asked for is not in the rig's graph (a user error: exit 2)."""


def lifecycle_command(opts) -> int:
    """`pdtm lifecycle RUN [NODE] [TRANSITION|get]`: a lab node's state, or one transition by the standard
    lifecycle services; without NODE every lab node's state.  Exit 0 done, 1 refused, 2 no such run or node."""
    import sys

    from pdtm_ros.interfaces import LAB_NODES, TOKEN_TRANSITIONS, TRANSITIONS, ros_node_name

    if opts.node is not None and opts.node not in LAB_NODES:
        raise ConfigError(f"no lab node '{opts.node}'; choose from {', '.join(LAB_NODES)}")
    node = None if opts.node is None else ros_node_name(opts.node)  # (site_server: the graph's pdtc)
    transition = opts.transition or "get"
    if transition not in (*TRANSITIONS, "get"):
        raise ConfigError(f"{transition!r} is no transition; choose from {', '.join(TRANSITIONS)} "
                          "or get")
    if opts.node is None and transition != "get":
        raise ConfigError(f"{transition} needs a NODE (pdtm lifecycle RUN NODE {transition})")
    domain = rig_domain(opts.run, opts.domain)
    token = operator_token(opts.run) if transition in TOKEN_TRANSITIONS else None
    op = Operator(domain, opts.timeout)
    try:
        if opts.node is None:
            # the rig's nodes, by the logs it writes (RUN/logs/<node>.log): the listing waits for each of them
            logs = Path(opts.run) / "logs"
            expected = [ros_node_name(n) for n in LAB_NODES if (logs / f"{n}.log").is_file()]
            lines = [f"{n}: {state}" for n, state in op.lifecycle_states(expected)]
            ok, message = True, "\n".join(lines)
        elif transition == "get":
            ok, message = True, f"{opts.node}: {op.lifecycle_state(node)}"
        else:
            ok, message = op.lifecycle(node, transition, token)
    except NodeMissing as exc:
        print(f"pdtm lifecycle: error: {exc}", file=sys.stderr)
        return 2
    except OperatorError as exc:
        print(f"pdtm lifecycle: error: {exc}", file=sys.stderr)
        return 1
    finally:
        op.close()
    for line in message.splitlines():
        print(f"pdtm lifecycle: {line}", file=sys.stdout if ok else sys.stderr)
    return 0 if ok else 1


def operator_command(opts) -> int:
    """`pdtm pause | resume | reset | estop | status` with its options ``opts``: one request to a running rig."""
    import sys

    domain = rig_domain(opts.run, opts.domain)
    token = operator_token(opts.run) if opts.command in ("pause", "resume", "reset") else None
    op = Operator(domain, opts.timeout)
    try:
        ok, message = op.act(opts.command, token, getattr(opts, "reason", ""))
    except OperatorError as exc:
        print(f"pdtm {opts.command}: error: {exc}", file=sys.stderr)
        return 1
    finally:
        op.close()
    if opts.command == "status":
        message = "\n".join(f"pdtm status: {line}" for line in message.splitlines())
        print(message)
        return 0
    print(f"pdtm {opts.command}: {message}", file=sys.stdout if ok else sys.stderr)
    return 0 if ok else 1
