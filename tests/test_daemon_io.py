"""The daemon's Zenoh ports over real loopback Zenoh: malformed and oversized samples are counted, never raised."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest

from service.daemon.io import MemoryInputs, ZenohPorts
from service.daemon.settings import ZenohSettings
from core.messages import MAX_JSON_BYTES, Keys, ObservationMsg

pytestmark = pytest.mark.network


def _good_msg(frame_id: int) -> ObservationMsg:
    return ObservationMsg(frame_id=frame_id, timestamp_s=float(frame_id), keypoints_px=np.full((15, 2), 100.0),
                          confidence=np.ones(15), lift_m=np.zeros((15, 3)), lift_confidence=np.ones(15))


def test_malformed_and_oversized_samples_are_counted_and_dropped(tcp_port):
    from core.zenoh_io import Publisher, close_quietly, open_session

    rng = np.random.default_rng(1)
    garbage = [b"", b"not json", b"[" + b"1," * (MAX_JSON_BYTES // 2) + b"1]",
               json.dumps({"schema": "activemocap.observation", "version": 1}).encode(),
               bytes(rng.integers(0, 256, 512, dtype=np.uint8))]
    garbage += [bytes(rng.integers(0, 256, int(n), dtype=np.uint8)) for n in rng.integers(1, 4000, 20)]

    async def main():
        router = open_session(listen=[f"tcp/127.0.0.1:{tcp_port}"], mode="router")
        ports = ZenohPorts.open(ZenohSettings(connect=(f"tcp/127.0.0.1:{tcp_port}",)))
        ports.start()
        sender = open_session(connect=[f"tcp/127.0.0.1:{tcp_port}"], mode="client")
        keys = Keys()
        obs_pub, frame_pub = Publisher(sender, keys.observation), Publisher(sender, keys.frame)
        try:
            await asyncio.sleep(0.5)
            got = []
            for payload in garbage:
                obs_pub.put(payload)
                frame_pub.put(payload)
                got.append(await ports.next_observation(0.2))
            obs_pub.publish(_good_msg(7))
            good = await ports.next_observation(2.0)
            await asyncio.sleep(0.2)
            return got, good, ports.counters()
        finally:
            close_quietly(obs_pub, frame_pub, sender)
            ports.close()
            close_quietly(router)

    got, good, counters = asyncio.run(main())
    assert all(g is None for g in got)
    assert good is not None and good.frame_id == 7
    # Every sample that arrived is accounted for: the good one, or malformed, or replaced unread (dropped).
    for kind, good_count in (("observation", 1), ("frame", 0)):
        c = {k: counters[f"{kind}.{k}"] for k in ("received", "malformed", "dropped")}
        assert c["received"] == c["malformed"] + c["dropped"] + good_count
        assert c["malformed"] >= len(garbage) - 2, c
    assert counters["frame.recorded"] == 0


def test_memory_inputs_keep_only_the_newest():
    async def main():
        box = MemoryInputs()
        for k in range(5):
            box.put(_good_msg(k))
        first = await box.next_observation(0.1)
        second = await box.next_observation(0.05)
        return first, second, box.counters()

    first, second, counters = asyncio.run(main())
    assert first.frame_id == 4 and second is None
    assert counters["observation.received"] == 5 and counters["observation.dropped"] == 4
