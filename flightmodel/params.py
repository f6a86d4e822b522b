"""Flight-model parameters: a frozen dataclass with units, and its TOML file (the one the daemon reads).

The model (see :mod:`flightmodel.model`) has one blend factor and one input strength for the
horizontal axes (north, east) and one pair for the vertical axis (down):

* ``kind = "gain"``: ``a_input = gain * (v_cmd - v)``, gains in 1/s (the input acceleration
  is proportional to the velocity error, like the P term of PX4's velocity loop);
* ``kind = "magnitude"``: ``a_input = magnitude * v_cmd / top_speed``, magnitudes in m/s^2
  (the paper's fixed-magnitude acceleration along the commanded direction).

For both kinds the vertical command is first clamped to the autopilot's vertical speed
limits (``max_climb_m_s``, ``max_descent_m_s``; PX4 clamps only the vertical component,
MPC_Z_VEL_MAX_UP / MPC_Z_VEL_MAX_DN). They are airframe settings, not fitted. The default
parameters are the joint fit to the PX4 SITL (SIH quadrotor) logs (docs/flightmodel.md).
"""

from __future__ import annotations

import logging
import math
import tomllib
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, Mapping

from core.files import atomic_write_text  # noqa: F401 - re-exported: flightmodel.params.atomic_write_text

KINDS = ("gain", "magnitude")

log = logging.getLogger("activemocap.flightmodel")

FILE_VERSION = 1
"""Version of the parameter file layout (``[flightmodel]`` table, plus optional ``[fit]``)."""


class FlightModelParamsError(ValueError):
    """A parameter value or parameter file is wrong; the message names the field or file."""


