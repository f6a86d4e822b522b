"""Replay logged PX4 velocity commands through the emulator dynamics and compare positions.

Used by ``benchmarks/emulator_vs_px4.py`` and its test. Pure numerics over arrays; the only I/O
is :func:`read_px4_csv`, which reads the CSV format of ``../shared/data/px4_sih`` (columns
``t_s, phase, n_m, e_m, d_m, vn_m_s, ve_m_s, vd_m_s, yaw_deg, cmd_vn, cmd_ve, cmd_vd,
cmd_yaw_deg``).

Each horizon starts from the logged position, velocity and yaw at a command change and runs
the logged commands (delayed by the airframe's ``command_delay_s`` horizontally and
``vertical_command_delay_s`` vertically, since the ``cmd_*`` columns date a setpoint by its
arrival in PX4). The controller's hidden state (tilt, integrator, D
filter) is not in the log: a *cold* start takes it level and trimmed; a *warm* start first
runs the controller for ``warmup_s`` with position and velocity pinned to the log, so the
hidden state is what these commands and this motion would have built up.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from sim_bridge.emulator.dynamics import MulticopterState, delayed_velocity_setpoint, step
from sim_bridge.emulator.params import AirframeParams, ControllerParams

OFFBOARD_PHASES = ("offboard_start", "reposition", "hold", "random_segments", "orbit", "brake")


@dataclass(frozen=True)
class Px4Log:
    """A PX4 SITL log. Shapes: ``t_s (T,)``, ``position_ned_m (T, 3)``, ``velocity_ned_m_s (T, 3)``,
    ``yaw_rad (T,)``, ``cmd_velocity_ned_m_s (T, 3)`` and ``cmd_yaw_rad (T,)`` (NaN outside
    offboard), ``phase (T,)`` strings."""

    path: str
    t_s: np.ndarray
    phase: np.ndarray
    position_ned_m: np.ndarray
    velocity_ned_m_s: np.ndarray
    yaw_rad: np.ndarray
    cmd_velocity_ned_m_s: np.ndarray
    cmd_yaw_rad: np.ndarray


_COLUMNS = ("t_s", "phase", "n_m", "e_m", "d_m", "vn_m_s", "ve_m_s", "vd_m_s", "yaw_deg",
            "cmd_vn", "cmd_ve", "cmd_vd", "cmd_yaw_deg")


def read_px4_csv(path: str | Path) -> Px4Log:
    """Read one ``px4_sih_*.csv``; raises ValueError naming the file, row and column on bad data."""
    path = Path(path)
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in _COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: missing columns {missing}")
        rows = list(reader)
    if not rows:
        raise ValueError(f"{path}: no rows")

    def column(name: str) -> np.ndarray:
        try:
            return np.array([float(r[name]) for r in rows])
        except ValueError as exc:
            raise ValueError(f"{path}: column {name}: {exc}") from None

    t = column("t_s")
    if not np.all(np.diff(t) > 0):
        raise ValueError(f"{path}: t_s is not strictly increasing")
    return Px4Log(
        path=str(path),
        t_s=t,
        phase=np.array([r["phase"] for r in rows]),
        position_ned_m=np.stack([column("n_m"), column("e_m"), column("d_m")], axis=-1),
        velocity_ned_m_s=np.stack([column("vn_m_s"), column("ve_m_s"), column("vd_m_s")], axis=-1),
        yaw_rad=np.radians(column("yaw_deg")),
        cmd_velocity_ned_m_s=np.stack([column("cmd_vn"), column("cmd_ve"), column("cmd_vd")], axis=-1),
        cmd_yaw_rad=np.radians(column("cmd_yaw_deg")),
    )


def horizon_starts(log: Px4Log, phases=OFFBOARD_PHASES, horizon_s: float = 0.6, warmup_s: float = 0.0) -> np.ndarray:
    """Row indices where the command changes inside ``phases``, with a full horizon after them."""
    in_phase = np.isin(log.phase, phases) & np.all(np.isfinite(log.cmd_velocity_ned_m_s), axis=-1)
    change = np.zeros(len(log.t_s), dtype=bool)
    change[1:] = np.any(log.cmd_velocity_ned_m_s[1:] != log.cmd_velocity_ned_m_s[:-1], axis=-1) | (
        log.cmd_yaw_rad[1:] != log.cmd_yaw_rad[:-1]
    )
    candidates = np.flatnonzero(in_phase & change)
    end_ok = log.t_s[candidates] + horizon_s <= log.t_s[-1]
    start_ok = log.t_s[candidates] - warmup_s >= log.t_s[0]
    keep = []
    for i in candidates[end_ok & start_ok]:
        j = np.searchsorted(log.t_s, log.t_s[i] + horizon_s)
        if np.all(in_phase[i:j]):
            keep.append(i)
    return np.array(keep, dtype=int)


def _command_at(log: Px4Log, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The setpoint PX4 had at ``times_s`` (..,): velocity (.., 3) and yaw (..); NaN becomes 0 / logged yaw."""
    idx = np.clip(np.searchsorted(log.t_s, times_s, side="right") - 1, 0, len(log.t_s) - 1)
    vel = log.cmd_velocity_ned_m_s[idx]
    yaw = log.cmd_yaw_rad[idx]
    vel = np.where(np.isfinite(vel), vel, 0.0)
    yaw = np.where(np.isfinite(yaw), yaw, log.yaw_rad[idx])
    return vel, yaw


