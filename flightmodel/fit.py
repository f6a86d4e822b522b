"""Fitting the flight model to control steps: horizons, held-out split, casadi joint fit, two-stage fit, RMSE.

A *horizon* starts at control step k (with step k-1 in the same segment, which gives the
previous acceleration ``(v_k - v_{k-1}) / (t_k - t_{k-1})``) and covers the next S = 3 steps,
fewer where the segment or the block ends (masked). The model is rolled from the logged
state at k with the logged commands and step durations and compared with the logged
positions at k+1..k+S. The fit minimises the mean squared position error over every 1-, 2-
and 3-step horizon.

Held-out split: the steps of each log are cut into contiguous blocks of ``block_steps``
(50 steps = 10 s) by their index in the log, alternately train (even blocks) and test (odd
blocks). A horizon belongs to the block of its start and never reaches outside it (its
k-1..k+S all lie in the block), so no position is shared by a train and a test horizon.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from flightmodel.logs import ControlSteps, FlightLogError
from flightmodel.model import clamp_command, constant_velocity, rollout
from flightmodel.params import FlightModelParams

HORIZON_STEPS = 3
ALPHA_MIN = 1e-3
INPUT_MIN = 1e-6
INPUT_MAX = 200.0
IPOPT_OPTIONS = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False, "ipopt.tol": 1e-10}


@dataclass(frozen=True)
class Horizons:
    """H prediction problems of up to S steps.

    position_m, velocity_m_s, prev_accel_m_s2: (H, 3) at the start; commands_m_s: (H, S, 3);
    dt_s: (H, S); target_m: (H, S, 3) logged positions after each step; mask: (H, S) bool,
    step s exists; start: (H,) index of the start step in its ControlSteps.
    """

    position_m: np.ndarray
    velocity_m_s: np.ndarray
    prev_accel_m_s2: np.ndarray
    commands_m_s: np.ndarray
    dt_s: np.ndarray
    target_m: np.ndarray
    mask: np.ndarray
    start: np.ndarray = field(repr=False)

    def __len__(self) -> int:
        return int(self.mask.shape[0])

    @property
    def steps(self) -> int:
        return int(self.mask.shape[1])

    def take(self, index) -> "Horizons":
        return Horizons(*(getattr(self, n)[index] for n in
                          ("position_m", "velocity_m_s", "prev_accel_m_s2", "commands_m_s", "dt_s", "target_m", "mask", "start")))

    @staticmethod
    def concatenate(parts: "list[Horizons]") -> "Horizons":
        names = ("position_m", "velocity_m_s", "prev_accel_m_s2", "commands_m_s", "dt_s", "target_m", "mask", "start")
        return Horizons(*(np.concatenate([getattr(p, n) for p in parts]) for n in names))


def make_horizons(steps: ControlSteps, horizon: int = HORIZON_STEPS, block: np.ndarray | None = None,
                  starts: np.ndarray | None = None) -> Horizons:
    """Every horizon of ``steps`` (optionally only those starting at ``starts``).

    ``block`` (K,) int: a horizon must not leave the block of its start (see the module doc).
    """
    k = len(steps)
    group = steps.segment if block is None else steps.segment * (int(np.max(block, initial=0)) + 1) + np.asarray(block)
    candidates = np.arange(1, k) if starts is None else np.asarray(starts, dtype=int)
    candidates = candidates[(candidates >= 1) & (candidates < k - 1)]
    candidates = candidates[(group[candidates - 1] == group[candidates]) & (group[candidates + 1] == group[candidates])]
    offs = np.arange(horizon + 1)
    idx = np.minimum(candidates[:, None] + offs[None, :], k - 1)  # (H, S+1): k .. k+S
    same = group[idx] == group[candidates][:, None]
    mask = np.cumprod(same[:, 1:], axis=1).astype(bool)
    t = steps.t_s
    dt = np.where(mask, t[idx[:, 1:]] - t[idx[:, :-1]], 1.0)
    prev_dt = t[candidates] - t[candidates - 1]
    prev_accel = (steps.velocity_m_s[candidates] - steps.velocity_m_s[candidates - 1]) / prev_dt[:, None]
    return Horizons(
        position_m=steps.position_m[candidates],
        velocity_m_s=steps.velocity_m_s[candidates],
        prev_accel_m_s2=prev_accel,
        commands_m_s=steps.commanded_velocity_m_s[idx[:, :-1]],
        dt_s=dt,
        target_m=steps.position_m[idx[:, 1:]],
        mask=mask,
        start=candidates,
    )


def split_blocks(steps: ControlSteps, block_steps: int = 50) -> np.ndarray:
    """(K,) block id of each step: index in the log // block_steps. Even blocks train, odd blocks test."""
    return np.arange(len(steps)) // int(block_steps)


