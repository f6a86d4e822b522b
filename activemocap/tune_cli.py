"""``activemocap tune``: search config weights for the lowest eval error on training clips, report it on held-out ones.

The search itself is :mod:`activemocap.experiments.tune`; this module parses the flags, runs it on the executor of
``--executor`` and writes ``--out``: best.toml (the searched keys only, for ``--config``), results.json and
search.png. docs/tuning.md.
"""

from __future__ import annotations

import json
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "tune", help="search the fusion and decision weights (or any config keys) for the lowest eval error",
        description="Search config values with Optuna (seeded TPE) for the lowest mean error of an eval's episodes on "
                    "the --train motions, then run the given and the best values on the --test motions. Writes "
                    "best.toml (for --config), results.json and search.png to --out (docs/tuning.md).")
    p.add_argument("experiment", choices=("teleport", "flight"), help="the eval whose error is minimised")
    p.add_argument("--train", required=True, metavar="M[,M...]", help="motions the search scores its trials on")
    p.add_argument("--test", required=True, metavar="M[,M...]", help="held-out motions, run with the given and best values")
    p.add_argument("--param", action="append", default=[], metavar="KEY=LOW:HIGH[:log]",
                   help="also search this config key (repeatable), e.g. fusion.reconstruction_weights.ground=0.05:1.0:log; "
                        "replaces a default key's range")
    p.add_argument("--params-only", action="store_true",
                   help="search only the --param keys, not the default weights (fusion.reconstruction_weights and "
                        "fusion.decision_weights: lift, smoothness, bone, ground, each its default /10..x10, log)")
    p.add_argument("--trials", type=int, default=20, help="trials, the config as given the first (default 20)")
    p.add_argument("--sampler-seed", type=int, default=0, help="the TPE sampler's seed: same seed, same trials (default 0)")
    p.add_argument("--policy", default="active", help="the policy flown in every episode (default active)")
    p.add_argument("--seeds", type=int, default=1, help="episode seeds 0..N-1 per motion (default 1)")
    p.add_argument("--frames", type=int, default=None,
                   help="frames per episode (default: teleport.frames or flight_experiment.frames)")
    p.add_argument("--config", default=None, metavar="FILE", help="a TOML config file over the built-in defaults")
    p.add_argument("--jobs", type=int, default=1, help="a trial's episodes run at once (default 1)")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="where the episodes run: local worker processes or Ray tasks (the [cluster] extra)")
    p.add_argument("--ray-address", metavar="ADDR", default=None, help="with --executor ray: a running cluster")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created): best.toml, results.json, search.png")
    p.set_defaults(func=handler)


def handler(args) -> int:
    from activemocap.experiments.sweep import SweepStopped, stop_on_signals

    with stop_on_signals():
        run = _Tune()
        try:
            return run(args)
        except SweepStopped as stop:
            run.write(complete=False)
            print(f"stopped by {stop.by} after {len(run.records)} trials; wrote {run.out / 'results.json'}", flush=True)
            return stop.exit_status


