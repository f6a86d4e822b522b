"""The daemon records its own flight (``daemon.record_mcap``): its ports, teed into an MCAP recorder.

:class:`RecordingInputs` records every observation the daemon takes in, :class:`RecordingOutputs`
every message it publishes, each on its Zenoh key, through a
:class:`~service.recording.process.ProcessRecorder` (the loop only enqueues; a child process
decodes, derives the Foxglove channels and compresses). The file sits next to the flight log:
``flight_X.csv`` -> ``flight_X.mcap``.
"""

from __future__ import annotations

from pathlib import Path

from core.messages import Keys


def open_flight_recorder(flight_log_path: Path, keys: Keys):
    """An MCAP recorder (in its own process) for the flight whose log is ``flight_log_path`` (same name, ``.mcap``)."""
    from service.recording.process import ProcessRecorder

    path = Path(flight_log_path).with_suffix(".mcap")
    return ProcessRecorder(path, keys.prefix, metadata={"flight_log": str(flight_log_path)})


class RecordingInputs:
    """An input port whose observations are also recorded on ``{prefix}/observation``."""

    def __init__(self, inner, recorder, keys: Keys) -> None:
        self.inner, self.recorder, self.key = inner, recorder, keys.observation

    async def next_observation(self, timeout_s: float):
        msg = await self.inner.next_observation(timeout_s)
        if msg is not None:
            self.recorder.write(self.key, msg)
        return msg

    def counters(self) -> dict[str, int]:
        return self.inner.counters()

    def close(self) -> None:
        self.inner.close()

    def __getattr__(self, name):
        return getattr(self.inner, name)


class RecordingOutputs:
    """An output port whose messages are also recorded, each on ``{prefix}/<kind>``."""

    def __init__(self, inner, recorder, keys: Keys) -> None:
        self.inner, self.recorder, self.keys = inner, recorder, keys

    def publish(self, kind: str, msg) -> None:
        self.inner.publish(kind, msg)
        self.recorder.write(f"{self.keys.prefix}/{kind}", msg)

    def counters(self) -> dict[str, int]:
        out = dict(self.inner.counters())
        out["recording.failed"] = self.recorder.failed
        return out

    def close(self) -> None:
        self.inner.close()

    def __getattr__(self, name):
        return getattr(self.inner, name)
