"""Two drones end to end in separate processes: a loopback child with 2 emulators, the bridge and the one
Zenoh router; two daemons, each in its own process with its own config (real MAVSDK, real Zenoh as a client).

Until the daemons' team wiring lands they fly as two independent single drones under their own prefixes:
both must complete the capture and land, each fused pose scored in its own frame, and neither
daemon's keys may carry the other's messages.
"""

from __future__ import annotations

import threading

import pytest

from activemocap.loopback import SimProcess
from activemocap.team_demo import fly_team, team_spec
from core.zenoh_io import close_quietly, open_session
from tests.support.daemon import loopback_settings
from tests.support.env import free_tcp_port, free_udp_port
from tests.support.px4 import PX4_SIH
from tests.test_e2e_loopback import ERROR_BOUND_M

pytestmark = [pytest.mark.slow, pytest.mark.network]

FRAMES = 20
BASE = {"daemon": {"online_refit": False}, "vehicle": {"connect_timeout_s": 30.0},
        "mission": {"calibration_duration_s": 5.0, "capture_frames": FRAMES}}


class MissionWatch:
    """A client of the router that records which prefixes' ``mission`` keys it hears (the router forwards between clients)."""

    def __init__(self, endpoint: str) -> None:
        self.keys: set[str] = set()
        self._lock = threading.Lock()
        self.session = open_session(connect=[endpoint], mode="client")
        self.sub = self.session.declare_subscriber("**/mission", self._on)

    def _on(self, sample) -> None:
        with self._lock:
            self.keys.add(str(sample.key_expr))

    def close(self) -> None:
        close_quietly(self.sub, self.session)


def _report(d: dict) -> str:
    return "\n".join(f"{t['time_s']:.2f} {t['to']}: {t['reason']}" for t in d.get("transitions", [])) + d.get("log_tail", "")


@pytest.mark.skipif(PX4_SIH.is_file(), reason="tests/test_px4_team.py flies the same two daemons against two real PX4s")
def test_two_emulators_two_daemons_one_router_capture_and_land(tmp_path):
    cfg, settings = loopback_settings(tmp_path)
    ports = [free_udp_port(), free_udp_port()]
    while ports[1] == ports[0]:
        ports[1] = free_udp_port()
    members, spec = team_spec(2, cfg, settings, mavlink_ports=ports, zenoh_port=free_tcp_port(), still_s=30.0)
    with SimProcess(spec) as sim:
        watch = MissionWatch(sim.zenoh_endpoint)
        try:
            drones = fly_team(sim, members, tmp_path / "team", mavlink_urls=sim.mavlink_urls, base_tables=BASE,
                              subject_position_m=cfg.get_key("sim.subject_position_m"), timeout_s=400.0)
            snaps = [sim.command("snapshot", drone=k) for k in range(2)]
        finally:
            watch.close()
    for d, snap in zip(drones, snaps):
        assert d["outcome"] == "completed", _report(d)
        assert d["frames_captured"] >= FRAMES
        assert d["frames_evaluated"] >= FRAMES and d["mean_joint_error_m"] < ERROR_BOUND_M, (d["drone"], d["mean_joint_error_m"])
        assert d["setpoints_outside_envelope"] == 0
        assert not snap["armed"] and snap["landed_state"] == 1, snap
        # No cross-talk: each daemon read only its own prefix's observations, all well-formed.
        assert d["counters"].get("observation.malformed", 0) == 0, d["counters"]
    assert [d["prefix"] for d in drones] == ["activemocap/drone1", "activemocap/drone2"]
    assert {"activemocap/drone1/mission", "activemocap/drone2/mission"} <= watch.keys, watch.keys
