"""``activemocap flightmodel fit|eval``: fit the flight model to logs, score it on held-out or other logs."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(subparsers) -> None:
    parser = subparsers.add_parser("flightmodel", help="fit and evaluate the drone flight model on flight logs",
                                   description="Fit the alpha-blended flight model (casadi/ipopt) to PX4 or daemon flight logs.")
    sub = parser.add_subparsers(dest="flightmodel_command", metavar="ACTION")
    sub.required = True

    fit = sub.add_parser("fit", help="fit on LOG... (train blocks), print test RMSE, write the parameter TOML",
                         description="Fit on the even 50-step blocks of the logs, score on the odd ones (held out).")
    fit.add_argument("logs", nargs="+", metavar="LOG", help="flight logs: .csv (px4_sih or daemon format) or .ulg")
    fit.add_argument("--out", required=True, metavar="FILE.toml", help="parameter file to write (the daemon reads it)")
    fit.add_argument("--kind", choices=["auto", "gain", "magnitude"], default="auto",
                     help="a_input variant; auto fits both and keeps the better one on the held-out blocks (default)")
    fit.add_argument("--block-steps", type=int, default=50, help="train/test block length in control steps (default 50)")
    _common(fit)
    fit.set_defaults(func=_fit)

    ev = sub.add_parser("eval", help="score a parameter file on LOG... (every horizon)")
    ev.add_argument("--params", required=True, metavar="FILE.toml", help="parameter file written by 'flightmodel fit'")
    ev.add_argument("logs", nargs="+", metavar="LOG", help="flight logs: .csv or .ulg")
    _common(ev)
    ev.set_defaults(func=_eval)


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", metavar="FILE", help="also write the parameters and every RMSE as JSON")
    parser.add_argument("--plot", metavar="FILE.png", help="also draw predicted vs logged 3-step trajectories")
    parser.add_argument("--dt", type=float, default=0.2, help="control step, s (default 0.2)")


def _read(args):
    from core.arguments import CliError, check_output_file
    from flightmodel.logs import FlightLogError, read_logs

    if not 0.01 <= args.dt <= 5.0:
        raise CliError(f"--dt must lie in [0.01, 5] s, got {args.dt}")
    for flag in ("out", "json", "plot"):
        check_output_file(f"--{flag}", getattr(args, flag, None))
    try:
        return read_logs(args.logs, dt_s=args.dt)
    except FlightLogError as exc:
        raise CliError(str(exc)) from None


def _fit(args) -> int:
    from core.arguments import CliError
    from flightmodel.fit import fit_logs, train_test_horizons
    from flightmodel.logs import FlightLogError
    from flightmodel.params import FlightModelParams, atomic_write_text, save_params

    if args.block_steps < 10:
        raise CliError(f"--block-steps must be at least 10, got {args.block_steps}")
    logs = _read(args)
    base = FlightModelParams(dt_s=args.dt)
    try:
        result = fit_logs(logs, kind=args.kind, block_steps=args.block_steps, base=base)
    except FlightLogError as exc:
        raise CliError(str(exc)) from None
    report = result.as_json()
    report["logs"] = list(args.logs)
    _print_report(report, f"held-out blocks of {len(args.logs)} log(s), {result.n_test} horizons; fitted on {result.n_train}")
    if args.plot:
        from flightmodel.plot import plot_predictions

        _, test = train_test_horizons(logs, args.block_steps)
        plot_predictions(args.plot, result.params, test, title="Predictions on the held-out steps (not used by the fit)")
        print(f"wrote {args.plot}")
    fit_meta = {
        "logs": [str(p) for p in args.logs],
        "split": f"alternating {args.block_steps}-step blocks, even train / odd test",
        "rmse_3_step_m": report["rmse_m"]["joint"]["3_step"],
        "rmse_3_step_constant_velocity_m": report["rmse_m"]["constant_velocity"]["3_step"],
        "two_stage": result.two_stage.as_dict(),
    }
    save_params(args.out, result.params, fit_meta)
    print(f"wrote {args.out}")
    if args.json:
        atomic_write_text(args.json, json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


def _eval(args) -> int:
    from core.arguments import CliError
    from flightmodel.fit import Horizons, evaluate_logs, make_horizons
    from flightmodel.logs import FlightLogError
    from flightmodel.params import FlightModelParams, FlightModelParamsError, atomic_write_text, load_fit_metadata, load_params

    try:
        params = load_params(args.params)
        meta = load_fit_metadata(args.params)
        two_stage = FlightModelParams.from_mapping(meta["two_stage"], f"{args.params} [fit.two_stage]") if "two_stage" in meta else None
    except FlightModelParamsError as exc:
        raise CliError(str(exc)) from None
    logs = _read(args)
    try:
        report = evaluate_logs(params, logs, two_stage)
    except FlightLogError as exc:
        raise CliError(str(exc)) from None
    report["logs"] = list(args.logs)
    report["params_file"] = str(args.params)
    _print_report(report, f"every horizon of {len(args.logs)} log(s), {report['horizons']} horizons")
    if args.plot:
        from flightmodel.plot import plot_predictions

        plot_predictions(args.plot, params, Horizons.concatenate([make_horizons(s) for s in logs]), title="Predictions of the flight model")
        print(f"wrote {args.plot}")
    if args.json:
        atomic_write_text(args.json, json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


def _print_report(report: dict, where: str) -> None:
    p = report["params"]
    unit = "1/s" if p["kind"] == "gain" else "m/s^2"
    print(f"flight model ({p['kind']}): alpha_xy={p['alpha_xy']:.4g} alpha_z={p['alpha_z']:.4g} "
          f"input_xy={p['input_xy']:.4g} {unit} input_z={p['input_z']:.4g} {unit} dt={p['dt_s']} s")
    for warning in report.get("warnings", []):
        print(f"  warning: {warning}")
    if "a_input_variants" in report:
        for kind, v in report["a_input_variants"].items():
            print(f"  a_input={kind}: held-out MSE {v['test_mse_m2']:.5f} m^2, 3-step RMSE {v['rmse_m']['joint']['3_step']:.4f} m")
    print(f"position RMSE (m) on {where}:")
    print(f"  {'model':<20}{'1 step':>10}{'2 steps':>10}{'3 steps':>10}")
    for name in ("joint", "two_stage", "constant_velocity"):
        if name in report["rmse_m"]:
            r = report["rmse_m"][name]
            print(f"  {name:<20}{r['1_step']:>10.4f}{r['2_step']:>10.4f}{r['3_step']:>10.4f}")
