"""``activemocap tune``: a seeded Optuna search of config values for the lowest eval error on training clips.

Each trial sets the searched keys over the user's config, runs the chosen eval's episodes (``teleport`` or
``flight``, one policy, the training motions x seeds) on an executor (local workers or Ray,
:mod:`activemocap.experiments.sweep`) and scores the mean of their middle-frame errors. Trial 0 is the config as
given, so the best can only match or beat it on the training clips; afterwards the given and the best values run on
the held-out motions, which the search never saw. The sampler is Optuna's TPE with a seed: the same command gives the
same trials. What it writes: :func:`best_toml` (only the searched keys, for ``--config``), :func:`results_document`
and :func:`plot_search`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

DEFAULT_SPACE = tuple(f"fusion.{part}.{term}" for part in ("reconstruction_weights", "decision_weights")
                      for term in ("lift", "smoothness", "bone", "ground"))
"""The weights searched without ``--params-only``. The projection weights stay fixed: only the ratios of an energy's
weights move its minimiser (and rank the candidates' Hessians), so one weight of each energy is the unit."""

DEFAULT_SPAN = 10.0
"""A default key is searched from its value / 10 to its value x 10, log-uniform (within its config bounds)."""


class TuneError(ValueError):
    """A bad ``--param`` or search setting; the message names the key or flag."""


@dataclass(frozen=True)
class Param:
    """One searched key: ``key`` (dotted, in config/default.toml), ``low``..``high`` (inclusive), ``log``: sampled
    log-uniform, ``integer``: an int key (rounded draws)."""

    key: str
    low: float
    high: float
    log: bool = False
    integer: bool = False


def _default_value(key: str):
    import config

    try:
        return config.load().get_key(key)
    except (KeyError, config.ConfigError):
        import difflib

        close = difflib.get_close_matches(key, config._known_keys(), n=1)
        hint = f" (did you mean {close[0]}?)" if close else ""
        raise TuneError(f"--param {key}: no such key in config/default.toml{hint}") from None


def _checked(key: str, low: float, high: float, log: bool) -> Param:
    from config.bounds import BOUNDS

    default = _default_value(key)
    if isinstance(default, dict):
        raise TuneError(f"--param {key}: a table of config/default.toml, not a key; name one of its keys ({key}.{next(iter(default), '...')})")
    if isinstance(default, bool) or not isinstance(default, (int, float)):
        raise TuneError(f"--param {key}: not a number in config/default.toml ({default!r}); only numeric keys are searched")
    if not (math.isfinite(low) and math.isfinite(high)) or not low < high:
        raise TuneError(f"--param {key}: the range must be LOW < HIGH, both finite, got {low:g}:{high:g}")
    lo_bound, hi_bound = BOUNDS.get(key, (None, None))
    if lo_bound is not None and low < lo_bound or hi_bound is not None and high > hi_bound:
        raise TuneError(f"--param {key}: {low:g}:{high:g} is outside its bounds "
                        f"[{'-inf' if lo_bound is None else f'{lo_bound:g}'}, {'inf' if hi_bound is None else f'{hi_bound:g}'}] "
                        "(config/bounds.py)")
    if log and low <= 0:
        raise TuneError(f"--param {key}: a log range needs LOW > 0, got {low:g}")
    return Param(key, float(low), float(high), bool(log), isinstance(default, int))


def parse_param(text: str) -> Param:
    """``KEY=LOW:HIGH`` or ``KEY=LOW:HIGH:log`` (e.g. ``fusion.reconstruction_weights.ground=0.05:1.0:log``), checked
    against config/default.toml (the key exists and is a number) and config/bounds.py (the range lies within)."""
    key, sep, spec = str(text).partition("=")
    key = key.strip()
    if not sep or not key:
        raise TuneError(f"--param {text}: expected KEY=LOW:HIGH[:log]")
    parts = [p.strip() for p in spec.split(":")]
    if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] not in ("log", "linear")):
        raise TuneError(f"--param {key}: expected KEY=LOW:HIGH[:log], got {text!r}")
    try:
        low, high = float(parts[0]), float(parts[1])
    except ValueError:
        raise TuneError(f"--param {key}: LOW and HIGH must be numbers, got {spec!r}") from None
    return _checked(key, low, high, len(parts) == 3 and parts[2] == "log")


