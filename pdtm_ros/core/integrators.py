"""PsD integrators of the PDTC: eq. (2), ``M x'' + C x' + F(x) = -M iota z''``.

The PDTC never evaluates F(x): each step it *predicts* the displacement to
impose, the test imposes it and measures the restoring force, and the
integrator *corrects* its state with that measured force.  Units: m, m/s,
m/s^2, N, kg; T_e in s.

* :class:`ExplicitNewmark` — gamma = 1/2, beta = 0 (central difference), the
  scheme of the paper's Ref. 9; stable for ``T_e * omega_max <= 2`` without
  damping, ``T_e <= 2 (sqrt(zeta^2 + 1) - zeta) / omega`` with it.
* the alpha operator-splitting schemes, alpha in [2/3, 1], beta = (2 - alpha)^2 / 4,
  gamma = 3/2 - alpha, the initial stiffness K as the implicit part (a lab cannot
  measure the tangent: OpenSees's ``algorithm Linear -initial``); both unconditionally
  stable for linear and softening specimens, both the same scheme for a linear specimen
  and at alpha = 1 (then: Newmark's average acceleration with the OS correction).
  They differ in *where* the restoring force of the (1 - alpha) weight is measured:

  - :class:`AlphaOSTP` (``alpha_os_tp``, OpenSees ``AlphaOS_TP``): the trapezoidal
    weighting of the restoring forces at the ends of the step, as in Nakashima,
    Kaminosono & Ishida (1990) and Combescure & Pegon (1997): the test imposes the
    predictor and the (1 - alpha) term re-uses the force measured in the previous step;
  - :class:`AlphaOS` (``alpha_os``, OpenSees ``AlphaOS``, Schellenberg's implementation
    for OpenFresco): the test imposes the displacement interpolated at t_n + alpha T_e
    between the two predictors and the whole restoring force is measured there.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pdtm_ros.core.structure import modes, natural_frequencies, rayleigh_damping


class UnstableTimeStepError(ValueError):
    """T_e violates the integrator's stability limit."""


def numerical_damping(m: np.ndarray, k: np.ndarray, zeta: float, kind: str = "rayleigh") -> np.ndarray:
    """Viscous damping matrix (N s/m) of the PsD equation: Rayleigh (modes 1 and n) or modal (every mode)."""
    if zeta == 0.0:
        return np.zeros_like(k)
    if kind == "rayleigh":
        return rayleigh_damping(m, k, zeta)
    if kind == "modal":
        lam, phi = modes(m, k)
        w = np.sqrt(lam)
        mphi = m @ phi
        return mphi @ np.diag(2.0 * zeta * w) @ mphi.T
    raise ValueError(f"damping kind {kind!r}: use 'rayleigh' or 'modal'")


def explicit_newmark_limit(m, k, c) -> float:
    """Largest stable T_e (s) of explicit Newmark for (M, C, K) (most critical mode)."""
    w = natural_frequencies(m, k)
    limits = []
    _, phi = modes(m, k)
    for j, wj in enumerate(w):
        if wj <= 0:
            continue
        pj = phi[:, j]
        zeta = float(pj @ c @ pj) / (2.0 * wj * float(pj @ m @ pj))
        limits.append(2.0 * (np.sqrt(zeta * zeta + 1.0) - zeta) / wj)
    return min(limits) if limits else np.inf


@dataclass
class PsDState:
    """State after step n: displacement d (m), velocity v (m/s), acceleration a (m/s^2)."""

    n: int
    d: np.ndarray
    v: np.ndarray
    a: np.ndarray
    r: np.ndarray  # measured restoring force used at this step, N


