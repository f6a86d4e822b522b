"""Zenoh sessions with explicit endpoints, and the bridge from Zenoh's threads into asyncio.

Zenoh's Python API has no asyncio: a subscriber's handler runs on one of Zenoh's own threads.
:func:`subscribe` hands each sample to the event loop with ``loop.call_soon_threadsafe`` into a
:class:`NewestMailbox`, which keeps only the latest sample and counts the ones a slow consumer
never saw. :class:`MessageSubscription` decodes on the consumer's side (a sample that is
overwritten is never decoded) and counts malformed samples instead of raising.

Sessions never use multicast scouting: every endpoint is explicit (loopback by default).
Gossip, which runs only over links already established, is on by default so that peers
connected to the same hub find each other; a router (``mode="router"``) forwards between
the peers and clients connected to it, which is what ``activemocap sim`` runs.
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from service.messages import Keys, Message, MessageError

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


def open_session(listen: Sequence[str] = (), connect: Sequence[str] = (), mode: str = "peer", *, gossip: bool = True):
    """Open a Zenoh session listening on / connecting to the given endpoints (e.g. ``"tcp/127.0.0.1:7447"``).

    Raises :class:`ZenohError` with the endpoints named when Zenoh refuses (port in use, bad address).
    A peer's ``connect`` endpoints need not be up yet: Zenoh keeps retrying them in the background.
    """
    import zenoh

    cfg = make_config(listen, connect, mode, gossip=gossip)
    try:
        return zenoh.open(cfg)
    except Exception as exc:  # zenoh raises its own ZError, not exported uniformly across versions
        raise ZenohError(f"zenoh: cannot open a {mode} session (listen={list(listen)}, connect={list(connect)}): {exc}") from None


def open_session_from_config(cfg, *, listen: Sequence[str] | None = None, connect: Sequence[str] | None = None,
                             mode: str | None = None):
    """A session from the ``[zenoh]`` config table, arguments over it (argument > config > default)."""
    return open_session(
        listen=cfg.resolve("zenoh.listen", None if listen is None else list(listen)),
        connect=cfg.resolve("zenoh.connect", None if connect is None else list(connect)),
        mode=cfg.resolve("zenoh.mode", mode),
        gossip=cfg.get_key("zenoh.gossip"),
    )


def keys_from_config(cfg) -> Keys:
    """The key expressions under ``zenoh.key_prefix``."""
    return Keys(cfg.get_key("zenoh.key_prefix"))


@dataclass(frozen=True)
class Received:
    """One raw sample: its key, payload and attachment bytes, and when it arrived (``time.time()``, s)."""

    key: str
    payload: bytes
    attachment: bytes | None
    received_s: float


def _to_received(sample) -> Received:
    attachment = sample.attachment
    return Received(
        key=str(sample.key_expr),
        payload=sample.payload.to_bytes(),
        attachment=None if attachment is None else attachment.to_bytes(),
        received_s=time.time(),
    )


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
        item = self.get_nowait()
        return item  # type: ignore[return-value]

    def close(self) -> None:
        self._closed = True
        self._event.set()

    @property
    def closed(self) -> bool:
        return self._closed


class Subscription:
    """A Zenoh subscriber delivering raw samples into a :class:`NewestMailbox` on ``loop``."""

    def __init__(self, session, key: str, loop: asyncio.AbstractEventLoop | None = None) -> None:
        self.key = key
        self.loop = loop or asyncio.get_running_loop()
        self.mailbox: NewestMailbox[Received] = NewestMailbox()
        self._subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        # Runs on a Zenoh thread: copy the bytes here, hand over to the loop, never raise.
        try:
            item = _to_received(sample)
            self.loop.call_soon_threadsafe(self.mailbox.put, item)
        except RuntimeError:  # the loop is closed: we are shutting down
            pass
        except Exception:  # noqa: BLE001 - a Zenoh callback must not raise
            log.exception("zenoh subscriber %s: handler failed", self.key)

    @property
    def received(self) -> int:
        return self.mailbox.received

    @property
    def dropped(self) -> int:
        return self.mailbox.dropped

    async def get(self, timeout_s: float | None = None) -> Received:
        return await self.mailbox.get(timeout_s)

    def get_nowait(self) -> Received | None:
        return self.mailbox.get_nowait()

    def __aiter__(self):
        return self.mailbox.__aiter__()

    def close(self) -> None:
        """Undeclare the subscriber and wake any waiter with MailboxClosed (idempotent)."""
        if self._subscriber is not None:
            try:
                self._subscriber.undeclare()
            except Exception:  # noqa: BLE001 - the session may already be closed
                pass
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


class MessageSubscription(_IterateUntilClosed[T]):
    """A :class:`Subscription` that decodes into ``message_type``, counting (not raising on) malformed samples.

    ``get()`` returns the next well-formed message; ``malformed`` counts the rejected samples,
    ``last_error`` holds the latest :class:`MessageError` text, and the first one of each
    subscription is logged as a warning (later ones at debug level, so a flood cannot fill the log).
    """

    def __init__(self, session, key: str, message_type: type[T], loop: asyncio.AbstractEventLoop | None = None) -> None:
        self.message_type = message_type
        self.raw = Subscription(session, key, loop)
        self.malformed = 0
        self.last_error: str | None = None
        self.last_received: Received | None = None

    @property
    def key(self) -> str:
        return self.raw.key

    @property
    def received(self) -> int:
        return self.raw.received

    @property
    def dropped(self) -> int:
        return self.raw.dropped

    def _decode(self, item: Received) -> T | None:
        try:
            msg = self.message_type.from_sample(item.payload, item.attachment)
        except MessageError as exc:
            self.malformed += 1
            self.last_error = str(exc)
            (log.warning if self.malformed == 1 else log.debug)("zenoh %s: dropped a malformed message: %s", self.key, exc)
            return None
        self.last_received = item
        return msg

    async def get(self, timeout_s: float | None = None) -> T:
        """The next well-formed message (TimeoutError after ``timeout_s`` in all; MailboxClosed once closed)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            msg = self._decode(await self.raw.get(left))
            if msg is not None:
                return msg

    def get_nowait(self) -> T | None:
        item = self.raw.get_nowait()
        return None if item is None else self._decode(item)

    def counters(self, kind: str) -> dict[str, int]:
        """Health counters ``{kind}.received``, ``{kind}.dropped``, ``{kind}.malformed``."""
        return {f"{kind}.received": self.received, f"{kind}.dropped": self.dropped, f"{kind}.malformed": self.malformed}

    def close(self) -> None:
        self.raw.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def subscribe(session, key: str, loop: asyncio.AbstractEventLoop | None = None) -> Subscription:
    """Raw newest-only subscription on ``loop`` (default: the running loop)."""
    return Subscription(session, key, loop)


