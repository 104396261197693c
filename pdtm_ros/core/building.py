"""Shear building: lumped floor masses on story springs (the emulated specimen).

Units: kg, m, s, N.  Floor i (0-based, 0 = first floor) sits on story i,
whose drift is ``x[i] - x[i-1]`` (``x[-1]`` = ground = 0).

Two roles:

* the restoring force ``F(x)`` of eq. (2) of the paper, with its initial
  stiffness matrix ``K`` (what the PDTC knows of the specimen: an estimate);
* the *physical* specimen dynamics ``M x'' + C x' + F(x) = f`` under the
  actuator forces f, integrated at the servo rate by :class:`SpecimenDynamics`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pdtm_ros.core.jit_cache import njit, plain_rows

from pdtm_ros.core.hysteresis import StorySpring, initial_state, spring_trial
from pdtm_ros.core.structure import natural_frequencies, rayleigh_damping, shear_stiffness


@njit(cache=True, inline="always")
def restoring_force(kinds, params, committed, trial, x, out):
    """Trial floor restoring forces F(x) (N) into ``out``; returns nothing.

    Story shear V_i acts on floor i (+) and floor i-1 (-).
    """
    n = x.shape[0]
    below = 0.0
    for i in range(n):
        v, _k = spring_trial(kinds[i], params[i], committed[i], trial[i], x[i] - below)
        out[i] = v
        if i > 0:
            out[i - 1] -= v
        below = x[i]


@njit(cache=True, inline="always")
def commit_states(committed, trial):
    for i in range(trial.shape[0]):
        for q in range(trial.shape[1]):
            committed[i, q] = trial[i, q]


@njit(cache=True, inline="always")
def specimen_predict(h, x, v, a):
    """Explicit Newmark (gamma=1/2, beta=0) displacement predictor: x_{k+1} = x + h v + h^2/2 a (in place)."""
    for i in range(x.shape[0]):
        x[i] += h * v[i] + 0.5 * h * h * a[i]


@njit(cache=True, inline="always")
def specimen_correct(h, x, v, a, f_act, minv_eff, c, kinds, params, committed, trial, rforce, rhs):
    """Finish the tick at x_{k+1}: F(x_{k+1}) (committed), then a_{k+1} and v_{k+1} from
    ``M a + C v + F(x) = f_act`` with the actuator forces f_act (N) at x_{k+1}.

    ``minv_eff`` = inverse of (M + h/2 C).  a, v, rforce are updated in place; ``rhs`` (n) is scratch.
    """
    n = x.shape[0]
    restoring_force(kinds, params, committed, trial, x, rforce)
    commit_states(committed, trial)
    for i in range(n):
        s = 0.0
        for j in range(n):
            s += c[i, j] * (v[j] + 0.5 * h * a[j])
        rhs[i] = f_act[i] - rforce[i] - s
    for i in range(n):
        an = 0.0
        for j in range(n):
            an += minv_eff[i, j] * rhs[j]
        v[i] += 0.5 * h * (a[i] + an)
        a[i] = an


class ShearBuilding:
    """n-story shear building with one :class:`StorySpring` per story."""

    def __init__(self, masses, springs: list[StorySpring], damping_ratio: float = 0.0):
        self.mass = np.asarray(masses, dtype=float)
        if len(springs) != len(self.mass):
            raise ValueError("one story spring per floor mass is needed")
        self.n = len(self.mass)
        self.M = np.diag(self.mass)
        self.kinds = np.array([s.kind for s in springs], dtype=np.int64)
        self.params = np.array([s.params for s in springs])
        self.K = shear_stiffness([s.k0 for s in springs])
        self.C = rayleigh_damping(self.M, self.K, damping_ratio)
        self.committed = np.array([initial_state(s.kind, s.params[0], s.params[1]) for s in springs])
        self.trial = self.committed.copy()
        self._force = np.zeros(self.n)
        self._views = None  # the arrays as the plain kernels take them (:meth:`_plain_views`)

    def __getstate__(self):  # (copy, deepcopy, pickle: a memoryview is not copied; the copy makes its own)
        return {**self.__dict__, "_views": None}

    def _plain_views(self) -> tuple:
        """(kinds, params, committed, trial, force) for :func:`restoring_force`: the building's arrays as the
        plain kernel takes them (memoryviews, the 2-D ones row by row, :func:`.jit_cache.plain_rows`), read
        and written in place."""
        if self._views is None:
            self._views = (memoryview(self.kinds), plain_rows(self.params), plain_rows(self.committed),
                           plain_rows(self.trial), memoryview(self._force))
        return self._views

    @property
    def omega(self) -> np.ndarray:
        return natural_frequencies(self.M, self.K)

    @property
    def periods(self) -> np.ndarray:
        return 2.0 * np.pi / self.omega

    def trial_force(self, x, plain: bool = False) -> np.ndarray:
        """Restoring force F(x) (N) at trial floor displacements x (m); nothing committed.  ``plain``: the
        kernels as plain Python (the same numbers without loading numba, :mod:`.jit_cache`)."""
        x = np.asarray(x, dtype=float)
        if plain:
            k, p, c, t, f = self._plain_views()
            restoring_force.plain(k, p, c, t, memoryview(x), f)
        else:
            restoring_force(self.kinds, self.params, self.committed, self.trial, x, self._force)
        return self._force.copy()

    def commit(self, plain: bool = False) -> None:
        """Trial state to committed (``plain``: numpy's copy of the array, what :func:`commit_states` does
        item by item in the compiled loops)."""
        if plain:
            self.committed[:, :] = self.trial
        else:
            commit_states(self.committed, self.trial)

    def revert(self) -> None:
        self.trial[:, :] = self.committed

    def impose(self, x, plain: bool = False) -> np.ndarray:
        """Impose x (m) quasi-statically and commit: the ideal actuator controller (``plain``: see
        :meth:`trial_force`)."""
        f = self.trial_force(x, plain)
        self.commit(plain)
        return f


@dataclass
class SpecimenDynamics:
    """Servo-rate physical dynamics of the specimen, ``M x'' + C x' + F(x) = f`` (eq. 4, first line).

    A tick is split in two so that the actuators can act on the predicted
    position: :meth:`predict` moves to x_{k+1}; the actuators compute
    f_{k+1} from the displacement increment; :meth:`correct` takes f_{k+1}.
    """

    building: ShearBuilding
    h: float  # servo period, s

    def __post_init__(self):
        b = self.building
        self.x = np.zeros(b.n)
        self.v = np.zeros(b.n)
        self.a = np.zeros(b.n)
        self.x_prev = np.zeros(b.n)
        self.restoring = np.zeros(b.n)
        self.scratch = np.zeros(b.n)  # specimen_correct's right-hand side
        self._minv = np.linalg.inv(b.M + 0.5 * self.h * b.C)

    def predict(self) -> np.ndarray:
        """Move to x_{k+1} (m); returns the displacement increment x_{k+1} - x_k (m)."""
        self.x_prev[:] = self.x
        specimen_predict(self.h, self.x, self.v, self.a)
        return self.x - self.x_prev

    def correct(self, f_act: np.ndarray) -> None:
        """Take the actuator forces f_act (N) at x_{k+1}; updates v, a, restoring."""
        b = self.building
        specimen_correct(self.h, self.x, self.v, self.a, f_act, self._minv, b.C,
                         b.kinds, b.params, b.committed, b.trial, self.restoring, self.scratch)
