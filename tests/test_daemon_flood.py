"""A flood of malformed samples on the observation key must not starve the daemon of the real ones.

The daemon's loop runs in lockstep (simulated time, deterministic), but its observations travel
over real Zenoh: the simulated camera publishes each frame from one session, the daemon reads
them through :class:`service.daemon.io.ZenohPorts` on another, and a third session floods the
same key with 10^4 malformed samples (random bytes, random JSON, near-valid observations with
wrong shapes) over 20 s of wall time, from the start of the calibration orbit. The clock only
moves on once each published frame has reached the daemon's mailbox, so the run with the flood
and the run without see the same frames, and the fused error can be compared.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time

import numpy as np
import pytest

import config
from service.daemon.io import ZenohPorts
from activemocap.lockstep import make_episode, run_episode
from service.daemon.mission import State
from service.daemon.runner import mean_joint_error
from service.daemon.settings import DaemonSettings
from core.messages import Keys
from core.skeleton import AVERAGE_BONE_LENGTHS_M
from core.zenoh_io import Publisher, close_quietly, open_session
from tests.support.env import free_tcp_port

pytestmark = [pytest.mark.slow, pytest.mark.network]

FLOOD_SAMPLES = 10_000
FLOOD_S = 20.0
CAPTURE_FRAMES = 75
"""15 s at 5 Hz: with the 5 s calibration orbit, the flooded phase lasts the flood's 20 s."""


def _malformed_payloads(rng: np.random.Generator) -> list[bytes]:
    good = {"schema": "activemocap.observation", "version": 1, "frame_id": 3, "timestamp_s": 1.0,
            "keypoints_px": [[1.0, 2.0]] * 15, "confidence": [1.0] * 15, "lift_m": [[0.0, 0.0, 0.0]] * 15,
            "lift_confidence": [1.0] * 15, "intrinsics": {"width_px": 640, "height_px": 480, "focal_px": 500.0},
            "camera": None, "source": "x"}
    out = [bytes(rng.integers(0, 256, int(n), dtype=np.uint8)) for n in rng.integers(1, 3000, 20)]
    out += [json.dumps({f"k{i}": float(v) for i, v in enumerate(rng.normal(size=int(n)))}).encode()
            for n in rng.integers(1, 50, 10)]
    out += [json.dumps(dict(good, keypoints_px=[[1.0, 2.0]] * 14)).encode(),
            json.dumps(dict(good, lift_m=[[0.0, 0.0]] * 15)).encode(),
            json.dumps(dict(good, confidence=[2.0] * 15)).encode(),
            json.dumps(dict(good, keypoints_px=[[1.0, 2.0, 3.0]] * 15)).encode(),
            json.dumps(dict(good, frame_id=-1)).encode()]
    return out


class ZenohFeed:
    """The lockstep frames over real Zenoh: ``put`` publishes on the observation key, the daemon reads its ports."""

    def __init__(self, publisher_session, daemon_session, keys: Keys) -> None:
        self.publisher = Publisher(publisher_session, keys.observation)
        self.ports = ZenohPorts(daemon_session, keys)
        self.published = 0

    def put(self, msg) -> None:
        self.publisher.publish(msg)
        self.published += 1

    def delivered(self) -> bool:
        return self.ports.observations.mailbox.received >= self.published

    async def next_observation(self, timeout_s: float):
        return await self.ports.next_observation(timeout_s)

    def counters(self) -> dict[str, int]:
        return self.ports.counters()

    def close(self) -> None:
        close_quietly(self.publisher)
        self.ports.close()


def _flood(endpoint: str, key: str, started: threading.Event, stop: threading.Event, sent: list[int]) -> None:
    payloads = _malformed_payloads(np.random.default_rng(7))
    session = open_session(connect=[endpoint], mode="client")
    pub = Publisher(session, key)
    try:
        started.wait()
        t0 = time.monotonic()
        for i in range(FLOOD_SAMPLES):
            due = t0 + i * FLOOD_S / FLOOD_SAMPLES
            while time.monotonic() < due:
                if stop.is_set():
                    return
                time.sleep(min(0.01, max(0.0, due - time.monotonic())))
            pub.put(payloads[i % len(payloads)])
            sent[0] += 1
    finally:
        close_quietly(pub, session)


