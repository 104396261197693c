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

import numba
import numpy as np

from pdtm_ros.core.actuator import actuator_step
from pdtm_ros.core.building import specimen_correct, specimen_predict
from pdtm_ros.core.instruments import read_channels
from pdtm_ros.core.plant import current_out_of_turn
from pdtm_ros.ros import rcl_direct as rcl
from pdtm_ros.ros.compiled import cdr
from pdtm_ros.ros.compiled.servo_io import (BLOCKED, CODE, FIRST_FREE, K, LAYOUT, OK, OUT_OF_TURN, STOPPED,
                                            CompiledLoop, encode_send, layout, take_in_turn, tick_ns)

BLOCK = 4096  # ticks per compiled call (the noise rows of a block; a multiple of the instruments' block)

# status words (after servo_io's K, CODE, DETAIL, BLOCKED)
SATURATED, STROKE, READS = FIRST_FREE, FIRST_FREE + 1, FIRST_FREE + 2
PUBLISHED = FIRST_FREE + 3  # PUBLISHED + i: messages published on PUBLISHERS[i]
PUBLISHERS = ("position", "daq", "true_state", "clock", "force")
STATUS_WORDS = PUBLISHED + len(PUBLISHERS)


@numba.njit(nogil=True, cache=True)
def _take_current(io, current_lay, u, status, stop, rate, want, scratch):
    """The AC's current answering DAQ sample ``want`` into ``u`` (A): take the oldest message, waiting for
    one (woken by the guard condition on a stop).  False: stop, or a code in ``status``."""
    if not take_in_turn(io, current_lay, status, stop, rate, want):
        return False
    cdr.decode_field(rcl.message_bytes(io[3]), current_lay[2], 2, u, scratch)
    return True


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
        if not encode_send(pubs[0], msg_out, lays[0], stamp_next, x, none, none, status, PUBLISHED, tries, scratch):
            return j
        if not encode_send(pubs[1], msg_out, lays[1], stamp, x_m, none, f_m, status, PUBLISHED + 1, tries, scratch):
            return j
        if not encode_send(pubs[2], msg_out, lays[2], stamp, truth_x, truth_v, truth_f, status, PUBLISHED + 2, tries,
                           scratch):
            return j
        if not encode_send(pubs[3], msg_out, lays[3], stamp, none, none, none, status, PUBLISHED + 3, tries, scratch):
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
        if not encode_send(pubs[4], msg_out, lays[4], stamp_next, x, none, force, status, PUBLISHED + 4, tries,
                           scratch):
            return j
        status[K] = k + 1
        if stop[0]:
            status[CODE] = STOPPED
            return j + 1
    return ticks


class CompiledPlant(CompiledLoop):
    """The loop of this module for a container's ``building`` and ``hydraulic_actuators`` nodes: it takes over
    their servo ticks (their core objects' arrays, their publishers, the actuators' loop subscription of the
    AC's current) in a thread of its own from :meth:`start` (the building's tick 0) to :meth:`stop`;
    :meth:`sync` copies its counters into the nodes' figures, :meth:`failure` says why it ended by itself."""

    name = "compiled plant loop"

    def __init__(self, building, actuators):
        pubs = (building.pub_pos, building.pub_daq, building.pub_true, building.pub_clock, actuators.pub)
        super().__init__(building, actuators.sub_u, pubs, STATUS_WORDS, PUBLISHED)
        self.building, self.actuators = building, actuators
        building.compiled = actuators.compiled = self
        sp, act, ins = building.specimen, actuators.actuators, building.instruments
        b = sp.building
        self.u = np.zeros(building.n)
        self.x_pist = actuators.plant.x.copy()
        clock = cdr.clock_layout()
        self.lays = (layout(building.position_wire), layout(building.daq_wire), layout(building.true_wire),
                     (clock.template, clock.mask, clock.offsets), layout(actuators.force_wire),
                     layout(actuators.current_wire))
        self.spec = (sp.h, sp.x, sp.v, sp.a, sp.x_prev, sp._minv, b.C, b.kinds, b.params, b.committed, b.trial,
                     sp.restoring, sp.scratch)
        self.act = (act.valve, act.force, act.phi, act.gam, act.p.u_max, act.p.f_max, act.p.stroke)
        self.daq = ins.read_args()
        # the loop loaded now (numba's cache, or a first compile), not at tick 0: a block of no ticks runs none
        plant_block(0, self.io, self.pubs, self.lays, self.rate, self.tries, self.spec, self.act, self.daq,
                    np.zeros((0, 2 * building.n)), self.u, self.x_pist, self.status, self.flags)

    def _run(self) -> None:
        ins, status = self.building.instruments, self.status
        while status[CODE] == OK:
            reads = status[READS]
            noise = ins.noise_rows(BLOCK)
            plant_block(BLOCK, self.io, self.pubs, self.lays, self.rate, self.tries, self.spec, self.act,
                        self.daq, noise, self.u, self.x_pist, status, self.flags)
            ins.consume(int(status[READS] - reads))

    def _failure(self, code: int, detail: int, k: int) -> str:
        return {
            OUT_OF_TURN: current_out_of_turn(detail, k),
            LAYOUT: f"a valve current at tick {k} is not the AC's JointState layout (joint names "
                    f"{self.building.names}, effort only): the compiled plant loop reads no other; run --servo python",
        }[code]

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
