"""Online refit: keep the flight model true to the airframe and the wind during a flight.

The daemon keeps the latest control steps in a :class:`StepBuffer` and now and then calls
:func:`refit_online`. The window's older steps are fitted (casadi / ipopt, warm-started from
the current parameters, with a weak pull towards them so that a window without excitation,
such as a hover, leaves them where they are); its newest ``holdout_steps`` are held out and
both parameter sets are scored there. The daemon adopts the new parameters only when
``stats.improved``. Two solvers minimise the same objective: a projected Levenberg-Marquardt
in numpy with exact forward sensitivities (default, a few milliseconds), and the casadi/ipopt
NLP, built once per window shape and reused (its data are casadi parameters).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from flightmodel.fit import ALPHA_MIN, INPUT_MAX, INPUT_MIN, IPOPT_OPTIONS, Horizons, _axis_rows, casadi_rollout_sse, make_horizons, mean_squared_error
from flightmodel.logs import ControlSteps
from flightmodel.params import FlightModelParams


@dataclass(frozen=True)
class RefitStats:
    """What a refit did. RMSEs are over all 1..S-step positions of the held-out horizons, metres."""

    success: bool
    improved: bool
    solve_time_s: float
    iterations: int
    fit_horizons: int
    holdout_horizons: int
    rmse_current_m: float
    rmse_new_m: float
    reason: str = ""


@lru_cache(maxsize=8)
def _solver(rows: int, horizon: int, kind: str, top_speed_m_s: float):
    """The refit NLP for ``rows`` horizons of ``horizon`` steps: data and prior are casadi parameters."""
    import casadi as ca

    x = ca.MX.sym("x", 4)
    width = 3 + 4 * horizon
    data_xy = ca.MX.sym("data_xy", 2 * rows, width)
    data_z = ca.MX.sym("data_z", rows, width)
    prior = ca.MX.sym("prior", 5)  # x_current (4), weight
    f = 0
    for (alpha, strength), data in (((x[0], x[2]), data_xy), ((x[1], x[3]), data_z)):
        cols = lambda i, n=1: data[:, 3 + i * horizon: 3 + (i + n) * horizon]  # noqa: E731
        f = f + casadi_rollout_sse(ca, kind, top_speed_m_s, alpha, strength, data[:, 0], data[:, 1], data[:, 2],
                                   cols(0), cols(1), cols(2), cols(3))
    count = ca.fmax(ca.sum1(ca.sum2(data_z[:, 3 + 3 * horizon:])), 1)
    scale = ca.vertcat(1.0, 1.0, 1.0 / ca.fmax(prior[2], 1e-3), 1.0 / ca.fmax(prior[3], 1e-3))
    f = f / count + prior[4] * ca.sumsqr((x - prior[:4]) * scale)
    p = ca.vertcat(ca.vec(data_xy), ca.vec(data_z), prior)
    opts = dict(IPOPT_OPTIONS, **{"ipopt.max_iter": 50, "ipopt.tol": 1e-8, "expand": True})
    return ca.nlpsol(f"flightmodel_refit_{rows}_{horizon}_{kind}", "ipopt", {"x": x, "f": f, "p": p}, opts)


def _packed(params: FlightModelParams, h: Horizons, rows: int) -> tuple[np.ndarray, np.ndarray]:
    """Column-major data matrices (2*rows, 3+4S) and (rows, 3+4S), zero-weight padded to ``rows`` horizons."""
    out = []
    for group, (p0, v0, a0, cmd, dt, target, w) in zip((2, 1), _axis_rows(params, h)):
        mat = np.zeros((group * rows, 3 + 4 * h.steps))
        mat[:, 3 + h.steps: 3 + 2 * h.steps] = params.dt_s  # padded rows: harmless durations, zero weight
        n = p0.shape[0] // group
        for g in range(group):
            sl = slice(g * n, (g + 1) * n)
            dst = slice(g * rows, g * rows + n)
            mat[dst] = np.column_stack([p0[sl], v0[sl], a0[sl], cmd[sl], dt[sl], target[sl], w[sl]])
        out.append(mat)
    return out[0], out[1]


def _lm_group(kind: str, top_speed: float, rows, theta0: np.ndarray, count: float, prior_weight: float,
              max_iter: int = 30) -> tuple[np.ndarray, int]:
    """Projected Levenberg-Marquardt for one axis group's (alpha, strength), exact forward sensitivities.

    Minimises sse / count + prior_weight * |(theta - theta0) * (1, 1/strength0)|^2 (the same
    objective as the ipopt variant). rows: (p0, v0, a0, cmd, dt, target, w) as in fit._axis_rows.
    """
    p0, v0, a0, cmd, dt, target, w = rows
    sw = np.sqrt(w / count)
    scale = np.array([1.0, 1.0 / max(theta0[1], 1e-3)])
    sp = np.sqrt(prior_weight) * scale
    lo, hi = np.array([ALPHA_MIN, INPUT_MIN]), np.array([1.0, INPUT_MAX])

    def residuals(theta, jacobian):
        alpha, k = theta
        x, v, a = p0, v0, a0
        dx = dv = da = np.zeros((p0.size, 2))
        res, jac = [], []
        for s in range(cmd.shape[1]):
            c, h = cmd[:, s], dt[:, s]
            if kind == "gain":
                a_in = k * (c - v)
                da_in = np.stack([-k * dv[:, 0], (c - v) - k * dv[:, 1]], axis=1)
            else:
                a_in = k * c / top_speed
                da_in = np.stack([np.zeros_like(c), c / top_speed], axis=1)
            a_new = alpha * a_in + (1 - alpha) * a
            if jacobian:
                da = alpha * da_in + (1 - alpha) * da
                da[:, 0] += a_in - a
                dx = dx + dv * h[:, None] + 0.5 * da * (h * h)[:, None]
                dv = dv + da * h[:, None]
                jac.append(dx * sw[:, s, None])
            a = a_new
            x = x + v * h + 0.5 * a * h * h
            v = v + a * h
            res.append((x - target[:, s]) * sw[:, s])
        r = np.concatenate(res + [sp * (theta - theta0)])
        return r, (np.vstack(jac + [np.diag(sp)]) if jacobian else None)

    theta = np.clip(theta0.astype(float), lo, hi)
    r, jac = residuals(theta, True)
    cost, lam, it = float(r @ r), 1e-3, 0
    for it in range(1, max_iter + 1):
        jtj, jtr = jac.T @ jac, jac.T @ r
        step = np.linalg.solve(jtj + lam * np.diag(np.diag(jtj) + 1e-12), -jtr)
        trial = np.clip(theta + step, lo, hi)
        r_trial, _ = residuals(trial, False)
        cost_trial = float(r_trial @ r_trial)
        if cost_trial < cost:
            converged = cost - cost_trial < 1e-10 * max(cost, 1e-12) or np.max(np.abs(trial - theta)) < 1e-7
            theta, lam = trial, max(lam / 10, 1e-9)
            r, jac = residuals(theta, True)
            cost = float(r @ r)
            if converged:
                break
        else:
            lam *= 10
            if lam > 1e8:
                break
    return theta, it


def refit_online(params: FlightModelParams, steps_window: ControlSteps, window_steps: int = 60, holdout_steps: int = 15,
                 horizon: int = 3, prior_weight: float = 1e-3, min_fit_horizons: int = 10,
                 method: str = "gauss_newton") -> tuple[FlightModelParams, RefitStats]:
    """Refit on the latest ``window_steps`` control steps, warm-started from ``params``.

    The newest ``holdout_steps`` steps are not fitted; both the current and the new parameters
    are scored on their horizons. Returns ``(new_params, stats)``; ``new_params`` is ``params``
    itself when the solve failed or there were too few horizons (``stats.reason`` says why).
    ``prior_weight`` (1/m^2 per unit of relative parameter change) keeps a weakly excited
    window from dragging the parameters around. ``method``: ``"gauss_newton"`` (projected
    Levenberg-Marquardt in numpy, the default: a few ms) or ``"ipopt"`` (the casadi NLP built
    once per window shape; the same objective, tens of ms).
    """
    if method not in ("gauss_newton", "ipopt"):
        raise ValueError(f"refit_online: method must be 'gauss_newton' or 'ipopt', got {method!r}")
    if holdout_steps < horizon + 2 or window_steps < holdout_steps + horizon + 2:
        raise ValueError(f"refit_online: need window_steps >= holdout_steps + {horizon + 2} and holdout_steps >= {horizon + 2}")
    k = len(steps_window)
    window = steps_window.take(slice(max(0, k - window_steps), k))
    n = len(window)
    block = (np.arange(n) >= n - holdout_steps).astype(int)
    h = make_horizons(window, horizon, block=block)
    is_holdout = block[h.start] == 1
    fit_h, hold_h = h.take(~is_holdout), h.take(is_holdout)
    rmse_current = float(np.sqrt(mean_squared_error(params, hold_h))) if len(hold_h) else float("nan")
    if len(fit_h) < min_fit_horizons or len(hold_h) == 0:
        return params, RefitStats(False, False, 0.0, 0, len(fit_h), len(hold_h), rmse_current, rmse_current,
                                  f"too few horizons ({len(fit_h)} to fit, {len(hold_h)} held out)")
    x_now = np.array([params.alpha_xy, params.alpha_z, params.input_xy, params.input_z])
    start = time.perf_counter()
    if method == "gauss_newton":
        count = float(fit_h.mask.sum())
        rows_xy, rows_z = _axis_rows(params, fit_h)
        th_xy, it_xy = _lm_group(params.kind, params.top_speed_m_s, rows_xy, x_now[[0, 2]], count, prior_weight)
        th_z, it_z = _lm_group(params.kind, params.top_speed_m_s, rows_z, x_now[[1, 3]], count, prior_weight)
        xs, iterations = np.array([th_xy[0], th_z[0], th_xy[1], th_z[1]]), it_xy + it_z
        success, reason = bool(np.all(np.isfinite(xs))), ""
    else:
        rows = window_steps - holdout_steps
        solver = _solver(rows, horizon, params.kind, params.top_speed_m_s)
        data_xy, data_z = _packed(params, fit_h, rows)
        p = np.concatenate([data_xy.ravel(order="F"), data_z.ravel(order="F"), x_now, [prior_weight]])
        sol = solver(x0=x_now, p=p, lbx=[ALPHA_MIN, ALPHA_MIN, INPUT_MIN, INPUT_MIN], ubx=[1.0, 1.0, INPUT_MAX, INPUT_MAX])
        info = solver.stats()
        xs, iterations = np.asarray(sol["x"]).ravel(), int(info.get("iter_count", 0))
        success = bool(info.get("success", False)) and bool(np.all(np.isfinite(xs)))
        reason = "" if success else f"ipopt: {info.get('return_status', 'failed')}"
    elapsed = time.perf_counter() - start
    if not success:
        return params, RefitStats(False, False, elapsed, iterations, len(fit_h), len(hold_h), rmse_current, rmse_current,
                                  reason or "non-finite solution")
    xs = np.clip(xs, [ALPHA_MIN, ALPHA_MIN, INPUT_MIN, INPUT_MIN], [1.0, 1.0, INPUT_MAX, INPUT_MAX])
    new = params.with_values(alpha_xy=xs[0], alpha_z=xs[1], input_xy=xs[2], input_z=xs[3])
    rmse_new = float(np.sqrt(mean_squared_error(new, hold_h)))
    return new, RefitStats(True, rmse_new < rmse_current, elapsed, iterations, len(fit_h), len(hold_h), rmse_current, rmse_new)


def compare_params(current: FlightModelParams, candidate: FlightModelParams, steps: ControlSteps, horizon: int = 3) -> dict[str, float]:
    """RMSE (m, all 1..S-step positions) of two parameter sets on every horizon of ``steps`` (e.g. the latest held-out ones)."""
    h = make_horizons(steps, horizon)
    if len(h) == 0:
        raise ValueError("compare_params: no horizons in these steps")
    cur = float(np.sqrt(mean_squared_error(current, h)))
    new = float(np.sqrt(mean_squared_error(candidate, h)))
    return {"rmse_current_m": cur, "rmse_candidate_m": new, "candidate_better": new < cur, "horizons": len(h)}


class StepBuffer:
    """Rolling buffer of the latest control steps as the daemon flies them (one :meth:`append` per step).

    A step whose start is not ``dt_s`` (within ``tolerance_s``) after the previous one, or
    that has no command (``None``: not in offboard control), starts a new segment.
    """

    def __init__(self, capacity: int = 120, dt_s: float = 0.2, tolerance_s: float = 0.07):
        self._rows: deque = deque(maxlen=int(capacity))
        self._dt, self._tol = float(dt_s), float(tolerance_s)
        self._segment = 0
        self._last_t: float | None = None

    def __len__(self) -> int:
        return len(self._rows)

    def append(self, t_s: float, position_m, velocity_m_s, yaw_rad: float, cmd_velocity_m_s, cmd_yaw_rad: float, phase: str = "offboard") -> None:
        """The state at the start of a control step and the command sent for it; non-finite input raises ValueError."""
        state = np.concatenate([np.asarray(position_m, float).reshape(3), np.asarray(velocity_m_s, float).reshape(3), [yaw_rad, t_s]])
        if not np.all(np.isfinite(state)):
            raise ValueError("StepBuffer.append: t_s, position, velocity and yaw must be finite")
        if cmd_velocity_m_s is None:
            self._segment += 1
            self._last_t = None
            return
        cmd = np.concatenate([np.asarray(cmd_velocity_m_s, float).reshape(3), [cmd_yaw_rad]])
        if not np.all(np.isfinite(cmd)):
            raise ValueError("StepBuffer.append: the command must be finite (None outside offboard control)")
        if self._last_t is None or abs(t_s - self._last_t - self._dt) > self._tol:
            self._segment += 1
        self._last_t = float(t_s)
        self._rows.append((float(t_s), state[:3], state[3:6], float(yaw_rad), cmd[:3], float(cmd[3]), self._segment, str(phase)))

    def prev_accel_m_s2(self) -> np.ndarray:
        """(3,) acceleration of the last step, (v_k - v_{k-1}) / (t_k - t_{k-1}): the model's ``prev_accel``; zeros at a segment start."""
        if len(self._rows) < 2 or self._rows[-1][6] != self._rows[-2][6]:
            return np.zeros(3)
        (t1, _, v1, *_), (t0, _, v0, *_) = self._rows[-1], self._rows[-2]
        return (v1 - v0) / (t1 - t0)

    def steps(self) -> ControlSteps:
        rows = list(self._rows)
        if not rows:
            z = np.zeros((0, 3))
            return ControlSteps(np.zeros(0), z, z, np.zeros(0), z, np.zeros(0), np.zeros(0, int), np.zeros(0, object), "step-buffer")
        cols = list(zip(*rows))
        return ControlSteps(np.array(cols[0]), np.stack(cols[1]), np.stack(cols[2]), np.array(cols[3]), np.stack(cols[4]),
                            np.array(cols[5]), np.array(cols[6]), np.array(cols[7], dtype=object), "step-buffer")
