"""The Zenoh helpers: newest-only mailbox semantics, and real loopback sessions with explicit endpoints."""

from __future__ import annotations

import asyncio
import json
import time

import numpy as np
import pytest

from core.messages import FrameMsg, HealthMsg, Keys, MessageError, ObservationMsg
from core.zenoh_io import (
    BlockingSubscription,
    MailboxClosed,
    NewestMailbox,
    Publisher,
    ZenohError,
    close_quietly,
    make_config,
    open_session,
    subscribe,
    subscribe_messages,
)


def test_mailbox_keeps_newest_and_counts_drops():
    async def main():
        box: NewestMailbox[int] = NewestMailbox()
        assert box.get_nowait() is None
        for i in range(5):
            box.put(i)
        assert (box.received, box.dropped) == (5, 4)
        assert await box.get() == 4
        assert box.get_nowait() is None
        with pytest.raises((asyncio.TimeoutError, TimeoutError)):
            await box.get(timeout_s=0.01)
        box.put(7)
        assert await box.get() == 7
        assert box.dropped == 4
        waiter = asyncio.create_task(box.get())
        await asyncio.sleep(0)
        box.close()
        with pytest.raises(MailboxClosed):
            await waiter
        box.put(8)
        assert box.received == 6
        items = [x async for x in box]
        assert items == []

    asyncio.run(main())


def test_mailbox_fed_from_another_thread():
    import threading

    async def main():
        loop = asyncio.get_running_loop()
        box: NewestMailbox[int] = NewestMailbox()

        def producer():
            for i in range(100):
                loop.call_soon_threadsafe(box.put, i)

        t = threading.Thread(target=producer)
        t.start()
        t.join()
        await asyncio.sleep(0.05)
        assert box.received == 100 and box.dropped == 99
        assert await box.get() == 99

    asyncio.run(main())


def test_config_is_explicit_and_rejects_bad_endpoints():
    cfg = make_config(["tcp/127.0.0.1:1"], ["tcp/127.0.0.1:2"], "peer")
    assert "false" in cfg.get_json("scouting/multicast/enabled")
    assert "tcp/127.0.0.1:1" in cfg.get_json("listen/endpoints")
    with pytest.raises(ZenohError, match="zenoh.connect"):
        make_config([], ["127.0.0.1:7447"])
    with pytest.raises(ZenohError, match="zenoh.mode"):
        make_config([], [], "broker")


@pytest.fixture
def zenoh_pair(tcp_port):
    """A router listening on a free loopback port and a peer connected to it; both closed after the test."""
    endpoint = f"tcp/127.0.0.1:{tcp_port}"
    router = open_session(listen=[endpoint], mode="router")
    peer = open_session(connect=[endpoint], mode="peer")
    yield router, peer, endpoint
    close_quietly(peer, router)


def _obs(i: int) -> ObservationMsg:
    return ObservationMsg(i, 0.2 * i, np.full((15, 2), float(i)), np.ones(15), np.zeros((15, 3)), np.ones(15), source="t")


