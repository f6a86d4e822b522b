"""The daemon configs of a several-drone simulation: one TOML file per drone for ``activemocap run --config``.

Each drone's daemon needs its own MAVLink link, its own key prefix, the router's endpoint, the
subject's position from its own home (its local frame: the world's subject minus its home), and
the team: ``team.members``, its ``team.id`` and, where the config knows it (the daemon's team
wiring adds it), ``team.home_ned_m``, its home in the team frame; and the simulation's obstacles
(``[scene]``: its cylinders, boxes and no-fly zones written out, moved into the drone's local frame, and
``scene.body_radius_m``), so that the daemon keeps its margin from what the simulator films and crashes
into. The files name only those keys, so everything else stays the built-in default (or the ``base``
table the caller gives).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

HOME_KEY = ("team", "home_ned_m")
"""The config key of a drone's home in the team frame, written only where the loaded defaults have it."""


def _knows(table: str, key: str) -> bool:
    import config

    return key in config.defaults().get(table, {})


def member_config(member, *, mavlink_url: str, zenoh_endpoint: str, members: Sequence, subject_position_m,
                  zenoh_mode: str = "client", base: Mapping | None = None, scene=None,
                  body_radius_m: float | None = None) -> dict:
    """Drone ``member``'s daemon config as nested tables (``base`` tables under it, the simulation's keys over them).

    ``scene`` (:class:`core.scene.Scene`, world frame; None or empty: none) becomes its ``[scene]`` table in the
    member's local frame, with ``body_radius_m`` when given."""
    tables: dict[str, dict] = {name: dict(values) for name, values in (base or {}).items()}
    home = [float(v) for v in member.home_ned_m]
    subject = [float(subject_position_m[0]) - home[0], float(subject_position_m[1]) - home[1]]
    tables.setdefault("vehicle", {})["connection_url"] = mavlink_url
    tables.setdefault("zenoh", {}).update(key_prefix=member.prefix, connect=[zenoh_endpoint], mode=zenoh_mode)
    tables.setdefault("mission", {})["subject_position_m"] = [round(v, 6) for v in subject]
    if scene is not None and not scene.empty:
        table = tables.setdefault("scene", {})
        table.update(scene.shifted([-v for v in home]).tables())
        if body_radius_m is not None:
            table["body_radius_m"] = float(body_radius_m)
    if len(members) > 1:
        team = tables.setdefault("team", {})
        team.update(members=[m.id for m in members], id=member.id)
        if _knows(*HOME_KEY):
            team[HOME_KEY[1]] = home
    return tables


def to_toml(tables: Mapping[str, Mapping], header: str = "") -> str:
    """TOML text of one level of tables of strings, numbers, booleans, inline tables and lists of them."""
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    for name, values in tables.items():
        lines += ["", f"[{name}]"]
        lines += [f"{key} = {_value(f'{name}.{key}', value)}" for key, value in values.items()]
    return "\n".join(lines).lstrip("\n") + "\n"


def _value(key: str, value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        if not math.isfinite(value):
            raise ValueError(f"{key}: {value!r} has no TOML form")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_value(key, v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{k} = {_value(f'{key}.{k}', v)}" for k, v in value.items()) + "}"
    raise ValueError(f"{key}: cannot write a {type(value).__name__} to TOML")


def write_member_configs(out_dir, members: Sequence, *, mavlink_urls: Sequence[str], zenoh_endpoint: str,
                         subject_position_m, zenoh_mode: str = "client", base: Mapping | None = None, scene=None,
                         body_radius_m: float | None = None) -> list[Path]:
    """Write ``droneK.toml`` (the member's id) for every member into ``out_dir``; the paths, drone 1 first.
    ``scene``, ``body_radius_m``: as :func:`member_config`."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--write-configs {out}: exists and is not a folder")
    if len(mavlink_urls) != len(members):
        raise ValueError(f"--write-configs: {len(members)} drones but {len(mavlink_urls)} MAVLink addresses")
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for member, url in zip(members, mavlink_urls):
        tables = member_config(member, mavlink_url=url, zenoh_endpoint=zenoh_endpoint, members=members,
                               subject_position_m=subject_position_m, zenoh_mode=zenoh_mode, base=base, scene=scene,
                               body_radius_m=body_radius_m)
        n, e, d = member.home_ned_m
        header = (f"{member.id} of {len(members)}: `activemocap run --config {member.id}.toml` beside its vehicle.\n"
                  f"Home (NED, world frame): [{n:g}, {e:g}, {d:g}] m; MAVLink system id {member.system_id}.")
        path = out / f"{member.id}.toml"
        path.write_text(to_toml(tables, header))
        paths.append(path)
    return paths


__all__ = ["HOME_KEY", "member_config", "to_toml", "write_member_configs"]
