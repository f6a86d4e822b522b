"""Config ``[team]``: the defaults are a single drone, a team parses into TeamSettings, every bad value names its key."""

from __future__ import annotations

import pytest

import config
from core.messages import Keys
from service.daemon.settings import DaemonSettings, TeamSettings

TEAM = ["drone1", "drone2", "drone3"]


def _settings(text: str = "", tmp_path=None, overrides=None) -> DaemonSettings:
    path = None
    if text:
        path = tmp_path / "team.toml"
        path.write_text(text)
    return DaemonSettings.from_config(config.load(path, overrides=overrides))


def test_defaults_are_a_single_drone():
    s = _settings()
    assert s.team == TeamSettings()
    assert not s.team.enabled and s.team.others == () and s.team_keys == {}
    assert s.team.min_separation_m == 3.0 and s.safety.min_separation_m == 3.0
    assert s.team.plan_stale_s < s.team.member_timeout_s and s.team.max_slot_offset_s > 0


def test_a_team_parses_with_its_members_keys(tmp_path):
    s = _settings('[team]\nmembers = ["drone1", "drone2", "drone3"]\nid = "drone2"\nmin_separation_m = 4.5\n'
                  '[zenoh]\nkey_prefix = "lab/drone2"\n', tmp_path)
    assert s.team.enabled and s.team.members == tuple(TEAM) and s.team.others == ("drone1", "drone3")
    assert {k: v.prefix for k, v in s.team_keys.items()} == {"drone1": "lab/drone1", "drone3": "lab/drone3"}
    assert s.team_keys["drone3"].team_plan == "lab/drone3/team_plan"
    assert s.safety.min_separation_m == 4.5  # the envelope keeps the team's separation
    five = TeamSettings(members=tuple(f"d{i}" for i in range(5)), id="d4")
    assert five.member_keys(Keys("activemocap/d4"))["d0"].vehicle == "activemocap/d0/vehicle"


def test_argument_over_config_over_default(tmp_path):
    path = tmp_path / "team.toml"
    path.write_text("[team]\nmin_separation_m = 4.0\n")
    assert _settings().team.min_separation_m == 3.0
    assert DaemonSettings.from_config(config.load(path)).team.min_separation_m == 4.0
    cfg = config.load(path, overrides={"team.min_separation_m": 5.0})
    assert DaemonSettings.from_config(cfg).team.min_separation_m == 5.0
    assert config.load(path).resolve("team.min_separation_m", 6.0) == 6.0
    with pytest.raises(config.ConfigError, match="team.min_separation_m"):
        config.load(path).resolve("team.min_separation_m", -1.0)


@pytest.mark.parametrize("text, key", [
    ('members = ["drone1", "drone1"]', "team.members: duplicate id"),
    ('members = ["drone1", "dr/one2"]', r"team.members\[1\]"),
    ('members = ["drone1", ""]', r"team.members\[1\]"),
    ("members = [1, 2]", r"team.members\[0\]"),
    ('members = "drone1"', "'team.members' must be list"),
    ('members = ["drone2", "drone3"]', "team.id"),
    ('members = ["drone1", "drone2"]\nid = "drone2"', "team.id"),  # zenoh.key_prefix still ends in drone1
    ('id = "a b"', "team.id"),
    ('subject_id = "*"', "team.subject_id"),
    ("min_separation_m = -3.0", "team.min_separation_m"),
    ("min_separation_m = 0.0", "team.min_separation_m"),
    ("plan_stale_s = -1.0", "team.plan_stale_s"),
    ("member_timeout_s = 0.0", "team.member_timeout_s"),
    ("max_slot_offset_s = -0.01", "team.max_slot_offset_s"),
    ("plan_stale_s = 5.0\nmember_timeout_s = 4.0", "team.member_timeout_s"),
    ('members = ["drone1", "drone2"]\nplan_stale_s = 0.1', "team.plan_stale_s"),
    ('members = ["drone1", "drone2"]\nmember_timeout_s = 0.5', "team.member_timeout_s"),
    ("separation_m = 3.0", "team.separation_m"),
])
def test_bad_team_values_name_the_key(tmp_path, text, key):
    with pytest.raises(config.ConfigError, match=key) as info:
        _settings(f"[team]\n{text}\n", tmp_path)
    assert str(tmp_path) in str(info.value)


def test_team_settings_check_themselves():
    with pytest.raises(ValueError, match="team.members: 17 drones"):
        TeamSettings(members=tuple(f"d{i}" for i in range(17)), id="d0")
    with pytest.raises(ValueError, match="team.min_separation_m"):
        TeamSettings(min_separation_m=float("nan"))
    with pytest.raises(ValueError, match="team.members: expected a list"):
        TeamSettings(members="drone1")
    assert TeamSettings(members=["a", "b"], id="b").members == ("a", "b")
