"""The servo loop's timing figures and its stall rule, without ROS: a fixed-size duration record
(whole-test percentiles with constant memory) and the real-clock plant's catch-up window."""
from __future__ import annotations

import numpy as np
import pytest

from pdtm_ros.nodes import timing
from pdtm_ros.nodes.timing import CATCH_UP_PERIODS, Durations, RealTimeLoop


def test_durations_percentiles_are_within_one_bin_of_the_exact_ones_in_constant_memory():
    rng = np.random.default_rng(7)
    x = np.concatenate([rng.lognormal(np.log(4e-4), 0.8, 50_000), np.zeros(5_000), [3.2]])
    d = Durations()
    size = len(d.counts)
    for v in x:
        d.add(float(v))
    assert len(d.counts) == size and d.n == len(x)
    for q in (50, 90, 99, 99.9):
        assert d.percentile(q) == pytest.approx(np.percentile(x, q), rel=0.011)
    assert d.percentile(1) == 0.0  # the zeros (ticks on time)
    assert d.max == 3.2 and d.percentile(100) == 3.2
    assert d.mean() == pytest.approx(x.mean(), rel=1e-12)
    assert Durations().percentile(99) == 0.0 and Durations().mean() == 0.0


class _Node:
    stop_reason = None


def _plant_loop(monkeypatch, rate: float, stall_s: float) -> RealTimeLoop:
    """A free-running loop at ``rate`` Hz on a fake monotonic clock that runs 10 ticks, stalls for
    ``stall_s`` s, then polls until it is on its deadline again."""
    clock = [100.0]
    monkeypatch.setattr(timing.time, "monotonic", lambda: clock[0])
    ran: list[int] = []
    loop = RealTimeLoop(_Node(), 1.0 / rate, ran.append)
    loop.start(0)
    for _ in range(10):
        loop.poll()
        clock[0] += loop.h
    clock[0] += stall_s
    loop.poll()
    assert ran == list(range(len(ran)))  # every tick run once, in order
    return loop


@pytest.mark.parametrize("rate", [1024.0, 2048.0])
def test_a_stall_within_the_catch_up_window_is_caught_up_tick_by_tick(monkeypatch, rate):
    loop = _plant_loop(monkeypatch, rate, (CATCH_UP_PERIODS - 0.5) / rate)
    rep = loop.report()
    assert rep["stalls past the catch-up window"] == 0 and rep["lab time lost to stalls s"] == 0.0
    assert loop.k == 11 + 3  # the ticks of the stall, run back to back
    assert rep["late ticks"] > 0


@pytest.mark.parametrize("rate", [1024.0, 2048.0])
def test_a_stall_past_the_window_moves_the_grid_on_and_reports_the_lab_time_lost(monkeypatch, rate):
    loop = _plant_loop(monkeypatch, rate, 0.1)
    rep = loop.report()
    assert rep["stalls past the catch-up window"] == 1
    assert rep["lab time lost to stalls s"] == pytest.approx(0.1, abs=1.0 / rate)
    assert loop.k == 11  # one tick on the new grid, not a burst of 0.1 s on one held valve current
    assert loop.stamp_ns(loop.k) == round((loop.k + loop.shift) * 1e9 / rate)  # the DAQ stamps stay on the grid
