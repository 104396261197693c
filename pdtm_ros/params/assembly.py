"""Build core objects from a validated :class:`~pdtm_ros.params.config.LabConfig`.

The reference run and every rig node call these same factories, so both
stand on identical numbers.

The controllers' factories (integrator, motion, step schedule, AC) need no
model of the plant, and importing this module loads none: the plant's
factories (specimen, actuators, instruments, loop design, whole test) import
theirs when called.  So the PDTC and AC nodes run on a lab's controller PC
with nothing of the emulated plant (docs/hardware.md, test/test_contract.py).
The factories of compiled objects (the AC, its guard, the step schedule) import
theirs when called too: a node that needs none of them (the recorder) never loads
numba.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pdtm_ros.params.config import ConfigError, LabConfig
from pdtm_ros.core.ground_motion import GroundMotion, GroundMotionError, load_from_config
from pdtm_ros.core.motion_keys import MOTION_KEYS, SOURCES
from pdtm_ros.core.integrators import UnstableTimeStepError, make_integrator, numerical_damping
from pdtm_ros.core.structure import shear_stiffness

if TYPE_CHECKING:  # the plant's types and the compiled objects', for annotations only
    from pdtm_ros.core.controller import ActuatorController
    from pdtm_ros.core.interlocks import ServoGuard
    from pdtm_ros.core.steps import StepSchedule
    from pdtm_ros.core.actuator import ActuatorParams, HydraulicActuators
    from pdtm_ros.core.faults import FaultPlan
    from pdtm_ros.core.building import ShearBuilding
    from pdtm_ros.core.instruments import Instruments
    from pdtm_ros.core.loop_design import LoopDesign
    from pdtm_ros.core.psd_test import PsDTest


def _vec(section: dict, key: str) -> np.ndarray:
    return np.asarray(section[key], dtype=float)


def make_building(cfg: LabConfig) -> ShearBuilding:
    """The physical specimen (building section)."""
    from pdtm_ros.core.building import ShearBuilding
    from pdtm_ros.core.hysteresis import StorySpring

    b = cfg.sections["building"]
    springs = [StorySpring(kind, k0, fy, alpha) for kind, k0, fy, alpha in
               zip(b["hysteresis"], b["story_stiffness"], b["yield_force"], b["post_yield_ratio"])]
    return ShearBuilding(b["mass"], springs, b["damping_ratio"])


def actuator_params(cfg: LabConfig) -> ActuatorParams:
    from pdtm_ros.core.actuator import ActuatorParams

    a = cfg.sections["hydraulic_actuators"]
    return ActuatorParams(_vec(a, "kh"), _vec(a, "kq"), _vec(a, "u_max"), _vec(a, "valve_tau"),
                          _vec(a, "leakage"), _vec(a, "f_max"), _vec(a, "stroke"))


def make_actuators(cfg: LabConfig) -> HydraulicActuators:
    from pdtm_ros.core.actuator import HydraulicActuators

    return HydraulicActuators(actuator_params(cfg), 1.0 / cfg.shared["servo_rate_hz"])


def make_controller(cfg: LabConfig) -> ActuatorController:
    from pdtm_ros.core.controller import ActuatorController

    ac = cfg.sections["actuator_controller"]
    return ActuatorController(ac["gd"], ac["gf"])


def make_guard(cfg: LabConfig, controller: ActuatorController | None = None) -> ServoGuard:
    """Eq. (1) with the AC's interlocks (actuator_controller.limits.*) and its safe hold, whose target
    ramp lasts trip_ramp_time (rounded to whole servo periods, at least one)."""
    from pdtm_ros.core.interlocks import LIMITS, Limits, ServoGuard

    ac = cfg.sections["actuator_controller"]
    limits = Limits(*(_vec(ac, f"limits.{name}") for name in LIMITS))
    ramp_ticks = max(1, int(round(ac["trip_ramp_time"] * cfg.shared["servo_rate_hz"])))
    return ServoGuard(controller or make_controller(cfg), limits, ramp_ticks)


def make_instruments(cfg: LabConfig) -> Instruments:
    from pdtm_ros.core.instruments import ChannelSpec, Instruments

    b = cfg.sections["building"]

    def spec(prefix: str) -> ChannelSpec:
        return ChannelSpec(_vec(b, f"{prefix}.sigma"), _vec(b, f"{prefix}.bias"),
                           _vec(b, f"{prefix}.range"), int(b[f"{prefix}.bits"]))

    return Instruments(spec("displacement"), spec("force"), b["noise_seed"])


def pdtc_matrices(cfg: LabConfig):
    """The PDTC's numerical mass, initial-stiffness estimate and damping (M, C, K)."""
    p = cfg.sections["pdtc"]
    m = np.diag(_vec(p, "mass"))
    k = shear_stiffness(p["story_stiffness"])
    c = numerical_damping(m, k, p["damping_ratio"], p["damping_kind"])
    return m, c, k


