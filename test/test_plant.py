"""The plant seam (core/plant.py): one emulated plant, driven whole or as the two halves two nodes drive.

ROS-free: the halves exchange x_{k+1} and f_{k+1} as float64 arrays that went through bytes (what the
building and hydraulic_actuators nodes send each other), and must give the whole plant's numbers to the bit;
the reference run's ServoLoop and the lab device go through the same object.
"""
import ast
import copy
from pathlib import Path

import numpy as np
import pytest

from pdtm_ros.core.building import SpecimenDynamics
from pdtm_ros.core.plant import EmulatedPlant, PlantActuators, PlantSpecimen
from pdtm_ros.params import assembly
from pdtm_ros.params.config import load_config

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "two_story_qhyst.yaml"


def _parts(cfg):
    h = 1.0 / cfg.shared["servo_rate_hz"]
    return (SpecimenDynamics(assembly.make_building(cfg), h), assembly.make_actuators(cfg),
            assembly.make_instruments(cfg))


def _wire(a: np.ndarray) -> np.ndarray:
    """What a message does to an array: float64 bytes and back."""
    return np.frombuffer(np.asarray(a, dtype=np.float64).tobytes(), dtype=np.float64).copy()


def _currents(k: int) -> np.ndarray:
    return np.array([0.02, -0.015]) * np.sin(2 * np.pi * 3.0 * k / 1024.0) + np.array([0.004, 0.002])


def test_halves_exchanging_messages_equal_the_whole_plant_to_the_bit():
    cfg = load_config(CONFIG)
    whole = EmulatedPlant.build(*_parts(cfg))
    dyn, act, ins = _parts(cfg)
    specimen, actuators = PlantSpecimen(dyn, ins), PlantActuators(act)
    force = np.zeros(2)  # the building node's copy of the actuator forces
    for k in range(3000):  # ~3 s of lab time: the Q-hyst stories yield
        xw, fw = (a.copy() for a in whole.sample())
        xs, fs = specimen.sample(force)
        np.testing.assert_array_equal(xw, xs)
        np.testing.assert_array_equal(fw, fs)
        u = _currents(k)
        whole.step(u)
        x_next = _wire(specimen.predict())
        force = _wire(actuators.actuate(_wire(u), x_next))
        specimen.settle(force)
    np.testing.assert_array_equal(whole.specimen.dynamics.x, specimen.dynamics.x)
    np.testing.assert_array_equal(whole.specimen.dynamics.v, specimen.dynamics.v)
    np.testing.assert_array_equal(whole.actuators.force, actuators.force)
    assert whole.ticks == specimen.k == actuators.k == 3000
    assert np.abs(whole.specimen.dynamics.x).max() > 1e-3  # the test moved the specimen


def test_servo_loop_and_lab_device_drive_the_same_plant():
    """ServoLoop.sample/plant_step and the lab device's DevicePlant are the plant's sample/step."""
    from pdtm_ros.core.psd_test import ServoLoop
    from pdtm_ros.hil.device import DevicePlant

    cfg = load_config(CONFIG)
    loop = ServoLoop(*_parts(cfg)[:2], None, _parts(cfg)[2])
    device = DevicePlant(cfg)
    plant = EmulatedPlant.build(*_parts(cfg))
    n = 2
    for k in range(500):
        x, f = plant.sample()
        xl, fl = loop.sample()
        payload = device.sample()
        np.testing.assert_array_equal(x, xl)
        np.testing.assert_array_equal(f, payload[n:2 * n])
        np.testing.assert_array_equal(x, payload[:n])
        for p in (plant.step, loop.plant_step, device.step):
            p(_currents(k))
    assert device.ticks == 500
    np.testing.assert_array_equal(device.plant.specimen.dynamics.v, plant.specimen.dynamics.v)


def test_plant_is_ros_free():
    tree = ast.parse((ROOT / "pdtm_ros" / "core" / "plant.py").read_text())
    mods = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    mods |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert all(m == "numpy" or m == "__future__" or m.startswith("pdtm_ros.core.") for m in mods), mods