def train_test_horizons(logs: list[ControlSteps], block_steps: int = 50, horizon: int = HORIZON_STEPS) -> tuple[Horizons, Horizons]:
    """Train and test horizons of several logs by the alternating-block split."""
    train, test = [], []
    for steps in logs:
        block = split_blocks(steps, block_steps)
        h = make_horizons(steps, horizon, block=block)
        is_test = block[h.start] % 2 == 1
        train.append(h.take(~is_test))
        test.append(h.take(is_test))
    return Horizons.concatenate(train), Horizons.concatenate(test)


# ----------------------------------------------------------------------------------------------
# metrics


def predict_horizons(params: FlightModelParams, h: Horizons) -> np.ndarray:
    """Predicted positions (H, S, 3) of the flight model."""
    return rollout(params, h.position_m, h.velocity_m_s, h.prev_accel_m_s2, h.commands_m_s, h.dt_s).positions_m


def rmse_by_step(predicted_m: np.ndarray, h: Horizons) -> dict[str, dict[str, float]]:
    """RMSE (m) of the 3D, horizontal and vertical position error after 1..S steps: {"1_step": {...}, ...}."""
    err = predicted_m - h.target_m
    out = {}
    for s in range(h.steps):
        m = h.mask[:, s]
        e = err[m, s]
        out[f"{s + 1}_step"] = {
            "rmse_m": float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))) if m.any() else float("nan"),
            "rmse_horizontal_m": float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1)))) if m.any() else float("nan"),
            "rmse_vertical_m": float(np.sqrt(np.mean(e[:, 2] ** 2))) if m.any() else float("nan"),
            "count": int(m.sum()),
        }
    return out


def evaluate(params: FlightModelParams | None, h: Horizons) -> dict[str, dict[str, float]]:
    """RMSE by step of the flight model with ``params``, or of the constant-velocity baseline when None."""
    if len(h) == 0:
        raise FlightLogError("no horizons to evaluate")
    pred = constant_velocity(h.position_m, h.velocity_m_s, h.dt_s) if params is None else predict_horizons(params, h)
    return rmse_by_step(pred, h)


def mean_squared_error(params: FlightModelParams, h: Horizons) -> float:
    """Mean over all masked (horizon, step) entries of the squared 3D position error, m^2."""
    err = predict_horizons(params, h) - h.target_m
    return float(np.sum(np.sum(err ** 2, axis=-1) * h.mask) / max(int(h.mask.sum()), 1))


# ----------------------------------------------------------------------------------------------
# joint fit (casadi / ipopt)


def _axis_rows(params: FlightModelParams, h: Horizons):
    """Per-axis scalar problems: horizontal rows (2H) and vertical rows (H), each (p0, v0, a0, cmd, dt, target, w)."""
    cmd = clamp_command(params, h.commands_m_s)
    w = h.mask.astype(float)
    rows = []
    for axes in ((0, 1), (2,)):
        cat = lambda a: np.concatenate([a[..., j] for j in axes], axis=0)  # noqa: E731
        rows.append((cat(h.position_m), cat(h.velocity_m_s), cat(h.prev_accel_m_s2), cat(cmd),
                     np.concatenate([h.dt_s] * len(axes)), cat(h.target_m), np.concatenate([w] * len(axes))))
    return rows


def casadi_rollout_sse(ca, kind: str, top_speed: float, alpha, strength, p0, v0, a0, cmd, dt, target, w):
    """Weighted sum of squared errors of one axis group, as a casadi expression (vectorised over rows).

    p0, v0, a0, w-like arguments are column vectors (R, 1) and cmd, dt, target, w are (R, S)
    (numeric or casadi symbols); alpha and strength are scalar symbols.
    """
    x, v, a = p0, v0, a0
    total = 0
    for s in range(cmd.shape[1]):
        c, h = cmd[:, s], dt[:, s]
        a_input = strength * (c - v) if kind == "gain" else strength * c / top_speed
        a = alpha * a_input + (1 - alpha) * a
        x = x + v * h + 0.5 * a * h * h
        v = v + a * h
        e = x - target[:, s]
        total = total + ca.sum1(w[:, s] * e * e)
    return total


