"""The servo ticks of one PsD step in one compiled call: the reference run's inner loop.

:func:`servo_ticks` runs ``ticks`` servo ticks (the tick of :mod:`.psd_test`, steps 1-5) without
returning to Python: the ramp command ``d(j)`` (:func:`.steps.step_command`), the AC's eq. (1)
(:func:`.controller.ac_current`, or :func:`.interlocks.checked_current` with the interlock limits),
the specimen's explicit-Newmark predictor (:func:`.building.specimen_predict`), the ZOH actuators of
eq. (3) (:func:`.actuator.actuator_step`), the specimen's correction with the story hysteresis
(:func:`.building.specimen_correct`), the DAQ sample with its seeded noise rows
(:func:`.instruments.read_channels`) and, if kept, the servo history.

These are the very ``@njit`` functions the rig's nodes call once per tick; numba inlines them here, so
the fused loop performs the same floating-point operations in the same order (no fast-math, no FMA
contraction) and the rig equals the reference to the bit.  Only the dispatch is gone: one compiled
call per PsD step instead of ~6 per servo tick.

:class:`FusedServo` binds the kernel to a :class:`.psd_test.ServoLoop`'s objects (it updates their
arrays in place, so the specimen, actuators and instruments end where the per-tick path would leave
them).  The step-level logic (issuing a step, the interlock's verdict, a trip, the PDTC's integration)
stays with the caller, :func:`.psd_test.run_realistic`.  Units: SI; ticks at the servo rate.
"""
from __future__ import annotations

import numpy as np
from pdtm_ros.core.jit_cache import njit

from pdtm_ros.core.actuator import actuator_step
from pdtm_ros.core.building import specimen_correct, specimen_predict
from pdtm_ros.core.controller import ac_current
from pdtm_ros.core.instruments import read_channels
from pdtm_ros.core.interlocks import checked_current
from pdtm_ros.core.steps import step_command

# rows of the servo-history array (ticks along axis 1); run_realistic names them
SERVO_KEYS = ("d_cmd", "x_meas", "f_meas", "u", "x_true", "f_true")


@njit(cache=True)
def servo_ticks(ticks, d_from, d_to, frac, check,
                gd, gf, lim, u_ac, u_valve,
                h, x, v, a, x_prev, dx, minv, c, kinds, params, committed, trial, rforce, rhs,
                valve, force, phi, gam, u_max, f_max, stroke,
                noise, sig_d, bias_d, rng_d, lsb_d, sig_f, bias_f, rng_f, lsb_f, x_m, f_m,
                servo, k, d, counts):
    """Run ``ticks`` servo ticks of one ramp + hold from the sample (x_m m, f_m N) taken before them.

    Command: ``d(j) = d_from + (d_to - d_from) frac[j]`` for ``j + 1 < len(frac)``, ``d_to`` after (m).
    AC: eq. (1) into ``u_ac`` (A); with ``check`` the interlock limits ``lim`` are checked as well and
    the first violation stops the loop *before* that tick's plant step (the caller trips and holds).
    ``u_valve`` holds the currents computed one tick earlier (they drive this tick's valves).
    ``noise``: the DAQ's next noise rows (at least ``ticks``; row j = sample j, displacement | force).
    ``servo`` (6, total, n): rows ``k..`` get d, x_meas, f_meas, u, x_true, f_true (see SERVO_KEYS);
    an array with no ticks keeps none.  ``counts`` += [valve-saturated ticks, stroke-exceeded ticks].

    Returns ``(ticks run, code)``: ``code`` 0, or the :func:`.interlocks.first_violation` code of the
    tick that was not run (its command is left in ``d``).
    """
    n = x.shape[0]
    keep = servo.shape[1] > 0
    for j in range(ticks):
        step_command(d_from, d_to, frac, j, d)  # the command of this tick (the AC's ramp)
        # 2. eq. (1) on the sample of this tick (and the interlock check)
        if check:
            code = checked_current(gd, gf, x_m, f_m, d, u_ac, lim)
            if code != 0:
                return j, code
        else:
            ac_current(gd, gf, x_m, f_m, d, u_ac)
        if keep:
            row = k + j
            for i in range(n):
                servo[0, row, i] = d[i]
                servo[1, row, i] = x_m[i]
                servo[2, row, i] = f_m[i]
                servo[3, row, i] = u_ac[i]
                servo[4, row, i] = x[i]
                servo[5, row, i] = force[i]
        # 3. predict x_{k+1}; 4. the actuators with u_{k-1} held; 5. the specimen takes f_{k+1}
        for i in range(n):
            x_prev[i] = x[i]
        specimen_predict(h, x, v, a)
        for i in range(n):
            dx[i] = x[i] - x_prev[i]
        flags = actuator_step(valve, force, u_valve, dx, x, h, phi, gam, u_max, f_max, stroke)
        counts[0] += flags & 1
        counts[1] += flags >> 1
        specimen_correct(h, x, v, a, force, minv, c, kinds, params, committed, trial, rforce, rhs)
        for i in range(n):
            u_valve[i] = u_ac[i]
        # 1. the DAQ sample that ends this tick (the next tick's sample)
        read_channels(x, force, noise[j], sig_d, bias_d, rng_d, lsb_d, sig_f, bias_f, rng_f, lsb_f, x_m, f_m)
    return ticks, 0


