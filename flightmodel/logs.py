"""Flight logs: read PX4 SITL CSVs, PX4 ULogs and the daemon's own logs; resample to control steps.

All three carry the same data: the vehicle's NED position and velocity at the telemetry rate,
and the velocity + yaw command it was flying. :func:`read_log` turns any of them into
:class:`ControlSteps`: the state at the start of every 0.2 s control step (taken when the
command changes), and the command held during the step, in segments of consecutive steps
flown under offboard control. The daemon writes its logs with :class:`FlightLogWriter`
(format in docs/flightmodel.md).
"""

from __future__ import annotations

import csv
import io
import logging
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger("activemocap.flightmodel")

FORMAT_VERSION = 1
"""Version of the daemon's flight-log format (header comment of files written by :class:`FlightLogWriter`)."""

COLUMNS = (
    "t_s", "phase", "n_m", "e_m", "d_m", "vn_m_s", "ve_m_s", "vd_m_s", "yaw_deg",
    "cmd_vn", "cmd_ve", "cmd_vd", "cmd_yaw_deg",
)
"""Columns of the px4_sih CSVs and of the daemon's flight log, in order."""

_STATE_COLUMNS = ("n_m", "e_m", "d_m", "vn_m_s", "ve_m_s", "vd_m_s", "yaw_deg")
_CMD_COLUMNS = ("cmd_vn", "cmd_ve", "cmd_vd", "cmd_yaw_deg")

NO_COMMAND_PHASES = frozenset({
    # px4_sih flights
    "preflight", "takeoff", "land", "landed", "manual", "failsafe",
    # the daemon's mission states outside offboard control (service.daemon.mission.State)
    "connecting", "waiting_armable", "arming", "taking_off", "finishing", "done", "aborted",
    "failsafe_action", "pilot_takeover", "link_lost",
})
"""Phases outside offboard control, where the cmd_* columns are NaN. Every other phase must carry a command."""

EXCLUDED_PHASES = frozenset({"offboard_start"})
"""Phases whose commands are logged but not flown in offboard mode yet (PX4 switches during them)."""

MAX_ROW_GAP_S = 0.1
"""A telemetry gap longer than this ends a segment."""

# ULog nav_state values (vehicle_status) named like the CSV phases where they correspond.
_NAV_STATE_NAMES = {0: "manual", 2: "posctl", 3: "mission", 4: "hold", 5: "rtl", 14: "offboard", 17: "takeoff", 18: "land"}
_NAV_STATE_OFFBOARD = 14


class FlightLogError(ValueError):
    """A flight log cannot be used; the message names the file and the problem."""


