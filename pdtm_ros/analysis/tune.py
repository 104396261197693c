"""`pdtm tune`: the AC gains and the step schedule that trade test speed against accuracy (issue 14).

The paper leaves the choice of ``Gd`` and ``Gf`` to trial and error: condition (5) ``Kh Gf > Gd > 0``
buys stability, condition (6) ``Gf K << Gd`` accuracy, and accuracy costs test speed.  This module
searches, per actuator, ``gd`` and ``gf`` and the step schedule (``ramp_time``, ``hold_time`` in whole
servo periods) for the **Pareto front** of

* lab time per test (s): PsD steps x (ramp + hold) ticks / servo rate, against
* accuracy: the realistic-vs-ideal-AC RMS error of the PDTC displacement (Figure 2, %), the largest over
  the floors counted (``floors``); the peak error and the end-of-hold tracking error are reported with it.

The search is an epsilon-constraint scan over lab time: each candidate schedule fixes the lab time, and
:func:`scipy.optimize.differential_evolution` minimises the error over the gains: per floor log10 ``gd``
(within ``gain_span`` of the config's) and log10 of the condition-(5) margin ``Kh Gf / Gd`` (from ``margin5``
to ``gain_span`` x the config's), so that (5) with its margin holds by construction and the budget is not
spent on gains it refuses; the config's gains are in the first population;
its evaluations Dask tasks (its ``workers=`` map runs them through :func:`pdtm_ros.analysis.runner.run_tasks`).
The front is the non-dominated set of every feasible evaluation.

A candidate is *feasible* when (the constraints, :class:`Constraints`):

1. condition (5) holds with a margin: ``Kh Gf / Gd >= margin5`` on every floor;
2. the emulated sampled loop is stable with a margin: spectral radius ``<= rho_max``;
3. a step command settles within the step: the loop's 2 % settling time of a unit *step* command
   ``<= ramp_time + hold_time`` (the step's smoother ramp settles no later);
4. on the test's motion the valve current never saturates (``|u| <= u_max``) and the pistons stay within
   their stroke, and
5. the AC's interlock limits are never approached: the peak of what each interlock checks (|x|, |f|,
   |d - x|, |u|, every servo tick) stays below ``limit_fraction`` of its limit.

1-3 are the loop-design analysis (`pdtm check`'s figures, cheap): a candidate that fails one is pruned
without running its test; 4-5 need the test (a reference run with the realistic AC, as `pdtm sweep`).
"""
from __future__ import annotations

import math
import re
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from pdtm_ros.params.config import SHARED, ConfigError, LabConfig

_PENALTY_PRUNED = 1e6  # objective of a candidate the loop design refuses (+ how far it is off)
_PENALTY_RUN = 1e3  # objective of a candidate whose test breaks a constraint (+ how far it is off)


@dataclass(frozen=True)
class Constraints:
    """What a feasible candidate must meet (see the module docstring)."""

    margin5: float = 1.5  # Kh Gf / Gd >= this, every floor
    rho_max: float = 0.98  # spectral radius of the sampled loop <= this
    limit_fraction: float = 0.8  # peak of each interlock's quantity <= this fraction of its limit

    def check(self) -> None:
        if not self.margin5 > 1.0:
            raise ConfigError(f"--margin5 {self.margin5}: condition (5) needs Kh Gf / Gd > 1: give a margin > 1")
        if not 0.0 < self.rho_max < 1.0:
            raise ConfigError(f"--rho-max {self.rho_max}: a stable sampled loop has spectral radius < 1: "
                              "give a value in (0, 1)")
        if not 0.0 < self.limit_fraction <= 1.0:
            raise ConfigError(f"--limit-fraction {self.limit_fraction}: a fraction of the interlock limits, "
                              "in (0, 1]")


@dataclass(frozen=True)
class Schedule:
    """One PsD step: ``ramp`` + ``hold`` servo ticks."""

    ramp: int
    hold: int

    @property
    def ticks(self) -> int:
        return self.ramp + self.hold

    def label(self) -> str:
        return f"{self.ramp}+{self.hold}"