class _Tune:
    """One ``tune``: its trials so far, so that a stop keeps them."""

    def __init__(self) -> None:
        self.records: list = []
        self.out = Path(".")
        self.document = None

    def write(self, complete: bool, held_out=None) -> None:
        if self.document is None:
            return
        from core.files import atomic_write_text

        doc = self.document(self.records, held_out, complete)
        atomic_write_text(self.out / "results.json", json.dumps(doc, indent=2) + "\n")

    def __call__(self, args) -> int:
        import config as config_mod
        from core.arguments import CliError, check_output_dir
        from activemocap.eval_cli import make_executor, motion_names, policy_names
        from activemocap.experiments import tune
        from activemocap.experiments.ray_executor import RayUnavailable

        try:
            space = tune.search_space([tune.parse_param(t) for t in args.param], args.params_only)
        except tune.TuneError as exc:
            raise CliError(str(exc)) from None
        if args.trials < 1:
            raise CliError(f"--trials: must be >= 1, got {args.trials}")
        if args.seeds < 1:
            raise CliError(f"--seeds: must be >= 1, got {args.seeds}")
        train, test = motion_names([args.train]), motion_names([args.test])
        if set(train) & set(test):
            raise CliError(f"--test: {', '.join(sorted(set(train) & set(test)))} is also a training motion; hold out others")
        if args.experiment == "teleport":
            from activemocap.experiments.teleport import POLICIES
        else:
            from activemocap.experiments.flight import POLICIES
        policy = policy_names(args.policy, POLICIES)
        if len(policy) != 1:
            raise CliError(f"--policy: one policy, got {args.policy}")
        try:
            cfg = config_mod.load(args.config)
            frames = int(cfg.resolve("teleport.frames" if args.experiment == "teleport" else "flight_experiment.frames",
                                     args.frames))
            cfg.with_overrides(tune.overrides(space, {p.key: p.low for p in space}), source="--param")
            cfg.with_overrides(tune.overrides(space, {p.key: p.high for p in space}), source="--param")
        except (config_mod.ConfigError, ValueError) as exc:
            raise CliError(str(exc)) from None
        executor = make_executor(args, processes=args.jobs > 1 or args.experiment == "flight",
                                 files=train + test)
        check_output_dir("--out", args.out)
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        task = tune.Task(args.experiment, policy[0], tuple(range(args.seeds)), frames)
        settings = {"trials": args.trials, "sampler": "optuna TPE", "sampler_seed": args.sampler_seed,
                    "config": cfg.source, "executor": args.executor, "jobs": args.jobs}
        self.document = lambda records, held_out, complete: tune.results_document(
            space, task, train, test, records, settings, held_out, complete)
        try:
            def on_trial(records) -> None:
                self.records = list(records)
                self.write(complete=False)
                r = records[-1]
                print(f"trial {r.number}: training error {r.train_error_m:.4f} m "
                      f"(best {tune.best_of(records).train_error_m:.4f} m)", flush=True)

            self.records = tune.search(space, task, train, cfg, executor, trials=args.trials, seed=args.sampler_seed,
                                       on_trial=on_trial)
            best = tune.best_of(self.records)
            given_values = self.records[0].values
            given_test = tune.evaluate(task, test, cfg.with_overrides(tune.overrides(space, given_values)), executor)
            best_test = given_test if best.number == 0 else tune.evaluate(
                task, test, cfg.with_overrides(tune.overrides(space, best.values)), executor)
            held_out = {"given_error_m": given_test, "best_error_m": best_test}
        except tune.TuneError as exc:
            raise CliError(str(exc)) from None
        except RayUnavailable as exc:
            raise CliError(str(exc)) from None
        finally:
            executor.close()
        note = (f"activemocap tune {args.experiment}: best of {args.trials} trials (trial {best.number}), policy "
                f"{task.policy}, training {','.join(train)}: {best.train_error_m:.4f} m (given {self.records[0].train_error_m:.4f} m); "
                f"held out {','.join(test)}: {held_out['best_error_m']:.4f} m (given {held_out['given_error_m']:.4f} m)")
        (self.out / "best.toml").write_text(tune.best_toml(space, best.values, note))
        self.write(complete=True, held_out=held_out)
        tune.plot_search(self.records, self.out / "search.png",
                         f"tune {args.experiment}, {task.policy} on {','.join(train)}: {len(self.records)} trials")
        print(note)
        print("| | given | best |\n| --- | --- | --- |")
        print(f"| training ({','.join(train)}) | {self.records[0].train_error_m:.4f} m | {best.train_error_m:.4f} m |")
        print(f"| held out ({','.join(test)}) | {held_out['given_error_m']:.4f} m | {held_out['best_error_m']:.4f} m |")
        for name in ("best.toml", "results.json", "search.png"):
            print(f"wrote {self.out / name}")
        return 0
