"""The emulator replayed against real PX4 SITL logs (../shared/data/px4_sih)."""

from __future__ import annotations

import pytest

from sim_bridge.emulator.replay import constant_velocity_baseline, read_px4_csv, replay

pytestmark = pytest.mark.shared_data


def test_orbit_log_position_rmse_over_0_6s_horizons(px4_sih_dir):
    log = read_px4_csv(px4_sih_dir / "px4_sih_orbit_cw.csv")
    result = replay(log)
    assert len(result.horizon_starts_s) > 300
    assert result.rmse_m < 0.2
    assert result.rmse_m < constant_velocity_baseline(log, result)


def test_random_log_vertical_error_is_small(px4_sih_dir):
    # The vertical setpoint reaches PX4's thrust within one 50 Hz loop; with the horizontal
    # delay on the vertical path too (the old model) this was 0.078 m.
    log = read_px4_csv(px4_sih_dir / "px4_sih_random_seed1.csv")
    result = replay(log)
    assert result.rmse_ned_m[2] < 0.06
    assert result.rmse_m < 0.13


def test_bad_csv_is_named(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("t_s,phase\n0,preflight\n")
    with pytest.raises(ValueError, match="bad.csv"):
        read_px4_csv(path)
