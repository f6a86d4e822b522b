"""A recorder in its own process, so that recording costs the daemon's event loop (and its GIL) almost nothing.

:class:`ProcessRecorder`: ``write(key, msg)`` / ``write_sample(key, payload, attachment)`` only
enqueue (a microsecond or so); a sender thread turns each message into its Zenoh sample (the
published messages are already encoded: :meth:`core.messages._JsonMessage.encode` keeps its
bytes) and pipes it to a child process, which decodes it as a subscriber would and writes the MCAP
(:class:`~service.recording.mcap_file.McapRecorder`, with the Foxglove channels). Measured in
benchmarks/loop.py (docs/viewer.md): the thread in the daemon's process did 1.5 ms of work per
frame at the median and 14 ms at the p99 (chunk compression), and held the GIL against the
event loop; in a child process that work leaves the daemon.

The child ignores SIGINT and SIGTERM (a Ctrl-C or systemd's stop reaches the whole process group)
and finishes the file when the pipe closes, also when the daemon dies. A failure to send is
counted (``failed``) and logged once, never raised into the caller.
"""

from __future__ import annotations

import logging
import multiprocessing
import queue
import struct
import threading
from pathlib import Path

log = logging.getLogger("activemocap.recording")

_HEADER = struct.Struct("<IIi")
"""Key length, payload length, attachment length (-1: none)."""
_STOP = object()


def pack_sample(key: str, payload: bytes, attachment: bytes | None) -> bytes:
    k = key.encode("utf-8")
    return b"".join((_HEADER.pack(len(k), len(payload), -1 if attachment is None else len(attachment)), k, payload,
                     attachment or b""))


def unpack_sample(data: bytes) -> tuple[str, bytes, bytes | None]:
    nk, np_, na = _HEADER.unpack_from(data)
    o = _HEADER.size
    key = data[o:o + nk].decode("utf-8")
    o += nk
    payload = data[o:o + np_]
    o += np_
    return key, payload, (None if na < 0 else data[o:o + na])


def _child(conn, path: str, prefix: str, metadata: dict | None, done) -> None:
    import signal

    from core.messages import MessageError
    from service.recording.mcap_file import McapRecorder

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    malformed = 0
    recorder = McapRecorder(path, prefix, metadata=metadata)
    try:
        while True:
            try:
                data = conn.recv_bytes()
            except (EOFError, OSError):
                break
            if not data:
                break
            try:
                recorder.write_sample(*unpack_sample(data))
            except MessageError:
                malformed += 1
    finally:
        recorder.close()
        done.send((sum(recorder.counts.values()), malformed))


class ProcessRecorder:
    """Records into ``path`` (MCAP) in a child process; see the module docstring. ``close()`` finishes the file."""

    def __init__(self, path: str | Path, prefix: str, *, metadata: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        self.failed = 0
        self.malformed = 0
        self.written = 0
        ctx = multiprocessing.get_context("spawn")
        recv, self._send = ctx.Pipe(duplex=False)
        self._done_recv, done_send = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_child, args=(recv, str(self.path), prefix, metadata, done_send),
                                 name="mcap-recorder", daemon=True)
        self._proc.start()
        recv.close()
        done_send.close()
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="mcap-recorder-sender", daemon=True)
        self._thread.start()

    def write(self, key: str, msg) -> None:
        self._queue.put((key, msg))

    def write_sample(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        self._queue.put((key, (payload, attachment)))

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            self._send_one(*item)

    def _send_one(self, key: str, obj) -> None:
        try:
            payload, attachment = obj if isinstance(obj, tuple) else obj.to_sample()
            self._send.send_bytes(pack_sample(key, payload, attachment))
        except Exception as exc:  # noqa: BLE001 - recording must never stop a flight
            self.failed += 1
            if self.failed == 1:
                log.warning("recorder: cannot record a message on %s: %s", key, exc)

    @property
    def pid(self) -> int | None:
        """The recording process's id."""
        return self._proc.pid

    def close(self, timeout_s: float = 60.0) -> Path | None:
        """Send what is queued, let the child finish the file; returns its path (None when it did not finish)."""
        if self._thread.is_alive():
            self._queue.put(_STOP)
            self._thread.join()
        try:
            self._send.send_bytes(b"")
        except OSError:
            pass
        self._send.close()
        finished = False
        if self._done_recv.poll(timeout_s):
            try:
                self.written, self.malformed = self._done_recv.recv()
                finished = True
            except EOFError:
                pass
        self._proc.join(5.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()
        if not finished:
            log.warning("recorder: %s was not finished (the recording process ended with %s)", self.path, self._proc.exitcode)
            return None
        if self.malformed:
            log.warning("recorder: %d malformed samples were not recorded in %s", self.malformed, self.path)
        return self.path
