"""Flight model: prediction, parameters and their file, fits recovering known parameters, online refit."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support.flightmodel import TRUE_PARAMS, write_synthetic_log
from flightmodel.fit import evaluate, fit_joint, fit_two_stage, make_horizons, mean_squared_error
from flightmodel.logs import read_log
from flightmodel.model import constant_velocity, predict, rollout
from flightmodel.online import StepBuffer, compare_params, refit_online
from flightmodel.params import FlightModelParams, FlightModelParamsError, load_fit_metadata, load_params, save_params


@pytest.fixture(scope="module")
def synthetic_steps(tmp_path_factory):
    path = write_synthetic_log(tmp_path_factory.mktemp("fm") / "synthetic.csv", n_steps=300, seed=3, noise_m=0.005)
    return read_log(path)


def test_predict_batched_matches_single_commands():
    p = FlightModelParams()
    rng = np.random.default_rng(0)
    cmds = rng.normal(size=(9, 3)) * 3
    x, v, a = np.array([1.0, 2.0, -3.0]), np.array([0.5, -1.0, 0.2]), np.array([0.1, 0.0, -0.3])
    out = predict(p, x, v, a, cmds, steps=3)
    assert out.positions_m.shape == (9, 3, 3) and out.velocities_m_s.shape == (9, 3, 3)
    for c in range(9):
        single = predict(p, x, v, a, cmds[c:c + 1], steps=3)
        np.testing.assert_allclose(out.positions_m[c], single.positions_m[0])
    # one step by hand: a = alpha * gain * (clamped cmd - v) + (1 - alpha) * a_prev
    cmd = np.clip(cmds[0], [-np.inf, -np.inf, -p.max_climb_m_s], [np.inf, np.inf, p.max_descent_m_s])
    alpha = np.array([p.alpha_xy, p.alpha_xy, p.alpha_z])
    gain = np.array([p.input_xy, p.input_xy, p.input_z])
    acc = alpha * gain * (cmd - v) + (1 - alpha) * a
    np.testing.assert_allclose(out.positions_m[0, 0], x + v * 0.2 + 0.5 * acc * 0.04)
    np.testing.assert_allclose(out.accelerations_m_s2[0, 0], acc)
    assert not out.positions_m.flags.writeable


def test_magnitude_kind_and_constant_velocity():
    p = FlightModelParams(kind="magnitude", alpha_xy=1.0, alpha_z=1.0, input_xy=2.0, input_z=2.0)
    out = predict(p, np.zeros(3), np.zeros(3), np.zeros(3), np.array([[4.0, 0.0, 0.0]]), steps=2)
    # a = 2 m/s^2 along north from rest: x = 0.5 a t^2
    np.testing.assert_allclose(out.positions_m[0, :, 0], [0.04, 0.16])
    cv = constant_velocity(np.zeros(3), np.array([1.0, 0, 0]), np.full(3, 0.2))
    np.testing.assert_allclose(cv[:, 0], [0.2, 0.4, 0.6])


def test_predict_rejects_bad_shapes_and_nan():
    p = FlightModelParams()
    with pytest.raises(ValueError, match="commanded_velocity_m_s"):
        predict(p, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="velocity_m_s must be finite"):
        predict(p, np.zeros(3), np.array([np.nan, 0, 0]), np.zeros(3), np.zeros((2, 3)))


@pytest.mark.parametrize("field,value", [("alpha_xy", 0.0), ("alpha_z", 1.2), ("input_xy", -1.0), ("kind", "pid"), ("dt_s", float("nan"))])
def test_params_validation_names_the_field(field, value):
    with pytest.raises(FlightModelParamsError, match=field):
        FlightModelParams(**{field: value})


def test_params_toml_round_trip(tmp_path):
    p = FlightModelParams(kind="magnitude", alpha_xy=0.3, input_xy=1.7)
    path = tmp_path / "fm.toml"
    save_params(path, p, {"logs": ["a.csv"], "two_stage": FlightModelParams().as_dict()})
    assert load_params(path) == p
    assert load_fit_metadata(path)["two_stage"]["kind"] == "gain"
    assert [f.name for f in tmp_path.iterdir()] == ["fm.toml"]  # no temp file left
    path.write_text("[flightmodel]\nalpha_xy = 2.0\n")
    with pytest.raises(FlightModelParamsError, match=r"fm\.toml.*alpha_xy"):
        load_params(path)
    path.write_text("[flightmodel]\nalpha = 0.5\n")
    with pytest.raises(FlightModelParamsError, match="unknown"):
        load_params(path)


def test_joint_fit_recovers_known_parameters(synthetic_steps):
    h = make_horizons(synthetic_steps)
    fitted = fit_joint(h, "gain")
    for name in ("alpha_xy", "alpha_z", "input_xy", "input_z"):
        assert getattr(fitted, name) == pytest.approx(getattr(TRUE_PARAMS, name), rel=0.06), name
    # the wrong a_input variant cannot do as well on data from the gain model
    assert mean_squared_error(fit_joint(h, "magnitude"), h) > 2 * mean_squared_error(fitted, h)


def test_joint_fit_at_least_as_good_as_two_stage(synthetic_steps):
    h = make_horizons(synthetic_steps)
    joint, two = fit_joint(h, "gain"), fit_two_stage(h, "gain")
    assert mean_squared_error(joint, h) <= mean_squared_error(two, h) * (1 + 1e-6)
    assert two.alpha_xy == pytest.approx(TRUE_PARAMS.alpha_xy, abs=0.05)
    assert evaluate(joint, h)["3_step"]["rmse_m"] < evaluate(None, h)["3_step"]["rmse_m"]


def test_online_refit_moves_towards_the_truth_and_is_judged_on_held_out_steps(synthetic_steps):
    start = FlightModelParams(alpha_xy=0.8, alpha_z=0.5, input_xy=0.7, input_z=1.5)
    new, stats = refit_online(start, synthetic_steps, window_steps=80, holdout_steps=15)
    assert stats.success and stats.improved
    assert stats.rmse_new_m < stats.rmse_current_m
    assert abs(new.alpha_xy - TRUE_PARAMS.alpha_xy) < abs(start.alpha_xy - TRUE_PARAMS.alpha_xy)
    assert abs(new.input_xy - TRUE_PARAMS.input_xy) < abs(start.input_xy - TRUE_PARAMS.input_xy)
    again, stats2 = refit_online(new, synthetic_steps.take(slice(0, 200)), window_steps=80, holdout_steps=15)
    assert stats2.success and stats2.fit_horizons == stats.fit_horizons  # same compiled shape, reused
    cmp = compare_params(start, new, synthetic_steps.take(slice(250, 300)))
    assert cmp["candidate_better"]


def test_online_refit_gauss_newton_matches_ipopt(synthetic_steps):
    start = FlightModelParams(alpha_xy=0.8, alpha_z=0.5, input_xy=0.7, input_z=1.5)
    gn, s_gn = refit_online(start, synthetic_steps, window_steps=80, holdout_steps=15, method="gauss_newton")
    ip, s_ip = refit_online(start, synthetic_steps, window_steps=80, holdout_steps=15, method="ipopt")
    assert s_gn.success and s_ip.success
    for name in ("alpha_xy", "alpha_z", "input_xy", "input_z"):
        assert getattr(gn, name) == pytest.approx(getattr(ip, name), rel=1e-4, abs=1e-5), name
    assert s_gn.rmse_new_m == pytest.approx(s_ip.rmse_new_m, rel=1e-5)


def test_online_refit_with_too_few_steps_keeps_parameters(synthetic_steps):
    p = FlightModelParams()
    new, stats = refit_online(p, synthetic_steps.take(slice(0, 12)), window_steps=60, holdout_steps=10)
    assert new is p and not stats.success and "too few" in stats.reason


def test_step_buffer_segments_and_window(synthetic_steps):
    buf = StepBuffer(capacity=50)
    s = synthetic_steps
    for k in range(60):
        buf.append(s.t_s[k], s.position_m[k], s.velocity_m_s[k], s.yaw_rad[k], s.commanded_velocity_m_s[k], s.commanded_yaw_rad[k])
    buf.append(s.t_s[60] + 1.0, s.position_m[60], s.velocity_m_s[60], 0.0, s.commanded_velocity_m_s[60], 0.0)
    np.testing.assert_allclose(buf.prev_accel_m_s2(), 0.0)  # a new segment has no previous step
    steps = buf.steps()
    assert len(steps) == 50 and steps.n_segments == 2
    buf.append(s.t_s[60] + 1.2, s.position_m[61], s.velocity_m_s[61], 0.0, s.commanded_velocity_m_s[61], 0.0)
    np.testing.assert_allclose(buf.prev_accel_m_s2(), (s.velocity_m_s[61] - s.velocity_m_s[60]) / 0.2)
    np.testing.assert_allclose(steps.position_m[0], s.position_m[11])
    with pytest.raises(ValueError, match="finite"):
        buf.append(100.0, [np.nan, 0, 0], np.zeros(3), 0.0, np.zeros(3), 0.0)


def test_rollout_accepts_per_step_durations():
    p = FlightModelParams()
    a = rollout(p, np.zeros(3), np.ones(3), np.zeros(3), np.zeros((1, 2, 3)), dt_s=np.array([[0.1, 0.3]]))
    b = rollout(p, np.zeros(3), np.ones(3), np.zeros(3), np.zeros((1, 2, 3)), dt_s=0.2)
    assert a.positions_m.shape == b.positions_m.shape == (1, 2, 3)
    assert not np.allclose(a.positions_m[0, 0], b.positions_m[0, 0])
