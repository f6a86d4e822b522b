"""The versioned messages exchanged over Zenoh, in one place: the bridge, the detector and the daemon import these.

Every message is a frozen dataclass with a ``SCHEMA`` name and a ``VERSION``. JSON messages
encode to UTF-8 JSON objects carrying ``"schema"`` and ``"version"`` fields, with arrays as
nested lists; :class:`FrameMsg` carries the raw JPEG/PNG bytes as the Zenoh payload and its
metadata as JSON in the Zenoh attachment, so the payload stays a plain image file.

Decoding trusts nothing: it checks the size, the JSON, the schema name, the version, that no
field is missing or unknown, and every field's type, shape, range and finiteness, and raises
:class:`MessageError` naming the field. It never returns NaN. Constructing a message runs the
same checks, so a sender cannot publish what a receiver would reject.

Field-by-field documentation with units: docs/messages.md. Key expressions: :class:`Keys`.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

import numpy as np

from core.camera import CameraPose, Intrinsics
from core.observation import Observation
from core.skeleton import NUM_JOINTS

MAX_JSON_BYTES = 1 << 20
"""Largest JSON message (and frame attachment) accepted, bytes (1 MiB)."""
MAX_IMAGE_BYTES = 16 << 20
"""Largest frame payload (the encoded image) accepted, bytes (16 MiB)."""
MAX_TEXT_CHARS = 256
"""Longest free-text field (names, modes, reasons, counter names), characters."""
MAX_CANDIDATES = 4096
MAX_PLAN_STEPS = 1024
"""Most predicted positions in one team plan."""
MAX_PLAN_HORIZON_S = 60.0
"""Furthest a team plan may predict past its own timestamp, seconds."""
MAX_COUNTERS = 1024
MAX_OBSTACLES = 4096
"""Most cylinders, boxes or no-fly polygons (each) in one scene message."""
MAX_FRAME_ID = 2**63 - 1
ROTATION_TOLERANCE = 1e-4
"""How far from orthonormal (max |R^T R - I|) a received R_world_from_camera may be."""

IMAGE_ENCODINGS: dict[str, bytes] = {"jpeg": b"\xff\xd8\xff", "png": b"\x89PNG\r\n\x1a\n"}
"""Frame encodings and the magic bytes their payload must start with."""


class MessageError(ValueError):
    """A message is malformed; the text names the schema and the field."""


MEMBER_ID_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,64}")
"""A team member's id (config ``team.id``, ``team.members``): one Zenoh key chunk, so the id can name its key prefix."""


def member_id_problem(value: Any) -> str:
    """What is wrong with a team member id ("" when nothing): shared by the config and the messages."""
    if not isinstance(value, str):
        return f"expected a string, got {type(value).__name__}"
    if not MEMBER_ID_PATTERN.fullmatch(value):
        return f"{value[:64]!r} must be 1-64 letters, digits, '_' or '-' (one key chunk)"
    return ""


# --------------------------------------------------------------------------------------------
# Field checks shared by construction and decoding. Each raises MessageError naming the field.


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def _float(name: str, value: Any, *, lo: float | None = None, hi: float | None = None) -> float:
    if not _is_number(value):
        raise MessageError(f"{name}: expected a number, got {type(value).__name__}")
    try:
        out = float(value)
    except OverflowError:
        raise MessageError(f"{name}: number out of range") from None
    if not math.isfinite(out):
        raise MessageError(f"{name}: must be finite, got {out!r}")
    if (lo is not None and out < lo) or (hi is not None and out > hi):
        raise MessageError(f"{name}: {out!r} outside [{lo}, {hi}]")
    return out


def _int(name: str, value: Any, *, lo: int | None = None, hi: int | None = None) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise MessageError(f"{name}: expected an integer, got {type(value).__name__}")
    out = int(value)
    if (lo is not None and out < lo) or (hi is not None and out > hi):
        raise MessageError(f"{name}: {out} outside [{lo}, {hi}]")
    return out


def _bool(name: str, value: Any) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise MessageError(f"{name}: expected true or false, got {type(value).__name__}")
    return bool(value)


def _text(name: str, value: Any, *, allow_empty: bool = True) -> str:
    if not isinstance(value, str):
        raise MessageError(f"{name}: expected a string, got {type(value).__name__}")
    if len(value) > MAX_TEXT_CHARS:
        raise MessageError(f"{name}: longer than {MAX_TEXT_CHARS} characters")
    if not allow_empty and not value:
        raise MessageError(f"{name}: must not be empty")
    return value


