"""Emulator vs. real PX4 SITL: position RMSE over 0.6 s horizons and the step-response figures.

Usage: python benchmarks/emulator_vs_px4.py [--data DIR] [--horizon-s 0.6]
       python benchmarks/emulator_vs_px4.py --live [--px4-sih PATH] [--instance N] [--horizon-s 0.6]
Prints one JSON object.

Replay (default): for each ../shared/data/px4_sih CSV, every command change in the offboard
phases starts a horizon from the logged state; the logged commands drive the emulator dynamics
(``sim_bridge.emulator.replay``). "warm" estimates the controller's hidden state from the 2 s
before the horizon, "cold" starts it level and trimmed; the constant-velocity extrapolation is
there for scale.

Live (``--live``): the emulator (over UDP, real time) and PX4 SITL (``px4-sih``, SIH quadrotor)
fly the same commanded sequence at once, each through its own raw MAVLink client
(``sim_bridge.px4_sitl.MavlinkClient``): take-off, OFFBOARD after one setpoint, then about 60 s
of velocity steps (north, east, up, down, with stops between) and a velocity-commanded orbit
with the yaw on its centre. The command is a function of each vehicle's own clock
(``time_boot_ms``), so PX4's lockstep clock running below real time does not change what it is
asked to do. Reported: the position RMSE between the two trajectories (each relative to where it
started the sequence) over the whole sequence and per segment, the RMSE of their displacement
over every ``--horizon-s`` window (the error of a short-horizon prediction the planner makes),
and the step-response figures of both side by side.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from sim_bridge.emulator.params import AirframeParams, ControllerParams
from sim_bridge.emulator.replay import read_px4_csv, warm_and_cold
from sim_bridge.emulator.step_response import PX4_SITL_TARGETS, step_response_figures

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO / ".." / "shared" / "data" / "px4_sih"
DEFAULT_PX4_SIH = REPO / ".." / "shared" / "px4_sitl" / "px4-sih"

ORBIT_RADIUS_M = 4.0
ORBIT_SPEED_M_S = 2.0
SEGMENTS: list[tuple[str, float, float]] = [
    # (name, start s, end s) of the sequence; the command of each is in :func:`command_at`
    ("hover", 0.0, 2.0), ("north_3", 2.0, 8.0), ("stop_n", 8.0, 12.0), ("east_2", 12.0, 17.0),
    ("stop_e", 17.0, 21.0), ("up_1", 21.0, 24.0), ("stop_u", 24.0, 27.0), ("down_1", 27.0, 30.0),
    ("stop_d", 30.0, 34.0), ("orbit", 34.0, 56.0), ("stop_o", 56.0, 60.0),
]
SEQUENCE_S = SEGMENTS[-1][2]


def command_at(t_s: float) -> tuple[float, float, float, float]:
    """The commanded (vn, ve, vd m/s, yaw rad) ``t_s`` seconds into the sequence."""
    name = next((n for n, a, b in SEGMENTS if a <= t_s < b), "stop_o")
    if name == "north_3":
        return 3.0, 0.0, 0.0, 0.0
    if name == "east_2":
        return 0.0, 2.0, 0.0, 0.0
    if name == "up_1":
        return 0.0, 0.0, -1.0, 0.0
    if name == "down_1":
        return 0.0, 0.0, 1.0, 0.0
    if name == "orbit":
        # counter-clockwise seen from above around a centre ORBIT_RADIUS_M east of the entry point
        omega = ORBIT_SPEED_M_S / ORBIT_RADIUS_M
        theta = omega * (t_s - 34.0) + math.pi  # angle of the vehicle seen from the centre
        vn, ve = -ORBIT_SPEED_M_S * math.sin(theta), ORBIT_SPEED_M_S * math.cos(theta)
        yaw = math.atan2(-math.sin(theta), -math.cos(theta))  # facing the centre
        return vn, ve, 0.0, yaw
    return 0.0, 0.0, 0.0, 0.0


def fly_sequence(client, out: dict, settle_s: float = 0.0, takeoff_timeout_s: float = 60.0) -> None:
    """Wait until the vehicle's clock reads ``settle_s``, arm, take off, OFFBOARD after one setpoint,
    fly :func:`command_at` on the vehicle's clock, Hold.

    Fills ``out``: ``t0_s`` (vehicle clock at the sequence start), ``samples`` (N, 7) rows of
    (t, n, e, d, vn, ve, vd) relative to the start time, ``takeoff_s``; ``error`` on failure.
    """
    try:
        client.wait(lambda: client.target_system is not None and client.latest_position() is not None, 30.0, "the vehicle")
        client.wait(lambda: client.latest_position().vehicle_s >= settle_s, settle_s + 60.0, "the estimator to settle")
        deadline = time.time() + 40.0
        while client.command(400, 1.0) != 0:  # arm; PX4 refuses until EKF2 has aligned
            if time.time() > deadline:
                raise RuntimeError("the vehicle never accepted the arm command")
            time.sleep(1.0)
        t_arm = client.vehicle_now_s()
        ground = client.latest_position().position_ned_m[2]
        client.command(22, -1.0, 0, 0, math.nan, math.nan, math.nan, math.nan)
        client.wait(lambda: ground - client.latest_position().position_ned_m[2] >= 2.4, takeoff_timeout_s, "the take-off")
        out["takeoff_s"] = client.latest_position().vehicle_s - t_arm
        client.wait(lambda: client.mode == "AUTO.LOITER", 20.0, "Hold after the take-off")
        client.send_setpoint(0.0, 0.0, 0.0, 0.0)
        if client.set_mode("OFFBOARD") != 0:
            raise RuntimeError("OFFBOARD refused")
        t0 = client.vehicle_now_s()
        out["t0_s"] = t0
        while True:
            now = client.vehicle_now_s()
            if now - t0 >= SEQUENCE_S:
                break
            client.stream(command_at(now - t0))
            time.sleep(0.01)
        client.set_mode("HOLD")
        client.stream(None)
        rows = [(s.vehicle_s - t0, *s.position_ned_m, *s.velocity_ned_m_s) for s in list(client.positions)
                if t0 <= s.vehicle_s <= t0 + SEQUENCE_S]
        samples = np.array(rows, dtype=float)
        samples[:, 1:4] -= samples[0, 1:4]
        out["samples"] = samples
    except Exception as exc:  # noqa: BLE001 - reported in the JSON
        out["error"] = f"{type(exc).__name__}: {exc}"


def _resample(samples: np.ndarray, grid: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(grid, samples[:, 0], samples[:, k]) for k in range(1, samples.shape[1])], axis=1)


def compare(emulator: np.ndarray, px4: np.ndarray, horizon_s: float, dt_s: float = 0.02) -> dict:
    """RMSE (m) between the two trajectories, overall and per segment, and over ``horizon_s`` displacements."""
    end = min(emulator[-1, 0], px4[-1, 0])
    grid = np.arange(0.0, end, dt_s)
    a, b = _resample(emulator, grid), _resample(px4, grid)
    diff = np.linalg.norm(a[:, :3] - b[:, :3], axis=1)
    k = int(round(horizon_s / dt_s))
    da, db = a[k:, :3] - a[:-k, :3], b[k:, :3] - b[:-k, :3]
    horizon = np.linalg.norm(da - db, axis=1)
    hv = np.abs(da[:, 2] - db[:, 2])
    per_segment = {}
    for name, t0, t1 in SEGMENTS:
        m = (grid >= t0) & (grid < t1)
        mh = m[:-k]
        per_segment[name] = {
            "position_rmse_m": round(float(np.sqrt(np.mean(diff[m] ** 2))), 3),
            "horizon_rmse_m": round(float(np.sqrt(np.mean(horizon[mh] ** 2))), 3),
            "velocity_rmse_m_s": round(float(np.sqrt(np.mean(np.sum((a[m, 3:] - b[m, 3:]) ** 2, axis=1)))), 3),
        }
    return {
        "position_rmse_m": round(float(np.sqrt(np.mean(diff ** 2))), 3),
        "position_max_m": round(float(diff.max()), 3),
        "horizon_s": horizon_s,
        "horizons": int(horizon.size),
        "horizon_rmse_m": round(float(np.sqrt(np.mean(horizon ** 2))), 3),
        "horizon_vertical_rmse_m": round(float(np.sqrt(np.mean(hv ** 2))), 3),
        "velocity_rmse_m_s": round(float(np.sqrt(np.mean(np.sum((a[:, 3:] - b[:, 3:]) ** 2, axis=1)))), 3),
        "per_segment": per_segment,
    }


def _crossing(samples: np.ndarray, column: int, t0: float, t1: float, level: float) -> float | None:
    m = (samples[:, 0] >= t0) & (samples[:, 0] < t1)
    t, v = samples[m, 0], samples[m, column]
    hit = v >= level if level >= 0 else v <= level
    return round(float(t[np.argmax(hit)] - t0), 3) if hit.any() else None


def step_figures(samples: np.ndarray) -> dict:
    """Step-response figures of one live flight (times from the command, s; speeds m/s)."""
    vn, ve, vd = 4, 5, 6

    def at(column, t):
        return round(float(np.interp(t, samples[:, 0], samples[:, column])), 3)

    v_end = at(vn, 8.0)
    return {
        "n3_t10_s": _crossing(samples, vn, 2.0, 8.0, 0.3),
        "n3_t63_s": _crossing(samples, vn, 2.0, 8.0, 0.63 * 3.0),
        "n3_t90_s": _crossing(samples, vn, 2.0, 8.0, 0.9 * 3.0),
        "n3_at_1s_m_s": at(vn, 3.0),
        "n3_at_5s_m_s": at(vn, 7.0),
        "brake_n_t37_s": _brake(samples, vn, 8.0, 12.0, v_end),
        "e2_t63_s": _crossing(samples, ve, 12.0, 17.0, 0.63 * 2.0),
        "e2_at_5s_m_s": at(ve, 17.0),
        "up1_t63_s": _crossing(samples, vd, 21.0, 24.0, -0.63),
        "up1_at_3s_m_s": -at(vd, 24.0),
        "down1_t63_s": _crossing(samples, vd, 27.0, 30.0, 0.63),
        "down1_at_3s_m_s": at(vd, 30.0),
        "orbit_speed_m_s": round(float(np.mean(np.hypot(*samples[(samples[:, 0] >= 40) & (samples[:, 0] < 56)][:, [vn, ve]].T))), 3),
    }


def _brake(samples: np.ndarray, column: int, t0: float, t1: float, v0: float) -> float | None:
    m = (samples[:, 0] >= t0) & (samples[:, 0] < t1)
    t, v = samples[m, 0], samples[m, column]
    hit = v <= 0.37 * v0
    return round(float(t[np.argmax(hit)] - t0), 3) if hit.any() else None


def _free_udp_ports(n: int) -> list[int]:
    """``n`` distinct free UDP ports on 127.0.0.1 (never PX4's defaults 14540 / 14550)."""
    import socket

    ports: list[int] = []
    while len(ports) < n:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in (14540, 14550) and port not in ports:
            ports.append(port)
    return ports


class SihTruth:
    """PX4 SIH's simulated truth: HIL_STATE_QUATERNION at 25 Hz on PX4's SIH display link (to UDP 19410+i).

    Its ``time_usec`` is 0, so each row is stamped on arrival with ``clock()`` (the PX4 client's
    estimate of PX4's clock). :meth:`samples` gives (N, 7) rows of (PX4 time s, n, e, d, vn, ve,
    vd), NED metres from the first sample (flat earth), m/s; None where that port could not be
    opened (another listener) or nothing arrived.
    """

    def __init__(self, instance: int, clock):
        from pymavlink import mavutil

        self.clock = clock
        self.rows: list[tuple] = []
        self.error: str | None = None
        self._stop = threading.Event()
        try:
            self._conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{19410 + instance}")
        except OSError as exc:
            self._conn, self.error = None, f"SIH truth port {19410 + instance}: {exc}"
            return
        self._thread = threading.Thread(target=self._run, daemon=True, name="sih-truth")
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self._conn.recv_match(type="HIL_STATE_QUATERNION", blocking=True, timeout=0.1)
            now = self.clock() if msg is not None else None
            if now is not None:
                self.rows.append((now, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3,
                                  msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01))

    def close(self) -> None:
        self._stop.set()
        if self._conn is not None:
            self._thread.join(2.0)
            self._conn.close()

    def samples(self, t0_s: float, duration_s: float) -> np.ndarray | None:
        rows = np.array([r for r in self.rows if t0_s <= r[0] <= t0_s + duration_s], dtype=float)
        if len(rows) < 10:
            return None
        lat0, lon0, alt0 = rows[0, 1:4]
        radius = 6_378_137.0
        out = np.empty_like(rows)
        out[:, 0] = rows[:, 0] - t0_s
        out[:, 1] = np.radians(rows[:, 1] - lat0) * radius
        out[:, 2] = np.radians(rows[:, 2] - lon0) * radius * math.cos(math.radians(lat0))
        out[:, 3] = -(rows[:, 3] - alt0)
        out[:, 4:] = rows[:, 4:]
        return out


def live(args) -> dict:
    from sim_bridge.emulator import Vehicle, VehicleConfig
    from sim_bridge.emulator.mavlink_server import MavlinkServer
    from sim_bridge.px4_sitl import MavlinkClient, start_px4

    run_dir = Path(tempfile.mkdtemp(prefix="emulator-vs-px4-"))
    ports = _free_udp_ports(3)
    sitl = start_px4(args.px4_sih, args.instance, ports[0], ports[1], run_dir)
    results = {"emulator": {}, "px4": {}}
    truth = None
    try:
        with MavlinkServer(Vehicle(VehicleConfig(seed=1)), f"udpout://127.0.0.1:{ports[2]}"), \
                MavlinkClient(ports[2]) as emu, MavlinkClient(sitl.api_port) as px4:
            truth = SihTruth(args.instance, px4.vehicle_now_s)
            threads = [threading.Thread(target=fly_sequence, args=(emu, results["emulator"], args.settle_s)),
                       threading.Thread(target=fly_sequence, args=(px4, results["px4"], args.settle_s))]
            started = time.time()
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            wall_s = time.time() - started
            px4_rate = None
            if "t0_s" in results["px4"] and px4.latest_position() is not None:
                first = px4.positions[0]
                last = px4.latest_position()
                px4_rate = (last.vehicle_s - first.vehicle_s) / max(last.wall_s - first.wall_s, 1e-9)
    finally:
        sitl.stop()
        if truth is not None:
            truth.close()
    errors = {k: v["error"] for k, v in results.items() if "error" in v}
    if errors:
        return {"mode": "live", "errors": errors}
    emu_s, px4_s = results["emulator"]["samples"], results["px4"]["samples"]
    truth_s = truth.samples(results["px4"]["t0_s"], SEQUENCE_S)
    if args.save is not None:
        np.savez(args.save, emulator=emu_s, px4=px4_s, px4_truth=np.zeros((0, 7)) if truth_s is None else truth_s)
    fe, fp = step_figures(emu_s), step_figures(px4_s)
    ft = step_figures(truth_s) if truth_s is not None else None
    return {
        "mode": "live",
        "sequence_s": SEQUENCE_S,
        "wall_s": round(wall_s, 1),
        "px4_clock_rate": None if px4_rate is None else round(px4_rate, 3),
        "takeoff_s": {"emulator": round(results["emulator"]["takeoff_s"], 2), "px4": round(results["px4"]["takeoff_s"], 2)},
        "comparison": compare(emu_s, px4_s, args.horizon_s),
        "comparison_to_sih_truth": None if truth_s is None else compare(emu_s, truth_s, args.horizon_s),
        "px4_estimate_vs_sih_truth": None if truth_s is None else compare(px4_s, truth_s, args.horizon_s),
        "step_response": {k: {"emulator": fe[k], "px4": fp[k], **({"px4_sih_truth": ft[k]} if ft else {})} for k in fe},
        "samples": {"emulator": int(len(emu_s)), "px4": int(len(px4_s)),
                    "px4_sih_truth": 0 if truth_s is None else int(len(truth_s))},
        "sih_truth_error": truth.error,
    }


def replay(args) -> dict:
    files = sorted(args.data.glob("px4_sih_*.csv"))
    if not files:
        raise SystemExit(f"no px4_sih_*.csv under {args.data}")
    airframe, ctrl = AirframeParams(), ControllerParams()
    logs = {path.name: warm_and_cold(read_px4_csv(path), airframe, ctrl, horizon_s=args.horizon_s) for path in files}
    figures = step_response_figures(airframe, ctrl)
    return {
        "horizon_s": args.horizon_s,
        "logs": logs,
        "step_response": {k: {"emulator": round(v, 3), "px4_sitl": PX4_SITL_TARGETS[k]} for k, v in figures.items()},
        "airframe": airframe.__dict__,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="folder with px4_sih_*.csv")
    parser.add_argument("--horizon-s", type=float, default=0.6, help="horizon length, seconds")
    parser.add_argument("--live", action="store_true", help="fly the emulator and PX4 SITL now instead of replaying logs")
    parser.add_argument("--px4-sih", type=Path, default=DEFAULT_PX4_SIH, help="the px4-sih launcher (live mode)")
    parser.add_argument("--instance", type=int, default=1, help="PX4 SITL instance number 0-9 (live mode)")
    parser.add_argument("--settle-s", type=float, default=30.0,
                        help="live mode: arm only once the vehicle's clock reads this, s (PX4's EKF2 aligns its heading "
                             "during the first tens of seconds; flying earlier, its track wanders off the command)")
    parser.add_argument("--save", type=Path, help="live mode: also write both trajectories (t, n, e, d, vn, ve, vd) to this .npz")
    args = parser.parse_args(argv)
    if args.live and not args.px4_sih.is_file():
        print(f"--live: px4-sih not found at {args.px4_sih}", file=sys.stderr)
        return 2
    out = live(args) if args.live else replay(args)
    print(json.dumps(out, indent=2))
    return 1 if "errors" in out else 0


if __name__ == "__main__":
    raise SystemExit(main())
