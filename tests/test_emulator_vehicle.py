"""PX4 flight-mode logic of the emulator, stepped in lockstep (no sockets)."""

from __future__ import annotations

import math

import pytest

from sim_bridge.emulator.vehicle import (
    HOLD, LAND, OFFBOARD, POSCTL, RTL, TAKEOFF, FlightMode, LandedState, OffboardSetpoint, Result, Vehicle, VehicleConfig,
)

FAST = VehicleConfig(ready_after_s=0.5, takeoff_delay_s=0.0, takeoff_ramp_s=1.0)


def airborne(config=FAST, altitude_m=2.0) -> Vehicle:
    v = Vehicle(config)
    v.step(0.6)
    assert v.arm().accepted
    assert v.takeoff(altitude_m).accepted
    while v.mode == TAKEOFF and v.time_s < 30:
        v.step(0.05)
    assert v.mode == HOLD and v.snapshot().landed_state == LandedState.IN_AIR
    return v


def stream(v: Vehicle, seconds: float, sp: OffboardSetpoint, rate_hz: float = 20.0) -> None:
    for _ in range(int(seconds * rate_hz)):
        v.set_offboard_setpoint(sp)
        v.step(1.0 / rate_hz)


def test_mode_encoding_is_px4s():
    assert OFFBOARD.custom_mode == 6 << 16
    assert HOLD.custom_mode == (4 << 16) | (3 << 24)
    assert FlightMode.from_custom_mode(RTL.custom_mode) == RTL and RTL.name == "AUTO.RTL"


def test_arming_refused_until_ready_and_takeoff_needs_arming():
    v = Vehicle(FAST)
    assert v.arm().result == Result.DENIED
    assert v.takeoff().result == Result.DENIED
    v.step(0.6)
    assert v.arm().accepted and v.armed


def test_offboard_needs_a_fresh_setpoint_then_failsafe_returns_without_rc():
    v = airborne()
    zero = OffboardSetpoint(velocity_ned_m_s=(0.0, 0.0, 0.0), yaw_rad=0.0)
    assert v.set_mode(OFFBOARD).result == Result.DENIED  # no setpoint yet
    v.set_offboard_setpoint(zero)
    v.step(1.1)
    assert v.set_mode(OFFBOARD).result == Result.DENIED  # older than COM_OF_LOSS_T (1 s)
    v.set_offboard_setpoint(zero)
    v.step(0.9)
    assert v.set_mode(OFFBOARD).accepted  # PX4: one setpoint younger than COM_OF_LOSS_T is enough
    v.set_mode(HOLD)
    v.set_offboard_setpoint(zero)
    assert v.set_mode(OFFBOARD).accepted  # and at once after it
    stream(v, 3.0, OffboardSetpoint(velocity_ned_m_s=(2.0, 0.0, 0.0), yaw_rad=math.pi / 2))
    s = v.snapshot()
    assert s.position_ned_m[0] > 3.0 and s.yaw_rad == pytest.approx(math.pi / 2, abs=0.05)
    last = v.last_setpoint_s
    while v.mode == OFFBOARD:
        v.step(0.004)
    assert v.mode == RTL and v.time_s - last == pytest.approx(1.05, abs=0.01)
    assert any(t.text.startswith("Failsafe activated") for t in v.drain_status_texts())


def test_offboard_loss_with_rc_takes_com_obl_rc_act():
    v = airborne(VehicleConfig(ready_after_s=0.5, takeoff_delay_s=0.0, rc_link=True))
    v.set_param("COM_OBL_RC_ACT", 4)
    zero = OffboardSetpoint(velocity_ned_m_s=(0.0, 0.0, 0.0))
    stream(v, 1.2, zero)
    assert v.set_mode(OFFBOARD).accepted
    v.step(1.2)
    assert v.mode == LAND
    v2 = airborne(VehicleConfig(ready_after_s=0.5, takeoff_delay_s=0.0, rc_link=True))
    stream(v2, 1.2, zero)
    assert v2.set_mode(OFFBOARD).accepted
    v2.step(1.2)
    assert v2.mode == POSCTL  # PX4's default: Position


def test_bad_setpoints_are_rejected_and_never_move_the_vehicle():
    for bad in (dict(velocity_ned_m_s=(math.nan, 0, 0)), dict(velocity_ned_m_s=(1e9, 0, 0)),
                dict(yaw_rad=math.inf, velocity_ned_m_s=(0, 0, 0)), dict()):
        with pytest.raises(ValueError):
            OffboardSetpoint(**bad)


def test_return_lands_at_home_and_disarms():
    v = airborne()
    v.set_param("RTL_RETURN_ALT", 3.0)
    v.set_param("RTL_DESCEND_ALT", 2.0)
    stream(v, 1.2, OffboardSetpoint(velocity_ned_m_s=(0.0, 0.0, 0.0)))
    v.set_mode(OFFBOARD)
    stream(v, 2.0, OffboardSetpoint(velocity_ned_m_s=(0.0, 2.0, 0.0)))
    assert v.return_to_launch().accepted
    peak = 0.0
    while v.armed and v.time_s < 80:
        v.step(0.05)
        peak = max(peak, -v.snapshot().position_ned_m[2])
    s = v.snapshot()
    assert not s.armed and s.landed_state == LandedState.ON_GROUND
    assert math.hypot(*s.position_ned_m[:2]) < 0.5 and peak == pytest.approx(3.0, abs=0.3)


def test_land_disarms_and_disarm_refused_in_air():
    v = airborne()
    assert v.disarm().result == Result.DENIED
    t0 = v.time_s
    assert v.land().accepted
    while v.armed and v.time_s < t0 + 30:
        v.step(0.05)
    assert not v.armed and v.snapshot().position_ned_m[2] == 0.0
    assert v.time_s - t0 < 2.0 / 0.7 + 1.5 + 2.0 + 2.0  # descent + land detector + COM_DISARM_LAND + slack


@pytest.mark.parametrize("streaming", [True, False])
def test_after_landing_the_intended_mode_comes_back(streaming):
    """PX4 goes back to the user's last armable mode on disarming in Land: OFFBOARD, setpoints or not."""
    v = airborne()
    zero = OffboardSetpoint(velocity_ned_m_s=(0.0, 0.0, 0.0))
    v.set_offboard_setpoint(zero)
    assert v.set_mode(OFFBOARD).accepted
    stream(v, 1.0, zero)
    assert v.land().accepted
    while v.armed and v.time_s < 60:
        stream(v, 0.1, zero) if streaming else v.step(0.1)
    assert not v.armed and v.mode == OFFBOARD
    stream(v, 0.5, zero) if streaming else v.step(3.0)
    assert v.mode == OFFBOARD
    v2 = airborne()
    assert v2.set_mode(HOLD).accepted and v2.land().accepted
    while v2.armed and v2.time_s < 60:
        v2.step(0.1)
    assert v2.mode == HOLD


def test_lockstep_is_deterministic():
    a, b = airborne(), airborne()
    assert a.snapshot() == b.snapshot()


def test_config_section_builds_the_vehicle_config():
    import config
    from sim_bridge.emulator.vehicle import vehicle_config_from

    cfg = config.load(overrides={"emulator.gust_std_m_s": 0.5, "emulator.rc_link": True})
    vc = vehicle_config_from(cfg.section("emulator"))
    assert vc.wind.gust_std_m_s == 0.5 and vc.rc_link and vc.physics_dt_s == 0.004
    with pytest.raises(config.ConfigError):
        config.load(overrides={"emulator.time_scale": 0.0})