def _capture(tmp_path, flood: bool):
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    keys = Keys("test/flood")
    cfg = config.load(overrides={"mission.capture_frames": CAPTURE_FRAMES, "mission.calibration": "orbit",
                                 "mission.calibration_duration_s": 5.0, "daemon.online_refit": False,
                                 "daemon.flight_log_dir": str(tmp_path)})
    settings = DaemonSettings.from_config(cfg)
    router = open_session(listen=[endpoint], mode="router")
    peer = open_session(connect=[endpoint], mode="peer")
    started, stop, sent = threading.Event(), threading.Event(), [0]
    flooder = threading.Thread(target=_flood, args=(endpoint, keys.observation, started, stop, sent), daemon=True)

    async def main():
        feed = ZenohFeed(router, peer, keys)
        ep = make_episode(cfg, settings, still_s=20.0, flight_log_path=tmp_path / f"flight_{flood}.csv", inputs=feed)
        settle = ep.clock._settle

        async def settle_after_delivery(max_rounds: int = 200) -> None:
            # Lockstep over a real network: time moves on only once the frames sent reached the daemon;
            # with the flood, from the calibration on, simulated time runs no faster than the wall clock.
            if pace["sim_s"] is not None:
                ahead = (ep.clock.now_s() - pace["sim_s"]) - (time.monotonic() - pace["wall_s"])
                if ahead > 0:
                    await asyncio.sleep(ahead)
            deadline = time.monotonic() + 5.0
            while not feed.delivered() and time.monotonic() < deadline:
                await asyncio.sleep(0.001)
            assert feed.delivered(), f"frame {feed.published} not delivered within 5 s"
            await settle(max_rounds)

        ep.clock._settle = settle_after_delivery
        pace = {"sim_s": None, "wall_s": None}
        while not feed.publisher.has_subscribers:
            await asyncio.sleep(0.01)

        async def start_flood(episode):
            while episode.daemon.mission.state is not State.CALIBRATING:
                await asyncio.sleep(0)
            pace.update(sim_s=episode.clock.now_s(), wall_s=time.monotonic())
            started.set()

        try:
            result = await run_episode(ep, max_time_s=300.0, during=start_flood if flood else None)
        finally:
            feed.close()
        return ep, result

    wall0 = time.monotonic()
    if flood:
        flooder.start()
    try:
        ep, result = asyncio.run(main())
    finally:
        stop.set()
        started.set()
        if flood:
            flooder.join(30.0)
        close_quietly(peer, router)
    print(f"flood={flood}: {time.monotonic() - wall0:.1f} s wall, {sent[0]} malformed sent")
    return ep, result, sent[0]


def test_a_malformed_flood_neither_starves_the_capture_nor_changes_its_result(tmp_path):
    clean_ep, clean, _ = _capture(tmp_path, flood=False)
    flood_ep, flooded, sent = _capture(tmp_path, flood=True)
    for result in (clean, flooded):
        assert result.outcome == "completed", result.transitions
        assert result.frames_captured == CAPTURE_FRAMES
    clean_err, n_clean = mean_joint_error(clean.decisions, clean_ep.truth)
    flood_err, n_flood = mean_joint_error(flooded.decisions, flood_ep.truth)
    assert n_clean == n_flood == CAPTURE_FRAMES
    assert abs(flood_err - clean_err) <= 0.1 * clean_err, (flood_err, clean_err)
    # Calibration saw the real frames only: the same human-sized bones as without the flood.
    assert np.allclose(flood_ep.daemon.bone_lengths_m, clean_ep.daemon.bone_lengths_m, atol=1e-3)
    assert not np.allclose(flood_ep.daemon.bone_lengths_m, AVERAGE_BONE_LENGTHS_M)
    # The flood ran during calibration and capture, and health says what arrived and from whom.
    assert sent > 1000
    malformed = flooded.counters["observation.malformed"]
    assert 0 < malformed <= sent
    health = flood_ep.daemon.outputs.messages["health"][-1].counters
    assert health["observation.malformed"] > 0
    per_source = {k: v for k, v in health.items() if k.startswith("observation.malformed.from.")}
    assert per_source and sum(per_source.values()) == health["observation.malformed"]
    assert clean.counters["observation.malformed"] == 0
    print(f"fused error {clean_err:.4f} m clean, {flood_err:.4f} m flooded; {sent} sent, {malformed} malformed counted")