class PsDIntegrator:
    """Common step interface: ``start(r0, ag0)``, then per step ``predict(ag_next)`` → impose → ``correct(r)``.

    A step's products of a matrix and a vector are written ``A.dot(x)``: numpy makes the BLAS call of
    ``A @ x`` (the same bits) without the ufunc machinery around it, a good part of a step's cost at a
    few floors."""

    name = "base"

    def __init__(self, m, c, k, dt: float, iota=None):
        self.M = np.asarray(m, dtype=float)
        self.C = np.asarray(c, dtype=float)
        self.K = np.asarray(k, dtype=float)
        self.dt = float(dt)
        self.iota = np.ones(len(self.M)) if iota is None else np.asarray(iota, dtype=float)
        self._m_iota = -self.M @ self.iota  # -M iota (kg): the load of a unit ground acceleration
        self.state: PsDState | None = None

    def load(self, ag: float) -> np.ndarray:
        """Effective earthquake force P = -M iota z'' (N) for ground acceleration ag (m/s^2)."""
        return self._m_iota * ag

    def start(self, r0: np.ndarray, ag0: float) -> PsDState:
        """Initial state at rest with the measured force r0 (N) and ground acceleration ag0 (m/s^2)."""
        n = len(self.M)
        a0 = np.linalg.solve(self.M, self.load(ag0) - r0)
        self.state = PsDState(0, np.zeros(n), np.zeros(n), a0, np.asarray(r0, float).copy())
        self._r_prev = np.asarray(r0, float).copy()
        self._d_pred_prev = np.zeros(n)
        self._p_prev = self.load(ag0)
        return self.state

    # what changes from step to step (the rest is fixed by the test's M, C, K and T_e)
    _STEP_STATE = ("_r_prev", "_d_pred_prev", "_p_prev", "_ag_next")

    def checkpoint(self) -> dict:
        """The integrator's whole step-to-step state as plain numbers (JSON-safe; floats round-trip
        exactly): after ``predict`` it includes the prediction, so :meth:`restore` into an integrator
        of the same test continues with ``correct`` bit for bit as this one would."""
        if self.state is None:
            raise ValueError("checkpoint: the integrator has not started")
        s = self.state
        out = {"name": self.name, "dt": self.dt, "n": s.n,
               **{k: np.asarray(getattr(s, k)).tolist() for k in ("d", "v", "a", "r")}}
        for key in self._STEP_STATE:
            if hasattr(self, key):
                val = getattr(self, key)
                out[key] = float(val) if np.ndim(val) == 0 else np.asarray(val).tolist()
        return out

    def restore(self, ckpt: dict) -> PsDState:
        """Take the state of :meth:`checkpoint` (refused if from another integrator or time step)."""
        if ckpt.get("name") != self.name or ckpt.get("dt") != self.dt:
            raise ValueError(f"checkpoint of a {ckpt.get('name')} integrator with T_e = {ckpt.get('dt')} s does "
                             f"not fit this {self.name} with T_e = {self.dt} s")
        arr = lambda key: np.asarray(ckpt[key], dtype=float)  # noqa: E731
        self.state = PsDState(int(ckpt["n"]), arr("d"), arr("v"), arr("a"), arr("r"))
        for key in self._STEP_STATE:
            if key in ckpt:
                setattr(self, key, ckpt[key] if key == "_ag_next" else arr(key))
        return self.state

    def predict(self, ag_next: float) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def correct(self, r_meas: np.ndarray) -> PsDState:  # pragma: no cover - abstract
        """Eq. (2) of the paper, the PsD equation, at t_{n+1} with the *measured* restoring force::

            M x'' + C x' + F(x) = f = -M iota z''                        (2)

        (the paper's has no C: C is the PDTC's numerical damping) solved for the new state with
        ``F(x_{n+1})`` = ``r_meas`` (N): M kg, C N s/m, x m, x' m/s, x'' and z'' (ground) m/s^2."""
        raise NotImplementedError


