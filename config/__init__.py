"""Configuration: TOML defaults shipped in ``config/default.toml``, a user file over them.

Precedence, in this one place: a command-line argument > the user's config file >
the built-in default. :func:`load` merges a user file over the defaults and rejects,
with the dotted key named, any key the defaults do not have, any value of the wrong
type, and any value outside the bounds in :mod:`config.bounds`.
"""

from __future__ import annotations

import copy
import math
import tomllib
from collections.abc import Mapping
from functools import lru_cache
from pathlib import Path
from typing import Any

from config.bounds import BOUNDS, CHOICES, OPEN_TABLES, RELATIVE_TO_CONFIG_FILE

DEFAULT_PATH = Path(__file__).with_name("default.toml")


class ConfigError(ValueError):
    """A config file or value is wrong; the message names the file and the dotted key."""


@lru_cache(maxsize=1)
def _defaults() -> dict[str, Any]:
    with DEFAULT_PATH.open("rb") as fh:
        return tomllib.load(fh)


def defaults() -> dict[str, Any]:
    """A fresh deep copy of the built-in defaults."""
    return copy.deepcopy(_defaults())


class Config(Mapping[str, Any]):
    """Read-only nested configuration with dotted-key access: ``cfg.get_key("fusion.window.past_frames")``."""

    def __init__(self, data: Mapping[str, Any], source: str = "<defaults>"):
        self._data = copy.deepcopy(dict(data))
        self.source = source

    def __getitem__(self, key: str) -> Any:
        return copy.deepcopy(self._data[key])

    def __iter__(self):
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def get_key(self, dotted: str) -> Any:
        node: Any = self._data
        for part in dotted.split("."):
            if not isinstance(node, Mapping) or part not in node:
                raise ConfigError(f"{self.source}: no config key '{dotted}'")
            node = node[part]
        return copy.deepcopy(node)

    def section(self, dotted: str) -> dict[str, Any]:
        value = self.get_key(dotted)
        if not isinstance(value, dict):
            raise ConfigError(f"{self.source}: '{dotted}' is a value, not a table")
        return value

    def resolve(self, dotted: str, argument: Any = None) -> Any:
        """The value for ``dotted``: the argument when given (not None), else this config's value."""
        if argument is not None:
            merged = _set_dotted(self._data, dotted, argument)
            _validate(merged, _defaults(), "", f"argument for '{dotted}'")
            return argument
        return self.get_key(dotted)

    def with_overrides(self, overrides: Mapping[str, Any], source: str = "overrides") -> "Config":
        data = copy.deepcopy(self._data)
        for dotted, value in overrides.items():
            data = _set_dotted(data, dotted, value)
        _validate(data, _defaults(), "", f"{self.source} + {source}")
        return Config(data, self.source)

    def as_dict(self) -> dict[str, Any]:
        return copy.deepcopy(self._data)


def load(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> Config:
    """The defaults, with the TOML file at ``path`` (if any) and dotted ``overrides`` over them.

    A relative path the file gives to a key of :data:`~config.bounds.RELATIVE_TO_CONFIG_FILE` is taken
    relative to the file's folder; ``overrides`` (the command line's) stay relative to the working directory.
    """
    data = defaults()
    source = "<defaults>"
    if path is not None:
        path = Path(path)
        source = str(path)
        try:
            with path.open("rb") as fh:
                user = tomllib.load(fh)
        except FileNotFoundError:
            raise ConfigError(f"{path}: config file not found") from None
        except IsADirectoryError:
            raise ConfigError(f"{path}: is a folder, not a config file") from None
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start}: {exc.reason}); a config file is UTF-8 TOML") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not valid TOML: {exc}") from None
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read the config file: {exc.strerror or exc}") from None
        _check_known(user, _defaults(), "", source)
        data = _merge(data, _relative_to_file(user, path.parent))
    cfg = Config(data, source)
    _validate(data, _defaults(), "", source)
    if overrides:
        cfg = cfg.with_overrides(overrides)
    return cfg


def _relative_to_file(user: dict[str, Any], folder: Path) -> dict[str, Any]:
    """``user`` with the relative paths of :data:`~config.bounds.RELATIVE_TO_CONFIG_FILE` joined onto ``folder``."""
    for dotted in RELATIVE_TO_CONFIG_FILE:
        *tables, key = dotted.split(".")
        node: Any = user
        for table in tables:
            node = node.get(table) if isinstance(node, dict) else None
        value = node.get(key) if isinstance(node, dict) else None
        if isinstance(value, str) and value and not Path(value).is_absolute():
            node[key] = str(folder / value)
    return user


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _set_dotted(data: Mapping[str, Any], dotted: str, value: Any) -> dict[str, Any]:
    out = copy.deepcopy(dict(data))
    node = out
    parts = dotted.split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"config key '{dotted}': '{part}' is a value, not a table")
    node[parts[-1]] = value
    return out