def parse_schedule(text: str) -> Schedule:
    """``RAMP+HOLD`` in servo ticks, e.g. ``32+64``."""
    a, plus, b = text.partition("+")
    try:
        ramp, hold = int(a), int(b)
    except ValueError:
        ramp = hold = -1
    if not plus or ramp < 1 or hold < 0:
        raise ConfigError(f"--schedule {text!r}: expected RAMP+HOLD in whole servo periods, RAMP >= 1, HOLD >= 0, "
                          "e.g. 32+64")
    return Schedule(ramp, hold)


def parse_floors(text: str | None, n: int) -> tuple[int, ...]:
    """The 1-based floors whose error counts (``1,2``; None: all)."""
    if text is None:
        return tuple(range(1, n + 1))
    floors = []
    for part in text.split(","):
        try:
            f = int(part)
        except ValueError:
            raise ConfigError(f"--floors {text!r}: expected floor numbers separated by commas, e.g. 1,2") from None
        if not 1 <= f <= n:
            raise ConfigError(f"--floors {text!r}: unknown floor {f}: this building has floors 1 to {n}")
        if f not in floors:
            floors.append(f)
    return tuple(floors)


def default_schedules(cfg: LabConfig) -> list[Schedule]:
    """The shipped schedule and a grid around it: ramp 1/4, 1/2, 1 x; hold 1/3, 1/2, 2/3, 1, 4/3 x."""
    ship = shipped_schedule(cfg)
    ramps = sorted({max(1, round(ship.ramp * f)) for f in (0.25, 0.5, 1.0)})
    holds = sorted({max(0, round(ship.hold * f)) for f in (1 / 3, 0.5, 2 / 3, 1.0, 4 / 3)})
    return [Schedule(r, h) for r in ramps for h in holds]


def shipped_schedule(cfg: LabConfig) -> Schedule:
    rate = cfg.shared["servo_rate_hz"]
    return Schedule(int(round(cfg.shared["ramp_time"] * rate)), int(round(cfg.shared["hold_time"] * rate)))


@dataclass
class Candidate:
    """One evaluated (schedule, gains): its status, why, and its metrics."""

    schedule: Schedule
    gd: list
    gf: list
    status: str  # feasible | infeasible (its test broke a constraint) | pruned (loop design)
    reason: str = ""
    error: float = math.nan  # the objective: RMS error %, largest over the floors counted
    lab_time_s: float = math.nan
    settling_time_s: float = math.nan
    metrics: dict = field(default_factory=dict)
    on_front: bool = False


class Scored(float):
    """The objective's value for scipy, carrying its :class:`Candidate` back from the Dask worker."""

    candidate: Candidate

    def __new__(cls, value: float, candidate: Candidate):
        obj = super().__new__(cls, value)
        obj.candidate = candidate
        return obj

    def __reduce__(self):
        return Scored, (float(self), self.candidate)


@dataclass
class GainObjective:
    """``x`` (log10 gd per floor, then log10 of Kh Gf / Gd per floor) -> the error of that candidate on
    ``schedule``.

    Picklable (a Dask task): the base config (with the test's motion) travels with it."""

    cfg: LabConfig
    schedule: Schedule
    constraints: Constraints
    floors: tuple[int, ...]

    def gains(self, x) -> tuple[list, list]:
        n = self.cfg.n_floors
        x = np.asarray(x, dtype=float)
        kh = np.asarray(self.cfg.sections["hydraulic_actuators"]["kh"], dtype=float)
        gd = 10.0 ** x[:n]
        return [float(v) for v in gd], [float(v) for v in 10.0 ** x[n:] * gd / kh]

    def __call__(self, x) -> Scored:
        gd, gf = self.gains(x)
        cand = evaluate_candidate(self.cfg, self.schedule, gd, gf, self.constraints, self.floors)
        if cand.status == "feasible":
            value = cand.error
        else:
            off = float(cand.metrics.get("violation", 1.0))
            value = (_PENALTY_PRUNED if cand.status == "pruned" else _PENALTY_RUN) * (1.0 + min(off, 1e3))
        return Scored(value, cand)


def candidate_config(cfg: LabConfig, schedule: Schedule, gd, gf) -> tuple[LabConfig | None, str]:
    """The candidate's config (as `pdtm sweep` builds a point's: validated, (5) and the loop checked)."""
    from pdtm_ros.analysis.sweep import Param, point_config

    rate = cfg.shared["servo_rate_hz"]
    params = [Param("actuator_controller", "gd", (), "vec"), Param("actuator_controller", "gf", (), "vec"),
              Param(SHARED, "ramp_time", (), "float"), Param(SHARED, "hold_time", (), "float")]
    return point_config(cfg, params, (list(gd), list(gf), schedule.ramp / rate, schedule.hold / rate))


