"""The actuator controller's servo loop, compiled: the ``actuator_controller`` node alone in its process, its
servo ticks answered by one nopython thread on rcl (sim clock).

What the node does per DAQ sample k in Python (:mod:`pdtm_ros.nodes.actuator_controller`, through
:class:`~pdtm_ros.core.ac_sequencer.AcSequencer` and :class:`~pdtm_ros.core.interlocks.ServoGuard`), done here
with the same core kernels in the same order, so the bags are equal to the bit:

1. the DAQ sample of tick k (x_k m, f_k N), taken from ``/daq/measurement`` (the subscription only this loop
   reads, :func:`pdtm_ros.ros.rcl_direct.create_loop_subscription`), in turn and of the DAQ's layout;
2. the command d_k of the step's ramp + hold (:func:`~pdtm_ros.core.steps.step_command`);
3. eq. (1) with the interlock limits checked (:func:`~pdtm_ros.core.interlocks.checked_current`), or, tripped,
   eq. (1) on the hold law's target ramp (:func:`~pdtm_ros.core.controller.ac_current`);
4. the valve current u_k published on ``/ac/valve_current``, stamped with sample k's stamp.

The sequencer stays the one source of the step protocol, in Python, on this loop's thread: the loop runs
the ticks it hands out (:meth:`AcSequencer.block`: the active step's ticks left, or the hold's) and reports
them back (:meth:`AcSequencer.answered`: a limit exceeded trips the guard there, and the hold answers that
sample); a sample the sequencer must see (a step boundary: its verdict, then the wait for the next command;
the hold done: the wait for a reset) goes to the node's Python path (``on_sample``).  The node's events that
touch the sequencer (a command, an e-stop, the watchdog, a reset) are served on this thread too, between two
ticks (:meth:`CompiledAc.call`): they set a request flag and trigger the guard condition, which returns the
compiled loop to Python at once, also from its wait for a sample.  Counters and the tick live in
``status`` (int64), which the node's figures read (:meth:`CompiledAc.sync`).

Supported: sim clock, the realistic AC alone in its process, no fault plan;
:func:`pdtm_ros.ros.compiled.unsupported` says why a rig cannot use it.
"""
from __future__ import annotations

import queue
import threading

import numba
import numpy as np

from pdtm_ros.core.controller import ac_current
from pdtm_ros.core.interlocks import checked_current
from pdtm_ros.core.steps import step_command
from pdtm_ros.ros import rcl_direct as rcl
from pdtm_ros.ros.compiled import cdr
from pdtm_ros.ros.compiled.servo_io import (BLOCKED, CODE, FIRST_FREE, K, LAYOUT, OK, OUT_OF_TURN, STOPPED,
                                            CompiledLoop, encode_send, layout, monotonic_ns, take_in_turn)

# status words (after servo_io's K, CODE, DETAIL, BLOCKED)
STAMP = FIRST_FREE  # the stamp (ns) of the sample in hand or of the last one answered
HAVE = FIRST_FREE + 1  # 1: a sample is in hand, taken and not answered
LIMIT = FIRST_FREE + 2  # the first_violation code of the sample in hand (0: none)
TAKEN_NS = FIRST_FREE + 3  # when the newest sample was taken (time.monotonic's clock, ns)
GAP_NS = FIRST_FREE + 4  # the longest time between two samples taken so far (ns)
PUBLISHED = FIRST_FREE + 5  # valve currents published
STATUS_WORDS = PUBLISHED + 1
NOT_FINITE = 6  # a code of this loop: a DAQ value that is NaN or inf
# stop flags: servo_io's stop, and a request to return to Python (an event to serve)
STOP, REQUEST = 0, 1
EVENT_WAIT_S = 0.2  # the loop's wait for an event while the sequencer holds a sample (s): stop read this often
ANSWER_WAIT_S = 10.0  # how long a service waits for the loop's thread to serve its request (s)


@numba.njit(nogil=True, cache=True)
def _take_sample(io, daq_lay, x, f, status, flags, rate, scratch, ts):
    """The DAQ sample of tick ``status[K]`` into ``x`` (m) and ``f`` (N), its stamp (ns) into ``status[STAMP]``
    (at once if one is in hand), when it was taken into ``status[TAKEN_NS]`` (``ts``: int64[2]).  False: a stop
    flag, or a code in ``status``."""
    if status[HAVE]:
        return True
    if not take_in_turn(io, daq_lay, status, flags, rate, status[K]):
        return False
    data = rcl.message_bytes(io[3])
    cdr.decode_field(data, daq_lay[2], 0, x, scratch)
    cdr.decode_field(data, daq_lay[2], 2, f, scratch)
    for i in range(x.shape[0]):
        if not (np.isfinite(x[i]) and np.isfinite(f[i])):
            status[CODE] = NOT_FINITE
            return False
    status[STAMP] = cdr.get_stamp(data)
    status[HAVE] = 1
    now = monotonic_ns(ts)
    if status[TAKEN_NS] > 0 and now - status[TAKEN_NS] > status[GAP_NS]:
        status[GAP_NS] = now - status[TAKEN_NS]
    status[TAKEN_NS] = now
    return True


