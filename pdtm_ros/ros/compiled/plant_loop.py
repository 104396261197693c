"""The composed plant's servo loop, compiled: the ``building`` and ``hydraulic_actuators`` nodes of one process
(``lab_container``, ``pdtm rig --compose plant``) ticked by one nopython thread on rcl (sim clock).

What the two nodes do per servo tick k in Python (:mod:`pdtm_ros.nodes.building`,
:mod:`pdtm_ros.nodes.hydraulic_actuators`, handing each other the position and the force in the process),
done here in one loop with the same core kernels in the same order, so the bags are equal to the bit:

5. (k > 0) the specimen takes the actuator forces f_k at x_k (:func:`~pdtm_ros.core.building.specimen_correct`);
1. the DAQ sample of tick k (:func:`~pdtm_ros.core.instruments.read_channels`, the instruments' seeded noise
   row k) and the true state (x_k m, v_k m/s, F(x_k) N);
3. the predicted x_{k+1} (:func:`~pdtm_ros.core.building.specimen_predict`);
   published: ``/building/position`` (stamp k+1), ``/daq/measurement``, ``/building/true_state`` and
   ``/clock`` (stamp k), in the building node's order;
4. the valves: at tick 0 zero current, else the AC's answer to DAQ sample k-1 (``/ac/valve_current``,
   taken from the subscription only this loop reads, :func:`pdtm_ros.ros.rcl_direct.create_loop_subscription`);
   eq. (3) over the tick with the pistons moving to x_{k+1} (:func:`~pdtm_ros.core.actuator.actuator_step`);
   published: ``/actuators/force`` (stamp k+1: position x_{k+1}, effort f_{k+1}).

The loop runs blocks of ticks (:data:`BLOCK`: the DAQ noise rows of a block are drawn by the Python side,
:meth:`Instruments.noise_rows`, in the same blocks as the per-tick path draws them) and returns between
them, or when it must stop: a stop asked (``stop[0]``, with the guard condition triggered to end a wait),
a current out of turn, a message of another layout, an rcl error, a reader that takes nothing for the
peer timeout.  Counters and the tick live in ``status`` (int64), which the Python node reads.

Supported: sim clock, the realistic AC in its own process, no fault plan (the sensor, actuator and topic
faults run on the Python path); :func:`pdtm_ros.ros.compiled.unsupported` says why a rig cannot use it.
"""
from __future__ import annotations

import threading

import numba
import numpy as np
from rclpy.guard_condition import GuardCondition

from pdtm_ros.core import servo_driver
from pdtm_ros.core.actuator import actuator_step
from pdtm_ros.core.building import specimen_correct, specimen_predict
from pdtm_ros.core.instruments import read_channels
from pdtm_ros.core.plant import current_out_of_turn
from pdtm_ros.core.jit_cache import load_numba
from pdtm_ros.ros import rcl_direct as rcl
from pdtm_ros.ros.compiled import cdr

load_numba()  # (the core's kernels are typed as their compiled functions, the core's cache locator is in)

BLOCK = 4096  # ticks per compiled call (the noise rows of a block; a multiple of the instruments' block)
WAIT_NS = 200_000_000  # one rcl_wait at most (ns): the stop flag is read at least this often
BLOCKED_TRY_S = 0.1  # Fast DDS's max_blocking_time: how long one publish to a full reader blocks (s)

# status words
K, CODE, DETAIL, SATURATED, STROKE, BLOCKED, READS = 0, 1, 2, 3, 4, 5, 6
PUBLISHED = 7  # PUBLISHED + i: messages published on PUBLISHERS[i]
PUBLISHERS = ("position", "daq", "true_state", "clock", "force")
STATUS_WORDS = PUBLISHED + len(PUBLISHERS)
# codes (status[CODE]); DETAIL: the tick of the current out of turn, the rcl return code, the publisher
OK, STOPPED, OUT_OF_TURN, LAYOUT, RCL_ERROR, READER_STUCK = 0, 1, 2, 3, 4, 5


