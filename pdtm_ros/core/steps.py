"""The PsD step as the PDTC and the AC share it, and the record of a run.

:class:`StepSchedule` is the ramp + hold of every step in servo ticks (the
command the AC follows between the PDTC's d_n and d_{n+1});
:class:`RunHistory` holds a test's per-step (and per-tick) arrays.  Neither
knows anything of the plant.  Units: SI; ticks at the servo rate.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pdtm_ros.core.jit_cache import njit


RAMP_SHAPES = ("cosine", "linear")


@njit(cache=True, inline="always")
def ramp_point(d_prev, d_next, fraction, out):
    """A point of the ramp: ``out = d_prev + (d_next - d_prev) * fraction`` (m), element by element."""
    for i in range(out.shape[0]):
        out[i] = d_prev[i] + (d_next[i] - d_prev[i]) * fraction


@njit(cache=True, inline="always")
def step_command(d_prev, d_next, fractions, j, out):
    """The AC's command at tick ``j`` (0-based) of a step from ``d_prev`` to ``d_next`` (m), into ``out``: the
    ramp's point ``fractions[j]`` of the way, ``d_next`` itself from the ramp's last tick on (the hold)."""
    if j + 1 >= fractions.shape[0]:
        for i in range(out.shape[0]):
            out[i] = d_next[i]
    else:
        ramp_point(d_prev, d_next, fractions[j], out)


@dataclass(frozen=True)
class StepSchedule:
    """Ramp and hold of each PsD step, in servo ticks.

    ``cosine`` ramps (zero velocity at both ends) excite the oil-column mode
    of the actuator/specimen far less than ``linear`` ones, so the measured
    force at the end of the hold carries less of the specimen's inertia.
    """

    ramp_ticks: int
    hold_ticks: int
    shape: str = "cosine"

    def __post_init__(self):
        if self.shape not in RAMP_SHAPES:
            raise ValueError(f"ramp shape {self.shape!r}: use one of {RAMP_SHAPES}")
        fractions = np.arange(1, self.ramp_ticks + 1) / self.ramp_ticks
        if self.shape == "cosine":
            fractions = 0.5 - 0.5 * np.cos(np.pi * fractions)
        object.__setattr__(self, "_fractions", fractions)

    @property
    def ticks(self) -> int:
        return self.ramp_ticks + self.hold_ticks

    def command(self, d_prev: np.ndarray, d_next: np.ndarray, j: int) -> np.ndarray:
        """Command (m) at tick j (0-based) of a step from d_prev to d_next (:func:`step_command`)."""
        out = np.empty(len(d_next))
        step_command(np.asarray(d_prev, dtype=float), np.asarray(d_next, dtype=float), self._fractions, j, out)
        return out

    @property
    def fractions(self) -> np.ndarray:
        """The ramp's fraction of the way at tick j = 0 .. ramp_ticks - 1 (the last one is 1)."""
        return self._fractions


@dataclass
class RunHistory:
    """Per-step arrays (index 0 = initial state) and, for realistic AC, per-tick arrays."""

    t: np.ndarray  # s (earthquake time)
    ag: np.ndarray  # m/s^2
    d: np.ndarray  # PDTC displacement state, m
    d_cmd: np.ndarray  # command imposed during the step ending at this index, m
    x_meas: np.ndarray  # measured displacement at end of hold, m
    f_meas: np.ndarray  # measured restoring force at end of hold, N
    v: np.ndarray  # m/s
    a: np.ndarray  # m/s^2
    x_true: np.ndarray  # true specimen displacement at end of hold, m
    r_true: np.ndarray  # true restoring force F(x_true) at end of hold, N
    servo: dict[str, np.ndarray] = field(default_factory=dict)
    trip: object = None  # with a guard: the interlock's Trip that ended the run early (core.interlocks)

    def arrays(self) -> dict[str, np.ndarray]:
        out = {k: getattr(self, k) for k in ("t", "ag", "d", "d_cmd", "x_meas", "f_meas", "v", "a", "x_true",
                                            "r_true")}
        out.update({f"servo_{k}": v for k, v in self.servo.items()})
        return out
