"""Step-response figures of the emulator dynamics, the numbers PX4 SITL was measured by.

Each response starts hovering at 10 m, trimmed, with the setpoint arriving at t = 0 (the
airframe's command delay applies). Times in seconds, speeds in m/s.
"""

from __future__ import annotations

import numpy as np

from sim_bridge.emulator.dynamics import MulticopterState, delayed_velocity_setpoint, step
from sim_bridge.emulator.params import AirframeParams, ControllerParams

PX4_SITL_TARGETS = {
    "h4_t63_s": "0.88-0.98",
    "h4_t90_s": "7.5-10",
    "h4_at_12s_m_s": "3.75",
    "h4_at_1s_m_s": "about 2.6",
    "h4_at_2s_m_s": "about 3.1",
    "brake_t37_s": "about 0.8",
    "n3_t10_s": "0.31",
    "n3_t63_s": "1.06",
    "n3_t90_s": "6.3",
    "climb_max_m_s": "2.74 (saturates)",
    "climb_t63_s": "0.84 (issue 5; the ULogs' thrust-limited climb gives 0.3-0.4)",
    "climb_at_1_2s_m_s": "2.62 (ULog, -4 m/s command from a 1.35 m/s descent)",
    "descent_m_s": "1.46",
}
"""The measured PX4 SITL response (issue 5), by figure name."""


def _trace(af: AirframeParams, ctrl: ControllerParams, command, duration_s: float, dt_s: float = 0.004) -> np.ndarray:
    """``(N, 4)`` rows of (t, vn, ve, vd) under ``command(t) -> (3,)`` velocity setpoints."""
    s = MulticopterState.at_rest((0.0, 0.0, -10.0), on_ground=False, hover_thrust=af.hover_thrust)
    af = AirframeParams(**{**af.__dict__, "ground_down_m": 1e6})
    rows, t = [], 0.0
    for _ in range(int(round(duration_s / dt_s))):
        s = step(s, delayed_velocity_setpoint(af, command, t), 0.0, True, af, ctrl, dt_s)
        t += dt_s
        rows.append((t, *s.velocity_ned_m_s))
    return np.array(rows)


def _first_time(trace: np.ndarray, column: int, level: float) -> float:
    hit = trace[:, column] >= level if level > 0 else trace[:, column] <= level
    return float(trace[np.argmax(hit), 0]) if hit.any() else float("inf")


def _at(trace: np.ndarray, column: int, t: float) -> float:
    return float(trace[min(np.searchsorted(trace[:, 0], t), len(trace) - 1), column])


def step_response_figures(af: AirframeParams = AirframeParams(), ctrl: ControllerParams = ControllerParams()) -> dict[str, float]:
    """The figures of :data:`PX4_SITL_TARGETS`, measured on the emulator."""
    def from_zero(v):
        return lambda t: np.array(v) if t >= 0 else np.zeros(3)

    h4 = _trace(af, ctrl, from_zero((4.0, 0.0, 0.0)), 16.0)
    v12 = _at(h4, 1, 12.0)
    brake = _trace(af, ctrl, lambda t: np.array([4.0, 0.0, 0.0]) if 0 <= t < 12.0 else np.zeros(3), 16.0)
    after = brake[brake[:, 0] >= 12.0]
    n3 = _trace(af, ctrl, from_zero((3.0, 0.0, 0.0)), 12.0)
    up = _trace(af, ctrl, from_zero((0.0, 0.0, -4.0)), 6.0)
    down = _trace(af, ctrl, from_zero((0.0, 0.0, 4.0)), 6.0)
    climb_max = float(-up[:, 3].min())
    return {
        "h4_t63_s": _first_time(h4, 1, 0.63 * 4.0),
        "h4_t90_s": _first_time(h4, 1, 0.9 * 4.0),
        "h4_at_12s_m_s": v12,
        "h4_at_1s_m_s": _at(h4, 1, 1.0),
        "h4_at_2s_m_s": _at(h4, 1, 2.0),
        "brake_t37_s": float(after[np.argmax(after[:, 1] <= 0.37 * v12), 0] - 12.0),
        "n3_t10_s": _first_time(n3, 1, 0.3),
        "n3_t63_s": _first_time(n3, 1, 0.63 * 3.0),
        "n3_t90_s": _first_time(n3, 1, 0.9 * 3.0),
        "climb_max_m_s": climb_max,
        "climb_t63_s": _first_time(up, 3, -0.63 * climb_max),
        "climb_at_1_2s_m_s": -_at(up, 3, 1.2),
        "descent_m_s": _at(down, 3, 5.0),
    }
