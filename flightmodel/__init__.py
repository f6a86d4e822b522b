"""The alpha-blended drone flight model: prediction, casadi fit, log readers, flight candidates.

Modules: ``params`` (FlightModelParams and its TOML file), ``model`` (rollout / predict),
``logs`` (read_log, ControlSteps, FlightLogWriter), ``fit`` (horizons, split, joint and
two-stage fits, RMSE), ``online`` (refit_online, StepBuffer), ``candidates``
(flight_candidates), ``plot`` and ``cli``. See docs/flightmodel.md.
"""
