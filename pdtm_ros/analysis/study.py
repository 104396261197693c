"""`pdtm study error-growth`: how measurement noise propagates through a PsD test.

A Monte Carlo over the instruments' noise seed on the single-process
reference run: each run's PDTC displacement history is compared with the
noise-free test's, step by step; the variance across runs of that error is
fitted with ``var ~ n^p`` (the paper: roughly linear growth, p ≈ 1): its
envelope over the late window (from the first natural period on) and over the
whole test, with a bootstrap 95 % CI on p (the protocol:
:mod:`pdtm_ros.core.error_growth`).  Every run is a Dask task
(:mod:`pdtm_ros.analysis.runner`: a LocalCluster of this machine's cores, or an
existing cluster), seeded by its own config and merged in run order, so the
result does not depend on the number of workers.  With ``rig_dir`` every run
(the noise-free one too) is a sim-clock rig instead (`pdtm rig`, one process
per node), one at a time on a one-worker cluster; the sim rig reproduces the
reference bit for bit, so both studies give the same variances.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from pdtm_ros.params.config import ConfigError, LabConfig
from pdtm_ros.core.error_growth import WINDOWS, envelope, growth_report, period_steps
from pdtm_ros.core.metrics import power_law_fit


def _with(cfg: LabConfig, hysteresis: str | None = None, seed: int | None = None, noise: bool = True) -> LabConfig:
    b = {}
    if hysteresis:
        b["hysteresis"] = [hysteresis] * cfg.n_floors
    if seed is not None:
        b["noise_seed"] = int(seed)
    if not noise:
        b["displacement.sigma"] = [0.0] * cfg.n_floors
        b["force.sigma"] = [0.0] * cfg.n_floors
    return cfg.replace(building=b)


class StudyError(RuntimeError):
    """A run of the study did not complete."""


def _displacements(cfg: LabConfig, ac: str) -> np.ndarray:
    """PDTC displacement history (steps+1, floors) of one reference run (a Dask task)."""
    from pdtm_ros.params import assembly
    from pdtm_ros.core.psd_test import run

    hist, _ = run(assembly.make_test(cfg, ac), ac, keep_servo=False)
    return hist.d


def _rig_displacements(cfg: LabConfig, ac: str, out: Path) -> np.ndarray:
    """PDTC displacement history of one sim-clock rig run (`pdtm rig` in its own process: the launcher
    needs a main thread), read from its bag; the run's directory is removed once read (kept, with its
    logs, if the run failed)."""
    from pdtm_ros.records.history import history_from_bag

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    params = out.with_name(out.name + ".yaml")
    params.write_text(_portable(cfg).to_params_yaml(launch_keys=False))
    proc = subprocess.run([sys.executable, "-m", "pdtm_ros.cli", "rig", str(params), "--out", str(out), "--ac", ac,
                           "--clock", "sim", "--quiet"], capture_output=True, text=True)
    if proc.returncode:
        last = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise StudyError(f"rig run {out.name} aborted: {last}; its logs are in {out / 'logs'}")
    d = history_from_bag(out / "bag", cfg.n_floors, cfg.shared["servo_rate_hz"]).d
    shutil.rmtree(out)
    params.unlink()
    return d


def _portable(cfg: LabConfig) -> LabConfig:
    """The config with a motion file given relative to its params file made absolute (to be written
    elsewhere)."""
    src = cfg.sections["pdtc"]["motion.source"]
    if src in ("el_centro", "kanai_tajimi") or Path(src).is_absolute():
        return cfg
    return cfg.replace(pdtc={"motion.source": str((Path(cfg.path).parent / src).resolve())})


def warm_up(cfg: LabConfig, ac: str) -> None:
    """Load the compiled kernels in this process (a two-step test): the local cluster's workers are
    forked from it and start with them loaded."""
    _displacements(cfg.replace(pdtc={"motion.duration": 2 * cfg.shared["time_step"]}), ac)


def study_tasks(cfg: LabConfig, runs: int, seed: int, ac: str, buildings: tuple[str, ...],
                rig_dir: Path | None = None) -> list:
    """The study's runs as :class:`pdtm_ros.analysis.runner.Task` s: per building the noise-free test, then one run
    per noise seed ``seed + r``."""
    from pdtm_ros.analysis.runner import Task

    tasks = []
    for kind in buildings:
        jobs = [(_with(cfg, kind, noise=False), f"{kind}-noise-free")]
        jobs += [(_with(cfg, kind, seed=seed + r), f"{kind}-seed-{seed + r}") for r in range(runs)]
        for job_cfg, label in jobs:
            if rig_dir is None:
                tasks.append(Task(label, _displacements, (job_cfg, ac)))
            else:
                tasks.append(Task(label, _rig_displacements, (job_cfg, ac, Path(rig_dir) / label)))
    return tasks


def error_growth(cfg: LabConfig, runs: int, seed: int = 0, ac: str = "realistic",
                 buildings: tuple[str, ...] = ("qhyst", "elastic"), workers: int | None = None,
                 progress=None, rig_dir: Path | None = None, scheduler: str | None = None,
                 store=None, bootstrap: int = 999) -> dict:
    """Variance of the displacement error vs step for each building kind; fits var ~ n^p per floor.

    ``progress(k)`` is called as runs complete, (runs + 1) per building (the noise-free one included).
    The runs are Dask tasks (:mod:`pdtm_ros.analysis.runner`) on ``scheduler`` or on a LocalCluster of
    ``workers`` processes (default: one per core; with ``rig_dir``: 1); ``store`` (a
    :class:`pdtm_ros.analysis.runner.TaskStore`) keeps each run's result as it comes and skips those it has.
    ``rig_dir``: run everything on the sim-clock rig, in that directory.
    ``bootstrap``: resamples of the bootstrap CI on p (:func:`summarise`)."""
    from pdtm_ros.analysis.runner import cluster, run_tasks

    if runs < 2:
        raise ValueError("the error-growth study needs at least 2 runs (--runs)")
    out: dict = {"runs": runs, "seed": seed, "ac": ac, "on": "rig" if rig_dir else "reference",
                 "buildings": {}}
    tasks = study_tasks(cfg, runs, seed, ac, buildings, rig_dir)
    if rig_dir is not None and not scheduler:
        workers = 1  # one rig (five node processes) at a time
    if rig_dir is None:
        warm_up(cfg, ac)
    with cluster(scheduler, workers) as client:
        results = dict(zip((t.key for t in tasks), run_tasks(tasks, client, store, progress)))
    for kind in buildings:
        base = results[f"{kind}-noise-free"]
        errors = [results[f"{kind}-seed-{seed + r}"] - base for r in range(runs)]
        out["buildings"][kind] = summarise(np.array(errors), base, cfg, bootstrap, seed)
    return out


def summarise(err: np.ndarray, base: np.ndarray, cfg: LabConfig, bootstrap: int = 999, seed: int = 0) -> dict:
    """One building's results from its errors (runs x steps+1 x floors) against the noise-free history
    ``base``: the errors themselves, the variance per step, the legacy fit of the raw variance over every step (``fit``) and the
    study protocol's (``growth``, :func:`pdtm_ros.core.error_growth.growth_report`: the envelope fitted
    over the late and whole windows, p with its bootstrap 95 % CI over ``bootstrap`` resamples)."""
    from pdtm_ros.params.assembly import pdtc_matrices

    var = err.var(axis=0, ddof=1)
    steps = np.arange(var.shape[0])
    fits = [_fit(steps[1:], var[1:, i]) for i in range(var.shape[1])]
    m, _c, k = pdtc_matrices(cfg)
    period = period_steps(m, k, cfg.shared["time_step"])
    return {
        "variance": var, "steps": steps, "errors": err,
        "fit": [{"floor": i + 1, **f} for i, f in enumerate(fits)],
        "growth": growth_report(err, period, bootstrap, seed),
        "peak_noise_free_displacement": np.abs(base).max(axis=0).tolist(),
        "final_error_std": np.sqrt(var[-1]).tolist(),
    }


def _fit(n: np.ndarray, var: np.ndarray) -> dict:
    try:
        return power_law_fit(n, var)
    except ValueError:  # no error at all (noise off): nothing grows
        return {"p": None, "c": None, "r2": None, "note": "no error variance to fit"}


def write_study(study: dict, out_dir: Path, dt: float) -> dict:
    """metrics.json, variance.npz and error_growth.png (variance vs step, log-log, with the fits)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    metrics = {"runs": study["runs"], "seed": study["seed"], "ac": study["ac"], "on": study["on"], "dt": dt,
               "buildings": {}}
    arrays = {}
    fig, axes = plt.subplots(1, len(study["buildings"]), figsize=(6 * len(study["buildings"]), 4.5), squeeze=False)
    for ax, (kind, res) in zip(axes[0], study["buildings"].items()):
        metrics["buildings"][kind] = {k: v for k, v in res.items() if k not in ("variance", "steps", "errors")}
        arrays[f"{kind}_variance"] = res["variance"]
        n, var, growth = res["steps"], res["variance"], res["growth"]
        for i in range(var.shape[1]):
            line, = ax.loglog(n[1:], var[1:, i], lw=0.8, alpha=0.7, label=f"floor {i + 1}: variance")
            late = growth["late"][i]
            if late["p"] is None:
                continue
            pts_n, pts_v = envelope(var[:, i], growth["period_steps"], late["n0"])
            ax.loglog(pts_n[:, 0], pts_v[:, 0], "o", ms=3, color=line.get_color())
            ci = late["p_ci"]
            ci_txt = f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci[0] is not None else ""
            whole = growth["whole"][i]
            ax.loglog(n[late["n0"]:], late["c"] * n[late["n0"]:] ** late["p"], "k--", lw=0.8,
                      label=f"floor {i + 1} envelope, n ≥ {late['n0']}: p = {late['p']:.2f}{ci_txt}, "
                            f"R² = {late['r2']:.3f}; whole test p = {whole['p']:.2f}")
        ax.set_xlabel("PsD step n")
        ax.set_ylabel("variance of displacement error (m²)")
        ax.set_title(f"{kind} building, {study['runs']} runs, {study['ac']} AC ({study['on']})")
        ax.legend(fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_dir / "error_growth.png", dpi=120)
    plt.close(fig)
    np.savez_compressed(out_dir / "variance.npz", **arrays)
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    return metrics


