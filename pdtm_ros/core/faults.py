"""Fault injection for a rehearsal: what goes wrong in a lab, on purpose (ROS-free).

A fault plan is a YAML file with a list ``faults``; each fault is active from
``start`` to ``end`` s of lab time (default: the whole test) and is drawn
from its own seeded generator (``seed`` of the plan + its index), so a
rehearsal can be repeated exactly.

=============  ==========================================  =================================
``kind``       keys                                        effect
=============  ==========================================  =================================
``latency``    ``topic``, ``delay`` (s)                    every message published late
``jitter``     ``topic``, ``sigma`` (s)                    an added delay ``|N(0, sigma)|``
``drop``       ``topic``, ``rate`` (0..1)                  messages lost with that probability
``sensor``     ``channel`` (displacement|force), ``floor``  ``mode``: ``noise`` (``value`` =
               (1-based), ``mode``, ``value``               sd, m or N), ``bias`` (m or N),
                                                           ``spike`` (``value`` = amplitude,
                                                           ``rate`` = spikes per s), ``dropout``
                                                           (the channel reads NaN), ``stuck``
                                                           (holds its reading at ``start``)
``actuator``   ``floor``, ``mode``, ``value``               ``saturation``: rated current
                                                           (A); ``capacity``: force
                                                           capacity (N)
=============  ==========================================  =================================

Topic faults act on the publishing node with the wall clock (real clock mode);
in lockstep (sim clock) a late or lost servo message would only stall the
test, so they are refused there.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

TOPIC_KINDS = ("latency", "jitter", "drop")
SENSOR_MODES = ("noise", "bias", "spike", "dropout", "stuck")
ACTUATOR_MODES = ("saturation", "capacity")


class FaultPlanError(ValueError):
    """A fault plan that cannot be used (one line: what and how to fix it)."""


@dataclass
class Fault:
    kind: str
    start: float = 0.0  # s of lab time
    end: float = float("inf")  # s of lab time
    topic: str = ""
    delay: float = 0.0  # s
    sigma: float = 0.0  # s
    rate: float = 0.0  # probability (drop) or spikes per second (sensor spike)
    channel: str = ""
    floor: int = 0  # 0-based
    mode: str = ""
    value: float = 0.0
    rng: np.random.Generator = field(default=None, repr=False)

    def active(self, t: float) -> bool:
        return self.start <= t < self.end

    def describe(self) -> str:
        window = f"{self.start:g}–{self.end:g} s" if np.isfinite(self.end) else f"from {self.start:g} s"
        if self.kind in TOPIC_KINDS:
            what = {"latency": f"+{self.delay * 1e3:g} ms", "jitter": f"σ {self.sigma * 1e3:g} ms",
                    "drop": f"{self.rate:.1%} lost"}[self.kind]
            return f"{self.kind} on {self.topic}: {what}, {window}"
        target = f"{self.channel} floor {self.floor + 1}" if self.kind == "sensor" else f"actuator floor {self.floor + 1}"
        return f"{target}: {self.mode} {self.value:g}, {window}"


def _number(entry: dict, key: str, where: str, low: float = 0.0, high: float = float("inf"),
            default: float | None = None) -> float:
    if key not in entry:
        if default is None:
            raise FaultPlanError(f"{where}: '{key}' is required")
        return default
    value = entry[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) \
            or not low <= value <= high:
        raise FaultPlanError(f"{where}.{key}: expected a number in [{low:g}, {high:g}], got {value!r}")
    return float(value)


def _choice(entry: dict, key: str, where: str, choices) -> str:
    value = entry.get(key)
    if value not in choices:
        raise FaultPlanError(f"{where}.{key}: expected one of {', '.join(choices)}, got {value!r}")
    return value


@dataclass
class FaultPlan:
    faults: list[Fault]
    source: str = ""

    @classmethod
    def load(cls, path: str | Path, n_floors: int, topics=None, real_clock: bool = True) -> "FaultPlan":
        """Read and check a plan; ``topics``: the topic names faults may name (None: any)."""
        path = Path(path)
        try:
            doc = yaml.safe_load(path.read_text())
        except OSError as exc:
            raise FaultPlanError(f"fault plan {path}: cannot read it ({exc.strerror}); give an existing "
                                 "YAML file") from exc
        except yaml.YAMLError as exc:
            raise FaultPlanError(f"fault plan {path}: not valid YAML ({str(exc).splitlines()[0]})") from exc
        if not isinstance(doc, dict) or not isinstance(doc.get("faults"), list):
            raise FaultPlanError(f"fault plan {path}: expected a mapping with a list 'faults'")
        seed = doc.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise FaultPlanError(f"fault plan {path}: seed: expected a non-negative integer, got {seed!r}")
        unknown = set(doc) - {"faults", "seed"}
        if unknown:
            raise FaultPlanError(f"fault plan {path}: unknown keys {sorted(unknown)} (known: faults, seed)")
        faults = [cls._fault(entry, f"fault plan {path}: faults[{i}]", n_floors, topics, real_clock,
                             np.random.default_rng([seed, i])) for i, entry in enumerate(doc["faults"])]
        return cls(faults, str(path))

    @staticmethod
    def _fault(entry, where: str, n: int, topics, real_clock: bool, rng) -> Fault:
        if not isinstance(entry, dict):
            raise FaultPlanError(f"{where}: expected a mapping with 'kind'")
        kind = _choice(entry, "kind", where, TOPIC_KINDS + ("sensor", "actuator"))
        f = Fault(kind=kind, rng=rng, start=_number(entry, "start", where, default=0.0),
                  end=_number(entry, "end", where, default=float("inf")))
        if f.end <= f.start:
            raise FaultPlanError(f"{where}: end ({f.end:g} s) must come after start ({f.start:g} s)")
        known = {"kind", "start", "end"}
        if kind in TOPIC_KINDS:
            if not real_clock:
                raise FaultPlanError(f"{where}: a {kind} fault needs the real clock (in sim-clock lockstep a late "
                                     "or lost servo message only stalls the test): run with --clock real")
            f.topic = entry.get("topic", "")
            if topics is not None and f.topic not in topics:
                raise FaultPlanError(f"{where}.topic: {f.topic!r} is not a rig topic (known: {', '.join(sorted(topics))})")
            key = {"latency": "delay", "jitter": "sigma", "drop": "rate"}[kind]
            setattr(f, key, _number(entry, key, where, high=1.0 if kind == "drop" else 10.0))
            known |= {"topic", key}
        else:
            f.floor = int(_number(entry, "floor", where, low=1, high=n)) - 1
            if kind == "sensor":
                f.channel = _choice(entry, "channel", where, ("displacement", "force"))
                f.mode = _choice(entry, "mode", where, SENSOR_MODES)
                known |= {"channel", "floor", "mode"}
                if f.mode in ("noise", "bias", "spike"):
                    f.value = _number(entry, "value", where, low=-np.inf if f.mode == "bias" else 0.0)
                    known.add("value")
                if f.mode == "spike":
                    f.rate = _number(entry, "rate", where)
                    known.add("rate")
            else:
                f.mode = _choice(entry, "mode", where, ACTUATOR_MODES)
                f.value = _number(entry, "value", where)
                known |= {"floor", "mode", "value"}
        extra = set(entry) - known
        if extra:
            raise FaultPlanError(f"{where}: keys {sorted(extra)} do not apply to a {kind} fault"
                                 f"{' (' + f.mode + ')' if f.mode else ''}")
        return f

    def of_kind(self, *kinds: str) -> list[Fault]:
        return [f for f in self.faults if f.kind in kinds]


class SensorFaults:
    """Applies the plan's sensor faults to each DAQ sample (x in m, f in N) at lab time t (s)."""

    def __init__(self, plan: FaultPlan, servo_period: float):
        self.faults = plan.of_kind("sensor")
        self.h = servo_period
        self._held: dict[int, float] = {}

    def __bool__(self) -> bool:
        return bool(self.faults)

    def apply(self, t: float, x_m: np.ndarray, f_m: np.ndarray) -> None:
        """Modify the sample in place."""
        for i, fault in enumerate(self.faults):
            if not fault.active(t):
                self._held.pop(i, None)
                continue
            channel = x_m if fault.channel == "displacement" else f_m
            j = fault.floor
            if fault.mode == "noise":
                channel[j] += fault.value * fault.rng.standard_normal()
            elif fault.mode == "bias":
                channel[j] += fault.value
            elif fault.mode == "spike":
                if fault.rng.random() < fault.rate * self.h:
                    channel[j] += fault.value * fault.rng.choice((-1.0, 1.0))
            elif fault.mode == "dropout":
                channel[j] = np.nan
            elif fault.mode == "stuck":
                channel[j] = self._held.setdefault(i, float(channel[j]))


