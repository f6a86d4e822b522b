"""Messages -> MCAP records: :class:`McapRecorder` (pure: a binary stream in, no threads, no network) and
:class:`BackgroundRecorder` (the same in a writer thread, for the daemon's loop, which only enqueues).

Channels (docs/viewer.md):

* one per key, topic = the Zenoh key (``{prefix}/plan``, ...): our JSON message, schema = the
  message's JSON schema (:mod:`service.recording.schema`), schema name = the message's ``SCHEMA``;
  the frame key's channel is ``foxglove.CompressedImage`` (the JPEG/PNG bytes unchanged) and its
  metadata goes to ``{prefix}/frame/metadata`` (JSON, schema ``activemocap.frame``);
* Foxglove well-known channels derived from them under each key (:mod:`service.recording.wellknown`;
  the obstacles of the latest scene message, the joints they hide, the chosen view)
  and ``{prefix}/tf_static`` (the z-up display frame).

Log and publish times are the message's ``timestamp_s`` (clamped at 0) in nanoseconds, so the
recording's timeline is the flight's: UNIX time in real time, simulated seconds in lockstep.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections import Counter
from pathlib import Path
from typing import BinaryIO

from mcap.writer import CompressionType, Writer

from core.messages import FrameMsg, MessageError, decode_any
from service.recording import wellknown
from service.recording.schema import message_schema_bytes

log = logging.getLogger("activemocap.recording")

PROFILE = "activemocap"
LIBRARY = "activemocap recorder"


def _ns(time_s: float) -> int:
    return max(0, int(round(float(time_s) * 1e9)))


class McapRecorder:
    """Writes messages of one drone (key prefix ``prefix``) to an MCAP stream or file; :meth:`close` finishes it.

    ``write(key, msg)`` records ``msg`` (any :mod:`core.messages` message) received on ``key``;
    ``write_sample(key, payload, attachment)`` decodes a raw Zenoh sample first (MessageError if
    malformed). ``counts``: messages written per topic. Not thread-safe: one writer.
    """

    def __init__(self, out: str | Path | BinaryIO, prefix: str, *, foxglove: bool = True, chunk_size: int = 1 << 20,
                 metadata: dict[str, str] | None = None) -> None:
        self.prefix = prefix
        self.foxglove = foxglove
        self._own = not hasattr(out, "write")
        self.path = Path(out) if self._own else None
        if self._own:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._tmp = self.path.with_name(self.path.name + ".part")
            self._stream = open(self._tmp, "wb")
        else:
            self._stream = out
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        if metadata:
            self._writer.add_metadata("activemocap", {str(k): str(v) for k, v in metadata.items()})
        self._schemas: dict[tuple[str, str], int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: Counter[str] = Counter()
        self.counts: Counter[str] = Counter()
        self._static_written = False
        self._known = wellknown.Known()
        self.closed = False

    # --- registration ------------------------------------------------------------------------
    def _schema_id(self, name: str, encoding: str, data_fn) -> int:
        sid = self._schemas.get((name, encoding))
        if sid is None:
            sid = self._writer.register_schema(name=name, encoding=encoding, data=data_fn())
            self._schemas[(name, encoding)] = sid
        return sid

    def _json_channel(self, topic: str, cls) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schema_id(cls.SCHEMA, "jsonschema", lambda: message_schema_bytes(cls))
            cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self._channels[topic] = cid
        return cid

    def _protobuf_channel(self, topic: str, message) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            schema = type(message).get_schema()
            sid = self._schema_id(schema.name, schema.encoding, lambda: bytes(schema.data))
            cid = self._writer.register_channel(topic=topic, message_encoding=schema.encoding, schema_id=sid)
            self._channels[topic] = cid
        return cid

    def _add(self, topic: str, channel_id: int, time_s: float, data: bytes) -> None:
        ns = _ns(time_s)
        self._writer.add_message(channel_id=channel_id, log_time=ns, publish_time=ns, data=data,
                                 sequence=self._sequence[topic])
        self._sequence[topic] += 1
        self.counts[topic] += 1

    def _add_foxglove(self, topic: str, time_s: float, message) -> None:
        self._add(topic, self._protobuf_channel(topic, message), time_s, message.encode())

    # --- writing -----------------------------------------------------------------------------
    def write(self, key: str, msg) -> None:
        """Record ``msg`` received on ``key`` (and, with ``foxglove``, its well-known derivatives)."""
        if self.closed:
            raise ValueError("recorder: already closed")
        t = float(msg.timestamp_s)
        if self.foxglove and not self._static_written:
            for tf in wellknown.static_transforms(t):
                self._add_foxglove(f"{self.prefix}/tf_static", t, tf)
            self._static_written = True
        if isinstance(msg, FrameMsg):
            self._add_foxglove(key, t, wellknown.compressed_image(msg))
            meta = msg.to_sample()[1]
            self._add(f"{key}/metadata", self._json_channel(f"{key}/metadata", FrameMsg), t, meta)
        else:
            self._add(key, self._json_channel(key, type(msg)), t, msg.encode())
        if self.foxglove:
            self._known.update(msg)
            for topic, derived in wellknown.derived(key, msg, self._known):
                self._add_foxglove(topic, t, derived)

    def write_sample(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        """Decode a raw sample (:func:`core.messages.decode_any`) and record it; MessageError if malformed."""
        self.write(key, decode_any(payload, attachment))

    def close(self) -> Path | None:
        """Finish the file (summary, index) and, for a path, move it into place; returns the path."""
        if self.closed:
            return self.path
        self.closed = True
        self._writer.finish()
        if self._own:
            self._stream.close()
            self._tmp.chmod(0o644)
            self._tmp.replace(self.path)
        return self.path

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_STOP = object()


class BackgroundRecorder:
    """A :class:`McapRecorder` fed through a queue by one writer thread: ``write`` only enqueues (a few microseconds).

    Encoding and compression happen on the thread. A message that cannot be written is counted
    (``failed``) and logged once; nothing raises into the caller. ``close()`` drains and finishes.
    Also accepts raw samples (``write_sample``), decoded on the thread (``malformed`` counts the bad ones).
    """

    def __init__(self, recorder: McapRecorder) -> None:
        self.recorder = recorder
        self.failed = 0
        self.malformed = 0
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="mcap-recorder", daemon=True)
        self._thread.start()

    @property
    def path(self) -> Path | None:
        return self.recorder.path

    def write(self, key: str, msg) -> None:
        self._queue.put((key, msg, None, False))

    def write_sample(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        self._queue.put((key, payload, attachment, True))

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            key, obj, attachment, raw = item
            try:
                if raw:
                    self.recorder.write_sample(key, obj, attachment)
                else:
                    self.recorder.write(key, obj)
            except MessageError as exc:
                self.malformed += 1
                if self.malformed == 1:
                    log.warning("recorder: dropped a malformed sample on %s: %s", key, exc)
            except Exception as exc:  # noqa: BLE001 - recording must never stop a flight
                self.failed += 1
                if self.failed == 1:
                    log.warning("recorder: cannot write a message on %s: %s", key, exc)

    def close(self) -> Path | None:
        """Write what is queued, finish the file; returns its path."""
        if self._thread.is_alive():
            self._queue.put(_STOP)
            self._thread.join()
        try:
            return self.recorder.close()
        except Exception as exc:  # noqa: BLE001
            log.warning("recorder: cannot finish %s: %s", self.recorder.path, exc)
            return None