def fit_joint(h: Horizons, kind: str = "gain", init: FlightModelParams | None = None, base: FlightModelParams | None = None) -> FlightModelParams:
    """All four parameters at once: casadi NLP, ipopt, alpha in [1e-3, 1], input strength > 0.

    ``base`` supplies the fixed settings (dt, top speed, vertical limits); ``init`` the start point.
    """
    import casadi as ca

    base = (base or FlightModelParams()).with_values(kind=kind)
    if len(h) == 0:
        raise FlightLogError("no horizons to fit")
    init = init.with_values(kind=kind) if init is not None else _default_start(base)
    x = ca.MX.sym("x", 4)  # alpha_xy, alpha_z, input_xy, input_z
    rows_xy, rows_z = _axis_rows(base, h)
    n = float(h.mask.sum())
    f = 0
    for (alpha, strength), rows in (((x[0], x[2]), rows_xy), ((x[1], x[3]), rows_z)):
        p0, v0, a0, cmd, dt, target, w = (ca.DM(r) for r in rows)
        f = f + casadi_rollout_sse(ca, kind, base.top_speed_m_s, alpha, strength, p0, v0, a0, cmd, dt, target, w)
    solver = ca.nlpsol("flightmodel_fit", "ipopt", {"x": x, "f": f / n}, IPOPT_OPTIONS)
    lbx, ubx = [ALPHA_MIN, ALPHA_MIN, INPUT_MIN, INPUT_MIN], [1.0, 1.0, INPUT_MAX, INPUT_MAX]
    x0 = [init.alpha_xy, init.alpha_z, init.input_xy, init.input_z]
    sol = solver(x0=x0, lbx=lbx, ubx=ubx)
    xs = np.clip(np.asarray(sol["x"]).ravel(), lbx, ubx)
    return base.with_values(alpha_xy=xs[0], alpha_z=xs[1], input_xy=xs[2], input_z=xs[3])


def _default_start(base: FlightModelParams) -> FlightModelParams:
    return base.with_values(alpha_xy=0.5, alpha_z=0.5, input_xy=1.0 if base.kind == "gain" else 2.0,
                            input_z=1.0 if base.kind == "gain" else 2.0)


# ----------------------------------------------------------------------------------------------
# the paper's two-stage fit


def fit_two_stage(h: Horizons, kind: str = "gain", base: FlightModelParams | None = None,
                  alphas: np.ndarray | None = None) -> FlightModelParams:
    """The paper's procedure, per axis group: for each alpha on a grid, the input strength by linear
    least squares on the 1-step positions (linear in it for a fixed alpha); then alpha by line
    search: the grid value whose (alpha, strength) has the least error over all 1..S-step horizons.
    """
    base = (base or FlightModelParams()).with_values(kind=kind)
    alphas = np.linspace(0.02, 1.0, 50) if alphas is None else np.asarray(alphas, dtype=float)
    chosen = {}
    for group, rows in zip(("xy", "z"), _axis_rows(base, h)):
        p0, v0, a0, cmd, dt, target, w = rows
        best = (np.inf, None, None)
        for alpha in alphas:
            # 1-step: target = p0 + v0 dt + 0.5 dt^2 (alpha * strength * u + (1 - alpha) a0)
            u = (cmd[:, 0] - v0) if kind == "gain" else cmd[:, 0] / base.top_speed_m_s
            basis = 0.5 * dt[:, 0] ** 2 * alpha * u
            resid = target[:, 0] - (p0 + v0 * dt[:, 0] + 0.5 * dt[:, 0] ** 2 * (1 - alpha) * a0)
            wt = w[:, 0]
            denom = float(np.sum(wt * basis * basis))
            strength = float(np.clip(np.sum(wt * basis * resid) / denom, INPUT_MIN, INPUT_MAX)) if denom > 0 else 1.0
            sse = _axis_sse(kind, base.top_speed_m_s, alpha, strength, rows)
            if sse < best[0]:
                best = (sse, float(alpha), strength)
        chosen[group] = best
    return base.with_values(alpha_xy=chosen["xy"][1], input_xy=chosen["xy"][2],
                            alpha_z=chosen["z"][1], input_z=chosen["z"][2])


def _axis_sse(kind: str, top_speed: float, alpha: float, strength: float, rows) -> float:
    p0, v0, a0, cmd, dt, target, w = rows
    x, v, a = p0.copy(), v0.copy(), a0.copy()
    total = 0.0
    for s in range(cmd.shape[1]):
        a_input = strength * (cmd[:, s] - v) if kind == "gain" else strength * cmd[:, s] / top_speed
        a = alpha * a_input + (1 - alpha) * a
        x = x + v * dt[:, s] + 0.5 * a * dt[:, s] ** 2
        v = v + a * dt[:, s]
        total += float(np.sum(w[:, s] * (x - target[:, s]) ** 2))
    return total


# ----------------------------------------------------------------------------------------------
# the whole procedure