class ActuatorFaults:
    """Applies the plan's actuator faults to the actuators' limits (``u_max`` A, ``f_max`` N per floor)."""

    def __init__(self, plan: FaultPlan, params):
        self.faults = plan.of_kind("actuator")
        self.params = params
        self.nominal = (params.u_max.copy(), params.f_max.copy())

    def __bool__(self) -> bool:
        return bool(self.faults)

    def apply(self, t: float) -> None:
        u_max, f_max = self.nominal[0].copy(), self.nominal[1].copy()
        for fault in self.faults:
            if fault.active(t):
                limit = u_max if fault.mode == "saturation" else f_max
                limit[fault.floor] = min(limit[fault.floor], fault.value)
        self.params.u_max[:] = u_max
        self.params.f_max[:] = f_max


class TopicFaults:
    """The plan's faults on one topic: for a message published at lab time t, its delay (s) or None (lost)."""

    def __init__(self, plan: FaultPlan, topic: str):
        self.faults = [f for f in plan.of_kind(*TOPIC_KINDS) if f.topic == topic]

    def __bool__(self) -> bool:
        return bool(self.faults)

    def delay(self, t: float) -> float | None:
        total = 0.0
        for fault in self.faults:
            if not fault.active(t):
                continue
            if fault.kind == "drop":
                if fault.rng.random() < fault.rate:
                    return None
            elif fault.kind == "latency":
                total += fault.delay
            else:
                total += abs(fault.sigma * fault.rng.standard_normal())
        return total
