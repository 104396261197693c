"""`pdtm`: the user entry point of pdtm_ros.

Every error a user can cause (bad config, unstable gains or T_e, unreadable
ground-motion file, missing peers) ends in one line ``pdtm: error: ...`` and
exit code 2, with nothing written.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from pdtm_ros.params.config import ConfigError, LabConfig, load_test_config

DEFAULT_CONFIG = "config/two_story_qhyst.yaml"


def default_config_path() -> str:
    """The shipped default test: in the checkout, or in the colcon/pip share directory."""
    here = Path(__file__).resolve().parent.parent / DEFAULT_CONFIG
    if here.is_file():
        return str(here)
    share = Path(sys.prefix) / "share" / "pdtm_ros" / DEFAULT_CONFIG
    return str(share) if share.is_file() else DEFAULT_CONFIG


def _out_dir(args, kind: str) -> Path:
    if args.out:
        return Path(args.out)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("bags") / f"{kind}-{args.ac}-{stamp}"


def _motion_override(args) -> dict:
    over = {}
    if getattr(args, "motion", None):
        over["source"] = str(Path(args.motion).resolve()) if Path(args.motion).exists() else args.motion
    for key in ("units", "scale", "dt", "duration"):
        val = getattr(args, key, None)
        if val is not None:
            over[key] = val
    return over


def _warn_drops(result: dict) -> None:
    from pdtm_ros.records.results import drops_warning

    if drops_warning(result):
        print(drops_warning(result), file=sys.stderr)


def _peak_mm(result: dict) -> str:
    from pdtm_ros.records.results import peak_mm

    return peak_mm(result)


def _load(args) -> LabConfig:
    return load_test_config(args.config)


def cmd_check(args) -> int:
    """Print the inner-loop design analysis; non-zero exit when (5) fails or the loop is unstable."""
    from pdtm_ros.params import assembly
    from pdtm_ros.analysis.report import design_table

    cfg = _load(args)
    design = assembly.loop_design(cfg)
    print(design_table(cfg, design))
    try:
        assembly.make_integrator_from(cfg)
        assembly.check_loop(cfg, design)
    except ConfigError as exc:
        print(f"pdtm: error: {exc}", file=sys.stderr)
        return 1
    return 0


def cmd_simulate(args) -> int:
    """Single-process reference run of the whole PsD test."""
    from pdtm_ros.analysis.simulate import simulate_command

    cfg, motion = _config_and_motion(args)
    return simulate_command(cfg, args, _out_dir(args, "simulate"), motion)


def _config_and_motion(args) -> tuple:
    """(config, its ground motion): the config with the CLI's ground-motion overrides written into
    pdtc.motion.* (validated), and the motion it gives (resampled to T_e)."""
    from pdtm_ros.params import assembly

    cfg = _load(args)
    over = _motion_override(args)
    if over:
        cfg = cfg.replace(pdtc={f"motion.{key}": val for key, val in over.items()})
    return cfg, assembly.make_motion(cfg)  # unreadable motion files fail here, before anything starts


def _config_with_motion(args) -> LabConfig:
    """The config of :func:`_config_and_motion` (its motion checked)."""
    return _config_and_motion(args)[0]


def _check_startable(cfg: LabConfig, ac: str) -> None:
    from pdtm_ros.params import assembly

    assembly.check_startable(cfg, ac)


def cmd_rig(args) -> int:
    """Distributed rig: one OS process per lab node."""
    from pdtm_ros.launch.rig import RigSpec, request_resume, run_rig

    if args.resume:
        return request_resume(Path(args.resume), quiet=args.quiet, timeout=args.timeout)
    cfg = _config_with_motion(args)
    _check_startable(cfg, args.ac)
    out = _out_dir(args, "rig")
    code, result = run_rig(RigSpec(cfg, out, args.ac, args.clock, quiet=args.quiet, timeout=args.timeout,
                                   hosts=tuple(args.host or ()), host_shm=args.host_shm, plant=args.plant,
                                   link=args.link, pdtc_wait=args.pdtc_wait, compose=args.compose, servo=args.servo,
                                   console=None if args.console is None else (args.bind, args.console),
                                   foxglove=args.foxglove))
    if code:
        print(f"pdtm rig: ABORTED: {result['reason']}", file=sys.stderr)
        print(f"pdtm rig: bag (aborted) in {out / 'bag'}; logs in {out / 'logs'}", file=sys.stderr)
        return code
    _warn_drops(result)
    print(f"pdtm rig: {result['steps']} steps, {args.clock} clock, {args.ac} AC, peak floor displacement "
          f"{_peak_mm(result)}, {result['wall_time_s']:.1f} s wall")
    if "bridge" in result:
        b = result["bridge"]
        print(f"pdtm rig: {b['link']} link to the lab device, round trip per tick p50 "
              f"{1e6 * b['round_trip_p50_s']:.0f} us, p99 {1e6 * b['round_trip_p99_s']:.0f} us")
    print(f"pdtm rig: bag in {out / 'bag'}, result in {out / 'result.json'}")
    return 0


def cmd_site(args) -> int:
    """The lab as an experimental site for OpenSees's genericClient: the rig with the site_server node
    in the PDTC's place (nodes/site_server.py, hil/generic_client_site.py)."""
    from pdtm_ros.launch.rig import RigSpec, run_rig
    from pdtm_ros.launch.spec import site_listener

    cfg = _config_with_motion(args)
    _check_startable(cfg, args.ac)  # T_e and, realistic AC, condition (5) and the loop gate the start
    out = _out_dir(args, "site")
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"--out {out}: exists and is not empty; choose a new directory (runs never overwrite)")
    listener = site_listener(args.port)
    port = listener.getsockname()[1]
    try:
        code, result = run_rig(RigSpec(cfg, out, args.ac, args.clock, quiet=args.quiet, timeout=args.timeout,
                                       servo=args.servo, site=listener, on_ready=lambda: print(f"pdtm site: listening on "
                                                                             f"127.0.0.1:{port}", flush=True)))
    finally:
        listener.close()
    if code:
        refused = str(result.get("reason", "")).startswith("refused the client")
        print(f"pdtm site: ABORTED: {result['reason']}", file=sys.stderr)
        print(f"pdtm site: bag (aborted) in {out / 'bag'}; logs in {out / 'logs'}", file=sys.stderr)
        return 2 if refused else code
    _warn_drops(result)
    print(f"pdtm site: {result['steps']} steps, {args.clock} clock, {args.ac} AC, peak floor displacement "
          f"{_peak_mm(result)}, {result['wall_time_s']:.1f} s wall; the client: {result['site']['client_end']}")
    print(f"pdtm site: bag in {out / 'bag'}, result in {out / 'result.json'}")
    return 0


