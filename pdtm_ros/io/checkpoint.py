"""The PDTC's per-step checkpoint: what a restarted PDTC needs to go on with the same test.

One JSON file, replaced atomically (written beside it, then renamed) after every completed PsD
step: the step index, the integrator's whole state including its prediction of the next command
(:meth:`~pdtm_ros.core.integrators.PsDIntegrator.checkpoint`; floats round-trip exactly), the
command of the step before (m), the DAQ stamp (ns) the next command follows, the AC's trip count at
that time, and a fingerprint of the test so that a checkpoint is never resumed into another test.
It survives a crash of the PDTC's process (the rename is atomic), not a power cut (no fsync: a
disk flush per step would stall the step loop on a busy machine).  ROS-free.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

from pdtm_ros.io.files import write_text_atomic

FORMAT = 1
# the keys that make two configs the same PsD test for the PDTC (its section but where it writes)
_TEST_SHARED = ("servo_rate_hz", "time_step", "ramp_time", "hold_time", "ramp_shape", "clock_mode", "ac_mode")
_NOT_TEST = ("checkpoint", "resume")


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable or from another test."""


def fingerprint_of(shared: dict, pdtc: dict) -> str:
    """sha256 over the settings that define the PDTC's test (shared timing + the pdtc section)."""
    doc = {"shared": {k: shared.get(k) for k in _TEST_SHARED},
           "pdtc": {k: v for k, v in sorted(pdtc.items()) if k not in _NOT_TEST}}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def write(path: Path, fingerprint: str, **state) -> None:
    """Replace ``path`` with this checkpoint (atomic rename; a reader never sees half a file)."""
    write_text_atomic(path, json.dumps({"format": FORMAT, "test": fingerprint, **state}))


def read(path: Path, fingerprint: str | None = None) -> dict:
    """The checkpoint in ``path``; CheckpointError (one line: what is wrong, what to do) if it is
    missing, unreadable, of another format or (``fingerprint`` given) of another test."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no PDTC checkpoint (the PDTC writes it after its first completed "
                              "step; a test that never got that far cannot be resumed: start it again)") from None
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: unreadable PDTC checkpoint ({exc}); start the test again") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a pdtm_ros PDTC checkpoint of format {FORMAT}")
    if fingerprint is not None and doc.get("test") != fingerprint:
        raise CheckpointError(f"{path}: the checkpoint is of another test (its timing, motion, integrator or "
                              "structure differ from these parameters): resume with the run's own params.yaml")
    return doc