def test_warm_up_copy_leaves_the_plant_alone():
    """The device's warm-up runs the kernels on a deep copy (tick 0 must not pay for loading them)."""
    from pdtm_ros.hil.device import DevicePlant

    device = DevicePlant(load_config(CONFIG))
    before = copy.deepcopy(device.plant.specimen.dynamics.x)
    device.warm_up()
    assert device.ticks == 0
    np.testing.assert_array_equal(device.plant.specimen.dynamics.x, before)


def test_valve_hold_waits_for_a_fresh_current_but_not_for_ever():
    """Real clock (core ValveHold, the rule of the hydraulic_actuators node and of the lab device): interval
    j runs on the newest current if it answers a sample at most lag_max ticks before j; otherwise it waits,
    counted once, for a fresher current, at most wait_max s (then it runs on the current held, counted)."""
    from pdtm_ros.core.plant import ValveHold

    hold = ValveHold(2, lag_max=2, wait_max=0.02)
    assert hold.ready(0, 0.0) and hold.ready(1, 0.0) and hold.u.tolist() == [0.0, 0.0]  # zero before the first
    assert hold.deadline() is None
    assert not hold.ready(2, 1.0) and not hold.ready(2, 1.01) and hold.waits == 1  # sample -1: 3 ticks before 2
    assert hold.deadline() == 1.02
    hold.take(0, np.array([0.01, 0.02]))
    assert hold.ready(2, 1.011) and hold.u.tolist() == [0.01, 0.02] and hold.deadline() is None
    assert abs(hold.waited - 0.011) < 1e-12 and hold.ready(2, 1.5) and hold.waited == 0.0
    hold.take(1, np.array([0.03, 0.04]))
    assert not hold.ready(4, 2.0) and hold.waits == 2
    hold.take(0, np.array([9.0, 9.0]))  # an older answer arriving late changes nothing
    assert not hold.ready(4, 2.019) and hold.u.tolist() == [0.03, 0.04]
    assert hold.ready(4, 2.02) and hold.gave_up == 1 and hold.u.tolist() == [0.03, 0.04]  # no fresher came
    assert abs(hold.waited - 0.02) < 1e-12
    never = ValveHold(2, lag_max=0)
    assert never.ready(1000, 0.0) and never.waits == 0


def test_the_default_loop_is_stable_with_the_default_hold_and_not_much_longer():
    """The delay margin behind hydraulic_actuators.current_lag_max (default 2 ms: 2 ticks at 1024 Hz, 4 at
    2048 Hz): the default loop's sampled spectral radius with the valves on the answer to sample j - lag
    (core/loop_design.py); a bound past the margin is refused at start."""
    from pdtm_ros.core.loop_design import sampled_loop, spectral_radius
    from pdtm_ros.params.config import ConfigError

    cfg = load_config(CONFIG).with_overrides(clock_mode="real")
    b, a, ac = assembly.make_building(cfg), assembly.actuator_params(cfg), cfg.sections["actuator_controller"]

    def rho(rate, lag):
        return spectral_radius(sampled_loop(b.M, b.C, b.K, a, ac["gd"], ac["gf"], 1.0 / rate, lag)[0])

    lag_max = assembly.valve_hold_ticks(cfg, "hydraulic_actuators")
    assert lag_max == 2 and assembly.valve_hold_ticks(cfg.with_overrides(servo_rate_hz=2048.0), "hardware_bridge") == 4
    assert rho(1024.0, 1) < rho(1024.0, lag_max) < 0.98 < 1.0 < rho(1024.0, lag_max + 1)
    assert rho(2048.0, 2 * lag_max) < 0.99 and rho(2048.0, 6) < 1.0 < rho(2048.0, 7)
    assert np.isclose(rho(1024.0, 1), assembly.loop_design(cfg).sampled_spectral_radius)
    assembly.check_loop(cfg)
    cfg = cfg.replace(hardware_bridge={"current_lag_max": 0.003})  # 3 ticks at 1024 Hz
    with pytest.raises(ConfigError, match=r"hardware_bridge.current_lag_max 0.003 s \(3 ticks at 1024 Hz\): the servo "
                       r"loop is unstable .*spectral radius 1.00"):
        assembly.check_loop(cfg)
    assembly.check_loop(cfg.with_overrides(clock_mode="sim"))  # a real-clock bound: not checked in sim clock