def cmd_rehearse(args) -> int:
    """A test on the rig under a fault plan: which interlocks fired, when, and did the test complete."""
    from pdtm_ros.analysis.rehearsal import rehearse_command

    cfg = _config_with_motion(args)
    _check_startable(cfg, args.ac)
    return rehearse_command(cfg, args, _out_dir(args, "rehearse"))


def cmd_dds_profile(args) -> int:
    """Fast DDS profile of one host of a multi-host rig (unicast to static peers, no multicast)."""
    from pdtm_ros.launch.multihost import profile_xml

    text = profile_xml(args.address, args.peer, shm=args.shm)
    if args.out:
        Path(args.out).write_text(text)
        print(f"pdtm dds-profile: wrote {args.out}; on this host: export FASTRTPS_DEFAULT_PROFILES_FILE="
              f"{Path(args.out).resolve()} ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT (docs/multihost.md)",
              file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


def cmd_demo(args) -> int:
    """The main job: the default test on the distributed rig, checked against the reference run."""
    from pdtm_ros.analysis.demo import run_demo

    out = Path(args.out) if args.out else Path("bags") / f"demo-{time.strftime('%Y%m%d-%H%M%S')}"
    return run_demo(_load(args), out, quiet=args.quiet)


def cmd_study(args) -> int:
    """Monte Carlo error-growth study on the reference run (or, --rig, on the sim-clock rig), as Dask tasks."""
    from pdtm_ros.analysis.study import study_command

    cfg = _config_with_motion(args)
    _check_startable(cfg, args.ac)
    return study_command(cfg, args)


def cmd_sweep(args) -> int:
    """The reference test over a grid of parameters, every point a Dask task: sweep.csv / .json / .png."""
    from pdtm_ros.analysis.sweep import parse_params, sweep_command

    parse_params(args.param or [])  # (a bad --param is refused before the config is read)
    return sweep_command(_config_with_motion(args), args)


def cmd_tune(args) -> int:
    """Gain design: the Pareto front of lab time against accuracy over the AC gains and the step schedule
    (pdtm_ros/analysis/tune.py), every test a Dask task; pareto.csv / .png, tuned.yaml, summary.md."""
    from pdtm_ros.analysis.tune import tune_command

    if args.ac != "realistic":
        raise ConfigError(f"--ac {args.ac}: pdtm tune designs the realistic AC's gains; leave --ac out")
    base = _load(args)
    cfg = _config_with_motion(args)
    _check_startable(cfg, "realistic")
    return tune_command(base, cfg, args)


def cmd_analyze(args) -> int:
    """Figures and tracking metrics of a run; Figure 2 with --against or --against-reference."""
    from pdtm_ros.analysis.analyze import analyze_command

    return analyze_command(args)

def cmd_bag_repair(args) -> int:
    """Rebuild a bag whose recorder was killed."""
    from pdtm_ros.io.bag import BagError, repair

    try:
        summary = repair(Path(args.bag))
    except BagError as exc:
        raise ConfigError(str(exc)) from None
    torn = f"; torn tail dropped ({summary['torn']})" if summary["torn"] else ""
    print(f"pdtm bag repair: {args.bag}: {summary['messages']} messages on {summary['topics']} topics kept{torn}; "
          f"marked aborted; the damaged file is kept as {summary['damaged_copy']}")
    return 0


def cmd_replay(args) -> int:
    """Republish a bag with its recorded timing."""
    from pdtm_ros.launch.replay import replay_command

    return replay_command(args)

def cmd_operator(args) -> int:
    """pdtm pause | resume | reset | estop | status: one request to a running rig."""
    from pdtm_ros.launch.operator import operator_command

    return operator_command(args)

def cmd_console(args) -> int:
    """pdtm console RUN: serve the page until Ctrl-C."""
    from pdtm_ros.console.server import serve

    if args.bind not in ("127.0.0.1", "localhost", "::1"):
        print(f"pdtm console: serving on {args.bind}: other machines can reach it (control needs the token)",
              file=sys.stderr)
    return serve(Path(args.run), args.bind, args.port)


def _add_config(sp) -> None:
    sp.add_argument("config", nargs="?", default=default_config_path(),
                    help=f"ROS 2 params file of the test (default: {DEFAULT_CONFIG})")


def _add_motion(sp) -> None:
    sp.add_argument("--motion", help="ground motion: .AT2, CSV/text file, 'el_centro' or 'kanai_tajimi'")
    sp.add_argument("--units", choices=["g", "m/s2"], help="acceleration units of a CSV/text motion")
    sp.add_argument("--scale", type=float, help="scale factor on the ground acceleration")
    sp.add_argument("--dt", type=float, help="time step (s) of a one-column motion file")
    sp.add_argument("--duration", type=float, help="test only the first DURATION s of the record")
    sp.add_argument("--ac", choices=["ideal", "realistic"], default="realistic",
                    help="actuator controller: ideal (command imposed exactly) or realistic (servo loop)")
    sp.add_argument("--out", help="output directory (default bags/<kind>-<ac>-<time>)")
    sp.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_dask(sp) -> None:
    sp.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                    help="run the tests on this existing Dask cluster (default: a local cluster of this machine)")
    sp.add_argument("--workers", type=int, metavar="N",
                    help="worker processes of the local cluster (default: one per core)")
    sp.add_argument("--resume", metavar="OUT",
                    help="continue the stopped run whose output directory is OUT (same options): only the "
                         "tests not yet done are run")