def evaluate_candidate(cfg: LabConfig, schedule: Schedule, gd, gf, cons: Constraints,
                       floors: tuple[int, ...]) -> Candidate:
    """Prune on the loop design (constraints 1-3), else run the test and check 4-5 (a Dask task)."""
    from pdtm_ros.params import assembly
    from pdtm_ros.analysis.sweep import evaluate_point

    cand = Candidate(schedule, list(gd), list(gf), "pruned")
    pcfg, reason = candidate_config(cfg, schedule, gd, gf)
    if pcfg is None:
        cand.reason = reason
        cand.metrics["violation"] = 1.0
        return cand
    design = assembly.loop_design(pcfg)
    step_s = schedule.ticks / cfg.shared["servo_rate_hz"]
    cand.settling_time_s = float(design.settling_time)
    off = []
    m5 = float(np.min(design.condition5_margin))
    if m5 < cons.margin5:
        off.append((cons.margin5 / m5 - 1.0, f"condition (5) margin Kh Gf / Gd {m5:.3g} < {cons.margin5:g}"))
    rho = float(design.sampled_spectral_radius)
    if rho > cons.rho_max:
        off.append((rho - cons.rho_max, f"spectral radius {rho:.4f} > {cons.rho_max:g}"))
    if not design.settling_time <= step_s:
        over = design.settling_time / step_s - 1.0 if math.isfinite(design.settling_time) else 1e3
        off.append((over, f"2 % settling time {design.settling_time * 1000:.1f} ms > ramp + hold "
                          f"{step_s * 1000:.1f} ms"))
    if off:
        cand.reason = "; ".join(r for _, r in off)
        cand.metrics["violation"] = sum(v for v, _ in off)
        return cand
    met = evaluate_point(pcfg, "realistic", servo_peaks=True)
    cand.metrics = met
    cand.lab_time_s = float(met["lab_time_s"])
    cand.error = max(met["rms_error_pct"][f - 1] for f in floors)
    off = []
    for name, fr in met["interlock_fraction"].items():
        worst = max(fr)
        if not worst <= cons.limit_fraction:
            off.append((worst - cons.limit_fraction if math.isfinite(worst) else 1e3,
                        f"peak {name} {worst:.2f} of its interlock limit > {cons.limit_fraction:g}"))
    if met["valve_saturated_ticks"]:
        off.append((1.0, f"valve current saturated {met['valve_saturated_ticks']} ticks"))
    if met["stroke_exceeded_ticks"]:
        off.append((1.0, f"stroke exceeded {met['stroke_exceeded_ticks']} ticks"))
    if not math.isfinite(cand.error):
        off.append((1e3, "the test's error is not finite"))
    if off:
        cand.status = "infeasible"
        cand.reason = "; ".join(r for _, r in off)
        met["violation"] = sum(v for v, _ in off)
    else:
        cand.status = "feasible"
    return cand


class DaskMap:
    """The ``workers=`` map of differential_evolution: every evaluation a Dask task (runner.run_tasks);
    keeps every :class:`Candidate` it sees."""

    def __init__(self, client, tag: str, progress=None):
        self.client, self.tag, self.progress = client, tag, progress
        self.candidates: list[Candidate] = []
        self._batch = 0

    def __call__(self, func, xs):
        from pdtm_ros.analysis.runner import Task, run_tasks

        xs = [np.array(x, dtype=float) for x in xs]
        tasks = [Task(f"{self.tag}-{self._batch}-{i}", func, (x,)) for i, x in enumerate(xs)]
        self._batch += 1
        values = run_tasks(tasks, self.client, progress=self.progress)
        for v in values:
            cand = getattr(v, "candidate", None)
            if cand is not None:
                self.candidates.append(cand)
        return [float(v) for v in values]


def pareto_front(cands: list[Candidate]) -> list[Candidate]:
    """The feasible candidates no other feasible one beats on both lab time and error, by lab time;
    along it more lab time always buys a smaller error."""
    feas = sorted((c for c in cands if c.status == "feasible"), key=lambda c: (c.lab_time_s, c.error))
    front, best = [], math.inf
    for c in feas:
        if c.error < best:
            front.append(c)
            best = c.error
    return front


