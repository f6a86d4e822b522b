"""The daemon's inputs and outputs: one port protocol each, over Zenoh here, in memory for lockstep and tests.

Inputs: :class:`~core.messages.ObservationMsg` (newest only when the planner is slow) and raw
:class:`~core.messages.FrameMsg` (with no detector configured: counted and, if a directory is
set, saved). Malformed samples are counted and dropped by :mod:`core.zenoh_io` (the first of
each kind logged); the port never raises into the loop.

Outputs: fused pose, plan, window, vehicle, mission and health messages. A failed publish is counted
and logged once per kind, never raised.
"""

from __future__ import annotations

import asyncio
import logging
from collections import Counter
from pathlib import Path
from typing import Protocol

from core.messages import FrameMsg, Keys, ObservationMsg

log = logging.getLogger("activemocap.io")


class InputPort(Protocol):
    async def next_observation(self, timeout_s: float) -> ObservationMsg | None: ...
    def counters(self) -> dict[str, int]: ...
    def close(self) -> None: ...


class OutputPort(Protocol):
    def publish(self, kind: str, msg) -> None: ...
    def counters(self) -> dict[str, int]: ...
    def close(self) -> None: ...


class MemoryInputs:
    """In-process newest-only observation input (lockstep, tests): ``put(msg)`` from the producer."""

    def __init__(self) -> None:
        from core.zenoh_io import NewestMailbox

        self.box: NewestMailbox[ObservationMsg] = NewestMailbox()

    def put(self, msg: ObservationMsg) -> None:
        self.box.put(msg)

    async def next_observation(self, timeout_s: float) -> ObservationMsg | None:
        from core.zenoh_io import MailboxClosed

        try:
            return await self.box.get(timeout_s)
        except (asyncio.TimeoutError, TimeoutError, MailboxClosed):
            return None

    def counters(self) -> dict[str, int]:
        return {"observation.received": self.box.received, "observation.dropped": self.box.dropped,
                "observation.malformed": 0}

    def close(self) -> None:
        self.box.close()


class MemoryOutputs:
    """Keeps the last ``keep`` messages of each kind (lockstep, tests)."""

    def __init__(self, keep: int = 1000) -> None:
        self.keep = keep
        self.messages: dict[str, list] = {}
        self._count: Counter[str] = Counter()

    def publish(self, kind: str, msg) -> None:
        box = self.messages.setdefault(kind, [])
        box.append(msg)
        if len(box) > self.keep:
            del box[: len(box) - self.keep]
        self._count[f"published.{kind}"] += 1

    def counters(self) -> dict[str, int]:
        return dict(self._count)

    def close(self) -> None:
        pass


class ZenohPorts:
    """Zenoh session + subscriptions + publishers of the daemon (both ports in one object)."""

    KINDS = ("fused_pose", "plan", "window", "vehicle", "mission", "health")

    def __init__(self, session, keys: Keys, frames_dir: str = "") -> None:
        from core.zenoh_io import Publisher, subscribe_messages

        self.session = session
        self.keys = keys
        self.observations = subscribe_messages(session, keys.observation, ObservationMsg)
        self.frames = subscribe_messages(session, keys.frame, FrameMsg)
        self.publishers = {kind: Publisher(session, getattr(keys, kind)) for kind in self.KINDS}
        self.frames_dir = Path(frames_dir) if frames_dir else None
        if self.frames_dir is not None:
            self.frames_dir.mkdir(parents=True, exist_ok=True)
        self.frames_recorded = 0
        self._publish_errors: Counter[str] = Counter()
        self._frame_task: asyncio.Task | None = None

    @classmethod
    def open(cls, zenoh_settings, frames_dir: str = "") -> "ZenohPorts":
        from core.zenoh_io import open_session

        z = zenoh_settings
        session = open_session(listen=list(z.listen), connect=list(z.connect), mode=z.mode, gossip=z.gossip,
                               config_file=z.config_file)
        return cls(session, Keys(z.key_prefix), frames_dir)

    def start(self) -> None:
        """Start the raw-frame recorder task (needs the running loop)."""
        self._frame_task = asyncio.create_task(self._record_frames(), name="frames")

    async def _record_frames(self) -> None:
        from core.zenoh_io import MailboxClosed

        while True:
            try:
                frame = await self.frames.get()
            except MailboxClosed:
                return
            self.frames_recorded += 1
            if self.frames_dir is not None:
                path = self.frames_dir / f"frame_{frame.frame_id:08d}.{'jpg' if frame.encoding == 'jpeg' else frame.encoding}"
                tmp = path.with_suffix(path.suffix + ".tmp")
                try:
                    tmp.write_bytes(frame.image)
                    tmp.replace(path)
                except OSError as exc:
                    self._publish_errors["frames.save_failed"] += 1
                    if self._publish_errors["frames.save_failed"] == 1:
                        log.warning("cannot save raw frame to %s: %s", path, exc)

    async def next_observation(self, timeout_s: float) -> ObservationMsg | None:
        from core.zenoh_io import MailboxClosed

        try:
            return await self.observations.get(timeout_s)
        except (asyncio.TimeoutError, TimeoutError, MailboxClosed):
            return None

    def publish(self, kind: str, msg) -> None:
        try:
            self.publishers[kind].publish(msg)
        except Exception as exc:  # noqa: BLE001 - an output must never stop the loop
            self._publish_errors[f"published.{kind}.failed"] += 1
            if self._publish_errors[f"published.{kind}.failed"] == 1:
                log.warning("zenoh publish %s failed: %s", kind, exc)

    def counters(self) -> dict[str, int]:
        out = {}
        out.update(self.observations.counters("observation"))
        out.update(self.frames.counters("frame"))
        out["frame.recorded"] = self.frames_recorded
        out.update({f"published.{k}": p.sent for k, p in self.publishers.items()})
        out.update(self._publish_errors)
        return out

    def close(self) -> None:
        from core.zenoh_io import close_quietly

        if self._frame_task is not None:
            self._frame_task.cancel()
        close_quietly(self.observations, self.frames, *self.publishers.values(), self.session)