def _args_demo(sp) -> None:
    _add_config(sp)
    sp.add_argument("--out", help="output directory (default bags/demo-<time>)")
    sp.add_argument("--quiet", action="store_true", help="no progress bar")


def _args_check(sp) -> None:
    _add_config(sp)


def _args_simulate(sp) -> None:
    _add_config(sp)
    _add_motion(sp)


def _args_analyze(sp) -> None:
    sp.add_argument("run", help="a `pdtm rig` output or bag directory, or a `pdtm simulate` output directory")
    versus = sp.add_mutually_exclusive_group()
    versus.add_argument("--against", help="a second run (e.g. the ideal-AC test): Figure 2 and global errors")
    versus.add_argument("--against-reference", action="store_true",
                        help="run the single-process ideal-AC reference of RUN's own test and compare with it "
                             "(Figure 2 and global errors; the reference goes to OUT/reference-ideal)")
    sp.add_argument("--out", help="output directory (default RUN/analysis)")


def _args_replay(sp) -> None:
    sp.add_argument("bag", help="a bag directory (or a `pdtm rig` output directory)")
    sp.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1)")
    sp.add_argument("--topics", nargs="+", help="only these topics (default: all but /clock with --clock)")
    sp.add_argument("--loop", action="store_true", help="play again and again until Ctrl-C")
    sp.add_argument("--clock", action="store_true", help="publish /clock from the bag's receive times")
    sp.add_argument("--delay", type=float, default=1.0, help="s to wait for subscribers before playing (1)")
    sp.add_argument("--quiet", action="store_true", help="no progress bar")


