"""What every compiled servo loop does on rcl (numba nopython, nogil): publish a servo message with the nodes'
back-pressure rule, take the message of a given tick from a loop subscription, and the status words
(int64) these calls report in, which each loop's Python side reads.

Status words shared by the loops (a loop's own words follow from :data:`FIRST_FREE`): :data:`K` the tick
the loop is at, :data:`CODE` why it returned (:data:`OK` ... :data:`READER_STUCK`), :data:`DETAIL` (the
tick of a message out of turn, the rcl return code, the word of the publisher whose reader is stuck),
:data:`BLOCKED` publishes a full reader blocked (and offered again).

Stop flags (uint8): ``stop[0]`` ends a loop (code :data:`STOPPED`); any other element set makes it return to
Python with the code unchanged (a request that Python must serve between ticks).  Either ends a wait: the
loop's guard condition, triggered with the flag, wakes it.
"""
from __future__ import annotations

import math
import threading

import numba
import numpy as np
from rclpy.guard_condition import GuardCondition

from pdtm_ros.core import servo_driver
from pdtm_ros.core.jit_cache import load_numba
from pdtm_ros.ros import rcl_direct as rcl
from pdtm_ros.ros.compiled import cdr

load_numba()  # (the core's kernels are typed as their compiled functions, the core's cache locator is in)

WAIT_NS = 200_000_000  # one rcl_wait at most (ns): the stop flags are read at least this often
BLOCKED_TRY_S = 0.1  # Fast DDS's max_blocking_time: how long one publish to a full reader blocks (s)

# status words
K, CODE, DETAIL, BLOCKED = 0, 1, 2, 3
FIRST_FREE = 4
# codes (status[CODE])
OK, STOPPED, OUT_OF_TURN, LAYOUT, RCL_ERROR, READER_STUCK = 0, 1, 2, 3, 4, 5

CLOCK_MONOTONIC = 1  # (linux/time.h: the clock of Python's time.monotonic)
_ext_clock_gettime = numba.types.ExternalFunction("clock_gettime", numba.types.int32(numba.types.int32,
                                                                                    numba.types.uintp))

# the servo grid's tick <-> stamp (ns) rules of the Python path, compiled from their one source
tick_ns = numba.njit(nogil=True, cache=True)(servo_driver.tick_ns)
tick_of_ns = numba.njit(nogil=True, cache=True)(servo_driver.tick_of_ns)


@numba.njit(nogil=True, cache=True)
def monotonic_ns(ts):
    """libc's clock_gettime(CLOCK_MONOTONIC) in ns, the clock of Python's ``time.monotonic`` (``ts``: int64[2],
    the ``struct timespec`` it fills)."""
    _ext_clock_gettime(CLOCK_MONOTONIC, ts.ctypes.data)
    return ts[0] * 1_000_000_000 + ts[1]


def publish_tries(peer_timeout: float) -> int:
    """Publishes offered to a reader a whole history behind before it counts as stuck: ``peer_timeout`` s of
    Fast DDS's blocking tries (the nodes' rule, ros/publishing.py)."""
    return max(math.ceil(peer_timeout / BLOCKED_TRY_S), 1)


@numba.njit(nogil=True, cache=True)
def send(pub, msg, status, word, tries):
    """Publish the message at ``msg``; a reader a whole history behind (sim clock's KEEP_ALL) makes it fail
    after blocking: offered again up to ``tries`` times (the node's back-pressure rule, ros/publishing.py).
    True if it went out (``status[word]`` counts it); else code READER_STUCK, DETAIL ``word``."""
    for _ in range(tries):
        if rcl.publish(pub, msg) == 0:
            status[word] += 1
            return True
        rcl.reset_error()
        status[BLOCKED] += 1
    status[CODE] = READER_STUCK
    status[DETAIL] = word
    return False


@numba.njit(nogil=True, cache=True)
def encode_send(pub, msg, lay, stamp, p, v, e, status, word, tries, scratch):
    """The message of layout ``lay`` (template, mask, offsets) stamped ``stamp`` (ns) with position ``p`` m,
    velocity ``v`` m/s, effort ``e`` (N or A) into the serialized message ``msg``, then :func:`send`."""
    template, offsets = lay[0], lay[2]
    buf = rcl.message_buffer(msg)
    cdr.encode(buf, template, stamp, offsets, p, v, e, scratch)
    rcl.set_message_length(msg, template.shape[0])
    return send(pub, msg, status, word, tries)


@numba.njit(nogil=True, cache=True)
def take_in_turn(io, lay, status, stop, rate, want):
    """Take the oldest message of the loop subscription ``io[1][0]`` into the serialized message ``io[3]``,
    waiting for one (woken by the guard conditions ``io[2]``): True if it is of layout ``lay`` and stamped
    with tick ``want`` (its bytes: ``rcl.message_bytes(io[3])``).  False: a stop flag (module doc), or a
    code in ``status`` (LAYOUT; OUT_OF_TURN with the tick it has in DETAIL; RCL_ERROR)."""
    ws, subs, guards, msg_in, info = io[0], io[1], io[2], io[3], io[4]
    template, mask = lay[0], lay[1]
    while True:
        ret = rcl.take(subs[0], msg_in, info)
        if ret == 0:
            data = rcl.message_bytes(msg_in)
            if not cdr.matches(data, data.shape[0], template, mask):
                status[CODE] = LAYOUT
                return False
            got = tick_of_ns(cdr.get_stamp(data), rate)
            if got != want:
                status[CODE] = OUT_OF_TURN
                status[DETAIL] = got
                return False
            return True
        if ret != rcl.RCL_RET_SUBSCRIPTION_TAKE_FAILED:
            rcl.reset_error()
            status[CODE] = RCL_ERROR
            status[DETAIL] = ret
            return False
        if stop[0]:
            status[CODE] = STOPPED
            return False
        for i in range(1, stop.shape[0]):
            if stop[i]:
                return False
        ret = rcl.wait_guarded(ws, subs, guards, WAIT_NS)
        if ret != 0 and ret != rcl.RCL_RET_TIMEOUT:
            rcl.reset_error()
            status[CODE] = RCL_ERROR
            status[DETAIL] = ret
            return False