def _check_known(user: Mapping[str, Any], ref: Mapping[str, Any], prefix: str, source: str) -> None:
    for key, value in user.items():
        dotted = f"{prefix}{key}"
        if prefix.rstrip(".") in OPEN_TABLES:
            continue
        if key not in ref:
            raise ConfigError(f"{source}: unknown config key '{dotted}'{_did_you_mean(dotted, prefix, ref)}")
        if isinstance(ref[key], dict):
            if not isinstance(value, Mapping):
                raise ConfigError(f"{source}: config key '{dotted}' must be a table")
            _check_known(value, ref[key], dotted + ".", source)


@lru_cache(maxsize=1)
def _known_keys() -> tuple[str, ...]:
    """Every dotted key of the defaults, tables included (``mission``, ``mission.capture_frames``)."""
    out: list[str] = []

    def walk(table: Mapping[str, Any], prefix: str) -> None:
        for key, value in table.items():
            out.append(prefix + key)
            if isinstance(value, dict) and prefix + key not in OPEN_TABLES:
                walk(value, f"{prefix}{key}.")

    walk(_defaults(), "")
    return tuple(out)


def _did_you_mean(dotted: str, prefix: str, ref: Mapping[str, Any]) -> str:
    """``"; did you mean 'mission.capture_frames'?"`` for ``mission.capture_frame``: difflib's ratio of the
    unknown key against the keys of its own table and the last part of every dotted key (``start_radius``
    in ``[candidates]`` finds ``mission.start_radius_m``); the best, and those within 0.15 of it (at most 3),
    at or above difflib.get_close_matches' cutoff of 0.6; "" when none is that close."""
    import difflib

    leaf = dotted[len(prefix):]

    def ratio(a: str, b: str) -> float:
        return difflib.SequenceMatcher(None, a, b).ratio()

    scores = {prefix + key: ratio(leaf, key) for key in ref}
    for known in _known_keys():
        scores[known] = max(scores.get(known, 0.0), ratio(leaf, known.rpartition(".")[2]))
    own = {prefix + key for key in ref}
    ranked = sorted(((score, key) for key, score in scores.items() if score >= 0.6),
                    key=lambda sk: (-sk[0], sk[1] not in own, sk[1]))  # a tie: its own table's key first
    if not ranked:
        return ""
    near = [f"'{key}'" for score, key in ranked if score >= ranked[0][0] - 0.15][:3]
    return f"; did you mean {near[0] if len(near) == 1 else ', '.join(near[:-1]) + ' or ' + near[-1]}?"


def _validate(data: Mapping[str, Any], ref: Mapping[str, Any], prefix: str, source: str) -> None:
    _check_known(data, ref, prefix, source)
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if prefix.rstrip(".") in OPEN_TABLES:
            continue
        default = ref[key]
        if isinstance(default, dict):
            _validate(value, default, dotted + ".", source)
            continue
        _check_value(dotted, value, default, source)


def _check_value(dotted: str, value: Any, default: Any, source: str) -> None:
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    elif isinstance(default, list):
        ok = isinstance(value, list)
    else:
        ok = isinstance(value, type(default))
    if not ok:
        raise ConfigError(
            f"{source}: config key '{dotted}' must be {type(default).__name__}, got {type(value).__name__} {value!r}"
        )
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{source}: config key '{dotted}' must be finite, got {value!r}")
    if dotted in BOUNDS:
        lo, hi = BOUNDS[dotted]
        items = value if isinstance(value, list) else [value]
        for item in items:
            if (lo is not None and item < lo) or (hi is not None and item > hi):
                bounds = f"within [{lo}, {hi}]" if lo is not None and hi is not None else f">= {lo}" if lo is not None else f"<= {hi}"
                each = " (each value)" if isinstance(value, list) else ""
                raise ConfigError(f"{source}: config key '{dotted}' = {value!r} is outside its bounds: must be {bounds}{each}")
    if dotted in CHOICES and value not in CHOICES[dotted]:
        raise ConfigError(
            f"{source}: config key '{dotted}' = {value!r} is not one of {', '.join(map(repr, CHOICES[dotted]))}"
        )