@dataclass
class TuneResult:
    shipped: Candidate
    candidates: list[Candidate]
    front: list[Candidate]
    chosen: Candidate
    objective: str
    max_error: float | None
    max_step_time: float | None
    limit: float | None = None  # the bound the chosen point met: error % (time) or step s (error); None: none


def tune(cfg: LabConfig, schedules: list[Schedule], cons: Constraints, floors: tuple[int, ...],
         objective: str = "time", max_error: float | None = None, max_step_time: float | None = None,
         popsize: int = 4, maxiter: int = 3, gain_span: float = 4.0, seed: int = 0,
         scheduler: str | None = None, workers: int | None = None, progress=None) -> TuneResult:
    """Evaluate the shipped gains, then per schedule a differential-evolution search over the gains;
    the front of every feasible evaluation and the chosen point (ConfigError if none is feasible).

    ``objective`` time: the least lab time whose error <= ``max_error`` (default: the shipped gains'
    error); error: the least error whose step takes <= ``max_step_time`` s (default: the shipped step's)."""
    from scipy.optimize import differential_evolution

    from pdtm_ros.analysis.runner import Task, cluster, run_tasks
    from pdtm_ros.analysis.study import warm_up

    cons.check()
    if objective not in ("time", "error"):
        raise ConfigError(f"--objective {objective}: use time or error")
    if popsize < 1 or maxiter < 0:
        raise ConfigError(f"--popsize {popsize} / --maxiter {maxiter}: popsize >= 1, maxiter >= 0")
    if not gain_span > 1.0:
        raise ConfigError(f"--gain-span {gain_span}: the gains are searched within [shipped / S, shipped x S]: S > 1")
    if max_error is not None and not max_error > 0:
        raise ConfigError(f"--max-error {max_error}: an RMS error in %, > 0")
    rate = cfg.shared["servo_rate_hz"]
    if max_step_time is not None:
        if not max_step_time > 0:
            raise ConfigError(f"--max-step-time {max_step_time}: a lab time per PsD step in s, > 0")
        schedules = [s for s in schedules if s.ticks / rate <= max_step_time + 1e-12]
        if not schedules:
            raise ConfigError(f"--max-step-time {max_step_time}: every candidate schedule's step takes longer: "
                              "raise it or give shorter --schedule RAMP+HOLD")
    ac = cfg.sections["actuator_controller"]
    gd0, gf0 = np.asarray(ac["gd"], dtype=float), np.asarray(ac["gf"], dtype=float)
    if np.any(gd0 <= 0) or np.any(gf0 <= 0):
        raise ConfigError("actuator_controller.gd/gf: the search is around the config's gains: give positive ones")
    kh = np.asarray(cfg.sections["hydraulic_actuators"]["kh"], dtype=float)
    span = math.log10(gain_span)
    m0 = np.log10(kh * gf0 / gd0)
    lo5 = math.log10(cons.margin5)
    bounds = [(v - span, v + span) for v in np.log10(gd0)] + [(lo5, max(v + span, lo5 + span)) for v in m0]
    x0 = np.clip(np.concatenate([np.log10(gd0), m0]), [b[0] for b in bounds], [b[1] for b in bounds])
    ship_sched = shipped_schedule(cfg)
    warm_up(cfg, "realistic")
    with cluster(scheduler, workers) as client:
        shipped = run_tasks([Task("shipped", evaluate_candidate, (cfg, ship_sched, gd0.tolist(), gf0.tolist(), cons,
                                                                   floors))], client, progress=progress)[0]
        cands = [shipped]
        for si, sched in enumerate(schedules):
            mapper = DaskMap(client, f"s{si}", progress)
            differential_evolution(GainObjective(cfg, sched, cons, floors), bounds, x0=x0, popsize=popsize,
                                   maxiter=maxiter, polish=False, seed=seed + si, updating="deferred",
                                   workers=mapper, init="latinhypercube",
                                   tol=0.0)
            cands += mapper.candidates
    front = pareto_front(cands)
    if not front:
        why = Counter(re.sub(r"\d[\d.e+-]*", "#", part.strip()) for c in cands for part in c.reason.split(";")
                      if c.reason)
        common = " / ".join(f"{n}x {text}" for text, n in why.most_common(2))
        raise ConfigError(f"{cfg.path}: no feasible point among {len(cands)} candidates (most often: {common}): "
                          "relax --margin5 / --rho-max / --limit-fraction, widen --gain-span or add --schedule")
    for c in front:
        c.on_front = True
    if objective == "time":
        limit = max_error if max_error is not None else (shipped.error if shipped.status == "feasible" else None)
        ok = [c for c in front if limit is None or c.error <= limit + 1e-12]
        if not ok:
            raise ConfigError(f"--max-error {limit:g}: no feasible point is that accurate (the best: "
                              f"{front[-1].error:.3g} %): raise --max-error or the search budget")
        chosen = min(ok, key=lambda c: (c.lab_time_s, c.error))
    else:
        limit = max_step_time if max_step_time is not None else ship_sched.ticks / rate
        ok = [c for c in front if c.schedule.ticks / rate <= limit + 1e-12]
        if not ok:
            raise ConfigError(f"--max-step-time {limit:g}: no feasible point has a step that short: raise it")
        chosen = min(ok, key=lambda c: (c.error, c.lab_time_s))
    return TuneResult(shipped, cands, front, chosen, objective, max_error, max_step_time, limit)


