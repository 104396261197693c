"""`pdtm sweep`: the reference test over a grid of parameters, every point a Dask task.

``--param KEY=START:STOP:COUNT`` (``KEY`` as ``section.key`` or ``/**.key``; a per-floor key gets the value
on every floor) spans ``COUNT`` evenly spaced values, ends included; the grid is the product of the
ranges, in the order given (the last one varies fastest).  Each point's config is validated as a params
file is and its gains checked against condition (5) and the sampled loop's stability before anything
runs: a point that fails is recorded as *refused* with the one-line reason, and not run.  Each point
that passes runs the ideal-AC and the (realistic-AC) test of its own config and gives (SI units, per
floor where it says so):

* ``rms_error_pct``, ``peak_error_pct``: the PDTC displacement against the ideal-AC test's (Figure 2),
  per floor;
* ``tracking_error_peak``: the end-of-hold tracking error, command - true displacement (m), per floor;
* ``lab_time_s``: the test's lab time (servo ticks / servo rate);
* ``margin5``: ``Kh Gf / Gd`` per floor (condition (5): > 1), ``ratio6``: ``||Gd^-1 Gf K||`` (condition (6):
  << 1), ``spectral_radius``: of the emulated sampled loop (< 1).

The points are merged in grid order, so the result does not depend on the number of workers.
"""
from __future__ import annotations

import copy
import csv
import io
import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pdtm_ros.params.config import SCHEMA, SHARED, ConfigError, LabConfig, validate

METRICS = ("rms_error_pct", "peak_error_pct", "tracking_error_peak", "lab_time_s", "margin5", "ratio6",
           "spectral_radius")
PER_FLOOR = ("rms_error_pct", "peak_error_pct", "tracking_error_peak", "margin5")
_NUMERIC = ("float", "int", "vec")


@dataclass(frozen=True)
class Param:
    """One swept key: ``section`` (``/**`` for the shared keys), ``name``, the values."""

    section: str
    name: str
    values: tuple[float, ...]
    kind: str

    @property
    def key(self) -> str:
        return f"{self.section}.{self.name}"


def parse_param(text: str) -> Param:
    """``KEY=START:STOP:COUNT`` (or ``KEY=VALUE``); ConfigError with a one-line reason otherwise."""
    where = f"--param {text!r}"
    key, eq, rng = text.partition("=")
    key, rng = key.strip(), rng.strip()
    if not eq or not key or not rng:
        raise ConfigError(f"{where}: expected KEY=START:STOP:COUNT, e.g. actuator_controller.gd=10:60:11")
    if key.startswith(SHARED + "."):
        section, name = SHARED, key[len(SHARED) + 1:]
    else:
        section, _, name = key.partition(".")
    if section not in SCHEMA:
        raise ConfigError(f"{where}: unknown section {section!r} (known: {', '.join(SCHEMA)})")
    if name not in SCHEMA[section]:
        raise ConfigError(f"{where}: unknown key {name!r} in {section} (known: {', '.join(sorted(SCHEMA[section]))})")
    kind = SCHEMA[section][name][0]
    if kind not in _NUMERIC:
        raise ConfigError(f"{where}: {key} is not a numeric parameter: only numbers can be swept")
    parts = rng.split(":")
    if len(parts) not in (1, 3):
        raise ConfigError(f"{where}: the range must be START:STOP:COUNT or one VALUE, got {rng!r}")
    try:
        nums = [float(p) for p in parts]
    except ValueError:
        raise ConfigError(f"{where}: {rng!r} is not numeric: START and STOP are numbers, COUNT a whole number") from None
    if not all(math.isfinite(v) for v in nums):
        raise ConfigError(f"{where}: the range must be finite, got {rng!r}")
    if len(nums) == 1:
        values = (nums[0],)
    else:
        count = nums[2]
        if count != int(count):
            raise ConfigError(f"{where}: COUNT must be a whole number, got {parts[2]!r}")
        if count < 1:
            raise ConfigError(f"{where}: empty range (COUNT {int(count)}): give COUNT >= 1")
        values = tuple(float(v) for v in np.linspace(nums[0], nums[1], int(count)))
    if kind == "int" and any(v != int(v) for v in values):
        raise ConfigError(f"{where}: {key} takes whole numbers, the range gives {values}")
    return Param(section, name, values, kind)


