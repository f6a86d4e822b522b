"""Read a recording back as messages: ``(key, message)`` in log-time order, as they were recorded.

JSON channels decode with their message class (so a recording is checked as strictly as a live
sample); a frame is rebuilt from its ``foxglove.CompressedImage`` channel (the image bytes) and its
``/metadata`` channel. The derived Foxglove channels are skipped: they carry nothing new.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader

from core.messages import MESSAGE_TYPES, FrameMsg, MessageError

COMPRESSED_IMAGE = "foxglove.CompressedImage"


class RecordingError(ValueError):
    """A file is not a readable recording (not MCAP, truncated, or a message in it is malformed); names the file."""


def _varint(data: bytes, i: int) -> tuple[int, int]:
    out = shift = 0
    while True:
        if i >= len(data):
            raise MessageError("foxglove.CompressedImage: truncated varint")
        b = data[i]
        i += 1
        out |= (b & 0x7F) << shift
        if not b & 0x80:
            return out, i
        shift += 7


def compressed_image_data(data: bytes) -> bytes:
    """The ``data`` field (number 2) of a protobuf-encoded foxglove.CompressedImage (a wire-format walk, no protobuf runtime)."""
    i, image = 0, None
    while i < len(data):
        tag, i = _varint(data, i)
        field, wire = tag >> 3, tag & 7
        if wire == 0:
            _, i = _varint(data, i)
        elif wire == 1:
            i += 8
        elif wire == 5:
            i += 4
        elif wire == 2:
            size, i = _varint(data, i)
            if field == 2:
                image = data[i:i + size]
            i += size
        else:
            raise MessageError(f"foxglove.CompressedImage: unsupported wire type {wire}")
    if image is None:
        raise MessageError("foxglove.CompressedImage: no image data")
    return bytes(image)


def read_messages(path: str | Path) -> Iterator[tuple[str, object]]:
    """Every message of the recording at ``path`` as ``(key, message)``, in log-time order.

    Raises :class:`RecordingError` naming the file (and the topic) for anything unreadable.
    """
    try:
        yield from _read(path)
    except McapError as exc:
        raise RecordingError(f"{path}: not a readable MCAP file ({exc})") from None
    except MessageError as exc:
        raise RecordingError(f"{path}: {exc}") from None


def _read(path: str | Path) -> Iterator[tuple[str, object]]:
    pending_images: dict[tuple[str, int], bytes] = {}
    pending_meta: dict[tuple[str, int], bytes] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            topic = channel.topic
            if schema is None:
                continue
            if schema.name == COMPRESSED_IMAGE and channel.message_encoding == "protobuf":
                pending_images[(topic, message.log_time)] = compressed_image_data(message.data)
            elif channel.message_encoding == "json" and schema.name == FrameMsg.SCHEMA and topic.endswith("/metadata"):
                pending_meta[(topic[: -len("/metadata")], message.log_time)] = message.data
            elif channel.message_encoding == "json" and schema.name in MESSAGE_TYPES:
                yield topic, MESSAGE_TYPES[schema.name].decode(message.data)
                continue
            else:
                continue
            for key in [k for k in pending_images if k in pending_meta]:
                yield key[0], FrameMsg.from_sample(pending_images.pop(key), pending_meta.pop(key))
