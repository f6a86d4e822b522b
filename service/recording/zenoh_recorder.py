"""The thin Zenoh layer of the recorder: every sample on ``{prefix}/**`` into a background or process recorder.

Unlike the daemon's newest-only inputs, a recording keeps every sample: Zenoh's handler thread
copies the bytes into the recorder's queue and returns; the writer thread decodes and writes.
"""

from __future__ import annotations

import threading
from collections import Counter

from core.messages import Keys
from core.zenoh_io import undeclare_quietly


class ZenohRecorder:
    """Records every sample under ``keys.all`` from ``session`` until :meth:`close` (which finishes the file)."""

    def __init__(self, session, keys: Keys, recorder) -> None:
        """``recorder``: a :class:`~service.recording.mcap_file.BackgroundRecorder` or
        :class:`~service.recording.process.ProcessRecorder` (anything with ``write_sample`` and ``close``)."""
        self.keys = keys
        self.recorder = recorder
        self.received: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._subscriber = session.declare_subscriber(keys.all, self._on_sample)

    def _on_sample(self, sample) -> None:
        key = str(sample.key_expr)
        attachment = sample.attachment
        self.recorder.write_sample(key, sample.payload.to_bytes(), None if attachment is None else attachment.to_bytes())
        with self._lock:
            self.received[key] += 1

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.received.values())

    def close(self):
        """Stop subscribing, write what is queued, finish the file; returns its path."""
        undeclare_quietly(self._subscriber)
        self._subscriber = None
        return self.recorder.close()
