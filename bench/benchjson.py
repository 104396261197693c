"""The benches' figures as data: what every ``bench/*.py --json FILE`` writes, and ``bench/report.py`` reads.

A bench collects its figures as it prints them::

    from benchjson import Figures
    figs = Figures("bench_safety", args)              # args: the parsed options (recorded as they were)
    figs.add("guarded AC law per tick", g_us, "us", baseline=("bare eq. (1)", c_us))
    ...
    figs.write(args.json)                             # no-op when --json was not given

The file (schema 1): ``bench``, ``date`` (ISO 8601, local time with offset), ``commit`` (``git rev-parse
HEAD``, ``dirty`` when the working tree has changes), ``machine`` (hostname, CPU count, platform, Python,
load average at the start and at the end), ``options``, and ``figures``: a list of ``{name, value, unit,
baseline}``, the baseline (``{name, value}`` or null) being the figure it is compared with *in the same run*.
"""
from __future__ import annotations

import json
import math
import os
import platform
import socket
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCHEMA = 1


def add_json_argument(ap) -> None:
    """The ``--json FILE`` option every bench takes."""
    ap.add_argument("--json", type=Path, metavar="FILE",
                    help="also write the figures as JSON to FILE (bench/report.py renders them)")


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def commit() -> dict:
    return {"sha": _git("rev-parse", "HEAD") or None, "dirty": bool(_git("status", "--porcelain", "--untracked-files=no"))}


def machine() -> dict:
    return {"hostname": socket.gethostname(), "cpus": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "load_average": [round(x, 2) for x in os.getloadavg()]}


def _number(v):
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


class Figures:
    """The figures of one bench run, in the order they were printed."""

    def __init__(self, bench: str, args=None):
        self.bench = bench
        self.options = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args or {}).items()
                        if k != "json"}
        self.started = time.time()
        self.machine = machine()
        self.figures: list[dict] = []

    def add(self, name: str, value, unit: str, baseline: tuple[str, float] | None = None) -> None:
        """One figure; ``baseline`` = (its name, its value) of the same run, or None."""
        self.figures.append({"name": name, "value": _number(value), "unit": unit,
                             "baseline": None if baseline is None else
                             {"name": baseline[0], "value": _number(baseline[1])}})

    def document(self) -> dict:
        end = machine()
        return {"schema": SCHEMA, "bench": self.bench,
                "date": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(self.started)),
                "wall_s": round(time.time() - self.started, 1), "commit": commit(),
                "machine": {**self.machine, "load_average_end": end["load_average"]},
                "options": self.options, "figures": self.figures}

    def write(self, path: Path | str | None) -> None:
        """Write the JSON to ``path`` (atomically); nothing when ``path`` is None."""
        if path is None:
            return
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.document(), indent=1) + "\n")
        tmp.replace(path)
        print(f"{self.bench}: figures in {path}")