class ExplicitNewmark(PsDIntegrator):
    """Explicit Newmark (gamma = 1/2, beta = 0): d_{n+1} needs only state n."""

    name = "explicit_newmark"
    _STEP_STATE = PsDIntegrator._STEP_STATE + ("_d_next",)

    def __init__(self, m, c, k, dt, iota=None):
        super().__init__(m, c, k, dt, iota)
        limit = explicit_newmark_limit(self.M, self.K, self.C)
        wmax = natural_frequencies(self.M, self.K)[-1]
        if self.dt > limit:
            raise UnstableTimeStepError(
                f"T_e = {self.dt:g} s is above the explicit Newmark stability limit {limit:.6g} s "
                f"(T_e * omega_max = {self.dt * wmax:.3f} > 2 for omega_max = {wmax:.4g} rad/s with damping): "
                "reduce /**.time_step or use pdtc.integrator 'alpha_os' or 'alpha_os_tp'")
        self._lhs_inv = np.linalg.inv(self.M + 0.5 * self.dt * self.C)

    def predict(self, ag_next: float) -> np.ndarray:
        s, T = self.state, self.dt
        self._ag_next = ag_next
        self._d_next = s.d + T * s.v + 0.5 * T * T * s.a
        return self._d_next.copy()

    def correct(self, r_meas: np.ndarray) -> PsDState:
        s, T = self.state, self.dt
        p = self.load(self._ag_next)
        a_next = self._lhs_inv.dot(p - r_meas - self.C.dot(s.v + 0.5 * T * s.a))
        v_next = s.v + 0.5 * T * (s.a + a_next)
        self.state = PsDState(s.n + 1, self._d_next, v_next, a_next, np.array(r_meas, dtype=float))
        return self.state