# the servo grid's tick <-> stamp (ns) rules of the Python path, compiled from their one source
tick_ns = numba.njit(nogil=True, cache=True)(servo_driver.tick_ns)
tick_of_ns = numba.njit(nogil=True, cache=True)(servo_driver.tick_of_ns)


@numba.njit(nogil=True, cache=True)
def _send(pub, msg, status, which, tries):
    """Publish the message at ``msg``; a reader a whole history behind (sim clock's KEEP_ALL) makes it fail
    after blocking: offered again up to ``tries`` times (the node's back-pressure rule, ros/publishing.py).
    True if it went out."""
    for _ in range(tries):
        if rcl.publish(pub, msg) == 0:
            status[PUBLISHED + which] += 1
            return True
        rcl.reset_error()
        status[BLOCKED] += 1
    status[CODE] = READER_STUCK
    status[DETAIL] = which
    return False


@numba.njit(nogil=True, cache=True)
def _encode_send(pub, msg, lay, stamp, p, v, e, status, which, tries, scratch):
    template, offsets = lay[0], lay[2]
    buf = rcl.message_buffer(msg)
    cdr.encode(buf, template, stamp, offsets, p, v, e, scratch)
    rcl.set_message_length(msg, template.shape[0])
    return _send(pub, msg, status, which, tries)


@numba.njit(nogil=True, cache=True)
def _take_current(io, current_lay, u, status, stop, rate, want, scratch):
    """The AC's current answering DAQ sample ``want`` into ``u`` (A): take the oldest message, waiting for
    one (woken by the guard condition on a stop).  False: stop, or a code in ``status``."""
    ws, subs, guards, msg_in, info = io[0], io[1], io[2], io[3], io[4]
    template, mask, offsets = current_lay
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
            cdr.decode_field(data, offsets, 2, u, scratch)
            return True
        if ret != rcl.RCL_RET_SUBSCRIPTION_TAKE_FAILED:
            rcl.reset_error()
            status[CODE] = RCL_ERROR
            status[DETAIL] = ret
            return False
        if stop[0]:
            status[CODE] = STOPPED
            return False
        ret = rcl.wait_guarded(ws, subs, guards, WAIT_NS)
        if ret != 0 and ret != rcl.RCL_RET_TIMEOUT:
            rcl.reset_error()
            status[CODE] = RCL_ERROR
            status[DETAIL] = ret
            return False


