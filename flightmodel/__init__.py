"""The alpha-blended drone flight model: prediction, casadi fit, log readers, flight candidates."""