class _AlphaOSBase(PsDIntegrator):
    """What both alpha-OS variants share: the predictors, the Jacobian and the corrector.

    Step n -> n+1 (tilde = predictor, K = the PDTC's initial stiffness, P = -M iota z''):

    1. ``d~_{n+1} = d_n + T v_n + (1/2 - beta) T^2 a_n``,  ``v~_{n+1} = v_n + (1 - gamma) T a_n``;
    2. the test imposes the command (the variant's) and measures the restoring force r;
    3. residual R (the variant's), ``DF = M / (beta T^2) + alpha gamma / (beta T) C + alpha K``,
       ``Delta = -DF^-1 R``;
    4. ``d_{n+1} = d~_{n+1} + Delta``, ``v_{n+1} = v~_{n+1} + gamma Delta / (beta T)``,
       ``a_{n+1} = Delta / (beta T^2)`` (the acceleration's predictor is 0: ``M a_{n+1}`` is
       the ``M Delta / (beta T^2)`` part of ``DF Delta``).

    Equivalently, with the OS estimate ``r(d) ~ r~ + K (d - d~)`` of the force at the corrected
    displacement, the HHT equation of motion
    ``M a_{n+1} + (1-alpha) (C v_n + r_n) + alpha (C v_{n+1} + r_{n+1}) = (1-alpha) P_n + alpha P_{n+1}``.
    """

    _STEP_STATE = PsDIntegrator._STEP_STATE + ("_d_pred", "_v_pred")

    def __init__(self, m, c, k, dt, iota=None, alpha: float = 2.0 / 3.0):
        super().__init__(m, c, k, dt, iota)
        if not (2.0 / 3.0 - 1e-12 <= alpha <= 1.0):
            raise ValueError(f"alpha-OS needs alpha in [2/3, 1], got {alpha}: set pdtc.alpha")
        self.alpha = alpha
        self.beta = (2.0 - alpha) ** 2 / 4.0
        self.gamma = 1.5 - alpha
        T, b, g = self.dt, self.beta, self.gamma
        self._df_inv = np.linalg.inv(self.M / (b * T * T) + alpha * g / (b * T) * self.C + alpha * self.K)

    def _predictors(self, ag_next: float) -> None:
        s, T, b, g = self.state, self.dt, self.beta, self.gamma
        self._ag_next = ag_next
        self._d_pred = s.d + T * s.v + (0.5 - b) * T * T * s.a
        self._v_pred = s.v + (1.0 - g) * T * s.a

    def _residual(self, r_meas: np.ndarray, p_next: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def correct(self, r_meas: np.ndarray) -> PsDState:
        s, T, b, g = self.state, self.dt, self.beta, self.gamma
        r_meas = np.asarray(r_meas, float)
        p_next = self.load(self._ag_next)
        inc = (-self._df_inv).dot(self._residual(r_meas, p_next))
        d_next = self._d_pred + inc
        v_next = self._v_pred + g * inc / (b * T)
        a_next = inc / (b * T * T)
        self._r_prev, self._d_pred_prev, self._p_prev = r_meas.copy(), self._d_pred, p_next
        self.state = PsDState(s.n + 1, d_next, v_next, a_next, r_meas.copy())
        return self.state


class AlphaOSTP(_AlphaOSBase):
    """alpha-OS with the trapezoidal weighting of the restoring forces: OpenSees ``AlphaOS_TP``.

    Command: the predictor ``d~_{n+1}``; the test measures ``r~_{n+1} = r(d~_{n+1})``.  Residual

    ``R = alpha (C v~_{n+1} + r~_{n+1} - P_{n+1})
    + (1 - alpha) (C v_n + r~_n + K (d_n - d~_n) - P_n)``:

    the (1 - alpha) term takes the force ``r~_n`` measured in the *previous* step, at the previous
    predictor d~_n, corrected to d_n with K (OpenSees stores it as ``Put`` when it commits step n,
    ``alphaKU = 1 - alpha`` on ``Ki (Ut - Upt)`` with ``-initial``).  One measurement per step, the
    step-end forces weighted (1 - alpha, alpha): the form of Nakashima, Kaminosono & Ishida (1990)
    and Combescure & Pegon (1997).
    """

    name = "alpha_os_tp"

    def predict(self, ag_next: float) -> np.ndarray:
        self._predictors(ag_next)
        return self._d_pred.copy()

    def _residual(self, r_meas, p_next):
        s, al = self.state, self.alpha
        return (al * (self.C.dot(self._v_pred) + r_meas - p_next)
                + (1.0 - al) * (self.C.dot(s.v) + self._r_prev + self.K.dot(s.d - self._d_pred_prev) - self._p_prev))


class AlphaOS(_AlphaOSBase):
    """alpha-OS with the restoring force measured at t_n + alpha T_e: OpenSees ``AlphaOS``.

    Command: ``d~_{n+alpha} = (1 - alpha) d~_n + alpha d~_{n+1}`` (between the previous and the new
    predictor; OpenSees's ``Ualpha``); the test measures ``r~_{n+alpha} = r(d~_{n+alpha})``.  Residual

    ``R = C ((1 - alpha) v_n + alpha v~_{n+1}) + r~_{n+alpha} + (1 - alpha) K (d_n - d~_n)
    - ((1 - alpha) P_n + alpha P_{n+1})``

    (the load at t_n + alpha T_e of the piecewise-linear record).  For a linear specimen
    ``r~_{n+alpha} + (1-alpha) K (d_n - d~_n) = K ((1-alpha) d_n + alpha d~_{n+1})``, as in
    :class:`AlphaOSTP`; for a yielding one the force is measured at one interpolated state instead
    of being interpolated between two measured ones.
    """

    name = "alpha_os"

    def predict(self, ag_next: float) -> np.ndarray:
        self._predictors(ag_next)
        al = self.alpha
        return (1.0 - al) * self._d_pred_prev + al * self._d_pred

    def _residual(self, r_meas, p_next):
        s, al = self.state, self.alpha
        return (self.C.dot((1.0 - al) * s.v + al * self._v_pred) + r_meas
                + ((1.0 - al) * self.K).dot(s.d - self._d_pred_prev) - ((1.0 - al) * self._p_prev + al * p_next))


INTEGRATORS = {"explicit_newmark": ExplicitNewmark, "alpha_os": AlphaOS, "alpha_os_tp": AlphaOSTP}


def make_integrator(name: str, m, c, k, dt, alpha: float = 2.0 / 3.0) -> PsDIntegrator:
    if name not in INTEGRATORS:
        raise ValueError(f"pdtc.integrator {name!r}: use one of {sorted(INTEGRATORS)}")
    if name in ("alpha_os", "alpha_os_tp"):
        return INTEGRATORS[name](m, c, k, dt, alpha=alpha)
    return ExplicitNewmark(m, c, k, dt)
