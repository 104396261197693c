"""The SIGUSR1 resume protocol: a PDTC that died inside a running rig (realistic AC, after its first checkpoint)
is started again from its checkpoint by ``pdtm rig --resume OUT`` (:func:`request_resume`), which finds the
running launcher by OUT/launcher.pid and sends it SIGUSR1; OUT/pdtc_lost is there while the launcher waits
(``RigRun.lose_pdtc`` / ``restart_pdtc``, ``RigSupervisor``)."""
from __future__ import annotations

import json
import os
import signal
import sys
import time
from pathlib import Path

from pdtm_ros.params.config import ConfigError

CHECKPOINT_FILE = "pdtc_checkpoint.json"  # OUT/...: the PDTC's per-step checkpoint (realistic AC)
LAUNCHER_FILE = "launcher.pid"  # OUT/...: the running launcher, for pdtm rig --resume
LOST_FILE = "pdtc_lost"  # OUT/...: present while the launcher waits for a restarted PDTC


def launcher_of(out: Path) -> int | None:
    """pid of the `pdtm rig` that is running with output ``out`` (None: none is)."""
    try:
        pid = int((out / LAUNCHER_FILE).read_text())
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except (OSError, ValueError):
        return None
    return pid if b"rig" in cmd else None  # (a stale file's pid reused by another program: not a rig)


def request_resume(out: Path, quiet: bool = False, timeout: float | None = None) -> int:
    """`pdtm rig --resume OUT`: have the running rig of OUT start its PDTC again from the checkpoint,
    then follow the test to its end; exit code 0 if it completed.  ConfigError when there is nothing
    to resume."""
    from pdtm_ros.io.checkpoint import CheckpointError, read

    out = Path(out)
    pid = launcher_of(out)
    if pid is None:
        done = out / "result.json"
        if done.is_file():
            raise ConfigError(f"--resume {out}: that rig has ended (result.json says "
                              f"{json.loads(done.read_text()).get('status')!r}); nothing to resume")
        raise ConfigError(f"--resume {out}: no `pdtm rig` is running with that output directory. Only a PDTC "
                          "that died inside a running rig can be resumed: the emulated specimen's state goes with "
                          "the rig's processes, so a whole-rig restart starts the test again")
    if not (out / LOST_FILE).exists():
        raise ConfigError(f"--resume {out}: its PDTC is running (pdtm status {out}); nothing to resume")
    try:
        ck = read(out / CHECKPOINT_FILE)
    except CheckpointError as exc:
        raise ConfigError(f"--resume: {exc}") from None
    if not quiet:
        print(f"pdtm rig: resuming {out} after step {ck['step']}/{ck['steps']}", file=sys.stderr)
    os.kill(pid, signal.SIGUSR1)
    t0 = time.monotonic()
    while launcher_of(out) == pid:  # the launcher ends with the test
        if timeout is not None and time.monotonic() - t0 > timeout:
            raise ConfigError(f"--resume {out}: the rig did not finish within {timeout:.0f} s (it runs on)")
        time.sleep(0.5)
    result = json.loads((out / "result.json").read_text()) if (out / "result.json").is_file() else {}
    if not quiet:
        print(f"pdtm rig: {out}: {result.get('status', 'no result.json')}"
              + (f" ({result['reason']})" if result.get("reason") else ""), file=sys.stderr)
    return 0 if result.get("status") == "completed" else 1


class LauncherSignals:
    """While a rig runs: SIGINT / SIGTERM ask it to stop (``stop``: the signals' names), SIGUSR1 to resume its
    PDTC (``resume``, cleared by the supervisor once seen).  :meth:`restore` puts the old handlers back."""

    def __init__(self):
        self.stop: list[str] = []
        self.resume: list[int] = []
        self._old = {s: signal.signal(s, self._on_stop) for s in (signal.SIGINT, signal.SIGTERM)}
        self._old[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, lambda *_: self.resume.append(1))

    def _on_stop(self, signum, _frame) -> None:
        self.stop.append(signal.Signals(signum).name)

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