def parse_params(texts: list[str]) -> list[Param]:
    params = [parse_param(t) for t in texts]
    keys = [p.key for p in params]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise ConfigError(f"--param {dup[0]}: given more than once")
    if not params:
        raise ConfigError("pdtm sweep: give at least one --param KEY=START:STOP:COUNT")
    return params


def grid(params: list[Param]) -> list[tuple[float, ...]]:
    """Every point of the product of the ranges, the last parameter varying fastest."""
    return list(itertools.product(*(p.values for p in params)))


def point_config(cfg: LabConfig, params: list[Param], point: tuple[float, ...]) -> tuple[LabConfig | None, str]:
    """(the point's config, '') or (None, why it is refused): validated as a params file, then T_e's
    stability, condition (5) and the sampled loop (`pdtm check`'s rules)."""
    from pdtm_ros.params import assembly

    shared = copy.deepcopy(dict(cfg.shared))
    sections = {k: copy.deepcopy(dict(v)) for k, v in cfg.sections.items()}
    for p, v in zip(params, point):
        if isinstance(v, (list, tuple)):  # a per-floor key with a value per floor
            val = [float(x) for x in v]
        else:
            val = int(v) if p.kind == "int" else float(v)
        target = shared if p.section == SHARED else sections.setdefault(p.section, {})
        target[p.name] = [val] * cfg.n_floors if p.kind == "vec" and not isinstance(val, list) else val
    try:
        new = validate(cfg.path, shared, sections)
        assembly.make_integrator_from(new)
        assembly.check_loop(new)
    except ConfigError as exc:
        return None, str(exc).replace(f"{cfg.path}: ", "", 1)
    return new, ""


def evaluate_point(cfg: LabConfig, ac: str, servo_peaks: bool = False) -> dict:
    """The metrics of one point (a Dask task): its ideal-AC and its ``ac`` test, and its loop design.

    ``servo_peaks`` (realistic AC): also ``interlock_fraction``, per limit (displacement, force,
    tracking_error, current) and floor the peak over every servo tick of what the AC's interlock checks
    (|x|, |f|, |d - x| measured, |u|) as a fraction of its limit, and ``valve_saturated_ticks`` /
    ``stroke_exceeded_ticks`` (ticks the valve current was clipped at u_max / the piston beyond the stroke).
"""
    from pdtm_ros.params import assembly
    from pdtm_ros.core.metrics import global_errors
    from pdtm_ros.core.psd_test import run
    from pdtm_ros.records.results import summarise

    motion = assembly.make_motion(cfg)
    ideal, _ = run(assembly.make_test(cfg, "ideal", motion), "ideal")
    test = assembly.make_test(cfg, ac, motion)
    hist, wall = run(test, ac, keep_servo=servo_peaks)
    res = summarise(test, hist, ac, wall, cfg)
    design = assembly.loop_design(cfg)
    errs = [global_errors(ideal.d[:, i], hist.d[:, i]) for i in range(hist.d.shape[1])]
    extra = _servo_peaks(cfg, hist, res) if servo_peaks else {}
    return {**extra,
        "rms_error_pct": [e["rms_error_pct"] for e in errs],
        "peak_error_pct": [e["peak_error_pct"] for e in errs],
        "tracking_error_peak": res.get("end_of_hold_tracking_error_peak"),
        "lab_time_s": test.steps * test.schedule.ticks / test.servo_rate_hz,
        "margin5": [float(m) for m in design.condition5_margin],
        "ratio6": float(design.condition6_ratio),
        "spectral_radius": float(design.sampled_spectral_radius),
    }