@numba.njit(nogil=True, cache=True)
def take_sample(io, daq_lay, x, f, status, flags, rate):
    """:func:`_take_sample` from Python: the sample the sequencer is to see."""
    return _take_sample(io, daq_lay, x, f, status, flags, rate, np.zeros(1), np.zeros(2, dtype=np.int64))


@numba.njit(nogil=True, cache=True)
def ac_block(ticks, j0, d_from, d_to, frac, armed, gd, gf, lim, u, x, f, d, io, pub, lays, rate, tries, status,
             flags):
    """Answer up to ``ticks`` DAQ samples from tick ``status[K]`` (see the module doc); returns those answered.

    The command of the i-th is ``step_command(d_from, d_to, frac, j0 + i)`` (m, into ``d``); ``armed``:
    eq. (1) with the limits ``lim`` checked (``gd`` A/m, ``gf`` A/N; the first exceeded stops the block before
    that sample is answered, its code in ``status[LIMIT]``, the sample in hand), else eq. (1) alone (the
    hold law).  ``u`` (A): the guard's output; ``x`` (m), ``f`` (N): the sample.  ``io``: (wait set,
    subscriptions [the DAQ's], guard conditions, message in, message info, message out) addresses; ``pub``:
    the current's publisher; ``lays``: the layouts (template, mask, offsets) of the DAQ and the current;
    ``rate``: the servo rate (Hz); ``tries``: publishes offered to a stuck reader.  Returns early on a stop
    flag (servo_io) or a code in ``status``."""
    none = np.zeros(0)
    scratch = np.zeros(1)
    ts = np.zeros(2, dtype=np.int64)
    for j in range(ticks):
        if flags[STOP]:
            status[CODE] = STOPPED
            return j
        if flags[REQUEST]:
            return j
        if not _take_sample(io, lays[0], x, f, status, flags, rate, scratch, ts):
            return j
        step_command(d_from, d_to, frac, j0 + j, d)
        if armed:
            code = checked_current(gd, gf, x, f, d, u, lim)
            if code != 0:
                status[LIMIT] = code
                return j
        else:
            ac_current(gd, gf, x, f, d, u)
        if not encode_send(pub, io[5], lays[1], status[STAMP], none, none, u, status, PUBLISHED, tries, scratch):
            return j
        status[HAVE] = 0
        status[K] += 1
    return ticks


class _Event:
    """A call of the node's to run on the loop's thread, and its outcome."""

    def __init__(self, fn, waited: bool):
        self.fn, self.waited, self.done = fn, waited, threading.Event()
        self.value, self.error = None, None

    def run(self) -> None:
        try:
            self.value = self.fn()
        except BaseException as exc:  # (the caller's, if it waits; else the loop's)
            self.error = exc
        self.done.set()