def study_command(cfg: LabConfig, opts) -> int:
    """`pdtm study error-growth` with its options ``opts``: runs, metrics.json and its figures, told."""
    from tqdm import tqdm

    from pdtm_ros.analysis.runner import command_out, command_store

    if opts.runs < 2:
        raise ConfigError(f"--runs {opts.runs}: the study needs at least 2 runs")
    kinds = ("qhyst", "elastic") if opts.building == "both" else (opts.building,)
    out = command_out(opts, "error-growth")
    store = command_store(opts, out, {"study": "error-growth", "params": cfg.to_params_yaml(), "runs": opts.runs,
                                      "seed": opts.seed, "ac": opts.ac, "buildings": list(kinds), "rig": opts.rig})
    bar = tqdm(total=(opts.runs + 1) * len(kinds), unit="run", desc="error growth" + (" (rig)" if opts.rig else ""),
               disable=opts.quiet)
    try:
        study = error_growth(cfg, opts.runs, opts.seed, opts.ac, kinds, workers=opts.workers, progress=bar.update,
                             rig_dir=out / "rig-runs" if opts.rig else None, scheduler=opts.scheduler, store=store)
    except StudyError as exc:
        print(f"pdtm study: ABORTED: {exc}; the runs done are kept: continue with --resume {out}", file=sys.stderr)
        return 1
    finally:
        bar.close()
    if opts.rig:
        (out / "rig-runs").rmdir()  # every run's directory was removed once read
    metrics = write_study(study, out, cfg.shared["time_step"])
    for kind, res in metrics["buildings"].items():
        fits = ", ".join(f"floor {f['floor']}: " + (f"p = {f['p']:.2f} (R² {f['r2']:.3f})" if f["p"] is not None
                                                     else f["note"]) for f in res["fit"])
        print(f"pdtm study: {kind} building, var ~ n^p: {fits}")
        print(f"pdtm study: {kind} building, envelope p [95 % CI]: {growth_line(res['growth'])}")
    print(f"pdtm study: wrote {out / 'metrics.json'}, {out / 'error_growth.png'}, {out / 'variance.npz'} "
          f"(each run's result in {out / 'tasks'})")
    return 0


def growth_line(growth: dict) -> str:
    """The study protocol's p with its CI per window and floor, on one line."""
    def one(f):
        if f["p"] is None:
            return f"floor {f['floor']}: -"
        lo, hi = f["p_ci"]
        ci = f" [{lo:.2f}, {hi:.2f}]" if lo is not None else ""
        return f"floor {f['floor']}: {f['p']:.2f}{ci}"

    return "; ".join(f"{w} (n >= {growth[w][0]['n0']}) " + ", ".join(one(f) for f in growth[w])
                     for w in ("late", "whole"))