def tuned_config(cfg: LabConfig, cand: Candidate) -> LabConfig:
    """``cfg`` (the user's own, its whole motion) with the candidate's gains and schedule."""
    new, reason = candidate_config(cfg, cand.schedule, cand.gd, cand.gf)
    if new is None:  # cannot happen for a feasible candidate: it was built the same way
        raise ConfigError(f"{cfg.path}: the tuned point is refused: {reason}")
    return new


def write_tune(res: TuneResult, cfg: LabConfig, test_cfg: LabConfig, floors, cons: Constraints, out) -> list:
    """pareto.csv, pareto.png, tuned.yaml, summary.md, tune.json (:mod:`.tune_report`)."""
    from pdtm_ros.analysis.tune_report import write_tune as write

    return write(res, cfg, test_cfg, floors, cons, out)


def tune_command(base: LabConfig, cfg: LabConfig, opts) -> int:
    """`pdtm tune` with its options ``opts`` (``base``: the user's config, ``cfg``: with the motion's options)."""
    import time
    from pathlib import Path

    from tqdm import tqdm

    out = Path(opts.out) if opts.out else Path("bags") / f"tune-{time.strftime('%Y%m%d-%H%M%S')}"
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError(f"--out {out}: exists and is not empty; choose a new directory (runs never overwrite)")
    floors = parse_floors(opts.floors, cfg.n_floors)
    cons = Constraints(opts.margin5, opts.rho_max, opts.limit_fraction)
    cons.check()
    schedules = [parse_schedule(t) for t in opts.schedule] if opts.schedule else default_schedules(cfg)
    if shipped_schedule(cfg) not in schedules and not opts.schedule:
        schedules.append(shipped_schedule(cfg))
    schedules = sorted(set(schedules), key=lambda s: (s.ticks, s.ramp))
    per = opts.popsize * 2 * cfg.n_floors * (opts.maxiter + 1)
    bar = tqdm(total=1 + per * len(schedules), unit="test", desc="tune", disable=opts.quiet)
    try:
        res = tune(cfg, schedules, cons, floors, opts.objective, opts.max_error, opts.max_step_time,
                   opts.popsize, opts.maxiter, opts.gain_span, opts.seed, opts.scheduler, opts.workers,
                   progress=bar.update)
    finally:
        bar.close()
    files = write_tune(res, base, cfg, floors, cons, out)
    c, s = res.chosen, res.shipped
    print(f"pdtm tune: {len(res.candidates)} candidates, {len(res.front)} on the Pareto front")
    print(f"pdtm tune: shipped {s.schedule.label()} ticks: lab time {s.lab_time_s:.3f} s, RMS error {s.error:.4g} % "
          f"({s.status}); chosen {c.schedule.label()} ticks, gd {c.gd}, gf {c.gf}: lab time {c.lab_time_s:.3f} s, "
          f"RMS error {c.error:.4g} %")
    print(f"pdtm tune: wrote {', '.join(str(f) for f in files)}")
    return 0