def _wait_until(pred, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while not pred() and time.monotonic() < deadline:
        time.sleep(0.01)
    return pred()


async def _until_matched(pub, timeout_s: float = 10.0) -> None:
    for _ in range(int(timeout_s / 0.01)):
        if pub.has_subscribers:
            return
        await asyncio.sleep(0.01)
    raise AssertionError(f"no subscriber reached {pub.key}")


@pytest.mark.network
def test_port_in_use_is_a_clear_error(zenoh_pair):
    _, _, endpoint = zenoh_pair
    with pytest.raises(ZenohError, match=endpoint.split(":")[-1]):
        open_session(listen=[endpoint], mode="router")


@pytest.mark.network
def test_messages_over_real_zenoh_newest_only_with_malformed_counted(zenoh_pair):
    router, peer, _ = zenoh_pair
    keys = Keys("test/drone")

    async def main():
        sub = subscribe_messages(peer, keys.observation, ObservationMsg)
        pub = Publisher(router, keys.observation)
        try:
            await _until_matched(pub)
            pub.publish(_obs(1))
            first = await sub.get(timeout_s=5.0)
            assert first.frame_id == 1 and first.source == "t"
            # A burst while the consumer is busy: only the newest survives, the rest are counted.
            for i in range(2, 12):
                pub.publish(_obs(i))
            await asyncio.sleep(0)
            deadline = time.monotonic() + 5.0
            while sub.received < 11 and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
            assert sub.received == 11
            newest = await sub.get(timeout_s=1.0)
            assert newest.frame_id == 11
            assert sub.dropped == 9
            # Malformed samples are counted and skipped; get() returns the next good one.
            for n, bad in enumerate((b"not json", HealthMsg(0.0, "x", {}).encode()), start=1):
                pub.put(bad)
                deadline = time.monotonic() + 5.0
                while sub.received < 11 + n and time.monotonic() < deadline:
                    await asyncio.sleep(0.01)
                with pytest.raises((asyncio.TimeoutError, TimeoutError)):
                    await sub.get(timeout_s=0.05)  # read, counted, skipped
                assert sub.malformed == n and "activemocap.observation" in sub.last_error
            pub.publish(_obs(12))
            msg = await sub.get(timeout_s=5.0)
            assert msg.frame_id == 12
            counters = sub.counters("observation")
            assert counters["observation.received"] == sub.received
        finally:
            sub.close()
            pub.close()
        with pytest.raises(MailboxClosed):
            await sub.get(timeout_s=1.0)

    asyncio.run(main())


@pytest.mark.network
def test_frames_travel_with_their_attachment(zenoh_pair):
    router, peer, _ = zenoh_pair
    keys = Keys("test/drone")
    frame = FrameMsg(5, 1.0, "jpeg", 32, 16, b"\xff\xd8\xff" + b"\x01" * 50)

    async def main():
        raw = subscribe(peer, keys.frame)
        sub = subscribe_messages(peer, keys.frame, FrameMsg)
        pub = Publisher(router, keys.frame)
        try:
            await _until_matched(pub)
            pub.publish(frame)
            got = await sub.get(timeout_s=5.0)
            item = await raw.get(timeout_s=5.0)
            assert got.image == frame.image and got.frame_id == 5
            assert item.payload == frame.image and item.attachment is not None and item.key == keys.frame
        finally:
            close_quietly(raw, sub, pub)

    asyncio.run(main())


@pytest.mark.network
def test_blocking_subscription(zenoh_pair):
    router, peer, _ = zenoh_pair
    with BlockingSubscription(peer, "test/x", ObservationMsg) as sub, Publisher(router, "test/x") as pub:
        assert _wait_until(lambda: pub.has_subscribers)
        pub.put(b"{}")
        assert _wait_until(lambda: sub.received == 1)
        with pytest.raises(TimeoutError):
            sub.get(timeout_s=0.05)  # the malformed sample is read, counted and skipped
        assert sub.malformed == 1 and "activemocap.observation" in sub.last_error
        pub.publish(_obs(3))
        assert sub.get(timeout_s=5.0).frame_id == 3
        with pytest.raises(TimeoutError):
            sub.get(timeout_s=0.05)


def test_message_error_is_value_error():
    assert issubclass(MessageError, ValueError)


@pytest.mark.network
def test_junk_never_replaces_the_newest_good_message_and_is_counted_per_sender(zenoh_pair, caplog):
    """Decoded on arrival: 300 malformed samples after a good one leave the good one in the mailbox;
    each is counted under its sender's entity id, with one rate-limited warning naming the key."""
    import logging

    router, peer, endpoint = zenoh_pair
    keys = Keys("test/drone")
    attacker = open_session(connect=[endpoint], mode="client")

    async def main():
        sub = subscribe_messages(peer, keys.observation, ObservationMsg)
        good, junk = Publisher(router, keys.observation), Publisher(attacker, keys.observation)
        try:
            await _until_matched(good)
            await _until_matched(junk)
            good.publish(_obs(4))
            while sub.received < 1:
                await asyncio.sleep(0.01)
            near_valid = json.loads(_obs(5).encode())
            near_valid["lift_m"] = near_valid["lift_m"][:14]  # a wrong shape
            for i in range(300):
                junk.put(b"\x00garbage" if i % 2 else json.dumps(near_valid).encode())
            deadline = time.monotonic() + 10.0
            while sub.received < 301 and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
            assert (sub.received, sub.malformed, sub.dropped) == (301, 300, 0)
            assert (await sub.get(timeout_s=1.0)).frame_id == 4
            counters = sub.counters("observation")
            senders = {k: v for k, v in counters.items() if k.startswith("observation.malformed.from.")}
            assert list(senders.values()) == [300]
            assert str(attacker.info.zid()) in next(iter(senders))
        finally:
            close_quietly(sub, good, junk)

    with caplog.at_level(logging.WARNING, logger="core.zenoh_io"):
        asyncio.run(main())
    warnings = [r.getMessage() for r in caplog.records if "malformed" in r.getMessage()]
    assert len(warnings) == 1 and keys.observation in warnings[0]
    close_quietly(attacker)


@pytest.mark.parametrize("turns", [0, 1, 2, 3])
def test_a_cancel_that_comes_with_the_item_is_not_lost(turns):
    """A loop of ``get(timeout)`` cancelled just as an item arrives stops. Before (asyncio.wait_for on Python 3.11)
    the cancel was swallowed and the loop ran on: the daemon's shutdown waited forever for its observation task."""
    from core.zenoh_io import NewestMailbox

    async def main() -> bool:
        box = NewestMailbox()

        async def consumer():
            while True:
                await box.get(5.0)

        task = asyncio.create_task(consumer())
        await asyncio.sleep(0)
        await asyncio.sleep(0)
        box.put(1)
        for _ in range(turns):
            await asyncio.sleep(0)
        task.cancel()
        done, _ = await asyncio.wait({task}, timeout=1.0)
        if not done:
            task.cancel()
        return bool(done) and task.cancelled()

    assert asyncio.run(main())