def _args_bag(sp) -> None:
    sp.add_argument("action", choices=["repair"])
    sp.add_argument("bag", help="the bag directory (with the .mcap file)")


def _args_study(sp) -> None:
    sp.add_argument("kind", choices=["error-growth"], help="the study to run")
    _add_config(sp)
    _add_motion(sp)
    sp.add_argument("--runs", type=int, default=100, help="Monte Carlo runs per building (default 100)")
    sp.add_argument("--seed", type=int, default=0, help="first noise seed (runs use seed, seed+1, ...)")
    sp.add_argument("--building", choices=["qhyst", "elastic", "both"], default="both",
                    help="story hysteresis of the specimen (default: both)")
    sp.add_argument("--rig", action="store_true",
                    help="run every test on the sim-clock rig (its processes as `pdtm rig` starts them), one after "
                         "the other, instead of the single-process reference: slow, keep --duration short")
    _add_dask(sp)


def _args_sweep(sp) -> None:
    _add_config(sp)
    _add_motion(sp)
    sp.add_argument("--param", action="append", metavar="KEY=START:STOP:COUNT",
                    help="a swept parameter, e.g. actuator_controller.gd=10:60:11 or /**.hold_time=0.05:0.15:5 "
                         "(COUNT values, ends included; a per-floor key gets the value on every floor); repeat "
                         "for a grid")
    sp.add_argument("--metric", default="rms_error_pct",
                    help="what the plot shows: rms_error_pct (default), peak_error_pct, tracking_error_peak, "
                         "lab_time_s, margin5, ratio6, spectral_radius")
    _add_dask(sp)