def default_param(key: str) -> Param:
    """A key of :data:`DEFAULT_SPACE`: its default / 10 .. x 10, log-uniform, clipped to its bounds."""
    from config.bounds import BOUNDS

    value = float(_default_value(key))
    lo_bound, hi_bound = BOUNDS.get(key, (None, None))
    low, high = value / DEFAULT_SPAN, value * DEFAULT_SPAN
    low = low if lo_bound is None else max(low, lo_bound)
    high = high if hi_bound is None else min(high, hi_bound)
    return _checked(key, low, high, True)


def search_space(params, params_only: bool = False) -> list[Param]:
    """:data:`DEFAULT_SPACE` (unless ``params_only``) with the ``--param`` ranges added or replacing a default's."""
    given = {p.key: p for p in params}
    if params_only and not given:
        raise TuneError("--params-only: name at least one --param")
    space = [] if params_only else [given.pop(k, None) or default_param(k) for k in DEFAULT_SPACE]
    return space + list(given.values())


# --- one evaluation --------------------------------------------------------------------------------

@dataclass(frozen=True)
class Task:
    """What a trial runs: the eval (``experiment``), its ``policy``, ``seeds``, captured ``frames`` and ``rate_hz``."""

    experiment: str
    policy: str
    seeds: tuple[int, ...]
    frames: int


def _teleport_jobs(task: Task, motions, cfg):
    from activemocap.eval_cli import teleport_settings
    from activemocap.experiments import teleport
    from sim_bridge.motion import load_motion

    settings = teleport_settings(cfg)
    rate_hz = float(cfg.get_key("teleport.rate_hz"))
    clips = [load_motion(m, rate_hz=rate_hz, num_frames=task.frames,
                         extend="loop" if Path(m).suffix.lower() in (".amc", ".bvh") else "error") for m in motions]
    planned = teleport.plan_episodes(clips, [task.policy], list(task.seeds), settings, None, cfg)
    return teleport.episode_job, [p.job for p in planned]


def _flight_jobs(task: Task, motions, cfg):
    from activemocap.experiments import flight

    exp = flight.FlightExperimentSettings.from_config(cfg, frames=task.frames)
    planned = flight.plan_episodes(list(motions), [task.policy], list(task.seeds), exp, cfg)
    return flight._episode_job, [p.job for p in planned]


def evaluate(task: Task, motions, cfg, executor) -> float:
    """The mean middle-frame error, metres, of ``task``'s episodes on ``motions`` under ``cfg``; an episode that fails
    is a :class:`TuneError` naming it (a search must not score a trial on part of its episodes)."""
    from activemocap.experiments.flight import single_threaded_blas

    fn, jobs = (_teleport_jobs if task.experiment == "teleport" else _flight_jobs)(task, motions, cfg)
    errors = []
    with single_threaded_blas():
        for outcome in executor.map(fn, jobs):
            if outcome is None:
                continue
            if outcome.error is not None:
                raise TuneError(f"an episode ({jobs[outcome.index][1]}, seed {jobs[outcome.index][2]}) failed: {outcome.error}")
            errors.append(float(outcome.result.mean_error_m))
    if not errors or not all(math.isfinite(e) for e in errors):
        raise TuneError(f"the episodes gave no finite error ({errors})")
    return float(sum(errors) / len(errors))


# --- the search ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TrialRecord:
    """One trial: its ``number`` (0: the config as given), the searched ``values`` {key: value} and its training error."""

    number: int
    values: dict
    train_error_m: float


def overrides(space, values: dict) -> dict:
    """{key: value} for ``with_overrides``: int keys as ints."""
    return {p.key: (int(round(values[p.key])) if p.integer else float(values[p.key])) for p in space}