def _delayed_command(log: Px4Log, airframe: AirframeParams, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The logged setpoint as the controller sees it at ``times_s``: horizontal and yaw delayed by
    ``command_delay_s``, vertical by ``vertical_command_delay_s``."""
    velocity = delayed_velocity_setpoint(airframe, lambda t: _command_at(log, t)[0], times_s)
    return velocity, _command_at(log, times_s - airframe.command_delay_s)[1]


def _interp(log_t: np.ndarray, values: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``values (T, k)`` at ``times (...)`` -> ``(..., k)``."""
    flat = times.ravel()
    out = np.stack([np.interp(flat, log_t, values[:, k]) for k in range(values.shape[1])], axis=-1)
    return out.reshape(times.shape + (values.shape[1],))


@dataclass(frozen=True)
class ReplayResult:
    """Errors of one replay. ``errors_m (N, K)``: 3D position error at K evenly spaced times
    ``times_s (K,)`` after each of N horizon starts; the RMSEs pool all of them."""

    horizon_starts_s: np.ndarray
    times_s: np.ndarray
    errors_m: np.ndarray
    errors_ned_m: np.ndarray

    @property
    def rmse_m(self) -> float:
        return float(np.sqrt(np.mean(self.errors_m**2)))

    @property
    def rmse_ned_m(self) -> tuple[float, float, float]:
        return tuple(float(x) for x in np.sqrt(np.mean(self.errors_ned_m**2, axis=(0, 1))))

    @property
    def final_rmse_m(self) -> float:
        return float(np.sqrt(np.mean(self.errors_m[:, -1] ** 2)))


def replay(
    log: Px4Log,
    airframe: AirframeParams = AirframeParams(),
    ctrl: ControllerParams = ControllerParams(),
    horizon_s: float = 0.6,
    warmup_s: float = 2.0,
    dt_s: float = 0.004,
    phases=OFFBOARD_PHASES,
    samples: int = 15,
) -> ReplayResult:
    """Position errors of the emulator against ``log`` over ``horizon_s`` horizons (all at once, batched)."""
    starts = horizon_starts(log, phases, horizon_s, warmup_s)
    if len(starts) == 0:
        raise ValueError(f"{log.path}: no offboard horizons in phases {phases}")
    t0 = log.t_s[starts]
    airframe = replace(airframe, ground_down_m=1e6)  # the EKF's ground drifts; never clamp a replay
    hover = airframe.hover_thrust
    n_warm = int(round(warmup_s / dt_s))
    n_run = int(round(horizon_s / dt_s))
    start_times = t0 - n_warm * dt_s
    state = MulticopterState.at_rest(
        _interp(log.t_s, log.position_ned_m, start_times),
        yaw_rad=np.interp(start_times, log.t_s, np.unwrap(log.yaw_rad)),
        velocity_ned_m_s=_interp(log.t_s, log.velocity_ned_m_s, start_times),
        on_ground=np.zeros(len(starts), dtype=bool),
        hover_thrust=hover,
    )
    armed = np.ones(len(starts), dtype=bool)
    t = start_times.copy()
    for _ in range(n_warm):
        vel_sp, yaw_sp = _delayed_command(log, airframe, t)
        state = step(state, vel_sp, yaw_sp, armed, airframe, ctrl, dt_s)
        t = t + dt_s
        state = replace(
            state,
            position_ned_m=_interp(log.t_s, log.position_ned_m, t),
            velocity_ned_m_s=_interp(log.t_s, log.velocity_ned_m_s, t),
            yaw_rad=np.angle(np.exp(1j * np.interp(t, log.t_s, np.unwrap(log.yaw_rad)))),
        )
    sample_every = max(1, n_run // samples)
    times, preds = [], []
    for k in range(1, n_run + 1):
        vel_sp, yaw_sp = _delayed_command(log, airframe, t)
        state = step(state, vel_sp, yaw_sp, armed, airframe, ctrl, dt_s)
        t = t + dt_s
        if k % sample_every == 0:
            times.append(k * dt_s)
            preds.append(np.array(state.position_ned_m))
    pred = np.stack(preds, axis=1)
    truth = _interp(log.t_s, log.position_ned_m, t0[:, None] + np.array(times)[None, :])
    err = pred - truth
    return ReplayResult(t0, np.array(times), np.linalg.norm(err, axis=-1), err)


def constant_velocity_baseline(log: Px4Log, result: ReplayResult) -> float:
    """RMSE of extrapolating the logged velocity at each horizon start (a reference point)."""
    t0 = result.horizon_starts_s
    p0 = _interp(log.t_s, log.position_ned_m, t0)
    v0 = _interp(log.t_s, log.velocity_ned_m_s, t0)
    pred = p0[:, None, :] + v0[:, None, :] * result.times_s[None, :, None]
    truth = _interp(log.t_s, log.position_ned_m, t0[:, None] + result.times_s[None, :])
    return float(np.sqrt(np.mean(np.sum((pred - truth) ** 2, axis=-1))))


def warm_and_cold(log: Px4Log, airframe: AirframeParams = AirframeParams(), ctrl: ControllerParams = ControllerParams(), **kw) -> dict:
    """Summary dict for one log: warm/cold RMSEs and the constant-velocity baseline, metres."""
    warm = replay(log, airframe, ctrl, warmup_s=kw.pop("warmup_s", 2.0), **kw)
    cold = replay(log, airframe, ctrl, warmup_s=0.0, **kw)
    return {
        "horizons": int(len(warm.horizon_starts_s)),
        "rmse_m_warm": warm.rmse_m,
        "rmse_ned_m_warm": warm.rmse_ned_m,
        "rmse_at_end_m_warm": warm.final_rmse_m,
        "rmse_m_cold": cold.rmse_m,
        "rmse_at_end_m_cold": cold.final_rmse_m,
        "rmse_m_constant_velocity": constant_velocity_baseline(log, warm),
    }


__all__ = [
    "Px4Log",
    "ReplayResult",
    "read_px4_csv",
    "replay",
    "warm_and_cold",
    "constant_velocity_baseline",
    "horizon_starts",
    "OFFBOARD_PHASES",
]

