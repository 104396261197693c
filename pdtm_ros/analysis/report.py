"""Plain-text tables for the terminal (`pdtm check`)."""
from __future__ import annotations

import numpy as np

from pdtm_ros.params.config import LabConfig
from pdtm_ros.core.loop_design import LoopDesign


def design_table(cfg: LabConfig, d: LoopDesign) -> str:
    """The inner-loop design figures of eq. (4)–(6) as a table."""
    ac, ha = cfg.sections["actuator_controller"], cfg.sections["hydraulic_actuators"]
    rate = cfg.shared["servo_rate_hz"]
    lines = [f"Inner-loop design analysis of {cfg.path} (linearised eq. 4, initial stiffness K)", ""]
    head = f"{'floor':>5} {'Gd A/m':>10} {'Gf A/N':>10} {'Kh N/m':>10} {'Kh*Gf/Gd':>9} {'(5)':>5} {'ss err':>8}"
    lines += [head, "-" * len(head)]
    for i in range(cfg.n_floors):
        ok = "ok" if d.condition5[i] else "FAIL"
        lines.append(f"{i + 1:>5} {ac['gd'][i]:>10.4g} {ac['gf'][i]:>10.4g} {ha['kh'][i]:>10.4g} "
                     f"{d.condition5_margin[i]:>9.3f} {ok:>5} {100 * d.relative_error_unit_step[i]:>7.2f}%")
    eig = np.sort_complex(d.eigenvalues)
    slowest = eig[np.argmax(eig.real)]
    lines += [
        "",
        f"condition (5) Kh Gf > Gd > 0           : {'met' if np.all(d.condition5) else 'VIOLATED'}",
        f"condition (6) ||Gd^-1 Gf K||_2 << 1    : {d.condition6_ratio:.4f}",
        f"continuous loop: slowest eigenvalue     : {slowest.real:.2f} {slowest.imag:+.2f}j 1/s "
        f"({'stable' if d.continuous_stable else 'UNSTABLE'})",
        f"servo loop at {rate:g} Hz: spectral radius : {d.sampled_spectral_radius:.5f} "
        f"({'stable' if d.sampled_stable else 'UNSTABLE'})",
        f"2 % settling time of a step command     : {d.settling_time * 1000:.1f} ms "
        f"(step schedule: ramp {cfg.shared['ramp_time'] * 1000:.1f} ms + hold {cfg.shared['hold_time'] * 1000:.1f} ms)",
        "steady-state error (Gd + Gf K)^-1 Gf K : " + np.array2string(d.steady_state_error, precision=4),
        "",
        "eigenvalues (1/s): " + ", ".join(f"{e.real:.1f}{e.imag:+.1f}j" for e in eig),
    ]
    return "\n".join(lines)
