"""`pdtm study error-growth`: how measurement noise propagates through a PsD test.

A Monte Carlo over the instruments' noise seed on the single-process
reference run: each run's PDTC displacement history is compared with the
noise-free test's, step by step; the variance across runs of that error is
fitted with ``var ~ n^p`` (the paper: roughly linear growth, p ≈ 1): its
envelope over the late window (from the first natural period on) and over the
whole test, with a bootstrap 95 % CI on p (the protocol:
:mod:`pdtm_ros.core.error_growth`).  Runs
are spread over the machine's cores.  With ``rig_dir`` every run (the
noise-free one too) is a sim-clock rig instead (:func:`pdtm_ros.launch.rig.run_rig`,
one process per node), one after the other; the sim rig reproduces the
reference bit for bit, so both studies give the same variances.
"""
from __future__ import annotations

import copy
import json
import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from contextlib import ExitStack
from functools import partial
from pathlib import Path

import numpy as np

from pdtm_ros.params.config import LabConfig
from pdtm_ros.core.error_growth import WINDOWS, envelope, growth_report, period_steps
from pdtm_ros.core.metrics import power_law_fit


def _with(cfg: LabConfig, hysteresis: str | None = None, seed: int | None = None, noise: bool = True) -> LabConfig:
    new = copy.deepcopy(cfg)
    b = new.sections["building"]
    if hysteresis:
        b["hysteresis"] = [hysteresis] * new.n_floors
    if seed is not None:
        b["noise_seed"] = int(seed)
    if not noise:
        b["displacement.sigma"] = [0.0] * new.n_floors
        b["force.sigma"] = [0.0] * new.n_floors
    return new


class StudyError(RuntimeError):
    """A run of the study did not complete."""


def _displacements(job: tuple[LabConfig, str, str]) -> np.ndarray:
    """PDTC displacement history (steps+1, floors) of one reference run."""
    from pdtm_ros.params import assembly
    from pdtm_ros.core.psd_test import run

    cfg, ac, _label = job
    hist, _ = run(assembly.make_test(cfg, ac), ac, keep_servo=False)
    return hist.d


def _rig_displacements(rig_dir: Path, job: tuple[LabConfig, str, str]) -> np.ndarray:
    """PDTC displacement history of one sim-clock rig run, read from its bag; the run's directory is
    removed once read (kept, with its logs, if the run failed)."""
    from pdtm_ros.io.history import history_from_bag
    from pdtm_ros.launch.rig import run_rig

    cfg, ac, label = job
    out = rig_dir / label
    code, result = run_rig(cfg, out, ac, "sim", quiet=True)
    if code:
        raise StudyError(f"rig run {label} aborted: {result.get('reason')}; its logs are in {out / 'logs'}")
    d = history_from_bag(out / "bag", cfg.n_floors, cfg.shared["servo_rate_hz"]).d
    shutil.rmtree(out)
    return d


def error_growth(cfg: LabConfig, runs: int, seed: int = 0, ac: str = "realistic",
                 buildings: tuple[str, ...] = ("qhyst", "elastic"), workers: int | None = None,
                 progress=None, rig_dir: Path | None = None, bootstrap: int = 999) -> dict:
    """Variance of the displacement error vs step for each building kind; fits var ~ n^p per floor.

    ``progress(1)`` is called after every run, the noise-free one included ((runs + 1) per building).
    ``rig_dir``: run everything on the sim-clock rig, sequentially, in that directory.
    ``bootstrap``: resamples of the bootstrap CI on p (:func:`summarise`)."""
    if runs < 2:
        raise ValueError("the error-growth study needs at least 2 runs (--runs)")
    workers = workers or min(2, os.cpu_count() or 1)
    out: dict = {"runs": runs, "seed": seed, "ac": ac, "on": "rig" if rig_dir else "reference",
                 "buildings": {}}
    with ExitStack() as stack:
        if rig_dir is None:
            mapper = partial(stack.enter_context(ProcessPoolExecutor(max_workers=workers)).map, _displacements)
        else:
            mapper = partial(map, partial(_rig_displacements, Path(rig_dir)))
        for kind in buildings:
            base, = mapper([(_with(cfg, kind, noise=False), ac, f"{kind}-noise-free")])
            if progress:
                progress(1)
            jobs = [(_with(cfg, kind, seed=seed + r), ac, f"{kind}-seed-{seed + r}") for r in range(runs)]
            errors = []
            for d in mapper(jobs):
                errors.append(d - base)
                if progress:
                    progress(1)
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