def _distribution(p: Param):
    import optuna

    if p.integer:
        return optuna.distributions.IntDistribution(int(math.ceil(p.low)), int(math.floor(p.high)), log=p.log)
    return optuna.distributions.FloatDistribution(p.low, p.high, log=p.log)


def search(space, task: Task, train, base_cfg, executor, *, trials: int, seed: int, on_trial=None) -> list[TrialRecord]:
    """``trials`` trials minimising :func:`evaluate` on ``train``: trial 0 ``base_cfg``'s own values (told to the
    sampler where they lie in the space), then Optuna's seeded TPE; ``on_trial(records)`` after each (write the
    outputs there)."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(direction="minimize", sampler=optuna.samplers.TPESampler(seed=int(seed)))
    distributions = {p.key: _distribution(p) for p in space}
    given = {p.key: base_cfg.get_key(p.key) for p in space}
    records = [TrialRecord(0, given, evaluate(task, train, base_cfg, executor))]
    if all(p.low <= float(given[p.key]) <= p.high for p in space):
        study.add_trial(optuna.trial.create_trial(params=given, distributions=distributions, value=records[0].train_error_m))
    if on_trial is not None:
        on_trial(records)
    for number in range(1, int(trials)):
        trial = study.ask(distributions)
        values = dict(trial.params)
        error = evaluate(task, train, base_cfg.with_overrides(overrides(space, values), source=f"tune trial {number}"),
                         executor)
        study.tell(trial, error)
        records.append(TrialRecord(number, values, error))
        if on_trial is not None:
            on_trial(records)
    return records


def best_of(records) -> TrialRecord:
    """The lowest training error (the earliest of equals, so the given config wins a tie)."""
    return min(records, key=lambda r: (r.train_error_m, r.number))


# --- outputs ---------------------------------------------------------------------------------------

def best_toml(space, values: dict, note: str = "") -> str:
    """A config file of only the searched keys, grouped by table, that ``--config`` (``config.load``) takes."""
    tables: dict[str, list[str]] = {}
    for key, value in overrides(space, values).items():
        table, _, name = key.rpartition(".")
        tables.setdefault(table, []).append(f"{name} = {value!r}")
    head = "".join(f"# {line}\n" for line in note.splitlines())
    return head + "\n".join(f"[{t}]\n" + "\n".join(lines) + "\n" for t, lines in tables.items())


def results_document(space, task: Task, train, test, records, settings: dict, held_out: dict | None,
                     complete: bool) -> dict:
    """results.json: the settings, the space, every trial, the best, and (once run) the held-out figures."""
    best = best_of(records) if records else None
    return {
        "complete": bool(complete),
        "settings": {**settings, "experiment": task.experiment, "policy": task.policy, "seeds": list(task.seeds),
                     "frames": task.frames, "train": list(train), "test": list(test)},
        "space": [{"key": p.key, "low": p.low, "high": p.high, "log": p.log, "integer": p.integer} for p in space],
        "trials": [{"number": r.number, "values": r.values, "train_error_m": r.train_error_m} for r in records],
        "given": None if not records else {"values": records[0].values, "train_error_m": records[0].train_error_m},
        "best": None if best is None else {"number": best.number, "values": best.values, "train_error_m": best.train_error_m},
        "held_out": held_out,
    }


def plot_search(records, path, title: str) -> Path:
    """Trial against its training error, with the best so far as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    numbers = [r.number for r in records]
    errors = [r.train_error_m for r in records]
    best = [min(errors[: i + 1]) for i in range(len(errors))]
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=100)
    ax.scatter(numbers, errors, s=16, label="trial")
    ax.step(numbers, best, where="post", color="C1", label="best so far")
    if records:
        ax.axhline(errors[0], color="0.6", lw=0.8, ls="--", label="given config (trial 0)")
    ax.set_xlabel("trial")
    ax.set_ylabel("training error, m")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
