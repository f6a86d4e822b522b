"""Two real PX4 SITL instances side by side (../shared/px4_sitl, ``px4-sih -i K``: system id K + 1 each), one
bridge filming both from their ground-station links, one Zenoh router, two daemons in their own processes.

The same topology and checks as tests/test_e2e_team.py (which flies emulators where PX4 is absent) with
PX4's own flight stack under each daemon: both capture and land, neither hears the other's keys. Each PX4's local frame has its origin where it started, as the emulators' do.
"""

from __future__ import annotations

import pytest

from activemocap.loopback import SimProcess
from activemocap.team_demo import fly_team, team_spec
from tests.support.daemon import loopback_settings
from tests.support.env import free_tcp_port
from tests.support.px4 import PX4_SIH, px4_factory  # noqa: F401  (fixture)
from tests.test_e2e_loopback import ERROR_BOUND_M
from tests.test_e2e_team import MissionWatch

pytestmark = [pytest.mark.slow, pytest.mark.network, pytest.mark.px4,
              pytest.mark.skipif(not PX4_SIH.is_file(), reason=f"PX4 SITL not found at {PX4_SIH}")]

FRAMES = 20
BASE = {"daemon": {"online_refit": False},
        "vehicle": {"connect_timeout_s": 30.0, "armable_timeout_s": 60.0},
        "mission": {"calibration_duration_s": 5.0, "capture_frames": FRAMES}}


def test_two_px4_instances_two_daemons_one_router_capture_and_land(px4_factory, tmp_path):  # noqa: F811
    sitls = [px4_factory(), px4_factory()]
    assert len({s.system_id for s in sitls}) == 2
    cfg, settings = loopback_settings(tmp_path)
    members, spec = team_spec(2, cfg, settings, mavlink_ports=[s.api_port for s in sitls], zenoh_port=free_tcp_port(),
                              external_mavlink=[s.gcs_url for s in sitls], still_s=30.0)
    with SimProcess(spec) as sim:
        watch = MissionWatch(sim.zenoh_endpoint)
        try:
            drones = fly_team(sim, members, tmp_path / "team", mavlink_urls=[s.api_url for s in sitls], base_tables=BASE,
                              subject_position_m=cfg.get_key("sim.subject_position_m"), timeout_s=420.0)
        finally:
            watch.close()
    for d, sitl in zip(drones, sitls):
        report = "\n".join(f"{t['time_s']:.2f} {t['to']}: {t['reason']}" for t in d.get("transitions", []))
        assert d["outcome"] == "completed", report + d.get("log_tail", "") + sitl.log_text()[-2000:]
        assert d["frames_captured"] >= FRAMES
        assert d["frames_evaluated"] >= FRAMES and d["mean_joint_error_m"] < ERROR_BOUND_M, (d["drone"], d["mean_joint_error_m"])
        assert d["setpoints_outside_envelope"] == 0
        assert "disarmed by landing" in sitl.log_text().lower()
        # No cross-talk: each daemon read only its own prefix's observations, all well-formed.
        assert d["counters"].get("observation.malformed", 0) == 0, d["counters"]
    assert [d["prefix"] for d in drones] == ["activemocap/drone1", "activemocap/drone2"]
    assert {"activemocap/drone1/mission", "activemocap/drone2/mission"} <= watch.keys, watch.keys
