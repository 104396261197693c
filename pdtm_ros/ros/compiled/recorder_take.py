"""The recorder's take of the servo streams, compiled: every message waiting in its servo-rate readers copied
into a ring of numpy arrays by one nopython call on rcl, then written to the bag from Python in batches.

The recorder is in no servo loop: it takes what waits in its readers every ``POLL_PERIOD`` s
(:meth:`pdtm_ros.nodes.recorder.RecorderNode.take_polled`).  On the Python path each message costs an rclpy
take (a ``bytes`` object and an info dict), a tuple and a key call of the sort.  Here :func:`take_into_ring`
takes them all with the GIL released, in the Python path's order (reader by reader, each oldest first), and
keeps, per message, where its CDR bytes are in ``arena`` and its two times: the header stamp (sim clock's bag
time, :func:`pdtm_ros.io.bag.stamp_ns`) and the DDS reception time (real clock's,
``rmw_message_info_t.received_timestamp``, what rclpy's info dict reports).  Python then orders the batch
by the bag's time with a stable sort, as the Python path's ``list.sort`` does, so the bag gets the same
messages at the same times in the same order: one MCAP message per sample, as received.

It works on the :class:`~pdtm_ros.ros.publishing.PolledReader` s the recorder made (their rcl handles held
until :meth:`RingTake.close`), so the graph is unchanged.
"""
from __future__ import annotations

import numba
import numpy as np

from pdtm_ros.core.jit_cache import load_numba
from pdtm_ros.ros import rcl_direct as rcl
from pdtm_ros.ros.compiled import cdr

load_numba()  # (the core's cache locator, as servo_io)

# the columns of ``slots`` (int64): where a message's bytes are in the arena, how many, its two times, its reader
OFFSET, LENGTH, STAMP, RECEIVED, READER = 0, 1, 2, 3, 4
SLOT_WORDS = 5
# status words: why the take returned, and its detail
CODE, DETAIL = 0, 1
OK, FULL, RCL_ERROR, TOO_LARGE = 0, 1, 2, 3
ARENA_BYTES = 8 * 1024 * 1024  # room for the CDR bytes of one batch (a servo sample is ~0.1-0.3 KiB)
SLOTS = 65536  # messages in one batch at most
ROOM = 64 * 1024  # free bytes a take needs before it takes another message (none of the servo streams is larger)


@numba.njit(nogil=True, cache=True)
def take_into_ring(subs, msg, info, arena, slots, status):
    """Take every message waiting in the subscriptions ``subs`` (uint64 ``rcl_subscription_t`` addresses), reader
    by reader, each oldest first, into ``arena`` (uint8) and ``slots`` (int64, one row per message: see the
    columns above), until none is left (``status[CODE]`` OK) or the ring has no room for another
    (:data:`FULL`: drain it and call again).  ``msg``: a serialized message's address, ``info``: a
    message info's.  Returns the count taken; an rcl error stops it (:data:`RCL_ERROR`, the return code in
    ``status[DETAIL]``), as does a message of more than :data:`ROOM` bytes (:data:`TOO_LARGE`, its size)."""
    status[CODE] = OK
    status[DETAIL] = 0
    used = 0
    n = 0
    for r in range(subs.size):
        while True:
            if n == slots.shape[0] or arena.size - used < ROOM:
                status[CODE] = FULL
                return n
            ret = rcl.take(subs[r], msg, info)
            if ret == rcl.RCL_RET_SUBSCRIPTION_TAKE_FAILED:
                break
            if ret != rcl.RCL_RET_OK:
                status[CODE] = RCL_ERROR
                status[DETAIL] = ret
                return n
            data = rcl.message_bytes(msg)
            size = data.size
            if size > ROOM:
                status[CODE] = TOO_LARGE
                status[DETAIL] = size
                return n
            arena[used:used + size] = data
            words = numba.carray(rcl.u64_pointer(info), 2)
            slots[n, OFFSET] = used
            slots[n, LENGTH] = size
            slots[n, STAMP] = cdr.get_stamp(data)
            slots[n, RECEIVED] = np.int64(words[rcl.INFO_RECEIVED_TIMESTAMP])
            slots[n, READER] = r
            used += size
            n += 1
    return n


class RingTake:
    """The compiled take for a recorder's ``readers`` (PolledReaders, in the recorder's order), on ``context``.

    :meth:`take` fills the ring and returns the batch: the messages' bytes (``bytes`` each), their stamps and
    reception times (ns) and reader indices, as arrays; ``full`` says more wait.  :meth:`close` releases the
    readers' handles (before their ``destroy``)."""

    name = "compiled take"

    def __init__(self, readers, context):
        rcl.check(context=context)  # RclMismatch: one line naming what differs
        self.readers = list(readers)
        self._held = []
        for reader in self.readers:
            reader.handle.__enter__()  # (rclpy defers its destruction until close)
            self._held.append(reader.handle)
        self.subs = np.array([reader.handle.pointer for reader in self.readers], dtype=np.uint64)
        self.msg, self.info = rcl.SerializedMessage(), rcl.MessageInfo()
        self.arena = np.zeros(ARENA_BYTES, dtype=np.uint8)
        self.slots = np.zeros((SLOTS, SLOT_WORDS), dtype=np.int64)
        self.status = np.zeros(2, dtype=np.int64)
        self.taken = 0
        take_into_ring(self.subs[:0], self.msg.address, self.info.address, self.arena, self.slots[:0],
                       self.status)  # (numba's cache loaded or the kernel compiled now, not at the first batch)

    def take(self):
        """(slots of the messages taken, their CDR bytes, full): one call of :func:`take_into_ring` (none once
        closed)."""
        if self.msg is None:
            return self.slots[:0], [], False
        n = take_into_ring(self.subs, self.msg.address, self.info.address, self.arena, self.slots, self.status)
        code, detail = int(self.status[CODE]), int(self.status[DETAIL])
        if code == RCL_ERROR:
            raise RuntimeError(f"the recorder's {self.name}: rcl_take_serialized_message returned {detail}: "
                               f"{rcl.lib.error()}")
        if code == TOO_LARGE:
            raise RuntimeError(f"the recorder's {self.name}: a servo message of {detail} bytes, more than the "
                               f"{ROOM} it makes room for; run --servo python")
        slots = self.slots[:n]
        arena = self.arena
        data = [arena[o:o + size].tobytes() for o, size in zip(slots[:, OFFSET].tolist(), slots[:, LENGTH].tolist())]
        self.taken += n
        return slots, data, code == FULL

    def close(self) -> None:
        """Release the readers' handles and the message buffer: no take after this."""
        for handle in self._held:
            handle.__exit__(None, None, None)
        self._held = []
        if self.msg is not None:
            self.msg.close()
            self.msg = None