def _args_tune(sp) -> None:
    _add_config(sp)
    _add_motion(sp)
    sp.add_argument("--objective", choices=["time", "error"], default="time",
                    help="the chosen point: time (default) the shortest test within --max-error; error the most "
                         "accurate within --max-step-time")
    sp.add_argument("--max-error", type=float, metavar="PCT",
                    help="--objective time: largest RMS error vs ideal AC, %% (default: the shipped gains')")
    sp.add_argument("--max-step-time", type=float, metavar="S",
                    help="longest PsD step (ramp + hold), s: schedules beyond it are not searched (default for "
                         "--objective error: the shipped step)")
    sp.add_argument("--floors", metavar="1,2", help="floors whose RMS error counts (the largest of them; default all)")
    sp.add_argument("--schedule", action="append", metavar="RAMP+HOLD",
                    help="a candidate step schedule in servo ticks, e.g. 32+64 (repeat; default: a grid around the "
                         "config's)")
    sp.add_argument("--margin5", type=float, default=1.5, help="condition (5): Kh Gf / Gd at least this (1.5)")
    sp.add_argument("--rho-max", type=float, default=0.98, help="sampled-loop spectral radius at most this (0.98)")
    sp.add_argument("--limit-fraction", type=float, default=0.8,
                    help="peak |x|, |f|, |d - x|, |u| at most this fraction of each interlock limit (0.8)")
    sp.add_argument("--gain-span", type=float, default=4.0,
                    help="search gd within [config / S, config x S] per floor, and the (5) margin Kh Gf / Gd from "
                         "--margin5 to S x the config's (4)")
    sp.add_argument("--popsize", type=int, default=4, help="differential evolution: population per dimension (4)")
    sp.add_argument("--maxiter", type=int, default=3, help="differential evolution: generations per schedule (3)")
    sp.add_argument("--seed", type=int, default=0, help="the search's random seed")
    sp.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                    help="run the tests on this existing Dask cluster (default: a local cluster of this machine)")
    sp.add_argument("--workers", type=int, metavar="N",
                    help="worker processes of the local cluster (default: one per core)")


def _add_servo(sp) -> None:
    sp.add_argument("--servo", choices=["python", "compiled"], default="python",
                    help="python (default): every servo tick on the nodes' Python path; compiled: the ticks of "
                         "the AC (alone in its process) and of the composed plant in compiled loops on rcl, and "
                         "the recorder's take of them compiled (sim clock, no fault plan, --compose plant or none; "
                         "docs/rig.md)")


def _args_rehearse(sp) -> None:
    _add_config(sp)
    _add_motion(sp)
    sp.add_argument("--faults", required=True, help="fault plan YAML (see pdtm_ros/core/faults.py)")
    sp.add_argument("--hold-timeout", type=float, default=30.0, metavar="S",
                    help="a rehearsal has no operator: end it (not completed) once the PDTC has held S s, e.g. on a "
                         "trip (default 30)")
    sp.add_argument("--clock", choices=["sim", "real"], default="real",
                    help="real (default: faults on the signal paths need it) or sim (sensor/actuator faults only)")
    sp.add_argument("--timeout", type=float, help="stop the rehearsal after TIMEOUT s of wall time")
    _add_servo(sp)