def _servo_peaks(cfg: LabConfig, hist, res: dict) -> dict:
    from pdtm_ros.core.interlocks import LIMITS

    ac = cfg.sections["actuator_controller"]
    sv = hist.servo
    seen = {"displacement": sv["x_meas"], "force": sv["f_meas"], "tracking_error": sv["d_cmd"] - sv["x_meas"],
            "current": sv["u"]}
    frac = {name: (np.abs(seen[name]).max(axis=0) / np.asarray(ac[f"limits.{name}"], dtype=float)).tolist()
            for name in LIMITS}
    return {"interlock_fraction": frac, "valve_saturated_ticks": res["valve_saturated_ticks"],
            "stroke_exceeded_ticks": res["stroke_exceeded_ticks"]}


def sweep_tasks(cfg: LabConfig, params: list[Param], ac: str):
    """(points, tasks): every grid point as a dict (values, status, reason), and a Task per runnable one."""
    from pdtm_ros.analysis.runner import Task

    points, tasks = [], []
    for i, point in enumerate(grid(params)):
        pcfg, reason = point_config(cfg, params, point)
        entry = {"index": i, "values": dict(zip((p.key for p in params), point)),
                 "status": "refused" if pcfg is None else "ok", "reason": reason}
        points.append(entry)
        if pcfg is not None:
            tasks.append(Task(f"point-{i}", evaluate_point, (pcfg, ac)))
    return points, tasks


def run_sweep(cfg: LabConfig, params: list[Param], ac: str = "realistic", scheduler: str | None = None,
              workers: int | None = None, store=None, progress=None, on_points=None) -> list[dict]:
    """Every grid point with its status and, if run, its metrics (grid order).  ``on_points(points)``
    is called once the grid is checked, before anything runs (e.g. to size a progress bar)."""
    from pdtm_ros.analysis.runner import cluster, run_tasks
    from pdtm_ros.analysis.study import warm_up

    points, tasks = sweep_tasks(cfg, params, ac)
    if on_points:
        on_points(points, tasks)
    if tasks:
        warm_up(tasks[0].args[0], ac)
        with cluster(scheduler, workers) as client:
            results = dict(zip((t.key for t in tasks), run_tasks(tasks, client, store, progress)))
        for p in points:
            if p["status"] == "ok":
                p["metrics"] = results[f"point-{p['index']}"]
    return points


def _columns(points: list[dict], n: int) -> list[str]:
    cols = []
    for m in METRICS:
        cols += [f"{m}_floor{i + 1}" for i in range(n)] if m in PER_FLOOR else [m]
    return cols


def _row(metrics: dict | None, n: int) -> list:
    out = []
    for m in METRICS:
        v = (metrics or {}).get(m)
        if m in PER_FLOOR:
            out += list(v) if v is not None else [""] * n
        else:
            out.append("" if v is None else v)
    return out


def metric_value(point: dict, metric: str) -> float:
    """The point's metric (the largest over floors for a per-floor one); NaN if not run."""
    v = point.get("metrics", {}).get(metric)
    if v is None:
        return float("nan")
    return float(np.max(v)) if metric in PER_FLOOR else float(v)


