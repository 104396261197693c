"""The emulated plant: hydraulic actuators bolted to the instrumented specimen (ROS-free).

The seam between the controllers and what a lab would have in steel and oil, as ros2_control's
``read()`` / ``write()``: :meth:`EmulatedPlant.sample` is the DAQ reading of the plant's state
(step 1 of the servo tick, :mod:`pdtm_ros.core.psd_test`), :meth:`EmulatedPlant.step` advances one
servo period ``h`` (s) with the valve currents ``u`` (A) held (steps 3-5):

3. the specimen predicts ``x_{k+1} = x_k + h v_k + h^2/2 a_k`` (explicit Newmark, m);
4. the actuators integrate eq. (3), ``f' = -Kh x' + Kh Kq u``, exactly over the tick with ``u`` held and
   the piston moving from ``x_k`` to ``x_{k+1}``: ``f_{k+1}`` (N);
5. the specimen takes ``f_{k+1}``: ``F(x_{k+1})``, ``a_{k+1}``, ``v_{k+1}``.

The plant has two halves, :class:`PlantSpecimen` (specimen dynamics, DAQ instruments, sensor faults: the
``building`` node) and :class:`PlantActuators` (eq. (3) with the valve model, actuator faults: the
``hydraulic_actuators`` node).  The reference run, the lab device behind the hardware link and a composed
plant (both nodes in one process) drive one :class:`EmulatedPlant`; two node processes each drive their
half and exchange ``x_{k+1}`` and ``f_{k+1}`` as messages, with the same calls in the same order, so
every arrangement gives the same numbers to the bit.
"""
from __future__ import annotations

import numpy as np

from pdtm_ros.core.actuator import HydraulicActuators
from pdtm_ros.core.building import SpecimenDynamics
from pdtm_ros.core.faults import ActuatorFaults, FaultPlan, SensorFaults
from pdtm_ros.core.instruments import Instruments


class PlantSpecimen:
    """The specimen under the actuators and its DAQ: steps 1, 3 and 5 of the servo tick.

    ``k`` is the tick of the state held (lab time ``k h`` s, the time the sensor faults' windows refer to)."""

    def __init__(self, dynamics: SpecimenDynamics, instruments: Instruments, plan: FaultPlan | None = None):
        self.dynamics = dynamics
        self.instruments = instruments
        self.sensor_faults = SensorFaults(plan, dynamics.h) if plan is not None else None
        self.k = 0

    @property
    def x(self) -> np.ndarray:
        """True floor displacements x_k (m)."""
        return self.dynamics.x

    def sample(self, force: np.ndarray):
        """Step 1: the DAQ reading (x_meas m, f_meas N) of x_k and the load cells' force ``force`` (N);
        the arrays are the instruments' buffers, overwritten by the next call."""
        return self.read(self.dynamics.x, force, self.k)

    def read(self, x: np.ndarray, force: np.ndarray, k: int):
        """The DAQ reading of displacements ``x`` (m) and forces ``force`` (N) at tick ``k``, sensor faults
        included (:meth:`sample`; the ideal AC reads the displacement it imposed)."""
        x_m, f_m = self.instruments.read(x, force)
        if self.sensor_faults:
            self.sensor_faults.apply(k * self.sensor_faults.h, x_m, f_m)
        return x_m, f_m

    def predict(self) -> np.ndarray:
        """Step 3: move to x_{k+1} (m, returned: the specimen's own array)."""
        self.dynamics.predict()
        return self.dynamics.x

    def settle(self, force: np.ndarray) -> None:
        """Step 5: take the actuator forces f_{k+1} (N) at x_{k+1}; the specimen is at tick k+1."""
        self.dynamics.correct(force)
        self.k += 1


class PlantActuators:
    """The hydraulic actuators, eq. (3) with the valve model: step 4 of the servo tick.

    ``k`` counts the ticks stepped (lab time ``k h`` s for the actuator faults' windows)."""

    def __init__(self, actuators: HydraulicActuators, plan: FaultPlan | None = None):
        self.model = actuators
        self.faults = ActuatorFaults(plan, actuators.p) if plan is not None else None
        self.x = np.zeros(actuators.force.shape)  # piston positions, m
        self.k = 0

    @property
    def force(self) -> np.ndarray:
        """Actuator forces now (N)."""
        return self.model.force

    def actuate(self, u: np.ndarray, x_next: np.ndarray) -> np.ndarray:
        """Step 4: valve currents u (A) held while the pistons move from x_k to ``x_next`` (m): f_{k+1} (N)."""
        if self.faults:
            self.faults.apply(self.k * self.model.h)
        self.model.step(u, x_next - self.x, x_next)
        self.x = x_next.copy()
        self.k += 1
        return self.model.force