@dataclass(frozen=True)
class FitResult:
    """Outcome of :func:`fit_logs`: the chosen parameters, the alternatives, and every RMSE on the test horizons."""

    params: FlightModelParams
    two_stage: FlightModelParams
    by_kind: dict
    rmse_m: dict
    n_train: int
    n_test: int
    block_steps: int
    warnings: tuple[str, ...] = ()

    def as_json(self) -> dict:
        return {
            "params": self.params.as_dict(),
            "params_two_stage": self.two_stage.as_dict(),
            "a_input_variants": self.by_kind,
            "rmse_m": self.rmse_m,
            "split": {"kind": "alternating contiguous blocks (even train, odd test), horizons inside one block",
                      "block_steps": self.block_steps, "train_horizons": self.n_train, "test_horizons": self.n_test},
            "warnings": list(self.warnings),
        }


def fit_logs(logs: list[ControlSteps], kind: str = "auto", block_steps: int = 50, base: FlightModelParams | None = None,
             horizon: int = HORIZON_STEPS) -> FitResult:
    """Fit on the train blocks of ``logs``; score joint, two-stage and constant velocity on the test blocks.

    ``kind="auto"`` fits both a_input variants and keeps the one with the lower test MSE over
    all 1..S-step horizons.
    """
    base = base or FlightModelParams()
    train, test = train_test_horizons(logs, block_steps, horizon)
    if len(train) < 10 or len(test) < 10:
        names = ", ".join(sorted({log.source for log in logs}))
        raise FlightLogError(f"{names}: too few control-step segments for a train/test split "
                             f"({len(train)} train and {len(test)} test horizons; need 10 of each)")
    kinds = ("gain", "magnitude") if kind == "auto" else (kind,)
    by_kind, fitted = {}, {}
    for k in kinds:
        joint = fit_joint(train, k, base=base)
        two = fit_two_stage(train, k, base=base)
        fitted[k] = (joint, two)
        by_kind[k] = {"params": joint.as_dict(), "test_mse_m2": mean_squared_error(joint, test),
                      "rmse_m": {"joint": _flat(evaluate(joint, test)), "two_stage": _flat(evaluate(two, test))}}
    best = min(kinds, key=lambda k: by_kind[k]["test_mse_m2"])
    joint, two = fitted[best]
    rmse = {"joint": _flat(evaluate(joint, test)), "two_stage": _flat(evaluate(two, test)),
            "constant_velocity": _flat(evaluate(None, test)),
            "detail": {"joint": evaluate(joint, test), "two_stage": evaluate(two, test), "constant_velocity": evaluate(None, test)}}
    return FitResult(joint, two, by_kind, rmse, len(train), len(test), block_steps, bound_warnings(joint))


def bound_warnings(params: FlightModelParams) -> tuple[str, ...]:
    """Parameters that ended on a bound of the fit: the logs did not pin them down (too little excitation)."""
    out = []
    for name, lo, hi in (("alpha_xy", ALPHA_MIN, 1.0), ("alpha_z", ALPHA_MIN, 1.0),
                         ("input_xy", INPUT_MIN, INPUT_MAX), ("input_z", INPUT_MIN, INPUT_MAX)):
        value = getattr(params, name)
        if value <= lo * 1.01 or (name.startswith("input") and value >= hi * 0.99):
            out.append(f"{name} = {value:.3g} is at a bound of the fit: the logs do not determine it "
                       "(fly commands that change speed and direction, as the random flight does)")
    return tuple(out)


def evaluate_logs(params: FlightModelParams, logs: list[ControlSteps], two_stage: FlightModelParams | None = None,
                  horizon: int = HORIZON_STEPS) -> dict:
    """RMSE of the given parameters (and optionally two-stage ones) and constant velocity on every horizon of ``logs``."""
    h = Horizons.concatenate([make_horizons(s, horizon) for s in logs])
    if len(h) == 0:
        raise FlightLogError("no horizons to evaluate")
    rmse = {"joint": _flat(evaluate(params, h))}
    if two_stage is not None:
        rmse["two_stage"] = _flat(evaluate(two_stage, h))
    rmse["constant_velocity"] = _flat(evaluate(None, h))
    rmse["detail"] = {"joint": evaluate(params, h), "constant_velocity": evaluate(None, h)}
    return {"params": params.as_dict(), "rmse_m": rmse, "horizons": len(h)}


def _flat(by_step: dict) -> dict[str, float]:
    return {k: v["rmse_m"] for k, v in by_step.items()}


__all__ = [
    "Horizons", "make_horizons", "split_blocks", "train_test_horizons", "predict_horizons", "rmse_by_step", "evaluate",
    "mean_squared_error", "fit_joint", "fit_two_stage", "FitResult", "fit_logs", "evaluate_logs",
]