class CompiledAc(CompiledLoop):
    """The loop of this module for an ``actuator_controller`` node: it takes over the answers to its DAQ
    samples (its guard's arrays, its sequencer, its current publisher, its loop subscription of the DAQ) in a
    thread of its own from :meth:`start` (the end of the node's activation) to :meth:`stop` (a deactivate
    leaves it running: the AC's hold keeps the loop closed); :meth:`call` runs the node's events that touch
    the sequencer on that thread; :meth:`sync` copies its counters into the node's figures, :meth:`failure`
    says why it ended by itself (the node then takes ErrorProcessing).  Built when the node is configured
    (``runner.assemble``), closed by its cleanup before an activation (``LabNode.when_released``)."""

    name = "compiled AC loop"

    def __init__(self, ac):
        super().__init__(ac, ac.sub_daq, (ac.pub,), STATUS_WORDS, PUBLISHED, flags=2)
        self.ac, self.seq, self.servo = ac, ac.seq, ac.guard
        ac.compiled = self
        self.x, self.f, self.d = np.zeros(ac.n), np.zeros(ac.n), np.zeros(ac.n)
        self.lays = (layout(ac.daq_wire), layout(ac.current_wire))
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._sync_lock = threading.Lock()
        self._serving = False  # events go to the loop's thread (between start and the end of its thread)
        self._warm_up()

    def _warm_up(self) -> None:
        """Load the compiled functions now (numba's cache, or a first compile), not at the first sample: a sample
        in hand is taken at once, a block of no ticks answers none."""
        g, status = self.servo, self.status
        status[HAVE] = 1
        take_sample(self.io, self.lays[0], self.x, self.f, status, self.flags, self.rate)
        ac_block(0, 0, g.hold_position, g.hold_position, g.ramp.fractions, True, g.gd, g.gf, g.lim, g.u, self.x,
                 self.f, self.d, self.io, self.pubs[0], self.lays, self.rate, self.tries, status, self.flags)
        status[:] = 0

    def start(self) -> None:
        self._serving = True
        super().start()

    # -- the node's events ------------------------------------------------------------------------
    def call(self, fn, wait: bool = False, interrupt: bool = True):
        """Run ``fn()`` (an event of the node's that touches the sequencer or the guard) where they live: on
        the loop's thread between two ticks, or here and now before its start and after its end.
        ``interrupt``: return the compiled loop to Python for it at once (else at the step's end, or in its
        next wait); ``wait``: for its result (a service's answer; RuntimeError if the loop's thread does not
        serve it within :data:`ANSWER_WAIT_S`), else None."""
        event = _Event(fn, wait)
        with self._lock:
            queued = self._serving
            if queued:
                self.events.put(event)
        if not queued:
            event.run()
        elif interrupt:
            self.flags[REQUEST] = 1
            self.guard.trigger()
        if not wait:
            if not queued and event.error is not None:
                raise event.error
            return None
        if not event.done.wait(ANSWER_WAIT_S):
            raise RuntimeError(f"the {self.name} did not serve a request within {ANSWER_WAIT_S:.0f} s")
        if event.error is not None:
            raise event.error
        return event.value

    def _serve(self, wait_s: float = 0.0) -> None:
        """Run the events queued (waiting up to ``wait_s`` for the first); one that fails with nobody waiting for
        it ends the loop with its error."""
        self.flags[REQUEST] = 0
        try:
            event = self.events.get(timeout=wait_s) if wait_s > 0 else self.events.get_nowait()
        except queue.Empty:
            return
        while True:
            if event is not None:
                event.run()
                if event.error is not None and not event.waited:
                    raise event.error
            try:
                event = self.events.get_nowait()
            except queue.Empty:
                return

    # -- the thread -------------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            self._loop()
        finally:
            with self._lock:
                self._serving = False
            self._serve()  # (what came meanwhile; later ones run on their caller's thread)

    def _loop(self) -> None:
        seq, g, status, flags = self.seq, self.servo, self.status, self.flags
        while status[CODE] == OK and not flags[STOP]:
            self._serve()
            if seq.samples:  # the sequencer holds a sample: it waits for a command or a reset
                self._serve(EVENT_WAIT_S)
                continue
            status[K] = seq.next_tick
            block = seq.block(seq.next_tick)
            if block is None:  # a sample the sequencer sees (a step boundary, the hold done)
                if take_sample(self.io, self.lays[0], self.x, self.f, status, flags, self.rate):
                    status[HAVE] = 0
                    self.ac.on_sample(int(status[STAMP]), self.x.copy(), self.f.copy())
                continue
            ticks, j0, d_from, d_to, frac, armed = block
            status[LIMIT] = 0
            ran = ac_block(ticks, j0, d_from, d_to, frac, armed, g.gd, g.gf, g.lim, g.u, self.x, self.f, self.d,
                           self.io, self.pubs[0], self.lays, self.rate, self.tries, status, flags)
            taken = ran > 0 or status[HAVE]
            sample = (int(status[STAMP]), self.x.copy(), self.f.copy()) if taken else None
            self.ac.act(seq.answered(ran, self.d.copy(), sample, status[TAKEN_NS] * 1e-9, int(status[LIMIT])))

    def _failure(self, code: int, detail: int, k: int) -> str:
        names = self.ac.names
        return {
            OUT_OF_TURN: f"a DAQ sample of tick {detail} arrived while the AC answers tick {k} (sim clock answers "
                         "each sample in its turn): was a sample lost or sent twice?",
            LAYOUT: f"a DAQ sample at tick {k} is not the DAQ's JointState layout (joint names {names}, position "
                    "and effort): the compiled AC loop reads no other; run --servo python",
            NOT_FINITE: f"a DAQ sample at tick {k} holds a NaN or inf value: the compiled AC loop stops (the Python "
                        "path refuses such a sample at its boundary and counts it: run --servo python)",
        }[code]

    def stop(self) -> None:
        self.events.put(None)  # (ends the loop's wait for an event)
        super().stop()

    def sync(self) -> None:
        """The loop's counters into the node's figures (the currents published, publishes blocked, the longest
        DAQ gap); from the executor's thread (the figures every second) and from the loop's (a trip's report)."""
        with self._sync_lock:
            s = self.status.copy()
            a, topic = self.ac, self.topics[0]
            a.published[topic] = a.published.get(topic, 0) + int(s[PUBLISHED] - self._synced[PUBLISHED])
            a.blocked_publishes += int(s[BLOCKED] - self._synced[BLOCKED])
            a.daq_gap = max(a.daq_gap, s[GAP_NS] * 1e-9)
            self._synced = s

