"""The daemon's inputs and outputs: one port protocol each, over Zenoh here, in memory for lockstep and tests.

Inputs: :class:`~core.messages.ObservationMsg` (newest only when the planner is slow) and raw
:class:`~core.messages.FrameMsg` (with no detector configured: counted and, if a directory is
set, saved). Malformed samples are counted and dropped by :mod:`core.zenoh_io` (the first of
each kind logged); the port never raises into the loop.

Outputs: fused pose, plan, window, vehicle, mission and health messages. A failed publish is counted
and logged once per kind, never raised.

A team (config ``[team]``): the input port also holds the raw samples of the other members' keys
(``team_samples()``: (key, payload, received_s), read by :class:`~service.daemon.teamlink.TeamLink`,
which decodes and counts them), and the output port publishes ``team_observation`` and ``team_plan``
too. :class:`MemoryBus` joins the in-memory ports of several daemons in one process, keyed as over
Zenoh (lockstep teams).
"""

from __future__ import annotations

import asyncio
import logging
from collections import Counter, deque
from pathlib import Path
from typing import Protocol

from core.messages import FrameMsg, Keys, ObservationMsg

log = logging.getLogger("activemocap.io")


class InputPort(Protocol):
    async def next_observation(self, timeout_s: float) -> ObservationMsg | None: ...
    def counters(self) -> dict[str, int]: ...
    def close(self) -> None: ...
    # A team's port also has: def team_samples(self) -> list[tuple[str, bytes, float]]


TEAM_SAMPLES_HELD = 1024
"""Raw team samples a port holds until the daemon takes them (the oldest are dropped first, counted)."""


class TeamSamples:
    """A bounded buffer of raw team samples ``(key, payload, received_s)``; safe to fill from another thread."""

    def __init__(self, held: int = TEAM_SAMPLES_HELD) -> None:
        self._box: deque[tuple[str, bytes, float]] = deque(maxlen=int(held))
        self.received = 0
        self.dropped = 0

    def put(self, key: str, payload: bytes, received_s: float) -> None:
        if len(self._box) == self._box.maxlen:
            self.dropped += 1
        self._box.append((key, payload, float(received_s)))
        self.received += 1

    def take(self) -> list[tuple[str, bytes, float]]:
        out = []
        while True:
            try:
                out.append(self._box.popleft())
            except IndexError:
                return out

    def counters(self) -> dict[str, int]:
        return {"team.samples.received": self.received, "team.samples.dropped": self.dropped}


class OutputPort(Protocol):
    def publish(self, kind: str, msg) -> None: ...
    def counters(self) -> dict[str, int]: ...
    def close(self) -> None: ...


class MemoryInputs:
    """In-process newest-only observation input (lockstep, tests): ``put(msg)`` from the producer."""

    def __init__(self) -> None:
        from core.zenoh_io import NewestMailbox

        self.box: NewestMailbox[ObservationMsg] = NewestMailbox()
        self.team: TeamSamples | None = None
        """A team's raw samples (:meth:`put_team`); None until the first arrives."""

    def put(self, msg: ObservationMsg) -> None:
        self.box.put(msg)

    def put_team(self, key: str, payload: bytes, received_s: float) -> None:
        """One raw sample of another member's key (a :class:`MemoryBus` delivers them)."""
        if self.team is None:
            self.team = TeamSamples()
        self.team.put(key, payload, received_s)

    def team_samples(self) -> list[tuple[str, bytes, float]]:
        return [] if self.team is None else self.team.take()

    async def next_observation(self, timeout_s: float) -> ObservationMsg | None:
        from core.zenoh_io import MailboxClosed

        try:
            return await self.box.get(timeout_s)
        except (asyncio.TimeoutError, TimeoutError, MailboxClosed):
            return None

    def counters(self) -> dict[str, int]:
        out = {"observation.received": self.box.received, "observation.dropped": self.box.dropped,
               "observation.malformed": 0}
        if self.team is not None:
            out.update(self.team.counters())
        return out

    def close(self) -> None:
        self.box.close()


class MemoryBus:
    """Zenoh's role between the in-memory ports of several daemons in one process: a sample put on a key
    goes, encoded, to every port subscribed to that exact key, stamped with ``clock.now_s()`` on arrival."""

    def __init__(self, clock) -> None:
        self.clock = clock
        self._subscribers: dict[str, list] = {}
        self.sent = 0
        self.down: set[str] = set()
        """Key prefixes whose samples are lost (a member whose link is down, in tests)."""

    def subscribe(self, keys, inputs: "MemoryInputs") -> None:
        """Deliver every sample on ``keys`` to ``inputs.put_team``."""
        for key in keys:
            self._subscribers.setdefault(key, []).append(inputs)

    def put(self, key: str, payload: bytes) -> None:
        if any(key.startswith(prefix + "/") for prefix in self.down):
            return
        now = self.clock.now_s()
        for inputs in self._subscribers.get(key, ()):
            inputs.put_team(key, payload, now)
        self.sent += 1