def layout(wire) -> tuple:
    """(template, mask, offsets) of a :class:`~pdtm_ros.ros.servo_cdr.JointStateWire`, as the kernels take it."""
    lay = cdr.wire_layout(wire)
    return lay.template, lay.mask, lay.offsets


class CompiledLoop:
    """The Python side every compiled servo loop shares: the start-up check of rcl, the loop's rcl objects (a
    wait set on its one loop subscription ``sub`` and a guard condition that ends its waits, a message in and
    out, the message info; ``io``: their addresses, as :func:`take_in_turn` takes them), the publishers
    ``pubs`` (rclpy's, their handles held until :meth:`close`), the status words and stop flags, and the
    thread (:meth:`start` to :meth:`stop`; :meth:`failure` says why it ended by itself).

    A loop subclasses it with ``_run`` (the thread's body), ``sync`` (its counters into the nodes' figures)
    and ``_failure(code, detail, k)`` (the reason of a code of its own); ``published`` is the status word
    of the first publisher's count (one word per publisher, in ``pubs``' order)."""

    name = "compiled servo loop"

    def __init__(self, node, sub, pubs, words: int, published: int, flags: int = 1):
        # RclMismatch: one line naming what differs.  (No loopback through the node: a container's participant
        # ignores its own endpoints; test/test_rcl_direct.py runs it.)
        rcl.check(context=node.context)
        self.node = node
        self.status = np.zeros(words, dtype=np.int64)
        self.flags = np.zeros(flags, dtype=np.uint8)  # stop flags (module doc)
        self.published = published
        self.guard = GuardCondition(None, None, context=node.context)  # wakes the loop's wait (no executor's)
        self.wait_set = rcl.WaitSet([sub], [self.guard], context=node.context)
        self.msg_in, self.msg_out, self.info = rcl.SerializedMessage(), rcl.SerializedMessage(), rcl.MessageInfo()
        ws = self.wait_set
        self.io = (ws.address, ws.subscriptions, ws.guard_conditions, self.msg_in.address, self.info.address,
                   self.msg_out.address)
        self.topics = tuple(p.topic_name for p in pubs)
        self.pubs = np.array([p.handle.pointer for p in pubs], dtype=np.uint64)
        self._held = [p.handle for p in pubs]
        for handle in self._held:
            handle.__enter__()  # (rclpy defers their destruction until the loop has stopped)
        self.rate = float(node.ticks.rate)
        self.tries = publish_tries(node.peer_timeout)
        self.thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self._synced = np.zeros(words, dtype=np.int64)

    def start(self) -> None:
        """The loop runs in its thread from now on (the GIL is released inside its compiled calls)."""
        self.thread = threading.Thread(target=self._guarded, name=self.name, daemon=True)
        self.thread.start()

    def _guarded(self) -> None:
        try:
            self._run()
        except BaseException as exc:  # (reported by failure(); the node aborts with it)
            self.error = exc
            self.status[CODE] = RCL_ERROR

    def _run(self) -> None:
        raise NotImplementedError

    def _failure(self, code: int, detail: int, k: int) -> str:
        raise NotImplementedError

    def sync(self) -> None:
        raise NotImplementedError

    @property
    def running(self) -> bool:
        return self.thread is not None and self.thread.is_alive()

    def failure(self) -> str | None:
        """Why the loop ended by itself (None: it runs, was never started, or was asked to stop)."""
        if self.thread is None or self.running:
            return None
        code, detail, k = (int(w) for w in self.status[[CODE, DETAIL, K]])
        if code in (OK, STOPPED) and self.error is None:
            return None
        if self.error is not None:
            return f"the {self.name} failed at tick {k}: {type(self.error).__name__}: {self.error}"
        if code == RCL_ERROR:
            return f"the {self.name}: rcl returned {detail} at tick {k}"
        if code == READER_STUCK:
            return (f"{self.node.get_name()}: a reader of {self.topics[detail - self.published]} took no sample for "
                    f"{self.node.peer_timeout:.0f} s; is a node stalled?")
        return self._failure(code, detail, k)

    def stop(self) -> None:
        """End the loop between two ticks (or in a wait) and wait for its thread."""
        self.flags[0] = 1
        if self.thread is not None:
            self.guard.trigger()
            self.thread.join()
        self.sync()

    def close(self) -> None:
        """Release rcl's and rclpy's objects (after :meth:`stop`)."""
        if self.running:
            self.stop()
        self.wait_set.close()
        for m in (self.msg_in, self.msg_out):
            m.close()
        for handle in self._held:
            handle.__exit__(None, None, None)
        self._held = []
        self.guard.destroy()
