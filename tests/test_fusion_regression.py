"""Regression guards on the fusion harness (``activemocap fuse``): the fused error of one clip at
each rate, measured when the ground term, the rate-invariant smoothness and the looped clips
landed (2026-12-20). A change that lets the error grow back by 20 % fails here."""

from __future__ import annotations

import pytest

import config
from activemocap.fuse_cli import run_fuse

MEASURED_M = {"walk@5": 0.0852, "07_05@15": 0.1045}
"""With the defaults (the ground term and smoothness 0.01 they were measured with on 2026-12-20)."""


@pytest.mark.slow
def test_walk_at_5_hz_stays_within_20_percent_of_its_measured_error():
    r = run_fuse(config.load(), "walk", "orbit", 40, 0, rate_hz=5.0)
    assert r["errors_m"]["fused"] <= 1.2 * MEASURED_M["walk@5"]
    assert r["errors_m"]["fused"] < 0.5 * r["errors_m"]["lift"]


@pytest.mark.slow
@pytest.mark.shared_data
def test_cmu_walk_at_15_hz_with_correlated_noise_stays_within_20_percent(cmu_dir):
    cfg = config.load().with_overrides({"fusion.past_window_s": 0.6, "fusion.future_window_s": 0.2, "observation.noise_correlation_s": 0.2})
    r = run_fuse(cfg, str(cmu_dir / "07_05.amc"), "orbit", 90, 0, rate_hz=15.0)
    assert r["errors_m"]["fused"] <= 1.2 * MEASURED_M["07_05@15"]
    assert r["errors_m"]["fused"] < 0.5 * r["errors_m"]["lift"]