def make_integrator_from(cfg: LabConfig):
    m, c, k = pdtc_matrices(cfg)
    p = cfg.sections["pdtc"]
    try:
        return make_integrator(p["integrator"], m, c, k, cfg.shared["time_step"], alpha=p["alpha"])
    except UnstableTimeStepError as exc:
        raise ConfigError(f"{cfg.path}: /**.time_step: {exc}") from None


# the pdtc.motion.* keys each kind of source takes (core/motion_keys.py, the one table of them)
_MOTION_KEYS = {src: tuple(k for k, e in MOTION_KEYS.items() if k != "source" and src in e.sources) for src in SOURCES}


def make_motion(cfg: LabConfig, override: dict | None = None) -> GroundMotion:
    """Ground motion of the test, resampled to T_e (pdtc.motion.* keys, overridable from the CLI)."""
    p = cfg.sections["pdtc"]
    spec = {key.split(".", 1)[1]: v for key, v in p.items() if key.startswith("motion.")}
    spec.update({k: v for k, v in (override or {}).items() if v is not None})
    src = spec["source"]
    kind = src if src in ("el_centro", "kanai_tajimi") else "file"
    if kind == "file" and not Path(src).is_absolute() and "source" not in (override or {}):
        src = str(Path(cfg.path).parent / src)
    # config defaults of 0 mean 'not set'; a value given on the command line is always passed on
    # (so --scale 0 or --dt 0 is refused, not silently ignored)
    given = {k for k, v in (override or {}).items() if v is not None}
    chosen = {k: spec[k] for k in _MOTION_KEYS[kind] if spec.get(k) or k in given}
    try:
        return load_from_config({"source": src, **chosen}, dt_target=cfg.shared["time_step"])
    except GroundMotionError as exc:
        raise ConfigError(f"{cfg.path}: pdtc.motion: {exc}") from None


def _loop_inputs(cfg: LabConfig) -> tuple:
    """(M, C, initial K, actuator parameters, gd, gf, servo period h): what the loop analyses take."""
    b = make_building(cfg)
    ac = cfg.sections["actuator_controller"]
    return b.M, b.C, b.K, actuator_params(cfg), ac["gd"], ac["gf"], 1.0 / cfg.shared["servo_rate_hz"]


def loop_design(cfg: LabConfig) -> LoopDesign:
    """Design analysis of the inner loop with the specimen's initial stiffness."""
    from pdtm_ros.core.loop_design import analyse_loop

    return analyse_loop(*_loop_inputs(cfg))


def valve_hold_ticks(cfg: LabConfig, section: str) -> int:
    """Real clock: the most servo ticks a valve current may answer a DAQ sample before the interval it is
    held over (``<section>.current_lag_max`` s at the servo rate, :class:`pdtm_ros.core.plant.ValveHold`;
    0: no bound).  A time, not a count of ticks: the loop's delay margin is about the same time at every
    servo rate (the default 2 ms is 2 ticks at 1024 Hz, 4 at 2048 Hz)."""
    return int(cfg.sections[section]["current_lag_max"] * cfg.shared["servo_rate_hz"] + 1e-9)


def valve_hold(cfg: LabConfig, section: str, lag_max: int | None = None):
    """Real clock: the valves' hold of ``section`` (:class:`pdtm_ros.core.plant.ValveHold`): currents at most
    ``lag_max`` ticks (default :func:`valve_hold_ticks`) before the interval they are held over, a wait for
    a fresher one of at most ``<section>.current_wait_max`` s."""
    from pdtm_ros.core.plant import ValveHold

    lag = valve_hold_ticks(cfg, section) if lag_max is None else lag_max
    return ValveHold(cfg.n_floors, lag, cfg.sections[section]["current_wait_max"])