class FusedServo:
    """:func:`servo_ticks` bound to a servo loop's specimen, actuators, AC gains and instruments.

    The state lives in those objects' own arrays (updated in place); the current sample is the
    instruments' output arrays (``instruments.x``, ``instruments.f``, as :meth:`Instruments.read`
    leaves them), and ``loop.u_valve`` the currents at the valves."""

    def __init__(self, loop, lim: np.ndarray | None = None):
        sp, act, ins, b = loop.specimen, loop.actuators, loop.instruments, loop.specimen.building
        n = sp.x.shape[0]
        self.loop = loop
        self.n = n
        self.u = loop.controller.u  # the AC's output array (the guard's too)
        self.d = np.zeros(n)  # the command of the last tick run, m
        self.counts = np.zeros(2, dtype=np.int64)
        self.lim = np.zeros((4, n)) if lim is None else lim
        self._dx = np.zeros(n)
        self._args_ac = (loop.controller.gd, loop.controller.gf, self.lim, self.u, loop.u_valve)
        self._args_plant = (sp.h, sp.x, sp.v, sp.a, sp.x_prev, self._dx, sp._minv, b.C, b.kinds, b.params,
                            b.committed, b.trial, sp.restoring, sp.scratch,
                            act.valve, act.force, act.phi, act.gam, act.p.u_max, act.p.f_max, act.p.stroke)
        self._args_daq = ins.read_args()

    @property
    def sample(self) -> tuple[np.ndarray, np.ndarray]:
        """The DAQ sample of the tick to come (x m, f N): copies."""
        return self.loop.instruments.x.copy(), self.loop.instruments.f.copy()

    def run(self, ticks: int, d_from, d_to, frac: np.ndarray, check: bool, servo: np.ndarray,
            k: int) -> tuple[int, int]:
        """``ticks`` servo ticks (see :func:`servo_ticks`) from global tick ``k``; returns (ticks run, code)."""
        ins = self.loop.instruments
        noise = ins.noise_rows(ticks)
        self.counts[:] = 0
        done, code = servo_ticks(ticks, d_from, d_to, frac, check, *self._args_ac, *self._args_plant, noise,
                                 *self._args_daq, servo, k, self.d, self.counts)
        ins.consume(done)
        act = self.loop.actuators
        act.saturated_ticks += int(self.counts[0])
        act.stroke_exceeded += int(self.counts[1])
        return done, code
