"""`pdtm study error-growth`: how measurement noise propagates through a PsD test.

A Monte Carlo over the instruments' noise seed on the single-process
reference run: each run's PDTC displacement history is compared with the
noise-free test's, step by step; the variance across runs of that error is
fitted with ``var ~ n^p`` (the paper: roughly linear growth, p ≈ 1).  Runs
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
                 progress=None, rig_dir: Path | None = None) -> dict:
    """Variance of the displacement error vs step for each building kind; fits var ~ n^p per floor.

    ``progress(1)`` is called after every run, the noise-free one included ((runs + 1) per building).
    ``rig_dir``: run everything on the sim-clock rig, sequentially, in that directory."""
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
            err = np.array(errors)  # runs x steps+1 x floors
            var = err.var(axis=0, ddof=1)
            steps = np.arange(var.shape[0])
            fits = [_fit(steps[1:], var[1:, i]) for i in range(var.shape[1])]
            out["buildings"][kind] = {
                "variance": var, "steps": steps,
                "fit": [{"floor": i + 1, **f} for i, f in enumerate(fits)],
                "peak_noise_free_displacement": np.abs(base).max(axis=0).tolist(),
                "final_error_std": np.sqrt(var[-1]).tolist(),
            }
    return out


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
        metrics["buildings"][kind] = {k: v for k, v in res.items() if k not in ("variance", "steps")}
        arrays[f"{kind}_variance"] = res["variance"]
        n = res["steps"]
        for i, fit in enumerate(res["fit"]):
            if fit["p"] is None:
                continue
            ax.loglog(n[1:], res["variance"][1:, i], lw=1, label=f"floor {i + 1}: p = {fit['p']:.2f}, "
                      f"R² = {fit['r2']:.3f}")
            ax.loglog(n[1:], fit["c"] * n[1:] ** fit["p"], "k--", lw=0.8)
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
