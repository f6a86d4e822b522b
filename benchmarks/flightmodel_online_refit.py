"""Time of one online flight-model refit (flightmodel.online.refit_online) on a rolling window of PX4 steps.

Slides the window over a log (the px4_sih random flight by default, else a synthetic one),
refits from the built-in parameters at each position, and prints JSON: median / p90 / max
wall time per call (including the horizon building and the held-out scoring), the ipopt
solve time alone, and how often the new parameters were adopted; for the numpy
Levenberg-Marquardt (default of refit_online) and for the casadi/ipopt solver.

    python benchmarks/flightmodel_online_refit.py [--log FILE] [--window 100] [--holdout 15] [--calls 80] [--method both]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from flightmodel.logs import read_log  # noqa: E402
from flightmodel.online import refit_online  # noqa: E402
from flightmodel.params import FlightModelParams  # noqa: E402

DEFAULT_LOG = REPO / ".." / "shared" / "data" / "px4_sih" / "px4_sih_random_seed1.ulg"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log", type=Path, default=DEFAULT_LOG if DEFAULT_LOG.is_file() else None)
    parser.add_argument("--window", type=int, default=100, help="window, control steps (daemon.refit_window_steps)")
    parser.add_argument("--holdout", type=int, default=15, help="held-out steps (daemon.refit_holdout_steps)")
    parser.add_argument("--calls", type=int, default=80)
    parser.add_argument("--method", choices=["gauss_newton", "ipopt", "both"], default="both")
    args = parser.parse_args()
    if args.log is None:
        sys.path.insert(0, str(REPO))
        from tests.support.flightmodel import write_synthetic_log

        path = Path(tempfile.mkdtemp()) / "synthetic.csv"
        steps = read_log(write_synthetic_log(path, n_steps=600))
    else:
        steps = read_log(args.log)
    params = FlightModelParams()
    ends = np.linspace(args.window, len(steps), args.calls).astype(int)
    methods = ("gauss_newton", "ipopt") if args.method == "both" else (args.method,)
    ms = lambda xs, q: float(np.percentile(xs, q) * 1e3)  # noqa: E731
    report = {"benchmark": "flightmodel.online.refit_online", "log": str(args.log) if args.log else "synthetic",
              "window_steps": args.window, "holdout_steps": args.holdout, "calls": len(ends)}
    for method in methods:
        refit_online(params, steps.take(slice(0, args.window)), args.window, args.holdout, method=method)  # builds once
        total, solve, adopted = [], [], 0
        for end in ends:
            t = time.perf_counter()
            _, stats = refit_online(params, steps.take(slice(0, end)), args.window, args.holdout, method=method)
            total.append(time.perf_counter() - t)
            solve.append(stats.solve_time_s)
            adopted += int(stats.improved)
        report[method] = {
            "total_ms": {"median": ms(total, 50), "p90": ms(total, 90), "max": ms(total, 100)},
            "solve_ms": {"median": ms(solve, 50), "p90": ms(solve, 90), "max": ms(solve, 100)},
            "adopted_fraction": adopted / len(total),
        }
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