def _args_rig(sp) -> None:
    from pdtm_ros.console.paths import tcp_port

    _add_config(sp)
    _add_motion(sp)
    sp.add_argument("--clock", choices=["sim", "real"], default="sim",
                    help="sim: deterministic lockstep on /clock; real: wall clock at the servo rate")
    sp.add_argument("--timeout", type=float, help="abort the rig after TIMEOUT s of wall time")
    sp.add_argument("--host", action="append", metavar="NODE=NETNS",
                    help="run NODE (or 'lab': every node but the pdtc) in network namespace NETNS; "
                         "give one per host, e.g. --host pdtc=ns_a --host lab=ns_b (root; see docs/multihost.md)")
    sp.add_argument("--host-shm", action="store_true",
                    help="with --host: shared memory between the nodes of one host (UDP between hosts)")
    sp.add_argument("--plant", choices=["ros", "bridge"], default="ros",
                    help="ros: the emulated building and hydraulic_actuators nodes; bridge: a lab device process "
                         "behind the hardware link (docs/hardware.md)")
    sp.add_argument("--link", choices=["tcp", "udp"], help="--plant bridge: the link (default hardware_bridge.link)")
    sp.add_argument("--compose", choices=["plant", "none", "all"], default="plant",
                    help="which lab nodes share an OS process (a lab_container, one executor): plant (default) "
                         "building + hydraulic_actuators; none: one process per node; all: every node but the "
                         "recorder (see the README's compose modes)")
    _add_servo(sp)
    sp.add_argument("--resume", metavar="RUN",
                    help="the PDTC of the running rig with output RUN died: start it again from its checkpoint "
                         "(same test, same bag) and follow the test to its end")
    sp.add_argument("--pdtc-wait", type=float, default=600.0, metavar="S",
                    help="after the PDTC died, how long the rig holds waiting for --resume (default 600 s)")
    sp.add_argument("--console", nargs="?", type=tcp_port, const=0, metavar="PORT",
                    help="serve the browser console of the rig (pdtm console) on PORT (default: a free one); "
                         "its URL with the operator token is printed")
    sp.add_argument("--bind", default="127.0.0.1", metavar="ADDR",
                    help="--console: the address to serve on (default 127.0.0.1; another exposes the console)")
    sp.add_argument("--foxglove", nargs="?", type=tcp_port, const=8765, metavar="PORT",
                    help="stream the rig's topics to Foxglove (foxglove-sdk WebSocket server on 127.0.0.1:PORT, "
                         "default 8765; layout config/foxglove/pdtm.json)")


def _args_site(sp) -> None:
    from pdtm_ros.console.paths import tcp_port

    _add_config(sp)
    _add_motion(sp)
    sp.add_argument("--port", type=tcp_port, default=0, help="TCP port on 127.0.0.1 (0, the default: any free one; "
                                                         "printed once the site is ready)")
    sp.add_argument("--clock", choices=["sim", "real"], default="sim",
                    help="sim: deterministic lockstep; real: wall clock at the servo rate")
    sp.add_argument("--timeout", type=float, help="abort after TIMEOUT s of wall time")
    _add_servo(sp)


def _args_console(sp) -> None:
    from pdtm_ros.console.paths import add_arguments

    add_arguments(sp)


def _args_dds_profile(sp) -> None:
    sp.add_argument("--address", required=True, help="this host's IPv4 address (UDP is bound to it only)")
    sp.add_argument("--peer", action="append", required=True, help="another host's IPv4 address (repeat)")
    sp.add_argument("--shm", action="store_true",
                    help="also shared memory between this host's own processes (real machines only)")
    sp.add_argument("--out", help="write the XML to this file (default: standard output)")


def cmd_lifecycle(args) -> int:
    """pdtm lifecycle RUN [NODE] [TRANSITION|get]: the standard lifecycle services of a rig's node."""
    from pdtm_ros.launch.operator import lifecycle_command

    return lifecycle_command(args)


def _args_lifecycle(sp) -> None:
    sp.add_argument("run", help="the rig's output directory (it holds ros_domain_id and operator_token)")
    sp.add_argument("node", nargs="?", help="a lab node (pdtc, actuator_controller, building, ...); "
                                            "without it: every lab node's state")
    sp.add_argument("transition", nargs="?", help="configure | activate | deactivate | cleanup | shutdown | get "
                                                  "(default get); activate, deactivate, cleanup need the token")
    sp.add_argument("--domain", type=int, help="the rig's ROS_DOMAIN_ID instead of RUN's")
    sp.add_argument("--timeout", type=float, default=10.0, help="s to wait for the node's answer (10)")


def _args_operator(sp, estop: bool = False) -> None:
    sp.add_argument("run", nargs="?", help="the rig's output directory (it holds ros_domain_id)")
    sp.add_argument("--domain", type=int, help="the rig's ROS_DOMAIN_ID instead of RUN")
    sp.add_argument("--timeout", type=float, default=10.0, help="s to wait for the rig's answer (10)")
    if estop:
        sp.add_argument("--reason", default="operator e-stop", help="why (shown on /diagnostics)")