def write_sweep(points: list[dict], params: list[Param], metric: str, out: Path, meta: dict) -> list[Path]:
    """sweep.csv, sweep.json and (one or two parameters) sweep.png of ``metric``; returns the files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pdtm_ros.io.files import write_atomic, write_text_atomic

    out.mkdir(parents=True, exist_ok=True)
    n = int(meta["floors"])
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow([p.key for p in params] + ["status", "reason"] + _columns(points, n))
    for pt in points:
        w.writerow([pt["values"][p.key] for p in params] + [pt["status"], pt["reason"]] + _row(pt.get("metrics"), n))
    written = [out / "sweep.csv", out / "sweep.json"]
    write_text_atomic(written[0], buf.getvalue())
    doc = {**meta, "params": [{"key": p.key, "values": list(p.values)} for p in params], "metric": metric,
           "points": points}
    write_text_atomic(written[1], json.dumps(doc, indent=2) + "\n")
    if len(params) > 2:
        return written
    fig, ax = plt.subplots(figsize=(7, 5))
    label = metric + (" (largest over floors)" if metric in PER_FLOOR else "")
    if len(params) == 1:
        x = np.array(params[0].values)
        if metric in PER_FLOOR:
            for i in range(n):
                y = [pt["metrics"][metric][i] if pt["status"] == "ok" else np.nan for pt in points]
                ax.plot(x, y, "o-", label=f"floor {i + 1}")
            ax.legend()
        else:
            ax.plot(x, [metric_value(pt, metric) for pt in points], "o-")
        bad = [pt["values"][params[0].key] for pt in points if pt["status"] != "ok"]
        for b in bad:
            ax.axvline(b, color="0.8", lw=6, zorder=0)
        ax.set_xlabel(params[0].key)
        ax.set_ylabel(metric)
        ax.set_title(f"{label}{'; grey: refused' if bad else ''}")
    else:
        a, b = params
        z = np.array([metric_value(pt, metric) for pt in points]).reshape(len(a.values), len(b.values))
        im = ax.imshow(z, origin="lower", aspect="auto", cmap="viridis",
                       extent=_extent(b.values) + _extent(a.values))
        fig.colorbar(im, ax=ax, label=label)
        ax.set_xlabel(b.key)
        ax.set_ylabel(a.key)
        ax.set_title(f"{label}; blank: refused" if np.isnan(z).any() else label)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    png = out / "sweep.png"
    write_atomic(png, lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
    plt.close(fig)
    return written + [png]


def _extent(values) -> list[float]:
    v = np.asarray(values, dtype=float)
    half = 0.5 * (v[1] - v[0]) if len(v) > 1 else max(abs(v[0]) * 0.05, 0.5)
    return [float(v[0] - half), float(v[-1] + half)]


def sweep_command(cfg: LabConfig, opts) -> int:
    """`pdtm sweep` with its options ``opts``: the grid's points as Dask tasks, sweep.csv / .json / .png."""
    from tqdm import tqdm

    from pdtm_ros.analysis.runner import command_out, command_store

    params = parse_params(opts.param or [])
    out = command_out(opts, "sweep")
    meta = {"config": str(cfg.path), "ac": opts.ac, "floors": cfg.n_floors, "params_file": cfg.to_params_yaml()}
    store = command_store(opts, out, {"sweep": [[p.key, list(p.values)] for p in params], "ac": opts.ac,
                                      "params": meta["params_file"]})
    if opts.metric not in METRICS:
        raise ConfigError(f"--metric {opts.metric}: use one of {', '.join(METRICS)}")
    bar = None

    def on_points(points, tasks):
        nonlocal bar
        refused = [p for p in points if p["status"] != "ok"]
        print(f"pdtm sweep: {len(points)} points, {len(refused)} refused, {len(tasks)} to run")
        for p in refused:
            print(f"pdtm sweep:   refused {p['values']}: {p['reason']}")
        bar = tqdm(total=len(tasks), unit="point", desc="sweep", disable=opts.quiet)

    try:
        points = run_sweep(cfg, params, opts.ac, opts.scheduler, opts.workers, store,
                           progress=lambda k: bar.update(k), on_points=on_points)
    finally:
        if bar is not None:
            bar.close()
    files = write_sweep(points, params, opts.metric, out, meta)
    print(f"pdtm sweep: wrote {', '.join(str(f) for f in files)}" + ("" if len(params) <= 2 else
                                                                        " (no plot for more than two parameters)"))
    return 0
