"""JSON schemas of the messages, generated once from the message classes of :mod:`core.messages`.

Each message is a frozen dataclass; its fields' type hints and array shapes (the ``shape`` metadata
of array fields) say everything a JSON schema needs: ``int`` -> integer, ``float`` -> number,
``np.ndarray`` -> nested arrays of the field's shape, ``X | None`` -> X or null, and the two common
sub-objects (camera pose, intrinsics) as docs/messages.md defines them. Every field is required
and no other is allowed, as the decoder insists; ``schema`` and ``version`` are constants.
The frame's schema describes its metadata (the Zenoh attachment): the image travels apart.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import types
import typing

import numpy as np

from core.camera import CameraPose, Intrinsics
from core.messages import MESSAGE_TYPES, FrameMsg

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"


def _array(shape: tuple[int | None, ...], items: dict) -> dict:
    out = items
    for size in reversed(shape):
        out = {"type": "array", "items": out}
        if size is not None:
            out["minItems"] = out["maxItems"] = size
    return out


_NUMBER = {"type": "number"}
_CAMERA = {
    "type": "object",
    "description": "camera pose: NED position (m) and the rotation whose columns are the camera's x right, y down, z forward",
    "properties": {"position_m": _array((3,), _NUMBER), "R_world_from_camera": _array((3, 3), _NUMBER)},
    "required": ["position_m", "R_world_from_camera"],
    "additionalProperties": False,
}
_INTRINSICS = {
    "type": "object",
    "description": "pinhole camera model, pixels",
    "properties": {name: ({"type": "integer"} if f.type in ("int", int) else _NUMBER)
                   for name, f in ((f.name, f) for f in dataclasses.fields(Intrinsics))},
    "required": [f.name for f in dataclasses.fields(Intrinsics)],
    "additionalProperties": False,
}


def _field_schema(name: str, hint, metadata) -> dict:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        inner = [_field_schema(name, a, metadata) for a in args if a is not type(None)]
        if type(None) in args:
            inner.append({"type": "null"})
        return inner[0] if len(inner) == 1 else {"anyOf": inner}
    if hint is bool:
        return {"type": "boolean"}
    if hint is int:
        return {"type": "integer"}
    if hint is float:
        return _NUMBER
    if hint is str:
        return {"type": "string"}
    if hint is bytes:
        return {"type": "string", "contentEncoding": "base64"}
    if hint is CameraPose:
        return _CAMERA
    if hint is Intrinsics:
        return _INTRINSICS
    if hint is np.ndarray:
        if "shape" not in metadata:
            raise TypeError(f"{name}: an array field needs its shape (core.messages._shaped)")
        return _array(tuple(metadata["shape"]), {"type": metadata.get("items", "number")})
    if origin is tuple:
        (item, _ellipsis) = typing.get_args(hint)
        return {"type": "array", "items": _field_schema(name, item, {})}
    if origin is dict:
        key, value = typing.get_args(hint)
        if key is not str:
            raise TypeError(f"{name}: only string-keyed objects are JSON")
        return {"type": "object", "additionalProperties": _field_schema(name, value, {})}
    raise TypeError(f"{name}: no JSON schema for the type {hint!r}")


@functools.cache
def message_schema(cls: type) -> dict:
    """The JSON schema (draft 2020-12) of ``cls``'s JSON encoding (a frame's: its metadata)."""
    hints = typing.get_type_hints(cls)
    props: dict[str, dict] = {"schema": {"const": cls.SCHEMA}, "version": {"const": cls.VERSION}}
    for f in dataclasses.fields(cls):
        if cls is FrameMsg and f.name == "image":
            continue
        props[f.name] = _field_schema(f"{cls.SCHEMA}.{f.name}", hints[f.name], f.metadata)
    doc = (cls.__doc__ or "").strip().splitlines()
    return {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": cls.SCHEMA,
        "description": (doc[0] if doc else cls.SCHEMA) + " Fields and units: docs/messages.md.",
        "type": "object",
        "properties": props,
        "required": list(props),
        "additionalProperties": False,
    }


@functools.cache
def message_schema_bytes(cls: type) -> bytes:
    """:func:`message_schema` as the UTF-8 JSON an MCAP schema record carries."""
    return json.dumps(message_schema(cls), separators=(",", ":")).encode("utf-8")


def all_schemas() -> dict[str, dict]:
    """Schema name -> JSON schema, for every message type."""
    return {name: message_schema(cls) for name, cls in MESSAGE_TYPES.items()}
