#!/usr/bin/env python
"""Whole-process start-up benchmark: what a user waits for when scripting `pdtm` commands (not a test).

    .venv/bin/python bench/bench_startup.py [--pairs N] [--duration S]

Every figure is the wall time of a whole process (start to exit), with warm caches (each command is run
once first: numba's kernel cache, Python's bytecode), the median of ``--pairs`` alternating pairs:

1. ``pdtm simulate CONFIG --ac ideal`` against OpenSees (openseespy) on the same model in the same run: the
   default test's two-story building with bilinear stories (``hysteresis: [bilinear, bilinear]``, OpenSees
   ``Steel01`` with kinematic hardening only), the whole El Centro record (``--duration 0``; S s of it
   otherwise), the PDTC's Rayleigh damping on the initial stiffness, explicit Newmark (OpenSees
   ``integrator NewmarkExplicit 0.5``, ``algorithm Linear``): the model of test/test_opensees.py
   (pdtm_ros/hil/opensees_model.py).  Target:
   pdtm / OpenSees <= 1.0.  The peaks of both are printed side by side (the same model);
2. ``pdtm simulate`` (the default test, realistic AC): target <= 1.5 s;
3. ``pdtm check config/two_story_qhyst.yaml``: target <= 0.5 s;
4. ``pdtm --help``;

and, from one ``python -X importtime`` run of each command, the heavy packages it imports and its own
import time.  The children run without PYTHONDONTWRITEBYTECODE (a user's Python writes its bytecode cache;
this machine's sessions may set it), both sides alike.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from benchjson import Figures, add_json_argument  # noqa: E402
DEFAULT_CONFIG = ROOT / "config" / "two_story_qhyst.yaml"
TARGETS = {"ideal_ratio": 1.0, "realistic_s": 1.5, "check_s": 0.5}
HEAVY = ("numba", "llvmlite", "scipy", "rclpy", "dask", "distributed", "matplotlib", "tqdm", "yaml", "coverage")


# --------------------------------------------------------------------------- the OpenSees process
def opensees_process(spec_file: str) -> int:
    """The OpenSees side, as its own process: openseespy and numpy (what an OpenSees script imports) and the
    model of test/test_opensees.py (pdtm_ros/hil/opensees_model.py, which imports nothing of pdtm_ros)."""
    import numpy as np

    from pdtm_ros.hil.opensees_model import shear_building_run

    spec = json.loads(Path(spec_file).read_text())
    u, _v = shear_building_run(spec["mass"], spec["stories"], spec["a0"], spec["a1"], np.load(spec["record"]),
                               spec["dt"])
    print(json.dumps({"peak_displacement": np.abs(u).max(axis=0).tolist()}))
    return 0


# --------------------------------------------------------------------------- the bench
def child_env() -> dict:
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def pdtm_command() -> list[str]:
    script = Path(sys.executable).parent / "pdtm"
    return [str(script)] if script.is_file() else [sys.executable, "-m", "pdtm_ros.cli"]


def wall(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"bench_startup: {' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    return t


def pairs(a: list[str], b: list[str], n: int) -> tuple[list[float], list[float]]:
    """n alternating pairs (a b, b a, a b, ...) after one warm-up run of each."""
    wall(a), wall(b)
    ta, tb = [], []
    for k in range(n):
        for which in ((a, ta), (b, tb)) if k % 2 == 0 else ((b, tb), (a, ta)):
            which[1].append(wall(which[0]))
    return ta, tb


def imports(args: list[str]) -> tuple[list[str], float]:
    """(heavy packages loaded at the exit, total import time s) of one ``python -X importtime`` run of the
    command (an import that was only tried is not counted as loaded)."""
    code = ("import json, sys\nfrom pdtm_ros.cli import main\ntry:\n    rc = main(sys.argv[1:])\n"
            "except SystemExit as exc:  # --help\n    rc = exc.code\n"
            f"print(json.dumps(sorted(m for m in sys.modules if sys.modules[m] is not None and "
            f"(m.split('.')[0] in {HEAVY!r} and '.' not in m or m == 'scipy.linalg'))))\nsys.exit(rc)\n")
    proc = subprocess.run([sys.executable, "-X", "importtime", "-c", code, *args], cwd=ROOT, env=child_env(),
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    total = 0.0
    for ln in proc.stderr.splitlines():
        if ln.startswith("import time:") and ln.count("|") == 2:
            _self, cumulative, name = ln[len("import time:"):].split("|")
            if cumulative.strip().isdigit() and len(name) - len(name.lstrip()) == 1:
                total += int(cumulative) / 1e6  # a top-level import
    return json.loads(proc.stdout.strip().splitlines()[-1]), total


def opensees_spec(cfg_path: Path, folder: Path) -> Path:
    """The OpenSees model of the test at cfg_path (its numbers as pdtm's own assembly gives them)."""
    import numpy as np

    from pdtm_ros.core.structure import rayleigh_coefficients
    from pdtm_ros.params import assembly
    from pdtm_ros.params.config import load_config

    cfg = load_config(str(cfg_path))
    motion = assembly.make_motion(cfg)
    m, c, k = assembly.pdtc_matrices(cfg)
    a0, a1 = rayleigh_coefficients(m, k, cfg.sections["pdtc"]["damping_ratio"])
    np.testing.assert_allclose(a0 * m + a1 * k, c, rtol=1e-12, atol=1e-9)  # the PDTC's own C
    b = cfg.sections["building"]
    np.save(folder / "record.npy", motion.accel)
    spec = {"record": str(folder / "record.npy"), "dt": motion.dt, "mass": list(b["mass"]), "a0": a0, "a1": a1,
            "stories": [list(p) for p in zip(b["story_stiffness"], b["yield_force"], b["post_yield_ratio"])],
            "steps": motion.npts - 1}
    path = folder / "opensees.json"
    path.write_text(json.dumps(spec))
    return path


def bilinear_config(folder: Path, duration: float) -> Path:
    """The default test with bilinear stories and ``duration`` s of its record (0: all of it)."""
    import yaml

    doc = yaml.safe_load(DEFAULT_CONFIG.read_text())
    doc["building"]["ros__parameters"]["hysteresis"] = ["bilinear"] * len(doc["building"]["ros__parameters"]["mass"])
    doc["pdtc"]["ros__parameters"]["motion"]["duration"] = duration
    path = folder / "two_story_bilinear.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def line(name: str, times: list[float], target: str = "") -> str:
    spread = f"{min(times):.3f}-{max(times):.3f}"
    return f"  {name:<44} {statistics.median(times):7.3f} s  (range {spread}){target}"


def verdict(ok: bool) -> str:
    return "ok" if ok else "NOT MET"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=5, help="alternating pairs per figure (default 5)")
    ap.add_argument("--duration", type=float, default=0.0,
                    help="s of El Centro for the OpenSees comparison (default 0: the whole record)")
    ap.add_argument("--opensees", metavar="SPEC", help=argparse.SUPPRESS)  # the OpenSees child process
    add_json_argument(ap)
    args = ap.parse_args(argv)
    if args.opensees:
        return opensees_process(args.opensees)

    import platform

    print(f"pdtm start-up benchmark: python {platform.python_version()}, {os.cpu_count()} CPUs, "
          f"load average {', '.join(f'{x:.1f}' for x in os.getloadavg())}; median of {args.pairs} alternating pairs, "
          "warm caches, whole processes")
    pdtm = pdtm_command()
    with tempfile.TemporaryDirectory(prefix="bench_startup-") as tmp:
        folder = Path(tmp)
        cfg = bilinear_config(folder, args.duration)
        spec_file = opensees_spec(cfg, folder)
        spec = json.loads(spec_file.read_text())
        ideal = [*pdtm, "simulate", str(cfg), "--ac", "ideal", "--out", str(folder / "ideal")]
        opensees = [sys.executable, str(Path(__file__).resolve()), "--opensees", str(spec_file)]
        t_ideal, t_ops = pairs(ideal, opensees, args.pairs)
        ratio = statistics.median(t_ideal) / statistics.median(t_ops)
        pair_ratios = [a / b for a, b in zip(t_ideal, t_ops)]
        peaks = json.loads((folder / "ideal" / "result.json").read_text())["peak_displacement"]
        ops_out = subprocess.run(opensees, cwd=ROOT, env=child_env(), capture_output=True, text=True, check=True)
        ops_peaks = json.loads(ops_out.stdout.strip().splitlines()[-1])["peak_displacement"]
        print(f"\n1. the same test in both: the default building with bilinear stories, "
              f"{'the whole' if not args.duration else f'{args.duration:g} s of the'} El Centro record "
              f"({spec['steps']} steps of {spec['dt']:g} s), explicit Newmark, ideal AC")
        print(line("pdtm simulate CONFIG --ac ideal", t_ideal))
        print(line("OpenSees (openseespy, NewmarkExplicit)", t_ops))
        print(f"  {'pdtm / OpenSees':<44} {ratio:7.2f}    (per-pair ratios {min(pair_ratios):.2f}-"
              f"{max(pair_ratios):.2f}; target <= {TARGETS['ideal_ratio']:g}: "
              f"{verdict(ratio <= TARGETS['ideal_ratio'])})")
        print(f"  peak floor displacements, mm: pdtm {', '.join(f'{1e3 * p:.3f}' for p in peaks)}; OpenSees "
              f"{', '.join(f'{1e3 * p:.3f}' for p in ops_peaks)}")
        quiet = ideal + ["--quiet"]
        t_quiet, _ = pairs(quiet, opensees, 1)
        print(line("pdtm simulate CONFIG --ac ideal --quiet", t_quiet, "  (one pair: no progress bar, no tqdm)"))

        realistic = [*pdtm, "simulate", "--out", str(folder / "realistic")]
        check = [*pdtm, "check", str(DEFAULT_CONFIG)]
        t_real, t_check = pairs(realistic, check, args.pairs)
        t_help, _ = pairs([*pdtm, "--help"], check, args.pairs)
        print("\n2.-4. the other commands")
        print(line("pdtm simulate (default test, realistic AC)", t_real,
                   f"  target <= {TARGETS['realistic_s']:g} s: {verdict(statistics.median(t_real) <= TARGETS['realistic_s'])}"))
        print(line("pdtm check config/two_story_qhyst.yaml", t_check,
                   f"  target <= {TARGETS['check_s']:g} s: {verdict(statistics.median(t_check) <= TARGETS['check_s'])}"))
        print(line("pdtm --help", t_help))

        print("\nimports of each command (one python -X importtime run): heavy packages, total import time")
        for name, cli_args in (("simulate --ac ideal", ideal[len(pdtm):]), ("simulate (realistic)", realistic[len(pdtm):]),
                               ("check", check[len(pdtm):]), ("--help", ["--help"])):
            heavy, total = imports(cli_args)
            print(f"  {name:<22} {total:6.3f} s  {', '.join(heavy) or 'none of ' + ', '.join(HEAVY)}")
    figs = Figures("bench_startup", args)
    figs.add("pdtm simulate --ac ideal (median wall)", statistics.median(t_ideal), "s",
             baseline=("OpenSees, same model and record", statistics.median(t_ops)))
    figs.add("pdtm simulate, default test (median wall)", statistics.median(t_real), "s")
    figs.add("pdtm check (median wall)", statistics.median(t_check), "s")
    figs.add("pdtm --help (median wall)", statistics.median(t_help), "s")
    figs.write(args.json)
    print(f"\nload average at the end {', '.join(f'{x:.1f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