@dataclass(frozen=True)
class FlightModelParams:
    """Parameters of the alpha-blended acceleration model, SI units.

    ``input_xy`` / ``input_z`` are gains (1/s) for ``kind="gain"`` and magnitudes (m/s^2)
    for ``kind="magnitude"``; :attr:`input_unit` names it.
    """

    kind: str = "gain"
    alpha_xy: float = 0.567
    alpha_z: float = 0.820
    input_xy: float = 0.974
    input_z: float = 2.388
    dt_s: float = 0.2
    top_speed_m_s: float = 4.0
    max_climb_m_s: float = 3.0
    max_descent_m_s: float = 1.5

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise FlightModelParamsError(f"flight model: kind must be one of {KINDS}, got {self.kind!r}")
        for f in fields(self):
            if f.name == "kind":
                continue
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise FlightModelParamsError(f"flight model: {f.name} must be a finite number, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        for name in ("alpha_xy", "alpha_z"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise FlightModelParamsError(f"flight model: {name} must lie in (0, 1], got {getattr(self, name)}")
        for name in ("input_xy", "input_z", "dt_s", "top_speed_m_s", "max_climb_m_s", "max_descent_m_s"):
            if getattr(self, name) <= 0.0:
                raise FlightModelParamsError(f"flight model: {name} must be positive, got {getattr(self, name)}")

    @property
    def input_unit(self) -> str:
        return "1/s" if self.kind == "gain" else "m/s^2"

    def with_values(self, **changes: Any) -> "FlightModelParams":
        return replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_mapping(cls, table: Mapping[str, Any], source: str = "<mapping>") -> "FlightModelParams":
        """From a ``[flightmodel]``-style table; unknown keys are an error naming ``source``."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(table) - names - _IGNORED_KEYS)
        if unknown:
            raise FlightModelParamsError(f"{source}: unknown flight-model key(s) {unknown}")
        try:
            return cls(**{k: v for k, v in table.items() if k in names})
        except FlightModelParamsError as exc:
            raise FlightModelParamsError(f"{source}: {exc}") from None

    @classmethod
    def from_config(cls, section: Mapping[str, Any]) -> "FlightModelParams":
        """From the ``[flightmodel]`` config table: the file at ``params_path`` if set, else the table's values."""
        path = str(section.get("params_path", "") or "")
        if path:
            return load_params(path)
        return cls.from_mapping({k: v for k, v in section.items() if k in {f.name for f in fields(cls)}}, "[flightmodel]")


# A key a [flightmodel]-style table may carry besides the parameters: a parameter file to read instead.
_IGNORED_KEYS = frozenset({"params_path"})


FILE_TABLES = ("flightmodel", "fit")
"""The tables of a parameter file: the parameters, and the fit's provenance."""

FITTED_KEYS = ("kind", "alpha_xy", "alpha_z", "input_xy", "input_z")
"""What a fit estimates: a parameter file lacking one of them was not written by a fit."""


def load_params(path: str | Path) -> FlightModelParams:
    """Read the ``[flightmodel]`` table of a parameter file written by :func:`save_params`; logs what and from where.

    Anything else is refused, naming the file and what is missing or unexpected: a whole config file
    (its ``[flightmodel]`` table is the built-in parameters, not a fit), a table without the fitted keys.
    """
    params, data = _read_params_file(Path(path))
    fit = data.get("fit", {})
    logs = fit.get("logs") if isinstance(fit, dict) else None
    log.info("flight-model parameters from %s%s: kind %s, alpha_xy %.4g, alpha_z %.4g, input_xy %.4g %s, input_z %.4g %s, dt %g s",
             Path(path).resolve(), f" (fitted on {len(logs)} log(s))" if isinstance(logs, list) else "", params.kind,
             params.alpha_xy, params.alpha_z, params.input_xy, params.input_unit, params.input_z, params.input_unit, params.dt_s)
    return params


def check_params_file(path: str | Path) -> None:
    """Raise :class:`FlightModelParamsError` where :func:`load_params` would (a config's check, before any work)."""
    _read_params_file(Path(path))


def _read_params_file(path: Path) -> tuple[FlightModelParams, dict[str, Any]]:
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise FlightModelParamsError(f"{path}: flight-model parameter file not found") from None
    except IsADirectoryError:
        raise FlightModelParamsError(f"{path}: is a folder, not a flight-model parameter file") from None
    except UnicodeDecodeError:
        raise FlightModelParamsError(f"{path}: not UTF-8 text; a flight-model parameter file is TOML") from None
    except tomllib.TOMLDecodeError as exc:
        raise FlightModelParamsError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise FlightModelParamsError(f"{path}: cannot read: {exc.strerror or exc}") from None
    unexpected = [name for name in data if name not in FILE_TABLES]
    if unexpected:
        shown = ", ".join(f"[{name}]" for name in unexpected[:4]) + (f" and {len(unexpected) - 4} more" if len(unexpected) > 4 else "")
        raise FlightModelParamsError(
            f"{path}: not a flight-model parameter file (`activemocap flightmodel fit --out` writes one): "
            f"unexpected {shown} besides [flightmodel] and [fit]" + (" (a whole config file?)" if len(unexpected) > 1 else ""))
    table = data.get("flightmodel")
    if not isinstance(table, dict):
        raise FlightModelParamsError(f"{path}: no [flightmodel] table")
    params = FlightModelParams.from_mapping(table, str(path))
    missing = [key for key in FITTED_KEYS if key not in table]
    if missing:
        raise FlightModelParamsError(f"{path}: not a fitted flight-model parameter file: [flightmodel] lacks {', '.join(missing)}")
    return params, data


def load_fit_metadata(path: str | Path) -> dict[str, Any]:
    """The optional ``[fit]`` table of a parameter file (fit provenance, two-stage parameters); {} when absent."""
    with Path(path).open("rb") as fh:
        return dict(tomllib.load(fh).get("fit", {}))


def save_params(path: str | Path, params: FlightModelParams, fit: Mapping[str, Any] | None = None) -> None:
    """Write ``params`` (and an optional flat-or-nested ``[fit]`` table) atomically: temp file + rename."""
    lines = [
        f"# activemocap flight-model parameters, file version {FILE_VERSION}",
        f"# kind = {params.kind!r}: input_xy/input_z in {params.input_unit}",
        "[flightmodel]",
    ]
    lines += [f"{k} = {_toml_value(v)}" for k, v in params.as_dict().items()]
    if fit:
        lines += _toml_table("fit", fit)
    atomic_write_text(path, "\n".join(lines) + "\n")


def _toml_table(name: str, table: Mapping[str, Any]) -> list[str]:
    scalars = {k: v for k, v in table.items() if not isinstance(v, Mapping)}
    lines = ["", f"[{name}]"] + [f"{k} = {_toml_value(v)}" for k, v in scalars.items()]
    for key, value in table.items():
        if isinstance(value, Mapping):
            lines += _toml_table(f"{name}.{key}", value)
    return lines


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise FlightModelParamsError(f"cannot write non-finite value {value} to TOML")
        return repr(value)
    if isinstance(value, str):
        escaped = value.replace("\\", "\\\\").replace('"', '\\"')
        return f'"{escaped}"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise FlightModelParamsError(f"cannot write {type(value).__name__} to TOML")