@numba.njit(nogil=True, cache=True)
def plant_block(ticks, io, pubs, lays, rate, tries, spec, act, daq, noise, u, x_pist, status, stop):
    """Run up to ``ticks`` servo ticks from tick ``status[K]`` (see the module doc); returns the ticks run.

    ``io``: (wait set, subscriptions [the current's], guard conditions, message in, message info, message
    out) addresses; ``pubs``: publisher addresses in :data:`PUBLISHERS` order; ``lays``: the layouts
    (template, mask, offsets) of position, DAQ, true state, clock, force, current; ``rate``: the servo rate
    (Hz); ``tries``: publishes offered to a stuck reader before giving up.
    ``spec``: the specimen's (h s, x m, v m/s, a m/s2, x_prev, minv, C, kinds, params, committed, trial,
    restoring N, scratch); ``act``: the actuators' (valve A, force N, phi, gam, u_max, f_max, stroke);
    ``daq``: :meth:`Instruments.read_args` (x_m, f_m last); ``noise``: at least ``ticks`` rows;
    ``u`` (A) and ``x_pist`` (m): the current at the valves and the pistons' positions."""
    h, x, v, a, x_prev, minv, c, kinds, params, committed, trial, restoring, rhs = spec
    valve, force, phi, gam, u_max, f_max, stroke = act
    sig_d, bias_d, rng_d, lsb_d, sig_f, bias_f, rng_f, lsb_f, x_m, f_m = daq
    msg_out = io[5]
    n = x.shape[0]
    dx = np.zeros(n)
    none = np.zeros(0)
    scratch = np.zeros(1)
    truth_x, truth_v, truth_f = np.zeros(n), np.zeros(n), np.zeros(n)  # the true state of tick k
    for j in range(ticks):
        k = status[K]
        if k > 0:  # 5. the specimen takes f_k at x_k
            specimen_correct(h, x, v, a, force, minv, c, kinds, params, committed, trial, restoring, rhs)
        # 1. the DAQ sample of tick k; the true state is encoded before the prediction moves x
        read_channels(x, force, noise[j], sig_d, bias_d, rng_d, lsb_d, sig_f, bias_f, rng_f, lsb_f, x_m, f_m)
        status[READS] += 1
        stamp, stamp_next = tick_ns(k, rate), tick_ns(k + 1, rate)
        # 3. predict x_{k+1}; out go the position, the DAQ sample, the true state, /clock
        for i in range(n):
            x_prev[i] = x[i]
            truth_x[i], truth_v[i], truth_f[i] = x[i], v[i], restoring[i]
        specimen_predict(h, x, v, a)
        if not _encode_send(pubs[0], msg_out, lays[0], stamp_next, x, none, none, status, 0, tries, scratch):
            return j
        if not _encode_send(pubs[1], msg_out, lays[1], stamp, x_m, none, f_m, status, 1, tries, scratch):
            return j
        if not _encode_send(pubs[2], msg_out, lays[2], stamp, truth_x, truth_v, truth_f, status, 2, tries, scratch):
            return j
        if not _encode_send(pubs[3], msg_out, lays[3], stamp, none, none, none, status, 3, tries, scratch):
            return j
        # 4. the valves hold the answer to DAQ sample k-1 (zero at tick 0); eq. (3) to x_{k+1}
        if k == 0:
            for i in range(n):
                u[i] = 0.0
        elif not _take_current(io, lays[5], u, status, stop, rate, k - 1, scratch):
            return j
        for i in range(n):
            dx[i] = x[i] - x_pist[i]
        flags = actuator_step(valve, force, u, dx, x, h, phi, gam, u_max, f_max, stroke)
        status[SATURATED] += flags & 1
        status[STROKE] += flags >> 1
        for i in range(n):
            x_pist[i] = x[i]
        if not _encode_send(pubs[4], msg_out, lays[4], stamp_next, x, none, force, status, 4, tries, scratch):
            return j
        status[K] = k + 1
        if stop[0]:
            status[CODE] = STOPPED
            return j + 1
    return ticks


