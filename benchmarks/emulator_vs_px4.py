"""Emulator vs. real PX4 SITL: position RMSE over 0.6 s horizons and the step-response figures.

Usage: python benchmarks/emulator_vs_px4.py [--data DIR] [--horizon-s 0.6]
Prints one JSON object. For each ../shared/data/px4_sih CSV, every command change in the
offboard phases starts a horizon from the logged state; the logged commands drive the emulator
dynamics (``sim_bridge.emulator.replay``). "warm" estimates the controller's hidden state from
the 2 s before the horizon, "cold" starts it level and trimmed; the constant-velocity
extrapolation is there for scale.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sim_bridge.emulator.params import AirframeParams, ControllerParams
from sim_bridge.emulator.replay import warm_and_cold, read_px4_csv
from sim_bridge.emulator.step_response import PX4_SITL_TARGETS, step_response_figures

DEFAULT_DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "px4_sih"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="folder with px4_sih_*.csv")
    parser.add_argument("--horizon-s", type=float, default=0.6, help="horizon length, seconds")
    args = parser.parse_args(argv)
    files = sorted(args.data.glob("px4_sih_*.csv"))
    if not files:
        print(f"no px4_sih_*.csv under {args.data}", file=sys.stderr)
        return 2
    airframe, ctrl = AirframeParams(), ControllerParams()
    logs = {}
    for path in files:
        logs[path.name] = warm_and_cold(read_px4_csv(path), airframe, ctrl, horizon_s=args.horizon_s)
    figures = step_response_figures(airframe, ctrl)
    out = {
        "horizon_s": args.horizon_s,
        "logs": logs,
        "step_response": {k: {"emulator": round(v, 3), "px4_sitl": PX4_SITL_TARGETS[k]} for k, v in figures.items()},
        "airframe": airframe.__dict__,
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