def current_out_of_turn(answered: int, k: int) -> str | None:
    """Sim clock's pairing rule: tick k (k >= 1) takes the AC's answer to DAQ sample k-1; the reason a
    current answering sample ``answered`` breaks it (None: it does not)."""
    if answered == k - 1:
        return None
    return f"valve current of DAQ sample {answered} arrived when tick {k} needed sample {k - 1}"


class ValveHold:
    """Real clock: the valves' zero-order hold of the AC's newest current, and when the emulated plant waits.

    In the lockstep, as from a lab's AC, the valves take over the servo interval [t_j, t_{j+1}] the AC's
    answer to DAQ sample j-1 (one period of computation, :mod:`pdtm_ros.core.psd_test`).  On the wall clock
    they hold the newest current they have; but an AC held up by the emulating machine (not by its design)
    would make them hold a stale one for longer than the servo loop's delay margin: the linearised default
    loop (:func:`pdtm_ros.core.loop_design.sampled_loop` with a longer delay) has spectral radius 0.946 /
    0.972 / 1.005 with the answer to sample j-1 / j-2 / j-3 at 1024 Hz, and goes unstable from j-7 at
    2048 Hz.  So interval j waits (:meth:`ready` False, counted) for a current that answers a sample at
    most ``lag_max`` ticks before j (0: never waits), and the plant's lab time then runs slower than the
    wall clock; but not longer than ``wait_max`` s (then it runs on what it holds, counted): no fresher
    current may come (DAQ samples lost on the way, an AC gone).  Ticks are those of the DAQ's grid;
    before the AC's first current the valves hold zero, as the answer to the sample before tick 0."""

    WAIT_MAX = 0.02  # s: the default of current_wait_max: past the AC's closure tail at 2048 Hz, and 3 DAQ samples lost in a row

    def __init__(self, n: int, lag_max: int, wait_max: float = WAIT_MAX):
        self.u = np.zeros(n)  # valve currents held, A
        self.answered = -1  # the DAQ sample they answer
        self.lag_max, self.wait_max = lag_max, wait_max
        self.waits = 0  # intervals that waited
        self.gave_up = 0  # intervals that waited wait_max and ran on the current held
        self.waited = 0.0  # s the interval last made ready had waited (0: it did not wait)
        self._since = None  # monotonic s when the interval waiting started to wait

    def take(self, answered: int, u: np.ndarray) -> None:
        """A current ``u`` (A) from the AC, its answer to DAQ sample ``answered``."""
        if answered >= self.answered:
            self.u, self.answered = np.array(u, dtype=float), answered

    def ready(self, interval: int, now: float) -> bool:
        """May interval ``interval`` run at ``now`` (monotonic s) on the current held?  False: it waits
        (counted once); ask again when the next current has been taken, and by ``deadline()``."""
        fresh = self.lag_max == 0 or interval - self.answered <= self.lag_max
        if not fresh and self._since is None:
            self._since = now
            self.waits += 1
            return False
        waited = 0.0 if self._since is None else now - self._since
        if fresh or waited >= self.wait_max:
            self.gave_up += not fresh
            self.waited, self._since = waited, None
            return True
        return False

    def deadline(self) -> float | None:
        """Monotonic s at which the interval waiting stops waiting (None: none waits)."""
        return None if self._since is None else self._since + self.wait_max


class EmulatedPlant:
    """Actuators + specimen + DAQ advanced tick by tick (the read/write seam, see the module doc)."""

    def __init__(self, specimen: PlantSpecimen, actuators: PlantActuators):
        self.specimen = specimen
        self.actuators = actuators

    @classmethod
    def build(cls, dynamics: SpecimenDynamics, actuators: HydraulicActuators, instruments: Instruments,
              plan: FaultPlan | None = None) -> "EmulatedPlant":
        return cls(PlantSpecimen(dynamics, instruments, plan), PlantActuators(actuators, plan))

    @property
    def ticks(self) -> int:
        """Servo ticks stepped so far."""
        return self.specimen.k

    def sample(self):
        """Step 1: DAQ reading (x_meas m, f_meas N) of the state now (the instruments' buffers)."""
        return self.specimen.sample(self.actuators.force)

    def step(self, u: np.ndarray) -> None:
        """Steps 3-5: one servo tick with the valve currents u (A) held."""
        self.specimen.settle(self.actuators.actuate(u, self.specimen.predict()))