class MemoryOutputs:
    """Keeps the last ``keep`` messages of each kind (lockstep, tests); with a ``bus`` (a team), the kinds
    the other members read (:data:`TEAM_KINDS`) also go on it under ``keys``."""

    def __init__(self, keep: int = 1000, bus: MemoryBus | None = None, keys: Keys | None = None) -> None:
        if (bus is None) != (keys is None):
            raise ValueError("MemoryOutputs: give both bus and keys, or neither")
        self.keep = keep
        self.bus = bus
        self.keys = keys
        self.messages: dict[str, list] = {}
        self._count: Counter[str] = Counter()

    def publish(self, kind: str, msg) -> None:
        if self.bus is not None and kind in TEAM_KINDS:
            self.bus.put(getattr(self.keys, kind), msg.encode())
        box = self.messages.setdefault(kind, [])
        box.append(msg)
        if len(box) > self.keep:
            del box[: len(box) - self.keep]
        self._count[f"published.{kind}"] += 1

    def counters(self) -> dict[str, int]:
        return dict(self._count)

    def close(self) -> None:
        pass


TEAM_KINDS = ("team_observation", "team_plan", "vehicle", "mission")
"""The outputs a team's other members read."""


class ZenohPorts:
    """Zenoh session + subscriptions + publishers of the daemon (both ports in one object).

    ``team_keys``: a team's other members' keys to take raw samples of (:meth:`team_samples`);
    with them, ``team_observation`` and ``team_plan`` are published too."""

    KINDS = ("fused_pose", "plan", "window", "vehicle", "mission", "health", "scene")

    def __init__(self, session, keys: Keys, frames_dir: str = "", team_keys: tuple[str, ...] = ()) -> None:
        from core.zenoh_io import Publisher, subscribe_messages

        self.session = session
        self.keys = keys
        self.observations = subscribe_messages(session, keys.observation, ObservationMsg)
        self.frames = subscribe_messages(session, keys.frame, FrameMsg)
        kinds = self.KINDS + (("team_observation", "team_plan") if team_keys else ())
        self.publishers = {kind: Publisher(session, getattr(keys, kind)) for kind in kinds}
        self.team = TeamSamples() if team_keys else None
        self._team_subscribers = [session.declare_subscriber(key, self._on_team_sample) for key in team_keys]
        self.frames_dir = Path(frames_dir) if frames_dir else None
        if self.frames_dir is not None:
            self.frames_dir.mkdir(parents=True, exist_ok=True)
        self.frames_recorded = 0
        self._publish_errors: Counter[str] = Counter()
        self._frame_task: asyncio.Task | None = None

    @classmethod
    def open(cls, zenoh_settings, frames_dir: str = "", team_keys: tuple[str, ...] = ()) -> "ZenohPorts":
        from core.zenoh_io import open_session

        z = zenoh_settings
        session = open_session(listen=list(z.listen), connect=list(z.connect), mode=z.mode, gossip=z.gossip,
                               config_file=z.config_file)
        return cls(session, Keys(z.key_prefix), frames_dir, team_keys)

    def _on_team_sample(self, sample) -> None:
        # A Zenoh thread: copy the bytes into the bounded buffer; the loop decodes them. Never raises.
        from core.zenoh_io import to_received

        try:
            item = to_received(sample)
            self.team.put(item.key, item.payload, item.received_s)
        except Exception:  # noqa: BLE001 - a Zenoh callback must not raise
            log.exception("zenoh team subscriber: handler failed")

    def team_samples(self) -> list[tuple[str, bytes, float]]:
        return [] if self.team is None else self.team.take()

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
        if self.team is not None:
            out.update(self.team.counters())
        out.update({f"published.{k}": p.sent for k, p in self.publishers.items()})
        out.update(self._publish_errors)
        return out

    def close(self) -> None:
        from core.zenoh_io import close_quietly, undeclare_quietly

        if self._frame_task is not None:
            self._frame_task.cancel()
        for subscriber in self._team_subscribers:
            undeclare_quietly(subscriber)
        close_quietly(self.observations, self.frames, *self.publishers.values(), self.session)