def subscribe_messages(session, key: str, message_type: type[T], loop: asyncio.AbstractEventLoop | None = None) -> MessageSubscription[T]:
    """Decoded newest-only subscription on ``loop`` (default: the running loop)."""
    return MessageSubscription(session, key, message_type, loop)


class BlockingSubscription(Generic[T]):
    """Newest-only subscription for code without an event loop (threads, tests): ``get(timeout_s)`` blocks.

    With ``message_type`` None it yields :class:`Received`; otherwise decoded messages,
    counting malformed ones like :class:`MessageSubscription`.
    """

    def __init__(self, session, key: str, message_type: type[T] | None = None) -> None:
        self.key = key
        self.message_type = message_type
        self._cond = threading.Condition()
        self._item: Received | None = None
        self._closed = False
        self.received = 0
        self.dropped = 0
        self.malformed = 0
        self.last_error: str | None = None
        self._subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        try:
            item = _to_received(sample)
        except Exception:  # noqa: BLE001
            log.exception("zenoh subscriber %s: handler failed", self.key)
            return
        with self._cond:
            if self._closed:
                return
            self.received += 1
            if self._item is not None:
                self.dropped += 1
            self._item = item
            self._cond.notify_all()

    def get(self, timeout_s: float | None = None):
        """The next item (decoded when ``message_type`` is set); TimeoutError after ``timeout_s``."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            with self._cond:
                while self._item is None:
                    if self._closed:
                        raise MailboxClosed()
                    left = None if deadline is None else deadline - time.monotonic()
                    if left is not None and left <= 0:
                        raise TimeoutError(f"zenoh {self.key}: nothing received within {timeout_s} s")
                    self._cond.wait(left)
                item, self._item = self._item, None
            if self.message_type is None:
                return item
            try:
                return self.message_type.from_sample(item.payload, item.attachment)
            except MessageError as exc:
                self.malformed += 1
                self.last_error = str(exc)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self._subscriber is not None:
            try:
                self._subscriber.undeclare()
            except Exception:  # noqa: BLE001
                pass
            self._subscriber = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Publisher:
    """A declared Zenoh publisher for one key; ``publish(msg)`` sends any message of :mod:`service.messages`."""

    def __init__(self, session, key: str) -> None:
        self.key = key
        self._publisher = session.declare_publisher(key)
        self.sent = 0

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
        if attachment is None:
            self._publisher.put(payload)
        else:
            self._publisher.put(payload, attachment=attachment)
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
    "DEFAULT_ENDPOINT", "MODES", "ZenohError", "make_config", "open_session", "open_session_from_config",
    "keys_from_config", "Received", "MailboxClosed", "NewestMailbox", "Subscription", "MessageSubscription",
    "subscribe", "subscribe_messages", "BlockingSubscription", "Publisher", "close_quietly",
]
