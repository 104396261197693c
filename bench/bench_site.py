"""Benchmark of `pdtm site` (the lab as an OpenSees genericClient site): prints figures (not a test).

    .venv/bin/python bench/bench_site.py [--duration S] [--json FILE]

1. sim clock, realistic AC, the same S s of El Centro: PsD steps/s of the test phase of `pdtm rig` (the PDTC
   node's own wall time from its first sample to its last step) next to `pdtm site` driven by OpenSees
   (examples/opensees_hybrid.py, NewmarkExplicit: the client's analysis loop from its first step to its last),
   one run after the other, twice, alternating;
2. sim clock, ideal AC: the per-step round trip, seen by the client (wall time of one `analyze 1`: code 3 ->
   force back, with its other messages) and by the site (a step's code 3 in -> its force out), p50 / p99.

The machine is shared: the load average is printed before and after; the figures move with it.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "two_story_qhyst.yaml"
sys.path.insert(0, str(ROOT))

from bench_rig import pdtm  # noqa: E402  (bench/ is on sys.path)
from benchjson import Figures, add_json_argument  # noqa: E402

LINE = re.compile(r"pdtm site: listening on 127\.0\.0\.1:(\d+)\n")


def load() -> str:
    return " ".join(f"{v:.1f}" for v in os.getloadavg())


def site(out: Path, ac: str, duration: float) -> tuple[dict, dict]:
    """pdtm site and the OpenSees client against it: (site result.json, client output)."""
    proc = subprocess.Popen([sys.executable, "-m", "pdtm_ros.cli", "site", str(CONFIG), "--ac", ac, "--clock", "sim",
                             "--port", "0", "--duration", str(duration), "--out", str(out), "--quiet", "--timeout", "300"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    m = LINE.fullmatch(proc.stdout.readline())
    if m is None:
        proc.kill()
        raise SystemExit(f"pdtm site did not start: {proc.communicate()}")
    client = subprocess.run([sys.executable, str(ROOT / "examples" / "opensees_hybrid.py"), "--port", m.group(1),
                             "--duration", str(duration), "--out", str(out.parent / f"{out.name}-client.json")],
                            cwd=ROOT, capture_output=True, text=True)
    so, se = proc.communicate()
    if proc.returncode or client.returncode:
        raise SystemExit(f"site run failed:\n{so}\n{se}\n{client.stdout}\n{client.stderr}")
    return (json.loads((out / "result.json").read_text()),
            json.loads((out.parent / f"{out.name}-client.json").read_text()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=1.0, help="s of El Centro per run (default 1)")
    add_json_argument(ap)
    args = ap.parse_args()
    figs = Figures("bench_site", args)
    tmp = Path(tempfile.mkdtemp(prefix="bench_site-"))
    print(f"load average before: {load()}")
    rates = {"rig": [], "site": []}
    for rep in range(2):
        out = tmp / f"rig-{rep}"
        proc = pdtm("rig", CONFIG, "--clock", "sim", "--ac", "realistic", "--duration", args.duration, "--out", out,
                    "--quiet", "--timeout", 300)
        if proc.returncode:
            raise SystemExit(f"rig failed:\n{proc.stdout}\n{proc.stderr}")
        res = json.loads((out / "result.json").read_text())
        rates["rig"].append(res["steps"] / float(res["node_reports"]["pdtc"]["wall time s"]))
        res, client = site(tmp / f"site-{rep}", "realistic", args.duration)
        rates["site"].append(client["steps"] / sum(client["step_wall_s"]))
        print(f"run {rep + 1}: rig {rates['rig'][-1]:.2f} PsD steps/s ({rates['rig'][-1] * 160:.0f} servo ticks/s), "
              f"site {rates['site'][-1]:.2f} PsD steps/s (site node's own test phase: "
              f"{res['steps'] / float(res['node_reports']['pdtc']['wall time s']):.2f}, incl. the client's start), "
              f"load {load()}")
    rig, st = np.mean(rates["rig"]), np.mean(rates["site"])
    print(f"realistic AC, sim clock, {args.duration:g} s of El Centro: rig {rig:.2f} PsD steps/s, site {st:.2f} "
          f"(site / rig = {st / rig:.2f})")
    figs.add("realistic AC, sim clock: pdtm site, PsD steps/s", st, "steps/s", ("pdtm rig", rig))
    res, client = site(tmp / "site-ideal", "ideal", args.duration)
    rt = np.asarray(client["step_wall_s"])
    print(f"ideal AC, sim clock: per-step round trip seen by OpenSees p50 {1e3 * np.percentile(rt, 50):.2f} ms, "
          f"p99 {1e3 * np.percentile(rt, 99):.2f} ms ({len(rt)} steps, {len(rt) / rt.sum():.0f} steps/s); by the site "
          f"(code 3 in -> force out) p50 {1e3 * res['site']['step_round_trip_p50_s']:.2f} ms, "
          f"p99 {1e3 * res['site']['step_round_trip_p99_s']:.2f} ms")
    figs.add("ideal AC: step round trip seen by OpenSees, p50", 1e3 * np.percentile(rt, 50), "ms")
    figs.add("ideal AC: step round trip seen by OpenSees, p99", 1e3 * np.percentile(rt, 99), "ms")
    figs.add("ideal AC: step round trip seen by the site, p50", 1e3 * res["site"]["step_round_trip_p50_s"], "ms")
    print(f"load average after: {load()}  (outputs in {tmp})")
    figs.write(args.json)


if __name__ == "__main__":
    main()