class CompiledPlant:
    """The loop of this module for a container's ``building`` and ``hydraulic_actuators`` nodes: it takes over
    their servo ticks (their core objects' arrays, their publishers, the actuators' loop subscription of the
    AC's current) in a thread of its own from :meth:`start` (the building's tick 0) to :meth:`stop`;
    :meth:`sync` copies its counters into the nodes' figures, :meth:`failure` says why it ended by itself."""

    def __init__(self, building, actuators):
        # RclMismatch: one line naming what differs.  (No loopback through the node: a container's participant
        # ignores its own endpoints; test/test_rcl_direct.py runs it.)
        rcl.check(context=building.context)
        self.building, self.actuators = building, actuators
        building.compiled = actuators.compiled = self
        sp, act, ins = building.specimen, actuators.actuators, building.instruments
        b = sp.building
        self.status = np.zeros(STATUS_WORDS, dtype=np.int64)
        self.stop_flag = np.zeros(1, dtype=np.uint8)
        self.u = np.zeros(building.n)
        self.x_pist = actuators.plant.x.copy()
        self.guard = GuardCondition(None, None, context=building.context)  # wakes the loop's wait (no executor's)
        self.wait_set = rcl.WaitSet([actuators.sub_u], [self.guard], context=building.context)
        self.msg_in, self.msg_out, self.info = rcl.SerializedMessage(), rcl.SerializedMessage(), rcl.MessageInfo()
        ws = self.wait_set
        self.io = (ws.address, ws.subscriptions, ws.guard_conditions, self.msg_in.address, self.info.address,
                   self.msg_out.address)
        pubs = (building.pub_pos, building.pub_daq, building.pub_true, building.pub_clock, actuators.pub)
        self.topics = tuple(p.topic_name for p in pubs)
        self.pubs = np.array([p.handle.pointer for p in pubs], dtype=np.uint64)
        self._held = [p.handle for p in pubs]
        for handle in self._held:
            handle.__enter__()  # (rclpy defers their destruction until the loop has stopped)

        def layout(wire):
            lay = cdr.wire_layout(wire)
            return lay.template, lay.mask, lay.offsets

        clock = cdr.clock_layout()
        self.lays = (layout(building.position_wire), layout(building.daq_wire), layout(building.true_wire),
                     (clock.template, clock.mask, clock.offsets), layout(actuators.force_wire),
                     layout(actuators.current_wire))
        self.spec = (sp.h, sp.x, sp.v, sp.a, sp.x_prev, sp._minv, b.C, b.kinds, b.params, b.committed, b.trial,
                     sp.restoring, sp.scratch)
        self.act = (act.valve, act.force, act.phi, act.gam, act.p.u_max, act.p.f_max, act.p.stroke)
        self.daq = ins.read_args()
        self.rate = float(building.ticks.rate)
        self.tries = max(int(np.ceil(building.peer_timeout / BLOCKED_TRY_S)), 1)
        self.thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self._synced = np.zeros(STATUS_WORDS, dtype=np.int64)

    def start(self) -> None:
        """Tick 0 now: the loop runs in its thread (the GIL is released inside a block)."""
        self.thread = threading.Thread(target=self._run, name="compiled plant loop", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        ins, status = self.building.instruments, self.status
        try:
            while status[CODE] == OK:
                reads = status[READS]
                noise = ins.noise_rows(BLOCK)
                plant_block(BLOCK, self.io, self.pubs, self.lays, self.rate, self.tries, self.spec, self.act,
                            self.daq, noise, self.u, self.x_pist, status, self.stop_flag)
                ins.consume(int(status[READS] - reads))
        except BaseException as exc:  # (reported by failure(); the node aborts with it)
            self.error = exc
            status[CODE] = RCL_ERROR

    @property
    def running(self) -> bool:
        return self.thread is not None and self.thread.is_alive()

    def failure(self) -> str | None:
        """Why the loop ended by itself (None: it runs, was never started, or was asked to stop)."""
        if self.thread is None or self.running:
            return None
        code, detail, k = (int(w) for w in self.status[[CODE, DETAIL, K]])
        if code in (OK, STOPPED):
            return None
        if self.error is not None:
            return f"the compiled plant loop failed at tick {k}: {type(self.error).__name__}: {self.error}"
        return {
            OUT_OF_TURN: current_out_of_turn(detail, k),
            LAYOUT: f"a valve current at tick {k} is not the AC's JointState layout (joint names "
                    f"{self.building.names}, effort only): the compiled plant loop reads no other; run --servo python",
            RCL_ERROR: f"the compiled plant loop: rcl returned {detail} at tick {k}",
            READER_STUCK: f"{self.building.get_name()}: a reader of {self.topics[detail]} took no sample for "
                          f"{self.building.peer_timeout:.0f} s; is a node stalled?",
        }[code]

    def stop(self) -> None:
        """End the loop between two ticks (or its wait for a current) and wait for its thread."""
        self.stop_flag[0] = 1
        if self.thread is not None:
            self.guard.trigger()
            self.thread.join()
        self.sync()

    def sync(self) -> None:
        """The loop's counters into the nodes' figures (ticks, published counts, actuator flags)."""
        s = self.status.copy()
        b, a = self.building, self.actuators
        ticks = int(s[K])
        b.k = ticks
        a.k = ticks
        a.actuators.saturated_ticks += int(s[SATURATED] - self._synced[SATURATED])
        a.actuators.stroke_exceeded += int(s[STROKE] - self._synced[STROKE])
        b.blocked_publishes += int(s[BLOCKED] - self._synced[BLOCKED])
        for i, topic in enumerate(self.topics):
            node = a if i == PUBLISHERS.index("force") else b
            node.published[topic] = node.published.get(topic, 0) + int(s[PUBLISHED + i] - self._synced[PUBLISHED + i])
        self._synced = s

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
