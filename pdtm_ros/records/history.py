"""Per-step test history read back from a rig bag (ROS-free: rosbags decodes the CDR).

/pdtc/state (std_msgs/Float64MultiArray) carries, per PsD step,
``[step, t, ag, t_daq, d(n), v(n), a(n), f_meas(n), d_cmd(n), x_meas(n)]``;
/building/true_state (analysis only) gives the specimen's true displacement
and restoring force at the DAQ sample each step was read at.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from pdtm_ros.io.bag import BagError, deserialize, read_messages, stamp_ns
from pdtm_ros.core.steps import RunHistory
from pdtm_ros.interfaces import state_layout, state_size

from pdtm_ros.interfaces import STATE_FIELDS, T_PSD_STATE, T_TRUE_STATE, state_layout, state_size  # noqa: F401


def history_from_bag(bag: Path, n: int, servo_rate_hz: float) -> RunHistory:
    """RunHistory of a rig run from its bag (per-step arrays only)."""
    rows, true_raw = [], []
    for topic, _t, raw in read_messages(bag, [T_PSD_STATE, T_TRUE_STATE]):
        if topic == T_PSD_STATE:
            rows.append(np.asarray(deserialize(raw, "std_msgs/msg/Float64MultiArray").data))
        else:
            true_raw.append(raw)
    if not rows:
        raise BagError(f"{bag}: no /pdtc/state messages: the test never ran a step")
    data = np.array(rows)
    if data.shape[1] != state_size(n):
        raise BagError(f"{bag}: /pdtc/state has {data.shape[1]} values per step, expected {state_size(n)} "
                       f"for {n} floors")
    data = data[np.argsort(data[:, 0], kind="stable")]
    lay = state_layout(n)
    col = {k: data[:, s] for k, s in lay.items()}
    steps = len(data)
    x_true = np.full((steps, n), np.nan)
    r_true = np.full((steps, n), np.nan)
    if true_raw:
        stamps = np.array([stamp_ns(r) for r in true_raw], dtype=np.int64)
        want = np.round(col["t_daq"][:, 0] * 1e9).astype(np.int64)
        order = np.argsort(stamps, kind="stable")
        pos = np.clip(np.searchsorted(stamps[order], want), 0, len(order) - 1)
        for i, (p, w) in enumerate(zip(pos, want)):
            best = min((q for q in (p - 1, p) if q >= 0), key=lambda q: abs(stamps[order[q]] - w))
            if abs(stamps[order[best]] - w) <= 0.5e9 / servo_rate_hz:
                msg = deserialize(true_raw[order[best]], "sensor_msgs/msg/JointState")
                x_true[i], r_true[i] = msg.position, msg.effort
    return RunHistory(col["t"][:, 0], col["ag"][:, 0], col["d"], col["d_cmd"], col["x_meas"], col["f_meas"],
                       col["v"], col["a"], x_true, r_true)