def _shape_text(shape: tuple[int | None, ...]) -> str:
    return "(" + ", ".join("N" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def _nested_shape(name: str, value: Any, depth: int) -> tuple[int, ...]:
    """Shape of a rectangular nested list of ``depth`` levels (checked without numpy's silent conversions)."""
    if depth == 0:
        return ()
    if not isinstance(value, (list, tuple)):
        raise MessageError(f"{name}: expected a nested list of depth {depth}, got {type(value).__name__}")
    if not value:
        return (0,) + (0,) * (depth - 1)
    inner = [_nested_shape(name, v, depth - 1) for v in value]
    if any(s != inner[0] for s in inner):
        raise MessageError(f"{name}: ragged nested list")
    return (len(value),) + inner[0]


def _array(name: str, value: Any, shape: tuple[int | None, ...], *, lo: float | None = None,
           hi: float | None = None, dtype=float) -> np.ndarray:
    """A read-only array of ``shape`` (None = any size) from a nested list or an array; finite, in [lo, hi]."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in ("f", "i", "u") and not (dtype is bool and value.dtype.kind == "b"):
            raise MessageError(f"{name}: expected a numeric array, got dtype {value.dtype}")
        arr = np.array(value, dtype=dtype)
    else:
        got = _nested_shape(name, value, len(shape))
        if len(shape) and got[0] == 0:
            got = (0,) + tuple(0 if s is None else s for s in shape[1:])
        flat = value
        for _ in range(len(shape) - 1):
            flat = [x for row in flat for x in row]
        if dtype is bool:
            if any(not isinstance(x, (bool, np.bool_)) for x in (flat if shape else [flat])):
                raise MessageError(f"{name}: expected booleans")
        elif any(not _is_number(x) for x in (flat if shape else [flat])):
            raise MessageError(f"{name}: expected numbers only")
        try:
            arr = np.array(value, dtype=dtype).reshape(got) if (not shape or flat) else np.zeros(got, dtype=dtype)
        except OverflowError:
            raise MessageError(f"{name}: number out of range") from None
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        raise MessageError(f"{name}: expected shape {_shape_text(shape)}, got {arr.shape}")
    if dtype is not bool:
        if not np.all(np.isfinite(arr)):
            raise MessageError(f"{name}: contains NaN or infinite values")
        if (lo is not None and np.any(arr < lo)) or (hi is not None and np.any(arr > hi)):
            raise MessageError(f"{name}: values must lie in [{lo}, {hi}]")
    arr.setflags(write=False)
    return arr


def _camera(name: str, value: Any) -> CameraPose:
    """A single camera pose with an orthonormal right-handed rotation."""
    if isinstance(value, CameraPose):
        pos, rot = value.position_m, value.rotation
    elif isinstance(value, dict):
        _exact_keys(name, value, ("position_m", "R_world_from_camera"))
        pos, rot = value["position_m"], value["R_world_from_camera"]
    else:
        raise MessageError(f"{name}: expected a camera pose object, got {type(value).__name__}")
    pos = _array(f"{name}.position_m", pos, (3,))
    rot = _array(f"{name}.R_world_from_camera", rot, (3, 3))
    if np.max(np.abs(rot.T @ rot - np.eye(3))) > ROTATION_TOLERANCE or np.linalg.det(rot) <= 0:
        raise MessageError(f"{name}.R_world_from_camera: not a rotation matrix")
    return CameraPose(pos, rot)


def _camera_json(camera: CameraPose) -> dict:
    return {"position_m": camera.position_m.tolist(), "R_world_from_camera": camera.rotation.tolist()}


def _intrinsics(name: str, value: Any) -> Intrinsics:
    if isinstance(value, Intrinsics):
        return value
    if not isinstance(value, dict):
        raise MessageError(f"{name}: expected an intrinsics object, got {type(value).__name__}")
    _exact_keys(name, value, ("width_px", "height_px", "focal_px", "cx_px", "cy_px"))
    width = _int(f"{name}.width_px", value["width_px"], lo=1, hi=65536)
    height = _int(f"{name}.height_px", value["height_px"], lo=1, hi=65536)
    focal = _float(f"{name}.focal_px", value["focal_px"], lo=1e-6, hi=1e7)
    cx = _float(f"{name}.cx_px", value["cx_px"], lo=-1e7, hi=1e7)
    cy = _float(f"{name}.cy_px", value["cy_px"], lo=-1e7, hi=1e7)
    try:
        return Intrinsics(width_px=width, height_px=height, focal_px=focal, cx_px=cx, cy_px=cy)
    except ValueError as exc:
        raise MessageError(f"{name}: {exc}") from None


def _intrinsics_json(k: Intrinsics) -> dict:
    return {"width_px": int(k.width_px), "height_px": int(k.height_px), "focal_px": float(k.focal_px),
            "cx_px": float(k.cx_px), "cy_px": float(k.cy_px)}


def _exact_keys(name: str, obj: dict, keys: tuple[str, ...]) -> None:
    missing = [k for k in keys if k not in obj]
    if missing:
        raise MessageError(f"{name}: missing field '{missing[0]}'")
    extra = [k for k in obj if k not in keys]
    if extra:
        raise MessageError(f"{name}: unknown field '{str(extra[0])[:64]}'")


def _set(msg: Any, name: str, value: Any) -> None:
    object.__setattr__(msg, name, value)


def _shaped(*shape: int | None, items: str = "number"):
    """A dataclass field whose array has ``shape`` (None = any size) of JSON ``items``: for the recorder's JSON schemas."""
    return field(metadata={"shape": shape, "items": items})


# --------------------------------------------------------------------------------------------
# Envelope: size, UTF-8, JSON, schema, version.


def _parse_json(data: bytes | bytearray | memoryview | str, limit: int, what: str) -> Any:
    if isinstance(data, str):
        data = data.encode("utf-8", errors="surrogatepass")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MessageError(f"{what}: expected bytes, got {type(data).__name__}")
    if len(data) > limit:
        raise MessageError(f"{what}: {len(data)} bytes exceeds the {limit}-byte limit")
    try:
        text = bytes(data).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise MessageError(f"{what}: not UTF-8 ({exc.reason} at byte {exc.start})") from None

    def no_constants(token: str):
        raise ValueError(f"non-finite number {token}")

    try:
        return json.loads(text, parse_constant=no_constants)
    except (ValueError, RecursionError, OverflowError) as exc:
        raise MessageError(f"{what}: not valid JSON ({str(exc)[:120]})") from None


def _dump_json(obj: dict, what: str) -> bytes:
    try:
        out = json.dumps(obj, allow_nan=False, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    except ValueError as exc:
        raise MessageError(f"{what}: cannot encode ({exc})") from None
    if len(out) > MAX_JSON_BYTES:
        raise MessageError(f"{what}: encoded size {len(out)} bytes exceeds the {MAX_JSON_BYTES}-byte limit")
    return out


class _JsonMessage:
    """Shared encode/decode of the JSON messages: subclasses define SCHEMA, VERSION, _to_json, _from_json."""

    SCHEMA: ClassVar[str]
    VERSION: ClassVar[int]

    def encode(self) -> bytes:
        """UTF-8 JSON with "schema" and "version" first (encoded once: a message is immutable, and the
        daemon both publishes and records what it sends)."""
        out = self.__dict__.get("_encoded")
        if out is None:
            body = {"schema": self.SCHEMA, "version": self.VERSION}
            body.update(self._to_json())
            out = _dump_json(body, self.SCHEMA)
            object.__setattr__(self, "_encoded", out)
        return out

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview | str):
        """The message in ``data``; :class:`MessageError` naming the field for anything wrong."""
        obj = _parse_json(data, MAX_JSON_BYTES, cls.SCHEMA)
        if not isinstance(obj, dict):
            raise MessageError(f"{cls.SCHEMA}: expected a JSON object, got {type(obj).__name__}")
        schema = obj.get("schema")
        if schema != cls.SCHEMA:
            raise MessageError(f"{cls.SCHEMA}.schema: expected {cls.SCHEMA!r}, got {str(schema)[:64]!r}")
        version = obj.get("version")
        if isinstance(version, bool) or version != cls.VERSION:
            raise MessageError(f"{cls.SCHEMA}.version: expected {cls.VERSION}, got {str(version)[:32]}")
        names = tuple(f.name for f in fields(cls))
        _exact_keys(cls.SCHEMA, obj, ("schema", "version") + names)
        return cls._from_json({k: obj[k] for k in names})

    def to_sample(self) -> tuple[bytes, bytes | None]:
        """(payload, attachment) for a Zenoh put."""
        return self.encode(), None

    @classmethod
    def from_sample(cls, payload: bytes, attachment: bytes | None = None):
        """Decode a received Zenoh sample (the attachment is ignored for JSON messages)."""
        return cls.decode(payload)

    @classmethod
    def _from_json(cls, obj: dict):
        return cls(**obj)

    def _to_json(self) -> dict:
        raise NotImplementedError


def _wrap_init(schema: str, check) -> None:
    """Run ``check`` and prefix the schema to any MessageError (construction-time validation)."""
    try:
        check()
    except MessageError as exc:
        text = str(exc)
        raise MessageError(text if text.startswith(schema) else f"{schema}.{text}") from None


# --------------------------------------------------------------------------------------------
# Messages.


@dataclass(frozen=True, eq=False)
class ObservationMsg(_JsonMessage):
    """One frame's 2D joints and 3D lift: what a detector (or the bridge) sends the daemon.

    * ``frame_id``: sender's frame counter (>= 0); ``timestamp_s``: capture time on the sender's clock, seconds.
    * ``keypoints_px`` (15, 2) pixels (u right, v down); ``confidence`` (15,) in [0, 1], 0 = not seen.
    * ``lift_m`` (15, 3): camera frame (x right, y down, z forward), relative to the pelvis, metres.
    * ``lift_confidence`` (15,) in [0, 1]; ``intrinsics``: the camera's pinhole model.
    * ``camera``: the camera pose as the sender knows it, or None (the daemon uses its own telemetry).
    * ``source``: who made it ("sim_bridge", "mediapipe", ...).
    """

    SCHEMA: ClassVar[str] = "activemocap.observation"
    VERSION: ClassVar[int] = 1

    frame_id: int
    timestamp_s: float
    keypoints_px: np.ndarray = _shaped(NUM_JOINTS, 2)
    confidence: np.ndarray = _shaped(NUM_JOINTS)
    lift_m: np.ndarray = _shaped(NUM_JOINTS, 3)
    lift_confidence: np.ndarray = _shaped(NUM_JOINTS)
    intrinsics: Intrinsics = field(default_factory=Intrinsics)
    camera: CameraPose | None = None
    source: str = ""

    def __post_init__(self) -> None:
        def check() -> None:
            _set(self, "frame_id", _int("frame_id", self.frame_id, lo=0, hi=MAX_FRAME_ID))
            _set(self, "timestamp_s", _float("timestamp_s", self.timestamp_s))
            _set(self, "keypoints_px", _array("keypoints_px", self.keypoints_px, (NUM_JOINTS, 2)))
            _set(self, "confidence", _array("confidence", self.confidence, (NUM_JOINTS,), lo=0.0, hi=1.0))
            _set(self, "lift_m", _array("lift_m", self.lift_m, (NUM_JOINTS, 3), lo=-1e4, hi=1e4))
            _set(self, "lift_confidence", _array("lift_confidence", self.lift_confidence, (NUM_JOINTS,), lo=0.0, hi=1.0))
            _set(self, "intrinsics", _intrinsics("intrinsics", self.intrinsics))
            if self.camera is not None:
                _set(self, "camera", _camera("camera", self.camera))
            _set(self, "source", _text("source", self.source))

        _wrap_init(self.SCHEMA, check)

    def _to_json(self) -> dict:
        return {
            "frame_id": self.frame_id,
            "timestamp_s": self.timestamp_s,
            "keypoints_px": self.keypoints_px.tolist(),
            "confidence": self.confidence.tolist(),
            "lift_m": self.lift_m.tolist(),
            "lift_confidence": self.lift_confidence.tolist(),
            "intrinsics": _intrinsics_json(self.intrinsics),
            "camera": None if self.camera is None else _camera_json(self.camera),
            "source": self.source,
        }

    def to_observation(self, camera: CameraPose | None = None) -> Observation:
        """The fusion-side :class:`Observation`, with ``camera`` (e.g. from telemetry) or else the message's own.

        Raises MessageError when neither is available.
        """
        cam = camera if camera is not None else self.camera
        if cam is None:
            raise MessageError(f"{self.SCHEMA}.camera: the message has no camera pose and none was given")
        return Observation(
            timestamp_s=self.timestamp_s,
            keypoints_px=self.keypoints_px,
            confidence=self.confidence,
            lift_m=self.lift_m,
            camera=cam,
            intrinsics=self.intrinsics,
            lift_confidence=self.lift_confidence,
            frame_id=self.frame_id,
        )

    @classmethod
    def from_observation(cls, obs: Observation, *, source: str = "", include_camera: bool = True) -> "ObservationMsg":
        """The message for ``obs`` (its camera pose included unless ``include_camera`` is False)."""
        return cls(
            frame_id=obs.frame_id,
            timestamp_s=obs.timestamp_s,
            keypoints_px=obs.keypoints_px,
            confidence=obs.confidence,
            lift_m=obs.lift_m,
            lift_confidence=obs.lift_confidence,
            intrinsics=obs.intrinsics,
            camera=obs.camera if include_camera else None,
            source=source,
        )


@dataclass(frozen=True, eq=False)
class GroundTruthMsg(_JsonMessage):
    """The truth behind one simulated frame, for evaluation only (the daemon must not fly on it).

    * ``joints_m`` (15, 3): true joint positions, NED metres; ``camera``: true camera pose.
    * ``vehicle_position_m`` (3,) NED metres, ``vehicle_yaw_rad`` (0 = north, clockwise),
      ``gimbal_pitch_rad`` (positive nose-up) at ``timestamp_s``; ``frame_id`` matches the observation.
    * ``motion_time_s``: time within the motion clip (negative during the still phase).
    """

    SCHEMA: ClassVar[str] = "activemocap.ground_truth"
    VERSION: ClassVar[int] = 1

    frame_id: int
    timestamp_s: float
    joints_m: np.ndarray = _shaped(NUM_JOINTS, 3)
    camera: CameraPose
    vehicle_position_m: np.ndarray = _shaped(3)
    vehicle_yaw_rad: float
    gimbal_pitch_rad: float
    motion_time_s: float = 0.0
    source: str = ""

    def __post_init__(self) -> None:
        def check() -> None:
            _set(self, "frame_id", _int("frame_id", self.frame_id, lo=0, hi=MAX_FRAME_ID))
            _set(self, "timestamp_s", _float("timestamp_s", self.timestamp_s))
            _set(self, "joints_m", _array("joints_m", self.joints_m, (NUM_JOINTS, 3), lo=-1e7, hi=1e7))
            _set(self, "camera", _camera("camera", self.camera))
            _set(self, "vehicle_position_m", _array("vehicle_position_m", self.vehicle_position_m, (3,), lo=-1e7, hi=1e7))
            _set(self, "vehicle_yaw_rad", _float("vehicle_yaw_rad", self.vehicle_yaw_rad, lo=-100.0, hi=100.0))
            _set(self, "gimbal_pitch_rad", _float("gimbal_pitch_rad", self.gimbal_pitch_rad, lo=-math.pi, hi=math.pi))
            _set(self, "motion_time_s", _float("motion_time_s", self.motion_time_s))
            _set(self, "source", _text("source", self.source))

        _wrap_init(self.SCHEMA, check)

    def _to_json(self) -> dict:
        return {
            "frame_id": self.frame_id,
            "timestamp_s": self.timestamp_s,
            "joints_m": self.joints_m.tolist(),
            "camera": _camera_json(self.camera),
            "vehicle_position_m": self.vehicle_position_m.tolist(),
            "vehicle_yaw_rad": self.vehicle_yaw_rad,
            "gimbal_pitch_rad": self.gimbal_pitch_rad,
            "motion_time_s": self.motion_time_s,
            "source": self.source,
        }


@dataclass(frozen=True, eq=False)
class FrameMsg:
    """One camera image: the payload is the encoded image, the metadata travels as JSON in the attachment.

    * ``image``: the JPEG or PNG file bytes (must start with the format's magic bytes), at most 16 MiB.
    * ``encoding``: "jpeg" or "png"; ``width_px``/``height_px``: the image size, equal to the intrinsics'.
    * ``frame_id``, ``timestamp_s`` (capture time, sender's clock, s), ``intrinsics``,
      ``camera`` (pose as the sender knows it, or None), ``source``.
    """

    SCHEMA: ClassVar[str] = "activemocap.frame"
    VERSION: ClassVar[int] = 1

    frame_id: int
    timestamp_s: float
    encoding: str
    width_px: int
    height_px: int
    image: bytes = field(repr=False)
    intrinsics: Intrinsics | None = None
    camera: CameraPose | None = None
    source: str = ""

    def __post_init__(self) -> None:
        def check() -> None:
            _set(self, "frame_id", _int("frame_id", self.frame_id, lo=0, hi=MAX_FRAME_ID))
            _set(self, "timestamp_s", _float("timestamp_s", self.timestamp_s))
            encoding = _text("encoding", self.encoding)
            if encoding not in IMAGE_ENCODINGS:
                raise MessageError(f"encoding: expected one of {', '.join(IMAGE_ENCODINGS)}, got {encoding[:32]!r}")
            _set(self, "width_px", _int("width_px", self.width_px, lo=1, hi=65536))
            _set(self, "height_px", _int("height_px", self.height_px, lo=1, hi=65536))
            if not isinstance(self.image, (bytes, bytearray, memoryview)):
                raise MessageError(f"image: expected bytes, got {type(self.image).__name__}")
            image = bytes(self.image)
            if not image:
                raise MessageError("image: empty payload")
            if len(image) > MAX_IMAGE_BYTES:
                raise MessageError(f"image: {len(image)} bytes exceeds the {MAX_IMAGE_BYTES}-byte limit")
            if not image.startswith(IMAGE_ENCODINGS[encoding]):
                raise MessageError(f"image: payload does not start with the {encoding} signature")
            _set(self, "image", image)
            intr = self.intrinsics if self.intrinsics is not None else Intrinsics(self.width_px, self.height_px)
            intr = _intrinsics("intrinsics", intr)
            if (intr.width_px, intr.height_px) != (self.width_px, self.height_px):
                raise MessageError(
                    f"intrinsics: size {intr.width_px}x{intr.height_px} differs from the image's {self.width_px}x{self.height_px}"
                )
            _set(self, "intrinsics", intr)
            if self.camera is not None:
                _set(self, "camera", _camera("camera", self.camera))
            _set(self, "source", _text("source", self.source))

        _wrap_init(self.SCHEMA, check)

    def metadata(self) -> dict:
        return {
            "schema": self.SCHEMA,
            "version": self.VERSION,
            "frame_id": self.frame_id,
            "timestamp_s": self.timestamp_s,
            "encoding": self.encoding,
            "width_px": self.width_px,
            "height_px": self.height_px,
            "intrinsics": _intrinsics_json(self.intrinsics),
            "camera": None if self.camera is None else _camera_json(self.camera),
            "source": self.source,
        }

    def to_sample(self) -> tuple[bytes, bytes]:
        """(payload = image bytes, attachment = UTF-8 JSON metadata) for a Zenoh put."""
        return self.image, _dump_json(self.metadata(), self.SCHEMA)

    @classmethod
    def from_sample(cls, payload: bytes | bytearray | memoryview, attachment: bytes | bytearray | memoryview | None) -> "FrameMsg":
        """Decode a received frame; MessageError naming the field for anything wrong."""
        if attachment is None:
            raise MessageError(f"{cls.SCHEMA}.attachment: missing (the frame metadata travels in the Zenoh attachment)")
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            raise MessageError(f"{cls.SCHEMA}.image: expected bytes, got {type(payload).__name__}")
        if len(payload) > MAX_IMAGE_BYTES:
            raise MessageError(f"{cls.SCHEMA}.image: {len(payload)} bytes exceeds the {MAX_IMAGE_BYTES}-byte limit")
        obj = _parse_json(attachment, MAX_JSON_BYTES, f"{cls.SCHEMA}.attachment")
        if not isinstance(obj, dict):
            raise MessageError(f"{cls.SCHEMA}.attachment: expected a JSON object, got {type(obj).__name__}")
        if obj.get("schema") != cls.SCHEMA:
            raise MessageError(f"{cls.SCHEMA}.schema: expected {cls.SCHEMA!r}, got {str(obj.get('schema'))[:64]!r}")
        version = obj.get("version")
        if isinstance(version, bool) or version != cls.VERSION:
            raise MessageError(f"{cls.SCHEMA}.version: expected {cls.VERSION}, got {str(version)[:32]}")
        names = ("frame_id", "timestamp_s", "encoding", "width_px", "height_px", "intrinsics", "camera", "source")
        _exact_keys(cls.SCHEMA, obj, ("schema", "version") + names)
        try:
            if obj["intrinsics"] is None:
                raise MessageError("intrinsics: must not be null")
            return cls(image=bytes(payload), **{k: obj[k] for k in names})
        except MessageError as exc:
            text = str(exc)
            raise MessageError(text if text.startswith(cls.SCHEMA) else f"{cls.SCHEMA}.{text}") from None


@dataclass(frozen=True, eq=False)
class FusedPoseMsg(_JsonMessage):
    """The daemon's fused 3D pose of one frame: ``joints_m`` (15, 3) NED metres at ``timestamp_s`` (s)."""

    SCHEMA: ClassVar[str] = "activemocap.fused_pose"
    VERSION: ClassVar[int] = 1

    frame_id: int
    timestamp_s: float
    joints_m: np.ndarray = _shaped(NUM_JOINTS, 3)

    def __post_init__(self) -> None:
        def check() -> None:
            _set(self, "frame_id", _int("frame_id", self.frame_id, lo=0, hi=MAX_FRAME_ID))
            _set(self, "timestamp_s", _float("timestamp_s", self.timestamp_s))
            _set(self, "joints_m", _array("joints_m", self.joints_m, (NUM_JOINTS, 3), lo=-1e7, hi=1e7))

        _wrap_init(self.SCHEMA, check)

    def _to_json(self) -> dict:
        return {"frame_id": self.frame_id, "timestamp_s": self.timestamp_s, "joints_m": self.joints_m.tolist()}


@dataclass(frozen=True, eq=False)
class PlanMsg(_JsonMessage):
    """The planner's decision for one frame: every flight candidate, its uncertainty and the choice.

    * ``candidate_names`` (C,); ``positions_m`` (C, N, 3): each candidate's predicted NED positions
      at the N future frames, metres; ``uncertainty`` (C,): the policy's score (lower is better,
      finite; any finite value for an invalid candidate); ``valid`` (C,) booleans (inside the envelope).
    * ``chosen_index``: index of the chosen candidate, or -1 when none was chosen (then hover).
    * ``policy``: the policy's name ("active", "rotation-cw", ...).
    """

    SCHEMA: ClassVar[str] = "activemocap.plan"
    VERSION: ClassVar[int] = 1

    frame_id: int
    timestamp_s: float
    candidate_names: tuple[str, ...]
    positions_m: np.ndarray = _shaped(None, None, 3)
    uncertainty: np.ndarray = _shaped(None)
    valid: np.ndarray = _shaped(None, items="boolean")
    chosen_index: int
    policy: str

    def __post_init__(self) -> None:
        def check() -> None:
            _set(self, "frame_id", _int("frame_id", self.frame_id, lo=0, hi=MAX_FRAME_ID))
            _set(self, "timestamp_s", _float("timestamp_s", self.timestamp_s))
            names = self.candidate_names
            if not isinstance(names, (list, tuple)):
                raise MessageError(f"candidate_names: expected a list of strings, got {type(names).__name__}")
            if len(names) > MAX_CANDIDATES:
                raise MessageError(f"candidate_names: more than {MAX_CANDIDATES} candidates")
            names = tuple(_text(f"candidate_names[{i}]", n) for i, n in enumerate(names))
            count = len(names)
            _set(self, "candidate_names", names)
            _set(self, "positions_m", _array("positions_m", self.positions_m, (count, None, 3), lo=-1e7, hi=1e7))
            _set(self, "uncertainty", _array("uncertainty", self.uncertainty, (count,), lo=-1e300, hi=1e300))
            _set(self, "valid", _array("valid", self.valid, (count,), dtype=bool))
            chosen = _int("chosen_index", self.chosen_index, lo=-1, hi=count - 1)
            if chosen >= 0 and not self.valid[chosen]:
                raise MessageError(f"chosen_index: candidate {chosen} is not valid")
            _set(self, "chosen_index", chosen)
            _set(self, "policy", _text("policy", self.policy))

        _wrap_init(self.SCHEMA, check)

    def _to_json(self) -> dict:
        return {
            "frame_id": self.frame_id,
            "timestamp_s": self.timestamp_s,
            "candidate_names": list(self.candidate_names),
            "positions_m": self.positions_m.tolist(),
            "uncertainty": self.uncertainty.tolist(),
            "valid": self.valid.tolist(),
            "chosen_index": self.chosen_index,
            "policy": self.policy,
        }


@dataclass(frozen=True, eq=False)
class WindowMsg(_JsonMessage):
    """The fusion window behind one decision, for viewers: what was fused, what was forecast, what was commanded.

    * ``times_s`` (F,) and ``joints_m`` (F, 15, 3) NED metres, oldest first: frames 0..``current_index``
      were observed (fused), the rest are the window's forecast frames.
    * ``velocity_m_s`` (3,) NED and ``yaw_rad``: the setpoint the decision commanded (before the envelope).
    """

    SCHEMA: ClassVar[str] = "activemocap.window"
    VERSION: ClassVar[int] = 1

    frame_id: int
    timestamp_s: float
    times_s: np.ndarray = _shaped(None)
    joints_m: np.ndarray = _shaped(None, NUM_JOINTS, 3)
    current_index: int
    velocity_m_s: np.ndarray = _shaped(3)
    yaw_rad: float

    def __post_init__(self) -> None:
        def check() -> None:
            _set(self, "frame_id", _int("frame_id", self.frame_id, lo=0, hi=MAX_FRAME_ID))
            _set(self, "timestamp_s", _float("timestamp_s", self.timestamp_s))
            times = _array("times_s", self.times_s, (None,))
            if times.size == 0:
                raise MessageError("times_s: the window has no frames")
            _set(self, "times_s", times)
            _set(self, "joints_m", _array("joints_m", self.joints_m, (times.size, NUM_JOINTS, 3), lo=-1e7, hi=1e7))
            _set(self, "current_index", _int("current_index", self.current_index, lo=0, hi=times.size - 1))
            _set(self, "velocity_m_s", _array("velocity_m_s", self.velocity_m_s, (3,), lo=-1e4, hi=1e4))
            _set(self, "yaw_rad", _float("yaw_rad", self.yaw_rad, lo=-100.0, hi=100.0))

        _wrap_init(self.SCHEMA, check)

    def _to_json(self) -> dict:
        return {"frame_id": self.frame_id, "timestamp_s": self.timestamp_s, "times_s": self.times_s.tolist(),
                "joints_m": self.joints_m.tolist(), "current_index": self.current_index,
                "velocity_m_s": self.velocity_m_s.tolist(), "yaw_rad": self.yaw_rad}


@dataclass(frozen=True, eq=False)
class VehicleMsg(_JsonMessage):
    """The vehicle's state as the daemon sees it: NED ``position_m`` (3,), ``velocity_m_s`` (3,), ``yaw_rad``,
    PX4's ``flight_mode`` name (e.g. "OFFBOARD", "HOLD") and ``armed``, at ``timestamp_s`` (s)."""

    SCHEMA: ClassVar[str] = "activemocap.vehicle"
    VERSION: ClassVar[int] = 1

    timestamp_s: float
    position_m: np.ndarray = _shaped(3)
    velocity_m_s: np.ndarray = _shaped(3)
    yaw_rad: float
    flight_mode: str
    armed: bool

    def __post_init__(self) -> None:
        def check() -> None:
            _set(self, "timestamp_s", _float("timestamp_s", self.timestamp_s))
            _set(self, "position_m", _array("position_m", self.position_m, (3,), lo=-1e7, hi=1e7))
            _set(self, "velocity_m_s", _array("velocity_m_s", self.velocity_m_s, (3,), lo=-1e4, hi=1e4))
            _set(self, "yaw_rad", _float("yaw_rad", self.yaw_rad, lo=-100.0, hi=100.0))
            _set(self, "flight_mode", _text("flight_mode", self.flight_mode))
            _set(self, "armed", _bool("armed", self.armed))

        _wrap_init(self.SCHEMA, check)

    def _to_json(self) -> dict:
        return {
            "timestamp_s": self.timestamp_s,
            "position_m": self.position_m.tolist(),
            "velocity_m_s": self.velocity_m_s.tolist(),
            "yaw_rad": self.yaw_rad,
            "flight_mode": self.flight_mode,
            "armed": self.armed,
        }


@dataclass(frozen=True, eq=False)
class MissionMsg(_JsonMessage):
    """A mission state transition: ``state`` entered from ``previous_state`` because of ``reason``, at ``timestamp_s`` (s)."""

    SCHEMA: ClassVar[str] = "activemocap.mission"
    VERSION: ClassVar[int] = 1

    timestamp_s: float
    state: str
    previous_state: str = ""
    reason: str = ""

    def __post_init__(self) -> None:
        def check() -> None:
            _set(self, "timestamp_s", _float("timestamp_s", self.timestamp_s))
            _set(self, "state", _text("state", self.state, allow_empty=False))
            _set(self, "previous_state", _text("previous_state", self.previous_state))
            _set(self, "reason", _text("reason", self.reason))

        _wrap_init(self.SCHEMA, check)

    def _to_json(self) -> dict:
        return {"timestamp_s": self.timestamp_s, "state": self.state, "previous_state": self.previous_state,
                "reason": self.reason}


@dataclass(frozen=True, eq=False)
class HealthMsg(_JsonMessage):
    """Health counters of one process (``source``: "daemon", "detector", "sim_bridge"), name -> count >= 0.

    Counter names are free-form, by convention ``<what>.<kind>`` such as ``"observation.dropped"``,
    ``"observation.malformed"``, ``"frame.dropped"``.
    """

    SCHEMA: ClassVar[str] = "activemocap.health"
    VERSION: ClassVar[int] = 1

    timestamp_s: float
    source: str
    counters: dict[str, int]

    def __post_init__(self) -> None:
        def check() -> None:
            _set(self, "timestamp_s", _float("timestamp_s", self.timestamp_s))
            _set(self, "source", _text("source", self.source))
            counters = self.counters
            if not isinstance(counters, dict):
                raise MessageError(f"counters: expected an object, got {type(counters).__name__}")
            if len(counters) > MAX_COUNTERS:
                raise MessageError(f"counters: more than {MAX_COUNTERS} counters")
            out = {}
            for key, value in counters.items():
                _text("counters key", key, allow_empty=False)
                out[key] = _int(f"counters[{key!r}]", value, lo=0, hi=2**63 - 1)
            _set(self, "counters", dict(sorted(out.items())))

        _wrap_init(self.SCHEMA, check)

    def _to_json(self) -> dict:
        return {"timestamp_s": self.timestamp_s, "source": self.source, "counters": dict(self.counters)}


@dataclass(frozen=True, eq=False)
class TeamPlanMsg(_JsonMessage):
    """What one drone of a team announces to the others at each decision: where it is and where it will fly.

    The others keep their separation from it (safety envelope, candidate filter) and fold its views
    into their own decisions. Times are on the team's shared clock (NTP-synchronised, docs/messages.md).

    * ``member_id``: the sender's team id (config ``team.id``; its key prefix ends with it).
    * ``timestamp_s``: the decision's time, s; ``position_m`` (3,) NED m and ``velocity_m_s`` (3,) NED m/s:
      the sender's state then.
    * ``times_s`` (M,): strictly increasing, in (timestamp_s, timestamp_s + 60], s; ``positions_m`` (M, 3):
      the chosen candidate's predicted NED positions at those times, m. M = 0: no candidate was chosen,
      the sender holds its position.
    """

    SCHEMA: ClassVar[str] = "activemocap.team_plan"
    VERSION: ClassVar[int] = 1

    member_id: str
    timestamp_s: float
    position_m: np.ndarray = _shaped(3)
    velocity_m_s: np.ndarray = _shaped(3)
    times_s: np.ndarray = _shaped(None)
    positions_m: np.ndarray = _shaped(None, 3)

    def __post_init__(self) -> None:
        def check() -> None:
            problem = member_id_problem(self.member_id)
            if problem:
                raise MessageError(f"member_id: {problem}")
            t0 = _float("timestamp_s", self.timestamp_s)
            _set(self, "timestamp_s", t0)
            _set(self, "position_m", _array("position_m", self.position_m, (3,), lo=-1e7, hi=1e7))
            _set(self, "velocity_m_s", _array("velocity_m_s", self.velocity_m_s, (3,), lo=-1e4, hi=1e4))
            times = _array("times_s", self.times_s, (None,))
            if times.size > MAX_PLAN_STEPS:
                raise MessageError(f"times_s: more than {MAX_PLAN_STEPS} steps")
            if times.size and (times[0] <= t0 or times[-1] > t0 + MAX_PLAN_HORIZON_S):
                raise MessageError(f"times_s: must lie in (timestamp_s, timestamp_s + {MAX_PLAN_HORIZON_S:g}]")
            if np.any(np.diff(times) <= 0):
                raise MessageError("times_s: must be strictly increasing")
            _set(self, "times_s", times)
            _set(self, "positions_m", _array("positions_m", self.positions_m, (times.size, 3), lo=-1e7, hi=1e7))

        _wrap_init(self.SCHEMA, check)

    def _to_json(self) -> dict:
        return {"member_id": self.member_id, "timestamp_s": self.timestamp_s, "position_m": self.position_m.tolist(),
                "velocity_m_s": self.velocity_m_s.tolist(), "times_s": self.times_s.tolist(),
                "positions_m": self.positions_m.tolist()}


@dataclass(frozen=True, eq=False)
class SceneMsg(_JsonMessage):
    """The static obstacles the drone flies among (:class:`core.scene.Scene`, docs/scene.md), for recordings and viewers.

    Published by the daemon with its health while its ``[scene]`` has obstacles, so a recorder or viewer that
    joins late still gets them. NED metres, the vehicle's local frame:

    * ``cylinders`` (K, 4): north, east, radius, height (trees, posts);
    * ``boxes`` (B, 6): north, east, length along the yaw, width across it, yaw (rad, NED), height (buildings, walls);
    * ``no_fly_vertices_ne_m`` (V, 2): the no-fly polygons' north/east vertices one polygon after the other,
      ``no_fly_sizes`` (P,): each polygon's vertex count (>= 3, summing to V);
    * ``ground_d_m``: the down coordinate the cylinders and boxes stand on; ``source``: who sent it.
    """

    SCHEMA: ClassVar[str] = "activemocap.scene"
    VERSION: ClassVar[int] = 1

    timestamp_s: float
    cylinders: np.ndarray = _shaped(None, 4)
    boxes: np.ndarray = _shaped(None, 6)
    no_fly_vertices_ne_m: np.ndarray = _shaped(None, 2)
    no_fly_sizes: tuple[int, ...] = ()
    ground_d_m: float = 0.0
    source: str = ""

    def __post_init__(self) -> None:
        def check() -> None:
            _set(self, "timestamp_s", _float("timestamp_s", self.timestamp_s))
            for name, width, sizes in (("cylinders", 4, (2, 3)), ("boxes", 6, (2, 3, 5))):
                arr = _array(name, getattr(self, name), (None, width), lo=-1e7, hi=1e7)
                if len(arr) > MAX_OBSTACLES:
                    raise MessageError(f"{name}: more than {MAX_OBSTACLES} obstacles")
                if np.any(arr[:, list(sizes)] <= 0):
                    raise MessageError(f"{name}: sizes and heights must be > 0")
                _set(self, name, arr)
            verts = _array("no_fly_vertices_ne_m", self.no_fly_vertices_ne_m, (None, 2), lo=-1e7, hi=1e7)
            sizes = self.no_fly_sizes
            if not isinstance(sizes, (list, tuple)):
                raise MessageError(f"no_fly_sizes: expected a list of integers, got {type(sizes).__name__}")
            if len(sizes) > MAX_OBSTACLES:
                raise MessageError(f"no_fly_sizes: more than {MAX_OBSTACLES} polygons")
            sizes = tuple(_int(f"no_fly_sizes[{i}]", n, lo=3, hi=MAX_OBSTACLES) for i, n in enumerate(sizes))
            if sum(sizes) != len(verts):
                raise MessageError(f"no_fly_sizes: sum to {sum(sizes)}, but there are {len(verts)} vertices")
            _set(self, "no_fly_vertices_ne_m", verts)
            _set(self, "no_fly_sizes", sizes)
            _set(self, "ground_d_m", _float("ground_d_m", self.ground_d_m, lo=-1e7, hi=1e7))
            _set(self, "source", _text("source", self.source))

        _wrap_init(self.SCHEMA, check)

    def _to_json(self) -> dict:
        return {"timestamp_s": self.timestamp_s, "cylinders": self.cylinders.tolist(), "boxes": self.boxes.tolist(),
                "no_fly_vertices_ne_m": self.no_fly_vertices_ne_m.tolist(), "no_fly_sizes": list(self.no_fly_sizes),
                "ground_d_m": self.ground_d_m, "source": self.source}

    @classmethod
    def from_scene(cls, scene, timestamp_s: float, source: str = "") -> "SceneMsg":
        """The message of a :class:`core.scene.Scene`."""
        verts = np.concatenate([np.asarray(p) for p in scene.no_fly]) if scene.no_fly else np.zeros((0, 2))
        return cls(timestamp_s=timestamp_s, cylinders=scene.cylinders, boxes=scene.boxes, no_fly_vertices_ne_m=verts,
                   no_fly_sizes=tuple(len(p) for p in scene.no_fly), ground_d_m=scene.ground_d_m, source=source)

    def to_scene(self):
        """The :class:`core.scene.Scene` it carries."""
        from core.scene import Scene

        ends = np.cumsum((0,) + self.no_fly_sizes)
        polygons = tuple(self.no_fly_vertices_ne_m[a:b] for a, b in zip(ends[:-1], ends[1:]))
        return Scene(cylinders=self.cylinders, boxes=self.boxes, no_fly=polygons, ground_d_m=self.ground_d_m)


JSON_MESSAGES: tuple[type, ...] = (
    ObservationMsg, GroundTruthMsg, FusedPoseMsg, PlanMsg, WindowMsg, VehicleMsg, MissionMsg, HealthMsg,
    TeamPlanMsg, SceneMsg,
)
MESSAGE_TYPES: dict[str, type] = {cls.SCHEMA: cls for cls in JSON_MESSAGES + (FrameMsg,)}
"""Schema name -> message class."""

Message = (ObservationMsg | GroundTruthMsg | FrameMsg | FusedPoseMsg | PlanMsg | WindowMsg | VehicleMsg | MissionMsg
           | HealthMsg | TeamPlanMsg | SceneMsg)


def decode_any(payload: bytes | bytearray | memoryview, attachment: bytes | bytearray | memoryview | None = None) -> Message:
    """Decode a sample of any schema (by its "schema" field, or a frame when an attachment is present), e.g. for a recorder."""
    if attachment is not None:
        return FrameMsg.from_sample(payload, attachment)
    obj = _parse_json(payload, MAX_JSON_BYTES, "message")
    schema = obj.get("schema") if isinstance(obj, dict) else None
    cls = MESSAGE_TYPES.get(schema) if isinstance(schema, str) else None
    if cls is None or cls is FrameMsg:
        raise MessageError(f"message.schema: unknown schema {str(schema)[:64]!r}")
    return cls.decode(payload)


@dataclass(frozen=True)
class Keys:
    """The Zenoh key expressions of one drone, under ``prefix`` (config ``zenoh.key_prefix``)."""

    prefix: str = "activemocap/drone1"

    def __post_init__(self) -> None:
        p = self.prefix
        if not isinstance(p, str) or not p or p.startswith("/") or p.endswith("/") or any(c in p for c in "*$?#"):
            raise ValueError(f"zenoh.key_prefix: {p!r} must be a non-empty key without wildcards or leading/trailing '/'")

    @property
    def observation(self) -> str:
        return f"{self.prefix}/observation"

    @property
    def ground_truth(self) -> str:
        return f"{self.prefix}/ground_truth"

    @property
    def frame(self) -> str:
        return f"{self.prefix}/frame"

    @property
    def fused_pose(self) -> str:
        return f"{self.prefix}/fused_pose"

    @property
    def plan(self) -> str:
        return f"{self.prefix}/plan"

    @property
    def window(self) -> str:
        return f"{self.prefix}/window"

    @property
    def vehicle(self) -> str:
        return f"{self.prefix}/vehicle"

    @property
    def mission(self) -> str:
        return f"{self.prefix}/mission"

    @property
    def health(self) -> str:
        return f"{self.prefix}/health"

    @property
    def scene(self) -> str:
        """The obstacles (:class:`SceneMsg`), published with the daemon's health."""
        return f"{self.prefix}/scene"

    @property
    def team_plan(self) -> str:
        """A team member's :class:`TeamPlanMsg` (``{prefix}/plan`` keeps the viewer's :class:`PlanMsg`)."""
        return f"{self.prefix}/team_plan"

    @property
    def team_observation(self) -> str:
        """A team member's own observations (:class:`ObservationMsg`) with its camera pose in the team's frame."""
        return f"{self.prefix}/team_observation"

    def member(self, member_id: str) -> "Keys":
        """The keys of team member ``member_id``: the same root as this prefix, the id as its last chunk
        (``activemocap/drone1`` -> ``activemocap/drone2``)."""
        problem = member_id_problem(member_id)
        if problem:
            raise ValueError(f"team member id: {problem}")
        root = self.prefix.rpartition("/")[0]
        return Keys(f"{root}/{member_id}" if root else member_id)

    @property
    def all(self) -> str:
        """Wildcard matching every key of this drone (for a recorder or viewer)."""
        return f"{self.prefix}/**"
