"""Interlocks of the actuator controller (AC): limits per actuator, the trip, and the safe-hold law.

As a lab's servo controller does, the AC trips when, on any floor, the measured displacement |x| (m),
the load-cell force |f| (N), the tracking error |d - x| (m) or its own valve-current output |u| (A)
leaves its limit (NaN counts as outside), on an e-stop, or when a watchdog fires.  After a trip it no
longer follows the PDTC's commands; it holds:

* with feedback: eq. (1) on a target that moves from its value at the trip to the *hold position* (the
  command of the last completed PsD step, which the PDTC resumes from) along a cosine ramp of
  ``ramp_ticks`` servo periods (the shape of the step ramps), then stays there: the current changes
  smoothly, never by a step;
* without feedback (the DAQ went stale): the output current ramps from its last value to zero along
  the same shape (valves closed); once samples are back, the target starts where eq. (1) gives the
  current output (bumpless) and ramps to the hold position.

Nothing resumes by itself: :meth:`ServoGuard.reset` clears a trip only once no cause remains.

ROS-free: the AC node and the single-process reference (:func:`pdtm_ros.core.psd_test.run_realistic`
with a guard) call the same methods, tick by tick.  Units: SI (m, N, A), time in servo ticks.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pdtm_ros.core.jit_cache import njit

from pdtm_ros.core.controller import ActuatorController, ac_current
from pdtm_ros.core.steps import StepSchedule

LIMITS = ("displacement", "force", "tracking_error", "current")
_UNITS = {"displacement": "m", "force": "N", "tracking_error": "m", "current": "A"}
_SYMBOL = {"displacement": "|x|", "force": "|f|", "tracking_error": "|d - x|", "current": "|u|"}


@njit(cache=True, inline="always")
def first_violation(x, f, d, u, lim):
    """0 if every limit holds, else ``1 + q n + i`` for the first limit q (row of ``lim``: 0 |x| m,
    1 |f| N, 2 |d - x| m, 3 |u| A) exceeded on floor i.  NaN is never within a limit."""
    n = x.shape[0]
    for i in range(n):
        if not abs(x[i]) <= lim[0, i]:
            return 1 + i
        if not abs(f[i]) <= lim[1, i]:
            return 1 + n + i
        if not abs(d[i] - x[i]) <= lim[2, i]:
            return 1 + 2 * n + i
        if not abs(u[i]) <= lim[3, i]:
            return 1 + 3 * n + i
    return 0


@njit(cache=True, inline="always")
def checked_current(gd, gf, x, f, d, u, lim):
    """Eq. (1) into ``u`` (A), then :func:`first_violation`: one compiled call per servo tick."""
    ac_current(gd, gf, x, f, d, u)
    return first_violation(x, f, d, u, lim)


@dataclass(frozen=True)
class Limits:
    """Per-floor limits (vectors of length n): displacement m, force N, tracking error m, current A."""

    displacement: np.ndarray
    force: np.ndarray
    tracking_error: np.ndarray
    current: np.ndarray

    def matrix(self) -> np.ndarray:
        return np.array([self.displacement, self.force, self.tracking_error, self.current], dtype=float)


@dataclass
class Trip:
    """Why and when the interlock tripped (the first cause; later ones are counted, not kept)."""

    cause: str  # displacement | force | tracking_error | current | estop | watchdog
    detail: str  # one line for the operator
    tick: int  # servo tick of the DAQ sample it tripped on (or the next one the AC answers)
    floor: int | None = None  # 1-based, limit trips
    value: float | None = None
    limit: float | None = None
    values: dict = field(default_factory=dict)  # x, f, d, u at the trip (limit trips)

    def report(self) -> dict[str, str]:
        out = {"cause": self.cause, "detail": self.detail, "tick": str(self.tick)}
        for key in ("floor", "value", "limit"):
            if getattr(self, key) is not None:
                out[key] = repr(getattr(self, key))
        out.update({k: repr([float(v) for v in a]) for k, a in self.values.items()})
        return out


def describe_violation(code: int, x, f, d, u, lim) -> tuple[str, int, float, float]:
    """(limit name, floor 1-based, value, limit) of a :func:`first_violation` code."""
    n = len(x)
    q, i = divmod(code - 1, n)
    name = LIMITS[q]
    value = (abs(x[i]), abs(f[i]), abs(d[i] - x[i]), abs(u[i]))[q]
    return name, i + 1, float(value), float(lim[q, i])


class ServoGuard:
    """The AC's per-tick law with interlocks: eq. (1) while armed, the safe hold once tripped."""

    def __init__(self, controller: ActuatorController, limits: Limits, ramp_ticks: int):
        self.controller = controller
        self.gd, self.gf = controller.gd, controller.gf
        self.u = controller.u  # output currents, A (the controller's array)
        self.lim = limits.matrix()
        n = len(self.gd)
        if self.lim.shape != (4, n):
            raise ValueError(f"limits: expected 4 vectors of {n} values, got shape {self.lim.shape}")
        self.ramp = StepSchedule(max(int(ramp_ticks), 1), 0, "cosine")
        self._zero = np.zeros(n)
        self.target = self._zero  # the target (m) eq. (1) used last
        self.hold_position = self._zero  # command of the last completed PsD step, m
        self.trip: Trip | None = None
        self.trips = 0  # trips so far (each reset starts a new count)
        self.tick = -1
        self.feedback = True
        self._hold_from = self._zero
        self._u_from = self._zero
        self._hold_j = 0

    # -- per tick --------------------------------------------------------------------------------
    def current(self, x, f, d, tick: int | None = None) -> np.ndarray:
        """Valve currents (A) for DAQ sample (x m, f N) and command d (m) at ``tick`` (default: the
        next one).  A limit exceeded trips on this very sample and the hold law answers it."""
        self.tick = self.tick + 1 if tick is None else tick
        if self.trip is None:
            code = checked_current(self.gd, self.gf, x, f, d, self.u, self.lim)
            self.target = d
            if code == 0:
                return self.u
            self.trip_on_limit(code, x, f, d)
        return self._hold(x, f)

    def trip_on_limit(self, code: int, x, f, d) -> None:
        """Trip on the limit :func:`checked_current` reported (``code``) for sample (x m, f N), command
        d (m) and the output ``self.u`` (A) of tick ``self.tick``; the hold answers that sample."""
        self.target = d
        name, floor, value, limit = describe_violation(code, x, f, d, self.u, self.lim)
        self._trip(Trip(name, f"{name} limit on floor {floor}: {_SYMBOL[name]} = {value:.6g} "
                              f"{_UNITS[name]} > {limit:.6g} {_UNITS[name]} at tick {self.tick}",
                        self.tick, floor, value, limit,
                        {"x": np.array(x), "f": np.array(f), "d": np.array(d), "u": self.u.copy()}))

    # -- ticks run outside (the fused reference loop, core.fused_servo) ---------------------------
    def armed_ticks(self, ticks: int, target) -> None:
        """``ticks`` more samples were answered by :func:`checked_current` with no limit exceeded, the
        last one with command ``target`` (m)."""
        self.tick += ticks
        self.target = target

    def hold_ramp(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tripped, with feedback: the hold law's target ramp still to run, (from m, to m, fractions of
        the remaining ticks) -- eq. (1) on it is the hold (:meth:`_hold`)."""
        return self._hold_from, self.hold_position, self.ramp.fractions[self._hold_j:]

    def held(self, ticks: int, target) -> None:
        """``ticks`` ticks of the hold law were run outside, the last one with target ``target`` (m)."""
        self._hold_j += ticks
        self.tick += ticks
        self.target = target

    def _hold(self, x, f) -> np.ndarray:
        j = self._hold_j
        self._hold_j += 1
        if not self.feedback:
            self.u[:] = self.ramp.command(self._u_from, self._zero, j)
            return self.u
        self.target = self.ramp.command(self._hold_from, self.hold_position, j)
        return self.controller.current(x, f, self.target)

    def verify(self, x, f, d, tick: int) -> bool:
        """End of a PsD step: the DAQ sample (x m, f N) that completes the step to command d (m).
        True if it is within the displacement, force and tracking limits (d becomes the hold
        position); False, tripped, if not — then the step is not complete."""
        if self.trip is not None:
            return False
        code = first_violation(x, f, d, self._zero, self.lim)
        if code == 0:
            self.hold_position = d
            return True
        name, floor, value, limit = describe_violation(code, x, f, d, self._zero, self.lim)
        self._trip(Trip(name, f"{name} limit on floor {floor} at the end of a step: {_SYMBOL[name]} = "
                              f"{value:.6g} {_UNITS[name]} > {limit:.6g} {_UNITS[name]} at tick {tick}",
                        tick, floor, value, limit, {"x": np.array(x), "f": np.array(f), "d": np.array(d)}))
        self.tick = tick - 1  # the hold answers this sample
        return False

    # -- trips from outside -------------------------------------------------------------------
    def _trip(self, trip: Trip) -> None:
        self.trip = trip
        self.trips += 1
        self._hold_from = self.target
        self._hold_j = 0

    def trip_now(self, cause: str, detail: str, tick: int) -> bool:
        """E-stop or watchdog: hold from the last target.  False if already tripped (first cause kept)."""
        if self.trip is not None:
            return False
        self._trip(Trip(cause, detail, tick))
        return True

    def lose_feedback(self, detail: str, tick: int) -> bool:
        """The DAQ went stale: trip (if not yet) and ramp the current output to zero from its value now."""
        first = self.trip_now("watchdog", detail, tick)
        self.feedback = False
        self._u_from = self.u.copy()
        self._hold_j = 0
        return first

    def regain_feedback(self, x, f) -> None:
        """Samples are back (still tripped): bumpless, the target starts where eq. (1) gives the present
        output, ``x + (u + Gf f) / Gd``, and ramps to the hold position."""
        if self.feedback:
            return
        self.feedback = True
        self._hold_from = np.asarray(x) + (self.u + self.gf * np.asarray(f)) / self.gd
        self._hold_j = 0

    # -- state ------------------------------------------------------------------------------------
    def hold_left(self, settle_ticks: int = 0) -> int:
        """Ticks of the hold law still to run until the target has been at the hold position for
        ``settle_ticks`` (<= 0: done)."""
        return self.ramp.ramp_ticks + settle_ticks - self._hold_j

    def hold_done(self, settle_ticks: int = 0) -> bool:
        """Tripped, holding with feedback, the target at the hold position for ``settle_ticks`` more."""
        return self.trip is not None and self.feedback and self.hold_left(settle_ticks) <= 0

    def reset_blockers(self, x, f) -> list[str]:
        """What still stands in the way of a reset (empty: it may be cleared); (x, f) the newest sample."""
        if self.trip is None:
            return []
        if not self.feedback:
            return ["no DAQ feedback: the valves are closed until samples arrive"]
        if self._hold_j < self.ramp.ramp_ticks:
            return [f"hold ramp in progress ({self.ramp.ramp_ticks - self._hold_j} ticks left)"]
        code = first_violation(np.asarray(x, dtype=float), np.asarray(f, dtype=float), self.target, self.u,
                               self.lim)
        if code:
            name, floor, value, limit = describe_violation(code, x, f, self.target, self.u, self.lim)
            return [f"{name} still beyond its limit on floor {floor} ({value:.6g} {_UNITS[name]} > "
                    f"{limit:.6g} {_UNITS[name]})"]
        return []

    def reset(self) -> None:
        """Clear the trip (call only when :meth:`reset_blockers` is empty): the target stays at the
        hold position, from which the next command ramps."""
        self.trip = None
        self.target = self.hold_position
