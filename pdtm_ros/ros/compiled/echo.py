"""A compiled echo loop on rcl: the smallest loop of the compiled servo path's kind (wait, take the CDR bytes,
change one float, publish), the measure of its floor.  ``bench/bench_rcl_direct.py`` times round trips of it
against rclpy's; ``test/test_rcl_direct.py`` checks that what it takes is what rclpy sent, and that rclpy's
executor never takes from its subscription.
"""
from __future__ import annotations

import functools


@functools.cache
def echo_loop():
    """The compiled echo (numba is loaded and the loop compiled, or loaded from its cache, at the first call):

    ``echo(ws, subs, pub, msg, info, n, offset, delta, starts, stop, sequence)`` takes up to ``n`` messages
    from ``subs[0]`` (the wait set ``ws``'s), adds ``delta`` to the float64 at byte ``offset`` of each,
    keeps its publication sequence number in ``sequence[k]`` and publishes it on ``pub``, until
    ``stop[0]`` is set.  ``starts``: the loop sends ``msg`` first and does not answer the n-th message (the
    side that starts a ping-pong).  Returns the count taken, or -(rcl's code) of a failed call."""
    import numba
    import numpy as np

    from pdtm_ros.core.jit_cache import load_numba
    from pdtm_ros.ros import rcl_direct as rd
    from pdtm_ros.ros.compiled import cdr

    load_numba()  # (cdr's kernels are typed as their compiled functions inside this loop)
    OK, TIMEOUT, EMPTY = rd.RCL_RET_OK, rd.RCL_RET_TIMEOUT, rd.RCL_RET_SUBSCRIPTION_TAKE_FAILED

    @numba.njit(nogil=True, cache=True)
    def echo(ws, subs, pub, msg, info, n, offset, delta, starts, stop, sequence):
        scratch = np.zeros(1)
        if starts:
            while rd.publish(pub, msg) != OK:
                rd.reset_error()
        got = 0
        while got < n and stop[0] == 0:
            ret = rd.wait(ws, subs, 50_000_000)
            if ret == TIMEOUT:
                continue
            if ret != OK:
                return -ret
            if not rd.subscription_ready(ws, 0):
                continue
            while got < n:
                ret = rd.take(subs[0], msg, info)
                if ret == EMPTY:
                    break
                if ret != OK:
                    return -ret
                cdr.add_f64s(rd.message_bytes(msg), offset, delta, scratch)
                sequence[got] = rd.u64_pointer(info)[rd.INFO_PUBLICATION_SEQUENCE]  # (rmw_message_info_t's)
                got += 1
                if starts and got == n:
                    break
                while rd.publish(pub, msg) != OK:  # (a full reliable history refuses a sample: offer it again)
                    rd.reset_error()
        return got

    return echo
