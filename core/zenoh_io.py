"""Zenoh sessions with explicit endpoints, and the bridge from Zenoh's threads into asyncio.

Zenoh's Python API has no asyncio: a subscriber's handler runs on one of Zenoh's own threads.
:func:`subscribe` hands each sample to the event loop with ``loop.call_soon_threadsafe`` into a
:class:`NewestMailbox`, which keeps only the latest sample and counts the ones a slow consumer
never saw. :class:`MessageSubscription` decodes and validates each sample on arrival, on Zenoh's
thread, so only a well-formed message can replace the newest one: a flood of junk on a key
cannot starve the consumer of the real messages. Malformed samples are counted (in all and per
sender, from the sample's source info, which every :class:`Publisher` sets) and dropped with a
rate-limited warning naming the key.

Sessions never use multicast scouting: every endpoint is explicit (loopback by default). For
TLS/mTLS, user-password authentication and access control, ``zenoh.config_file`` names a Zenoh
JSON5 config that is passed through whole (:func:`load_config_file`); the endpoint keys are then
not applied (docs/messages.md shows a config that lets only the bridge publish observations and
only the daemon publish plans).
Gossip, which runs only over links already established, is on by default so that peers
connected to the same hub find each other; a router (``mode="router"``) forwards between
the peers and clients connected to it, which is what ``activemocap sim`` runs.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from core.messages import Keys, Message, MessageError

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
MODES = ("peer", "client", "router")

T = TypeVar("T")


class ZenohError(RuntimeError):
    """A session could not be opened (bad endpoint, port in use, nothing to connect to)."""


def _check_endpoints(name: str, endpoints: Sequence[str]) -> list[str]:
    if isinstance(endpoints, str):
        endpoints = [endpoints]
    out = []
    for ep in endpoints:
        if not isinstance(ep, str) or "/" not in ep or ep.split("/", 1)[0] not in ("tcp", "udp", "tls", "quic", "unixsock-stream", "ws"):
            raise ZenohError(f"zenoh.{name}: {ep!r} is not an endpoint like 'tcp/127.0.0.1:7447'")
        out.append(ep)
    return out


def make_config(listen: Sequence[str] = (), connect: Sequence[str] = (), mode: str = "peer", *, gossip: bool = True):
    """A ``zenoh.Config`` with exactly these endpoints, multicast scouting off."""
    import zenoh

    if mode not in MODES:
        raise ZenohError(f"zenoh.mode: {mode!r} is not one of {', '.join(MODES)}")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("listen/endpoints", json.dumps(_check_endpoints("listen", listen)))
    cfg.insert_json5("connect/endpoints", json.dumps(_check_endpoints("connect", connect)))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", json.dumps(bool(gossip)))
    return cfg


def load_config_file(path) -> Any:
    """The ``zenoh.Config`` of a Zenoh JSON5 config file, whole; :class:`ZenohError` naming the file otherwise."""
    import zenoh
    from pathlib import Path

    p = Path(path)
    if not p.is_file():
        raise ZenohError(f"zenoh.config_file {p}: {'is a folder' if p.is_dir() else 'not found'}")
    try:
        return zenoh.Config.from_file(str(p))
    except Exception as exc:  # noqa: BLE001 - zenoh's ZError: a JSON5 syntax or schema error
        text = " ".join(str(exc).split())
        raise ZenohError(f"zenoh.config_file {p}: not a valid Zenoh config: {text[:300]}") from None


def open_session(listen: Sequence[str] = (), connect: Sequence[str] = (), mode: str = "peer", *, gossip: bool = True,
                 config_file: str = ""):
    """Open a Zenoh session listening on / connecting to the given endpoints (e.g. ``"tcp/127.0.0.1:7447"``),
    or, with ``config_file``, exactly as that Zenoh JSON5 config says (the other arguments are not used).

    Raises :class:`ZenohError` with the endpoints (or the file) named when Zenoh refuses (port in use,
    bad address, bad certificate). A peer's ``connect`` endpoints need not be up yet: Zenoh keeps
    retrying them in the background.
    """
    import zenoh

    cfg = load_config_file(config_file) if config_file else make_config(listen, connect, mode, gossip=gossip)
    try:
        return zenoh.open(cfg)
    except Exception as exc:  # zenoh raises its own ZError, not exported uniformly across versions
        text = " ".join(str(exc).split())
        if config_file:
            raise ZenohError(f"zenoh.config_file {config_file}: cannot open the session: {text[:300]}") from None
        raise ZenohError(f"zenoh: cannot open a {mode} session (listen={list(listen)}, connect={list(connect)}): {text}") from None


def open_session_from_config(cfg, *, listen: Sequence[str] | None = None, connect: Sequence[str] | None = None,
                             mode: str | None = None):
    """A session from the ``[zenoh]`` config table, arguments over it (argument > config > default);
    with ``zenoh.config_file`` set, that file whole."""
    return open_session(
        listen=cfg.resolve("zenoh.listen", None if listen is None else list(listen)),
        connect=cfg.resolve("zenoh.connect", None if connect is None else list(connect)),
        mode=cfg.resolve("zenoh.mode", mode),
        gossip=cfg.get_key("zenoh.gossip"),
        config_file=cfg.get_key("zenoh.config_file"),
    )


def keys_from_config(cfg) -> Keys:
    """The key expressions under ``zenoh.key_prefix``."""
    return Keys(cfg.get_key("zenoh.key_prefix"))


UNKNOWN_SOURCE = "unknown"
OTHER_SOURCES = "other"
MAX_SOURCES_COUNTED = 16
"""Distinct senders counted by name per subscription; further ones share :data:`OTHER_SOURCES` (bounded memory)."""
WARN_INTERVAL_S = 10.0
"""A subscription logs at most one malformed-sample warning per this, seconds (with the count since the last)."""


@dataclass(frozen=True)
class Received:
    """One raw sample: its key, payload and attachment bytes, when it arrived (``time.time()``, s),
    and who sent it (``source``: the publisher's Zenoh entity id from the sample's source info, or
    :data:`UNKNOWN_SOURCE` when the sender set none)."""

    key: str
    payload: bytes
    attachment: bytes | None
    received_s: float
    source: str = UNKNOWN_SOURCE


def _source_of(sample) -> str:
    try:
        info = sample.source_info
        if info is None or info.source_id is None:
            return UNKNOWN_SOURCE
        gid = info.source_id
        return f"{gid.zid}/{gid.eid}"
    except Exception:  # noqa: BLE001 - source info is informational; older zenoh builds lack it
        return UNKNOWN_SOURCE


def to_received(sample) -> Received:
    """Copy a Zenoh sample's key, bytes and sender into a :class:`Received` (call on Zenoh's thread)."""
    attachment = sample.attachment
    return Received(
        key=str(sample.key_expr),
        payload=sample.payload.to_bytes(),
        attachment=None if attachment is None else attachment.to_bytes(),
        received_s=time.time(),
        source=_source_of(sample),
    )


class IntakeCounts:
    """What arrived on one key, counted on Zenoh's threads (thread-safe): every sample, the malformed
    ones in all and per sender, and the latest error; malformed samples log a rate-limited warning
    naming the key (the first at once, then at most one per :data:`WARN_INTERVAL_S` with the count
    since the previous one), so a flood can neither fill the log nor go unnoticed."""

    def __init__(self, key: str, warn_interval_s: float = WARN_INTERVAL_S) -> None:
        self.key = key
        self.warn_interval_s = float(warn_interval_s)
        self._lock = threading.Lock()
        self.received = 0
        self.malformed = 0
        self.malformed_by_source: dict[str, int] = {}
        self.last_error: str | None = None
        self._last_warning_s = -math.inf
        self._since_warning = 0

    def arrived(self) -> None:
        with self._lock:
            self.received += 1

    def reject(self, source: str, error: str) -> None:
        with self._lock:
            self.malformed += 1
            self.last_error = error
            if source not in self.malformed_by_source and len(self.malformed_by_source) >= MAX_SOURCES_COUNTED:
                source = OTHER_SOURCES
            self.malformed_by_source[source] = self.malformed_by_source.get(source, 0) + 1
            self._since_warning += 1
            now = time.monotonic()
            if now - self._last_warning_s < self.warn_interval_s:
                return
            count, self._since_warning, self._last_warning_s = self._since_warning, 0, now
        log.warning("zenoh %s: dropped %d malformed sample%s (latest from %s): %s", self.key, count,
                    "" if count == 1 else "s", source, error)

    def counters(self, kind: str) -> dict[str, int]:
        """``{kind}.malformed`` and ``{kind}.malformed.from.<source>`` (the health message's names)."""
        with self._lock:
            out = {f"{kind}.malformed": self.malformed}
            out.update({f"{kind}.malformed.from.{src}": n for src, n in self.malformed_by_source.items()})
        return out


def undeclare_quietly(subscriber) -> None:
    """Undeclare a Zenoh subscriber (or nothing for None), whether or not its session is still open."""
    if subscriber is None:
        return
    try:
        subscriber.undeclare()
    except Exception:  # noqa: BLE001 - the session may already be closed
        pass


class _IntakeCounted:
    """``received``, ``malformed`` and ``last_error`` of a subscription, from its ``intake`` (:class:`IntakeCounts`)."""

    intake: IntakeCounts

    @property
    def received(self) -> int:
        """Samples that arrived, well-formed or not."""
        return self.intake.received

    @property
    def malformed(self) -> int:
        return self.intake.malformed

    @property
    def last_error(self) -> str | None:
        return self.intake.last_error


class MailboxClosed(Exception):
    """The mailbox was closed while (or before) waiting on it."""


class _IterateUntilClosed(Generic[T]):
    """``async for`` over ``self.get()`` until the source raises :class:`MailboxClosed`."""

    def __aiter__(self):
        return self

    async def __anext__(self) -> T:
        try:
            return await self.get()  # type: ignore[attr-defined]
        except MailboxClosed:
            raise StopAsyncIteration from None


class NewestMailbox(_IterateUntilClosed[T]):
    """A one-slot mailbox on an event loop: a new item replaces an unread one, which is counted as dropped.

    ``put`` must run on the loop's thread (use ``loop.call_soon_threadsafe(box.put, item)`` from
    others); ``get`` waits for the next item. ``received`` counts every put, ``dropped`` the
    items replaced before anyone read them.
    """

    def __init__(self) -> None:
        self._item: T | None = None
        self._has_item = False
        self._event = asyncio.Event()
        self._closed = False
        self.received = 0
        self.dropped = 0

    def put(self, item: T) -> None:
        if self._closed:
            return
        self.received += 1
        if self._has_item:
            self.dropped += 1
        self._item, self._has_item = item, True
        self._event.set()

    def get_nowait(self) -> T | None:
        """The unread item, or None."""
        if not self._has_item:
            return None
        item, self._item, self._has_item = self._item, None, False
        self._event.clear()
        return item

    async def get(self, timeout_s: float | None = None) -> T:
        """The next unread item; TimeoutError after ``timeout_s``; MailboxClosed once closed."""
        while not self._has_item:
            if self._closed:
                raise MailboxClosed()
            if timeout_s is None:
                await self._event.wait()
            else:
                await asyncio.wait_for(self._event.wait(), timeout_s)
                # On Python 3.11 a cancel that comes as the item arrives is lost inside wait_for (it returns the
                # item and the task runs on as if never cancelled: the daemon's shutdown then waited forever for
                # its observation loop). The task still says it is being cancelled: honour it here. Not
                # asyncio.timeout instead: it schedules the wait differently, and the lockstep episodes, whose
                # order of events within a simulated instant follows the event loop's, would change.
                task = asyncio.current_task()
                if task is not None and task.cancelling():
                    raise asyncio.CancelledError
        item = self.get_nowait()
        return item  # type: ignore[return-value]

    def close(self) -> None:
        self._closed = True
        self._event.set()

    @property
    def closed(self) -> bool:
        return self._closed


class Subscription(_IntakeCounted):
    """A Zenoh subscriber delivering samples into a :class:`NewestMailbox` on ``loop``.

    With ``decode`` (a function of a :class:`Received` that raises ValueError, e.g. MessageError,
    on a malformed sample) each sample is decoded on arrival, on Zenoh's thread, and only a
    well-formed result reaches the mailbox: a flood of junk can never replace the newest good
    message. Malformed samples are counted in ``intake`` (in all and per sender) and dropped.
    Without ``decode`` the mailbox holds the raw :class:`Received`.
    """

    def __init__(self, session, key: str, loop: asyncio.AbstractEventLoop | None = None, decode=None) -> None:
        self.key = key
        self.loop = loop or asyncio.get_running_loop()
        self.mailbox: NewestMailbox = NewestMailbox()
        self.intake = IntakeCounts(key)
        self._decode = decode
        self._subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        # Runs on a Zenoh thread: copy the bytes, validate, hand over to the loop, never raise.
        try:
            item = to_received(sample)
            self.intake.arrived()
            if self._decode is not None:
                try:
                    item = self._decode(item)
                except ValueError as exc:  # MessageError and the other decoders' errors
                    self.intake.reject(item.source, str(exc))
                    return
            self.loop.call_soon_threadsafe(self.mailbox.put, item)
        except RuntimeError:  # the loop is closed: we are shutting down
            pass
        except Exception:  # noqa: BLE001 - a Zenoh callback must not raise
            log.exception("zenoh subscriber %s: handler failed", self.key)

    @property
    def dropped(self) -> int:
        """Well-formed samples replaced by a newer one before anyone read them."""
        return self.mailbox.dropped

    async def get(self, timeout_s: float | None = None):
        return await self.mailbox.get(timeout_s)

    def get_nowait(self):
        return self.mailbox.get_nowait()

    def __aiter__(self):
        return self.mailbox.__aiter__()

    def counters(self, kind: str) -> dict[str, int]:
        """Health counters ``{kind}.received``, ``{kind}.dropped``, ``{kind}.malformed`` and ``{kind}.malformed.from.<sender>``."""
        out = {f"{kind}.received": self.received, f"{kind}.dropped": self.dropped}
        out.update(self.intake.counters(kind))
        return out

    def close(self) -> None:
        """Undeclare the subscriber and wake any waiter with MailboxClosed (idempotent)."""
        undeclare_quietly(self._subscriber)
        self._subscriber = None
        if not self.mailbox.closed:
            try:
                self.loop.call_soon_threadsafe(self.mailbox.close)
            except RuntimeError:
                self.mailbox.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def message_decoder(message_type: type[T]):
    """The ``decode`` of a :class:`Subscription` into ``message_type`` (MessageError on a malformed sample)."""

    def decode(item: Received) -> T:
        return message_type.from_sample(item.payload, item.attachment)

    return decode


class MessageSubscription(Subscription, Generic[T]):
    """A :class:`Subscription` that decodes into ``message_type`` on arrival, counting (not raising on) malformed samples.

    ``get()`` returns the newest well-formed message; ``malformed`` counts the rejected samples
    and ``last_error`` holds the latest :class:`MessageError` text.
    """

    def __init__(self, session, key: str, message_type: type[T], loop: asyncio.AbstractEventLoop | None = None) -> None:
        self.message_type = message_type
        super().__init__(session, key, loop, decode=message_decoder(message_type))


def subscribe(session, key: str, loop: asyncio.AbstractEventLoop | None = None) -> Subscription:
    """Raw newest-only subscription on ``loop`` (default: the running loop)."""
    return Subscription(session, key, loop)


def subscribe_messages(session, key: str, message_type: type[T], loop: asyncio.AbstractEventLoop | None = None) -> MessageSubscription[T]:
    """Decoded newest-only subscription on ``loop`` (default: the running loop)."""
    return MessageSubscription(session, key, message_type, loop)


class BlockingSubscription(_IntakeCounted, Generic[T]):
    """Newest-only subscription for code without an event loop (threads, tests): ``get(timeout_s)`` blocks.

    With ``message_type`` None it yields :class:`Received`; otherwise messages decoded on arrival,
    malformed ones counted and dropped like :class:`Subscription` does.
    """

    def __init__(self, session, key: str, message_type: type[T] | None = None) -> None:
        self.key = key
        self.message_type = message_type
        self._decode = None if message_type is None else message_decoder(message_type)
        self._cond = threading.Condition()
        self._item = None
        self._has_item = False
        self._closed = False
        self.intake = IntakeCounts(key)
        self.dropped = 0
        self._subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        try:
            item = to_received(sample)
            self.intake.arrived()
            if self._decode is not None:
                try:
                    item = self._decode(item)
                except ValueError as exc:
                    self.intake.reject(item.source, str(exc))
                    return
        except Exception:  # noqa: BLE001
            log.exception("zenoh subscriber %s: handler failed", self.key)
            return
        with self._cond:
            if self._closed:
                return
            if self._has_item:
                self.dropped += 1
            self._item, self._has_item = item, True
            self._cond.notify_all()

    def get(self, timeout_s: float | None = None):
        """The next item (decoded when ``message_type`` is set); TimeoutError after ``timeout_s``."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._cond:
            while not self._has_item:
                if self._closed:
                    raise MailboxClosed()
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise TimeoutError(f"zenoh {self.key}: nothing received within {timeout_s} s")
                self._cond.wait(left)
            item, self._item, self._has_item = self._item, None, False
            return item

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        undeclare_quietly(self._subscriber)
        self._subscriber = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Publisher:
    """A declared Zenoh publisher for one key; ``publish(msg)`` sends any message of :mod:`core.messages`."""

    def __init__(self, session, key: str) -> None:
        self.key = key
        self._publisher = session.declare_publisher(key)
        self.sent = 0
        # Each sample carries the publisher's entity id as its source info, so receivers can count per sender.
        import zenoh

        source_info, entity = getattr(zenoh, "SourceInfo", None), getattr(self._publisher, "id", None)
        self._source_info = None if source_info is None or entity is None else (source_info, entity)

    @property
    def has_subscribers(self) -> bool:
        """Whether Zenoh knows of a subscriber matching this key (True when the session cannot tell)."""
        if self._publisher is None:
            return False
        try:
            return bool(self._publisher.matching_status.matching)
        except Exception:  # noqa: BLE001 - matching status is informational only
            return True

    def publish(self, msg: Message) -> None:
        payload, attachment = msg.to_sample()
        self.put(payload, attachment)

    def put(self, payload: bytes, attachment: bytes | None = None) -> None:
        if self._publisher is None:
            raise ZenohError(f"zenoh publisher {self.key}: already closed")
        kwargs = {} if attachment is None else {"attachment": attachment}
        if self._source_info is not None:
            make, entity = self._source_info
            kwargs["source_info"] = make(entity, self.sent)
        self._publisher.put(payload, **kwargs)
        self.sent += 1

    def close(self) -> None:
        if self._publisher is not None:
            try:
                self._publisher.undeclare()
            except Exception:  # noqa: BLE001 - the session may already be closed
                pass
            self._publisher = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def close_quietly(*things: Any) -> None:
    """Close subscriptions, publishers and sessions, in order, ignoring errors (for teardown paths)."""
    for thing in things:
        if thing is None:
            continue
        try:
            thing.close()
        except Exception:  # noqa: BLE001
            log.debug("zenoh: error while closing %r", thing, exc_info=True)


__all__ = [
    "DEFAULT_ENDPOINT", "MODES", "ZenohError", "make_config", "load_config_file", "open_session", "open_session_from_config",
    "keys_from_config", "Received", "to_received", "UNKNOWN_SOURCE", "IntakeCounts", "MailboxClosed", "NewestMailbox", "Subscription", "MessageSubscription",
    "message_decoder", "subscribe", "subscribe_messages", "BlockingSubscription", "Publisher", "close_quietly",
]
