"""result.json and history.npz of a test run (the same fields for `pdtm simulate` and `pdtm rig`).

Output files are written to a temporary name and renamed, so a run that fails
never leaves a file that looks complete.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pdtm_ros.params.config import LabConfig
from pdtm_ros.io.files import write_atomic, write_text_atomic
from pdtm_ros.core.psd_test import PsDTest, RunHistory


def summarise(test: PsDTest, hist: RunHistory, ac: str, wall_time: float, cfg: LabConfig) -> dict:
    """The result.json fields (SI units; per-floor lists); ``params`` is the test's whole params file
    (with the command line's overrides), from which `pdtm analyze --against-reference` rebuilds it."""
    drift = np.diff(np.concatenate([np.zeros((len(hist.d), 1)), hist.d], axis=1), axis=1)
    res = {
        "status": "completed",
        "config": str(cfg.path),
        "ac": ac,
        "integrator": test.integrator.name,
        "dt": test.integrator.dt,
        "steps": test.steps,
        "servo_rate_hz": test.servo_rate_hz,
        "ramp_ticks": test.schedule.ramp_ticks,
        "hold_ticks": test.schedule.hold_ticks,
        "motion": test.motion.to_dict(),
        "peak_displacement": np.abs(hist.d).max(axis=0).tolist(),
        "peak_drift": np.abs(drift).max(axis=0).tolist(),
        "peak_measured_displacement": np.abs(hist.x_meas).max(axis=0).tolist(),
        "peak_measured_force": np.abs(hist.f_meas).max(axis=0).tolist(),
        "wall_time_s": wall_time,
        "params": cfg.to_params_yaml(),
    }
    if ac == "realistic":
        ticks = test.steps * test.schedule.ticks
        err = hist.d_cmd - hist.x_true
        peak_r = np.maximum(np.abs(hist.r_true).max(axis=0), 1e-30)
        res.update({
            "servo_ticks": ticks,
            "lab_time_s": ticks / test.servo_rate_hz,
            "ticks_per_s": ticks / wall_time if wall_time > 0 else None,
            "end_of_hold_tracking_error_peak": np.abs(err).max(axis=0).tolist(),
            "end_of_hold_tracking_error_rms": np.sqrt((err ** 2).mean(axis=0)).tolist(),
            # share of the load-cell reading that is not restoring force (specimen inertia + damping)
            "inertia_force_ratio": (np.abs(hist.f_meas - hist.r_true).max(axis=0) / peak_r).tolist(),
            "valve_saturated_ticks": int(test.actuators.saturated_ticks),
            "stroke_exceeded_ticks": int(test.actuators.stroke_exceeded),
        })
    return res


def write_outputs(out_dir: Path, result: dict, hist: RunHistory | None = None) -> None:
    """Write history.npz (if given) then result.json, each atomically; result.json last."""
    out_dir.mkdir(parents=True, exist_ok=True)
    if hist is not None:
        def save_npz(tmp: Path):
            with open(tmp, "wb") as fh:
                np.savez(fh, **hist.arrays())  # uncompressed: noisy floats shrink ~40 %, at ~2 s of CPU
        write_atomic(out_dir / "history.npz", save_npz)
    write_text_atomic(out_dir / "result.json", json.dumps(result, indent=2) + "\n")


def peak_mm(result: dict) -> str:
    """The result's peak floor displacements, '[a, b] mm'."""
    return "[" + ", ".join(f"{p * 1000:.2f}" for p in result["peak_displacement"]) + "] mm"


def drops_warning(result: dict) -> str | None:
    """The warning line of a rig result whose recorder missed messages (None: it missed none)."""
    drops = json.loads(result.get("dropped_messages") or "{}")
    if drops:
        return f"pdtm: WARNING: MESSAGES DROPPED between publisher and recorder (published - recorded): {drops}"
    return None