def check_valve_hold(cfg: LabConfig, section: str) -> None:
    """Refuse (ConfigError) a valve-hold bound past the servo loop's delay margin: the default loop with the
    valves on currents that old (:func:`pdtm_ros.core.loop_design.sampled_loop`) would be unstable."""
    from pdtm_ros.core.loop_design import sampled_loop, spectral_radius

    lag = valve_hold_ticks(cfg, section)
    if lag <= 1:
        return
    rho = spectral_radius(sampled_loop(*_loop_inputs(cfg), lag)[0])
    if rho >= 1.0:
        raise ConfigError(
            f"{cfg.path}: {section}.current_lag_max {cfg.sections[section]['current_lag_max']:g} s ({lag} ticks "
            f"at {cfg.shared['servo_rate_hz']:g} Hz): the servo loop is unstable with the valves on currents that "
            f"old (spectral radius {rho:.4f} >= 1); lower it (0: the valves never wait for a fresher current)")


def check_loop(cfg: LabConfig, design: LoopDesign | None = None) -> LoopDesign:
    """Refuse (ConfigError) gains that violate condition (5), a loop that is unstable, or (real clock) a
    valve-hold bound past the loop's delay margin."""
    from pdtm_ros.core.controller import condition5_violation

    design = design or loop_design(cfg)
    ac = cfg.sections["actuator_controller"]
    wrong = condition5_violation(actuator_params(cfg).kh, _vec(ac, "gd"), _vec(ac, "gf"))
    if wrong:
        raise ConfigError(f"{cfg.path}: actuator_controller.gd/gf: {wrong}")
    if not design.sampled_stable:
        raise ConfigError(
            f"{cfg.path}: actuator_controller: the servo loop is unstable at {cfg.shared['servo_rate_hz']:g} Hz "
            f"(spectral radius {design.sampled_spectral_radius:.4f} >= 1): lower the gains or raise servo_rate_hz")
    if cfg.shared["clock_mode"] == "real":
        for section in ("hydraulic_actuators", "hardware_bridge"):  # the ROS plant's valves, the lab device's
            check_valve_hold(cfg, section)
    return design


def check_startable(cfg: LabConfig, ac: str) -> None:
    """Refuse a test whose T_e is unstable or (realistic AC) whose gains break (5) or the loop."""
    make_integrator_from(cfg)
    if ac == "realistic":
        check_loop(cfg)


def make_fault_plan(cfg: LabConfig, n_floors: int, topics=None, path: str | None = None) -> FaultPlan:
    """The test's fault plan (``path``, default ``/**.fault_plan``; empty: no faults) for ``n_floors``, checked
    against the clock mode and, given ``topics``, the signal paths its faults may name; ConfigError saying
    what is wrong."""
    from pdtm_ros.core.faults import FaultPlan, FaultPlanError

    path = cfg.shared["fault_plan"] if path is None else path
    if not path:
        return FaultPlan([])
    try:
        return FaultPlan.load(path, n_floors, topics=topics, real_clock=cfg.shared["clock_mode"] == "real")
    except FaultPlanError as exc:
        raise ConfigError(str(exc)) from None


def refuse_daq_faults(plan: FaultPlan) -> None:
    """ConfigError if a fault plan has a topic fault on the DAQ (a hardware bridge publishes it from the link)."""
    from pdtm_ros.interfaces import T_DAQ

    if any(f.topic == T_DAQ for f in plan.faults):
        raise ConfigError(f"{plan.source}: a topic fault on {T_DAQ} is not applied through the hardware bridge; "
                          "use hardware_bridge.drop_every on a UDP link, or --plant ros")


def make_schedule(cfg: LabConfig) -> StepSchedule:
    """Ramp + hold of every PsD step in servo ticks (shared keys ramp_time, hold_time, ramp_shape)."""
    from pdtm_ros.core.steps import StepSchedule

    s = cfg.shared
    rate = s["servo_rate_hz"]
    return StepSchedule(int(round(s["ramp_time"] * rate)), int(round(s["hold_time"] * rate)), s["ramp_shape"])


def make_test(cfg: LabConfig, ac: str, motion: GroundMotion | None = None) -> PsDTest:
    """Assemble a PsD test; ``ac`` is 'ideal' or 'realistic'."""
    from pdtm_ros.core.psd_test import PsDTest

    motion = motion or make_motion(cfg)
    test = PsDTest(make_building(cfg), make_integrator_from(cfg), motion, make_instruments(cfg),
                   make_schedule(cfg), cfg.shared["servo_rate_hz"])
    if ac == "realistic":
        check_loop(cfg)
        test.actuators = make_actuators(cfg)
        test.controller = make_controller(cfg)
    return test

