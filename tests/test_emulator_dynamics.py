"""Emulator dynamics: PX4 SITL step responses, determinism, batching, and refusal of NaN."""

from __future__ import annotations

import numpy as np
import pytest

from sim_bridge.emulator.dynamics import GustParams, MulticopterState, Wind, step
from sim_bridge.emulator.params import AirframeParams, ControllerParams, PX4_PARAMETERS, controller_params
from sim_bridge.emulator.step_response import step_response_figures

AF = AirframeParams()
CTRL = ControllerParams()


@pytest.fixture(scope="module")
def figures():
    return step_response_figures(AF, CTRL)


def test_horizontal_step_matches_px4_sitl(figures):
    assert 0.8 <= figures["h4_t63_s"] <= 1.15  # PX4: 0.88-0.98 s
    assert 6.5 <= figures["h4_t90_s"] <= 10.0  # PX4: 7.5-10 s, the integrator's slow tail
    assert figures["h4_at_12s_m_s"] == pytest.approx(3.75, abs=0.15)
    assert 0.6 <= figures["brake_t37_s"] <= 1.05  # PX4: about 0.8 s
    assert figures["n3_t63_s"] == pytest.approx(1.06, abs=0.15)


def test_vertical_limits_match_px4_sitl(figures):
    assert figures["climb_max_m_s"] <= 3.0 + 1e-6  # MPC_Z_VEL_MAX_UP
    assert figures["climb_max_m_s"] > 2.6
    assert figures["descent_m_s"] == pytest.approx(1.46, abs=0.08)


def test_climb_onset_is_thrust_limited_like_px4_sitl(figures):
    # PX4's ULog (random_seed1, t = 186.06 s): a -4 m/s command saturates the thrust setpoint at
    # ~0.95, the motors follow with SIH_T_TAU, the truth accelerates up at ~8 m/s^2 and its
    # vertical velocity has changed by 1.9 m/s (63 % of the 3 m/s clamp) 0.31 s after the
    # command. The old model, with the horizontal delay on the thrust too, needed 0.39 s.
    assert 0.25 <= figures["climb_t63_s"] <= 0.36
    # After 1.2 s PX4 had climbed to 2.62 m/s (EKF): the PI loop's slow tail against drag.
    assert 2.4 <= figures["climb_at_1_2s_m_s"] <= 2.8


def test_vertical_path_is_faster_than_horizontal():
    # The thrust answers a vertical setpoint after the short vertical delay; tilting needs the
    # attitude cascade first (the longer horizontal delay).
    assert AF.vertical_command_delay_s < AF.command_delay_s
    assert AF.thrust_time_constant_s == pytest.approx(0.05)  # SIH_T_TAU


def test_takeoff_to_4_m_takes_as_long_as_on_px4_sitl():
    from sim_bridge.emulator import TAKEOFF, Vehicle, VehicleConfig

    v = Vehicle(VehicleConfig(seed=1))
    v.step(1.5)
    assert v.arm().accepted and v.takeoff(4.0).accepted
    t0 = v.time_s
    while v.mode == TAKEOFF and v.time_s - t0 < 30.0:
        v.step(0.05)
    # PX4 SITL ULogs: AUTO.TAKEOFF -> Hold at 4 m in 7.8 s (random_seed1) and 8.5 s (orbit_cw):
    # 1 s spool-up, the 3 s velocity ramp from +g/MPC_Z_VEL_P_ACC, lift-off, the climb.
    assert 7.0 <= v.time_s - t0 <= 9.0
    assert v.snapshot().position_ned_m[2] == pytest.approx(-4.0, abs=0.1)


def test_deterministic_for_a_seed_and_batched_like_single():
    def fly(seed):
        wind = Wind(GustParams(mean_ned_m_s=(1.0, 0.0, 0.0), gust_std_m_s=1.0), seed=seed)
        s = MulticopterState.at_rest((0.0, 0.0, -5.0), on_ground=False, hover_thrust=AF.hover_thrust)
        for _ in range(250):
            s = step(s, (2.0, -1.0, 0.0), 0.5, True, AF, CTRL, 0.004, wind.step(0.004))
        return np.array(s.position_ned_m)

    np.testing.assert_array_equal(fly(3), fly(3))
    assert np.linalg.norm(fly(3) - fly(4)) > 1e-3
    single = MulticopterState.at_rest((0.0, 0.0, -5.0), on_ground=False, hover_thrust=AF.hover_thrust)
    batch = MulticopterState.at_rest(np.tile([0.0, 0.0, -5.0], (3, 1)), on_ground=np.zeros(3, bool), hover_thrust=AF.hover_thrust)
    cmds = np.array([[1.0, 0, 0], [0, 2.0, -1.0], [-3.0, 0, 1.0]])
    for _ in range(100):
        single = step(single, cmds[1], 0.3, True, AF, CTRL, 0.004)
        batch = step(batch, cmds, np.array([0.0, 0.3, 0.0]), np.ones(3, bool), AF, CTRL, 0.004)
    np.testing.assert_allclose(batch.position_ned_m[1], single.position_ned_m, atol=1e-12)


def test_nan_setpoint_is_refused_and_ground_holds_a_disarmed_vehicle():
    s = MulticopterState.at_rest((0.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        step(s, (np.nan, 0.0, 0.0), 0.0, True, AF, CTRL, 0.004)
    for _ in range(100):
        s = step(s, (0.0, 0.0, -3.0), 0.0, False, AF, CTRL, 0.004)
    assert s.position_ned_m[2] == 0.0 and bool(s.on_ground)


def test_parameter_table_feeds_the_controller():
    assert PX4_PARAMETERS["MPC_XY_VEL_P_ACC"].default == 1.8
    assert PX4_PARAMETERS["COM_OBL_RC_ACT"].type == "INT32"
    ctrl = controller_params({"MPC_XY_VEL_MAX": 3.0, "MPC_TILTMAX_AIR": 30.0})
    assert ctrl.xy_vel_max_m_s == 3.0 and ctrl.tilt_max_rad == pytest.approx(np.radians(30.0))
    with pytest.raises(ValueError, match="MPC_XY_VEL_MAX"):
        PX4_PARAMETERS["MPC_XY_VEL_MAX"].check(float("nan"))


def test_vehicle_feeds_vertical_setpoints_through_the_shorter_delay():
    from sim_bridge.emulator import OFFBOARD, TAKEOFF, OffboardSetpoint, Vehicle, VehicleConfig

    v = Vehicle(VehicleConfig(seed=2, ready_after_s=0.5, takeoff_ramp_s=1.0))
    v.step(1.0)
    assert v.arm().accepted and v.takeoff(3.0).accepted
    while v.mode == TAKEOFF:
        v.step(0.05)
    hover = OffboardSetpoint(velocity_ned_m_s=(0.0, 0.0, 0.0), yaw_rad=0.0)
    for _ in range(60):
        v.set_offboard_setpoint(hover)
        v.step(0.05)
    assert v.set_mode(OFFBOARD).accepted
    v.set_offboard_setpoint(OffboardSetpoint(velocity_ned_m_s=(3.0, 0.0, -3.0), yaw_rad=0.0))
    before = v.state
    v.step(0.06)  # past the vertical delay, inside the horizontal one
    assert v.state.collective_thrust > before.collective_thrust + 0.1
    assert abs(v.state.body_z_ned[0] - before.body_z_ned[0]) < 1e-3
    v.step(0.2)
    assert v.state.body_z_ned[0] < before.body_z_ned[0] - 0.05  # tilting forward (thrust north)