# every subcommand: its help, the function that adds its arguments, the function that runs it
COMMANDS = {
    "demo": ("main job: the default test on the rig, checked against the reference run", _args_demo, cmd_demo),
    "check": ("design analysis of the AC gains: conditions (5), (6), eigenvalues", _args_check, cmd_check),
    "simulate": ("single-process reference run of the whole PsD test", _args_simulate, cmd_simulate),
    "analyze": ("figures and tracking metrics of a rig bag or a simulate output", _args_analyze, cmd_analyze),
    "replay": ("republish a bag's messages with their recorded timing", _args_replay, cmd_replay),
    "bag": ("bag maintenance: `pdtm bag repair DIR` after a recorder was killed", _args_bag, cmd_bag_repair),
    "study": ("error-growth Monte Carlo over measurement-noise seeds (reference run)", _args_study, cmd_study),
    "sweep": ("the reference test over a grid of parameters (Dask tasks): errors, "
              "tracking, lab time, (5), (6), spectral radius per point", _args_sweep, cmd_sweep),
    "tune": ("gain design: Pareto front of lab time against accuracy over the AC gains "
             "and the step schedule (Dask tasks)", _args_tune, cmd_tune),
    "rehearse": ("a test on the rig under a fault plan: interlocks fired, completion", _args_rehearse,
                 cmd_rehearse),
    "rig": ("the distributed rig: every lab node as its own ROS 2 process, with a bag", _args_rig, cmd_rig),
    "site": ("the lab as an OpenSees genericClient site: the rig with a TCP server "
             "in the PDTC's place", _args_site, cmd_site),
    "console": ("the operator console in a browser: a running rig live (with Pause, "
                "Resume, E-stop, Reset), or a finished run / bag with a time slider", _args_console, cmd_console),
    "dds-profile": ("Fast DDS profile of one host of a multi-host rig (no multicast)", _args_dds_profile,
                    cmd_dds_profile),
    "pause": ("hold a running rig's test after the step in progress (PDTC)", _args_operator, cmd_operator),
    "resume": ("go on after a pause (refused while the interlock is tripped)", _args_operator, cmd_operator),
    "reset": ("clear the AC's interlock trip once its cause is gone; the test then resumes", _args_operator,
              cmd_operator),
    "estop": ("emergency stop: trip the AC's interlock (the AC holds, the PDTC pauses)",
              lambda sp: _args_operator(sp, estop=True), cmd_operator),
    "status": ("the PDTC's test status and the interlock's state", _args_operator, cmd_operator),
    "lifecycle": ("a rig node's managed-node state, or one transition (configure, activate, ...) by the "
                  "standard lifecycle services", _args_lifecycle, cmd_lifecycle),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The `pdtm` parser, every subcommand in it; ``command``: that one only (what `pdtm COMMAND ...` parses:
    the other subcommands' parsers are not built)."""
    p = argparse.ArgumentParser(prog="pdtm", description="pdtm_ros: rehearse a pseudo-dynamic structural test.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (text, add_arguments, func) in COMMANDS.items():
        if command is None or name == command:
            sp = sub.add_parser(name, help=text)
            add_arguments(sp)
            sp.set_defaults(func=func)
    return p


# commands that compute in this one process, on matrices the size of a few floors: BLAS's worker threads serve them
# nothing, and numpy's OpenBLAS starts its threads when numpy is imported (they spin a while waiting for work, on a
# core the command could use); one thread gives the same numbers (a matrix this small is never split among threads)
ONE_BLAS_THREAD = ("simulate", "check")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = argv[0] if argv and argv[0] in COMMANDS else None
    if command in ONE_BLAS_THREAD and "numpy" not in sys.modules:  # (the user's own setting wins)
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    args = build_parser(command).parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"pdtm: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pdtm: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