@dataclass(frozen=True)
class ControlSteps:
    """A log resampled to control steps. K steps, in segments of consecutive steps.

    t_s (K,): step start time, s (the log's clock); position_m, velocity_m_s (K, 3): NED state
    at the step start; yaw_rad (K,); commanded_velocity_m_s (K, 3) and commanded_yaw_rad (K,):
    the command held from t_s[k] to t_s[k+1] (for the last step of a segment, the command then
    active, which no target follows); segment (K,) int: steps k and k+1 are consecutive iff
    segment[k] == segment[k+1]; phase (K,) str; source: the file.
    """

    t_s: np.ndarray
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    yaw_rad: np.ndarray
    commanded_velocity_m_s: np.ndarray
    commanded_yaw_rad: np.ndarray
    segment: np.ndarray
    phase: np.ndarray
    source: str = "<memory>"

    def __post_init__(self) -> None:
        k = np.asarray(self.t_s).shape[0]
        expected = {"t_s": (k,), "position_m": (k, 3), "velocity_m_s": (k, 3), "yaw_rad": (k,),
                    "commanded_velocity_m_s": (k, 3), "commanded_yaw_rad": (k,), "segment": (k,), "phase": (k,)}
        for name, shape in expected.items():
            if name == "phase":
                arr = np.array(getattr(self, name), dtype=object)
            elif name == "segment":
                arr = np.array(getattr(self, name), dtype=int)
            else:
                arr = np.array(getattr(self, name), dtype=float)
                if not np.all(np.isfinite(arr)):
                    raise FlightLogError(f"{self.source}: control steps: {name} is not finite")
            if arr.shape != shape:
                raise FlightLogError(f"{self.source}: control steps: {name} must have shape {shape}, got {arr.shape}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def n_segments(self) -> int:
        return int(np.unique(self.segment).size)

    def take(self, index) -> "ControlSteps":
        """The steps at ``index`` (a slice or index array), keeping the segment ids."""
        return ControlSteps(self.t_s[index], self.position_m[index], self.velocity_m_s[index], self.yaw_rad[index],
                            self.commanded_velocity_m_s[index], self.commanded_yaw_rad[index], self.segment[index],
                            self.phase[index], self.source)

    @staticmethod
    def concatenate(logs: "list[ControlSteps]") -> "ControlSteps":
        """Several logs as one, with segment ids kept apart."""
        if not logs:
            raise FlightLogError("no control steps to concatenate")
        offset, segments = 0, []
        for log in logs:
            segments.append(log.segment + offset)
            offset += int(log.segment.max()) + 1 if len(log) else 0
        cat = lambda name: np.concatenate([getattr(log, name) for log in logs])  # noqa: E731
        return ControlSteps(cat("t_s"), cat("position_m"), cat("velocity_m_s"), cat("yaw_rad"),
                            cat("commanded_velocity_m_s"), cat("commanded_yaw_rad"), np.concatenate(segments),
                            cat("phase"), "+".join(log.source for log in logs))


@dataclass(frozen=True)
class _Telemetry:
    """Rows of a log: t (R,), position (R, 3), velocity (R, 3), yaw (R,) rad, phase (R,), commanded (R,) bool."""

    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    yaw: np.ndarray
    phase: np.ndarray
    commanded: np.ndarray


# ----------------------------------------------------------------------------------------------
# readers


def read_log(path: str | Path, dt_s: float = 0.2, min_steps: int = 10) -> ControlSteps:
    """Read a ``.ulg`` PX4 ULog or a CSV (px4_sih or daemon log) and resample it to control steps.

    Raises :class:`FlightLogError` naming the file for a missing file, missing columns,
    non-monotonic time, NaN values where none may be, or fewer than ``min_steps`` steps in
    segments of at least two steps.
    """
    path = Path(path)
    if path.is_dir():
        raise FlightLogError(f"{path}: is a folder, not a flight log; name the .csv or .ulg files in it (e.g. {path}/*.csv)")
    if not path.is_file():
        raise FlightLogError(f"{path}: flight log not found")
    if path.suffix.lower() == ".ulg":
        telemetry, events = _read_ulog(path)
    else:
        telemetry, events = _read_csv(path)
    steps = resample(telemetry, events, dt_s, str(path))
    if len(steps) < min_steps:
        raise FlightLogError(
            f"{path}: too few control steps under offboard control ({len(steps)} in {steps.n_segments} segment(s); "
            f"need at least {min_steps} in segments of two or more {dt_s} s steps)")
    return steps


def read_logs(paths, dt_s: float = 0.2, min_steps: int = 10) -> list[ControlSteps]:
    return [read_log(p, dt_s, min_steps) for p in paths]


def _read_csv(path: Path) -> tuple[_Telemetry, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise FlightLogError(f"{path}: not a text CSV flight log") from None
    numbered = [(n, line) for n, line in enumerate(text.splitlines(keepends=True), start=1)
                if line.strip() and not line.startswith("#")]
    if not numbered:
        raise FlightLogError(f"{path}: empty flight log (no header row)")
    line_numbers = [n for n, _ in numbered[1:]]
    reader = csv.reader(io.StringIO("".join(line for _, line in numbered)))
    header = next(reader)
    header = [h.strip() for h in header]
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise FlightLogError(f"{path}: missing column(s) {', '.join(missing)}")
    col = {name: header.index(name) for name in COLUMNS}
    numeric = [c for c in COLUMNS if c != "phase"]
    values, phases = [], []
    rows = list(zip(line_numbers, reader))
    last_line = rows[-1][0] if rows else None
    cut_off = not numbered[-1][1].endswith("\n")
    for line_no, row in rows:
        try:
            if len(row) != len(header):
                raise FlightLogError(f"{path}: line {line_no} has {len(row)} fields, the header has {len(header)}")
            try:
                values.append([float(row[col[c]]) for c in numeric])
            except ValueError:
                bad = next(c for c in numeric if not _is_float(row[col[c]]))
                raise FlightLogError(f"{path}: line {line_no}, column {bad}: not a number: {row[col[bad]]!r}") from None
        except FlightLogError as exc:
            if line_no != last_line:
                raise
            # The last row of a log cut off by a crash or a dead battery: keep the complete rows before it.
            log.warning("%s: the last row (line %d) is incomplete (%s); it looks cut off by a crash or power loss: "
                        "kept the %d complete rows, dropped 1", path, line_no, str(exc).split(": ", 1)[-1], len(values))
            break
        if line_no == last_line and cut_off:
            log.warning("%s: the last row (line %d) has no line end; it may be cut off: kept the %d complete rows, dropped 1",
                        path, line_no, len(values) - 1)
            values.pop()
            break
        phases.append(row[col["phase"]].strip())
    if not values:
        raise FlightLogError(f"{path}: no data rows")
    data = np.array(values)
    phase = np.array(phases, dtype=object)
    get = lambda name: data[:, numeric.index(name)]  # noqa: E731
    row_no = lambda i: line_numbers[int(i)]  # noqa: E731  (line number in the file)
    t = get("t_s")
    bad = ~np.isfinite(t)
    if bad.any():
        raise FlightLogError(f"{path}: line {row_no(np.argmax(bad))}: t_s is NaN")
    back = np.diff(t) <= 0
    if back.any():
        i = int(np.argmax(back)) + 1
        raise FlightLogError(f"{path}: time is not increasing: line {row_no(i)} has t_s = {t[i]} after {t[i - 1]}")
    state = np.stack([get(c) for c in _STATE_COLUMNS], axis=1)
    bad = ~np.isfinite(state)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise FlightLogError(f"{path}: line {row_no(i)}: {_STATE_COLUMNS[j]} is NaN")
    cmd = np.stack([get(c) for c in _CMD_COLUMNS], axis=1)
    finite = np.isfinite(cmd)
    partial = finite.any(axis=1) & ~finite.all(axis=1)
    if partial.any():
        i = int(np.argmax(partial))
        raise FlightLogError(f"{path}: line {row_no(i)}: some cmd_* columns are NaN and others not")
    nan_cmd = ~finite.all(axis=1)
    expected_nan = np.array([p in NO_COMMAND_PHASES for p in phase], dtype=bool)
    unexpected = nan_cmd & ~expected_nan
    if unexpected.any():
        i = int(np.argmax(unexpected))
        raise FlightLogError(
            f"{path}: line {row_no(i)}: cmd_* columns are NaN in phase {phase[i]!r} "
            f"(NaN commands are allowed only in {sorted(NO_COMMAND_PHASES)})")
    commanded = ~nan_cmd & np.array([p not in EXCLUDED_PHASES for p in phase], dtype=bool)
    telemetry = _Telemetry(t, state[:, :3], state[:, 3:6], np.radians(state[:, 6]), phase, commanded)
    # A command event wherever the commanded value differs from the row before (or control resumes).
    prev_cmd = np.vstack([np.full((1, 4), np.nan), cmd[:-1]])
    prev_commanded = np.concatenate([[False], commanded[:-1]])
    changed = commanded & (~prev_commanded | np.any(cmd != prev_cmd, axis=1))
    events = (t[changed], cmd[changed, :3], np.radians(cmd[changed, 3]))
    return telemetry, events


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _read_ulog(path: Path) -> tuple[_Telemetry, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """ULog: vehicle_local_position (state), trajectory_setpoint (commands), vehicle_status (offboard or not).

    Times are PX4 boot time in seconds (ULog timestamps / 1e6). The px4_sih CSVs of the same
    flights run on ``t_s = t_ulog - t0`` (t0 in the data README).
    """
    from pyulog import ULog

    topics = ["vehicle_local_position", "trajectory_setpoint", "vehicle_status"]
    try:
        ulog = ULog(str(path), topics)
    except Exception as exc:  # pyulog raises plain Exceptions for corrupt files
        raise FlightLogError(f"{path}: cannot parse ULog: {exc}") from None
    found = {d.name: d.data for d in ulog.data_list if d.multi_id == 0}
    missing = [t for t in topics if t not in found]
    if missing:
        raise FlightLogError(f"{path}: ULog lacks topic(s) {', '.join(missing)}")
    lp, sp, vs = found["vehicle_local_position"], found["trajectory_setpoint"], found["vehicle_status"]
    t_us = np.asarray(lp["timestamp_sample"] if "timestamp_sample" in lp else lp["timestamp"], dtype=np.int64)
    order = np.argsort(t_us, kind="stable")
    t_us = t_us[order]
    keep = np.concatenate([[True], np.diff(t_us) > 0])
    idx = order[keep]
    t = t_us[keep] / 1e6
    position = np.stack([np.asarray(lp[k], dtype=float)[idx] for k in ("x", "y", "z")], axis=1)
    velocity = np.stack([np.asarray(lp[k], dtype=float)[idx] for k in ("vx", "vy", "vz")], axis=1)
    yaw = np.asarray(lp["heading"], dtype=float)[idx]
    state_ok = np.all(np.isfinite(position), axis=1) & np.all(np.isfinite(velocity), axis=1) & np.isfinite(yaw)
    t, position, velocity, yaw = t[state_ok], position[state_ok], velocity[state_ok], yaw[state_ok]
    if t.size < 2:
        raise FlightLogError(f"{path}: vehicle_local_position has no valid samples")
    status_t = np.asarray(vs["timestamp"], dtype=np.int64) / 1e6
    nav_state = np.asarray(vs["nav_state"], dtype=int)
    nav_at = lambda times: nav_state[np.clip(np.searchsorted(status_t, times, side="right") - 1, 0, None)]  # noqa: E731
    row_nav = np.where(t < status_t[0], -1, nav_at(t))
    phase = np.array([_NAV_STATE_NAMES.get(int(n), f"nav_state_{int(n)}") for n in row_nav], dtype=object)
    sp_t = np.asarray(sp["timestamp"], dtype=np.int64) / 1e6
    sp_v = np.stack([np.asarray(sp[f"velocity[{i}]"], dtype=float) for i in range(3)], axis=1)
    sp_yaw = np.asarray(sp["yaw"], dtype=float)
    offboard_sp = (nav_at(sp_t) == _NAV_STATE_OFFBOARD) & (sp_t >= status_t[0])
    offboard_sp &= np.all(np.isfinite(sp_v), axis=1) & np.isfinite(sp_yaw)
    sp_t, sp_v, sp_yaw = sp_t[offboard_sp], sp_v[offboard_sp], sp_yaw[offboard_sp]
    # A row is commanded when PX4 is in offboard mode and has received an offboard setpoint.
    commanded = (row_nav == _NAV_STATE_OFFBOARD) & (sp_t.size > 0) & (t >= (sp_t[0] if sp_t.size else np.inf))
    value = np.column_stack([sp_v, sp_yaw])
    changed = np.concatenate([[True], np.any(value[1:] != value[:-1], axis=1) | (np.diff(sp_t) > MAX_ROW_GAP_S)])
    telemetry = _Telemetry(t, position, velocity, yaw, phase, commanded)
    return telemetry, (sp_t[changed], sp_v[changed], sp_yaw[changed])


# ----------------------------------------------------------------------------------------------
# resampling


def resample(telemetry: _Telemetry, events, dt_s: float = 0.2, source: str = "<memory>", tolerance_s: float | None = None) -> ControlSteps:
    """Control steps from telemetry rows and command events (times (E,), velocity (E, 3), yaw (E,)).

    Within each run of commanded rows (no telemetry gap over :data:`MAX_ROW_GAP_S`), the steps
    start at the command events; a gap between events of n*dt (within ``tolerance_s``, default
    0.35*dt) holds the same command for n steps (a value that did not change), any other gap
    ends the segment. The state at each step start is interpolated linearly from the rows.
    """
    tol = 0.35 * dt_s if tolerance_s is None else tolerance_s
    ev_t, ev_v, ev_yaw = (np.asarray(x, dtype=float) for x in events)
    t, commanded = telemetry.t, telemetry.commanded
    starts, cmds, yaws, segs = [], [], [], []
    segment = 0
    for lo, hi in _runs(commanded, t):
        t_lo, t_hi = t[lo], t[hi]
        sel = np.flatnonzero((ev_t >= t_lo - 1e-9) & (ev_t <= t_hi + 1e-9))
        if sel.size == 0:
            continue
        for n_ev, i in enumerate(sel):
            if n_ev == sel.size - 1:
                # The last command of the run: the event plus the whole steps that fit before the run ends.
                times = ev_t[i] + dt_s * np.arange(int(math.floor((t_hi - ev_t[i]) / dt_s + 1e-9)) + 1)
                ends_segment = False
            else:
                gap = ev_t[sel[n_ev + 1]] - ev_t[i]
                n = int(round(gap / dt_s))
                ends_segment = not (n >= 1 and abs(gap - n * dt_s) <= tol)
                times = ev_t[i:i + 1] if ends_segment else ev_t[i] + gap / n * np.arange(n)
            starts.append(times)
            cmds.append(np.broadcast_to(ev_v[i], (times.size, 3)))
            yaws.append(np.full(times.size, ev_yaw[i]))
            segs.append(np.full(times.size, segment))
            segment += int(ends_segment)
        segment += 1
    if not starts:
        return _empty_steps(source)
    ts = np.concatenate(starts)
    cmd = np.concatenate(cmds)
    cmd_yaw = np.concatenate(yaws)
    seg = np.concatenate(segs)
    # Drop segments of a single step: they hold no target.
    ids, counts = np.unique(seg, return_counts=True)
    keep = np.isin(seg, ids[counts >= 2])
    ts, cmd, cmd_yaw, seg = ts[keep], cmd[keep], cmd_yaw[keep], seg[keep]
    _, seg = np.unique(seg, return_inverse=True)
    position = np.stack([np.interp(ts, t, telemetry.position[:, j]) for j in range(3)], axis=1)
    velocity = np.stack([np.interp(ts, t, telemetry.velocity[:, j]) for j in range(3)], axis=1)
    yaw = _wrap(np.interp(ts, t, np.unwrap(telemetry.yaw)))
    row = np.clip(np.searchsorted(t, ts, side="right") - 1, 0, t.size - 1)
    return ControlSteps(ts, position, velocity, yaw, cmd, _wrap(cmd_yaw), seg, telemetry.phase[row], source)


def _runs(mask: np.ndarray, t: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) row indices of the maximal runs of True in ``mask`` without a time gap over MAX_ROW_GAP_S."""
    runs, start = [], None
    for i in range(mask.size):
        if mask[i] and start is None:
            start = i
        elif start is not None and (not mask[i] or t[i] - t[i - 1] > MAX_ROW_GAP_S):
            runs.append((start, i - 1))
            start = i if mask[i] else None
    if start is not None:
        runs.append((start, mask.size - 1))
    return runs


def _wrap(angle_rad):
    return (np.asarray(angle_rad) + np.pi) % (2 * np.pi) - np.pi


def _empty_steps(source: str) -> ControlSteps:
    z = np.zeros((0, 3))
    return ControlSteps(np.zeros(0), z, z, np.zeros(0), z, np.zeros(0), np.zeros(0, int), np.zeros(0, object), source)


# ----------------------------------------------------------------------------------------------
# the daemon's log


class FlightLogWriter:
    """Appends telemetry rows with the active command to a CSV flight log (the px4_sih columns).

    The file starts with a ``#`` comment naming the format version, then the header row.
    Each row is one ``write`` of a whole line followed by a flush, and the file is fsynced
    every ``fsync_every`` rows and on close, so a crash loses at most the rows since the last
    fsync and leaves at worst one cut-off last line, which :func:`read_log` skips. The header
    is put in place atomically (temp file + rename); an existing file is not overwritten
    unless ``overwrite``.
    """

    def __init__(self, path: str | Path, overwrite: bool = False, fsync_every: int = 50):
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise FileExistsError(f"{self.path}: flight log exists (pass overwrite=True to replace it)")
        header = (
            f"# activemocap flight log, format version {FORMAT_VERSION}; NED metres, m/s, degrees; "
            "cmd_* = command active at t_s, NaN outside offboard control\n" + ",".join(COLUMNS) + "\n"
        )
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(header)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; flight logs are meant to be shared
        os.replace(tmp, self.path)
        self._fh = self.path.open("a", encoding="utf-8")
        self._fsync_every = max(1, int(fsync_every))
        self._since_sync = 0
        self._last_t = -math.inf
        self.rows_written = 0

    def append(self, t_s: float, position_m, velocity_m_s, yaw_rad: float, cmd_velocity_m_s=None,
               cmd_yaw_rad: float | None = None, phase: str = "offboard") -> None:
        """One row: time (s, increasing), NED position (3,) m, velocity (3,) m/s, yaw rad, command or None."""
        if self._fh is None:
            raise ValueError(f"{self.path}: flight log is closed")
        t_s = float(t_s)
        if not math.isfinite(t_s) or t_s <= self._last_t:
            raise ValueError(f"{self.path}: t_s must be finite and increasing, got {t_s} after {self._last_t}")
        state = np.concatenate([np.asarray(position_m, float).reshape(3), np.asarray(velocity_m_s, float).reshape(3), [float(yaw_rad)]])
        if not np.all(np.isfinite(state)):
            raise ValueError(f"{self.path}: position, velocity and yaw must be finite")
        if cmd_velocity_m_s is None:
            cmd = np.full(4, np.nan)
        else:
            cmd = np.concatenate([np.asarray(cmd_velocity_m_s, float).reshape(3), [float(cmd_yaw_rad)]])
            if not np.all(np.isfinite(cmd)):
                raise ValueError(f"{self.path}: the command must be finite (pass None outside offboard control)")
        if not phase or any(ch in phase for ch in ",\n\r\"#"):
            raise ValueError(f"{self.path}: phase must be a non-empty name without commas, quotes or newlines, got {phase!r}")
        state[6] = math.degrees(float(_wrap(state[6])))
        if np.isfinite(cmd[3]):
            cmd[3] = math.degrees(float(_wrap(cmd[3])))
        fields_ = [f"{t_s:.6f}", phase] + [f"{x:.4f}" for x in state] + ["nan" if not np.isfinite(x) else f"{x:.4f}" for x in cmd]
        self._fh.write(",".join(fields_) + "\n")
        self._fh.flush()
        self._last_t = t_s
        self.rows_written += 1
        self._since_sync += 1
        if self._since_sync >= self._fsync_every:
            os.fsync(self._fh.fileno())
            self._since_sync = 0

    def close(self) -> None:
        if self._fh is not None:
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()
            self._fh = None

    def __enter__(self) -> "FlightLogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
