"""benchmarks/realtime_vs_lockstep.py: one seed flown in lockstep and in real time over the UDP loopback.

Only the report's structure and that both flights worked are checked; the ratio of the two errors
depends on the machine's timing and is the benchmark's to measure, not a test's to assert. The real-time
flight is ``run_demo(out=None)`` with ``watch`` and ``keep``, as the benchmarks call it: the same flight
checks that its temporary folder is gone on return.
"""

from __future__ import annotations

import math

import pytest

from tests.support.benchmarks import load_benchmark

pytestmark = [pytest.mark.slow, pytest.mark.network]

FRAMES = 20


def test_one_seed_in_lockstep_and_real_time_reports_both_errors_frame_by_frame(tmp_path, monkeypatch):
    import tempfile

    bench = load_benchmark("realtime_vs_lockstep")
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    watched, flown = [], {}
    listener, realtime_run = bench._true_camera_listener, bench.realtime_run

    def watch(cameras, cfg, settings):
        watched.append(settings.loop.flight_log_dir)
        return listener(cameras, cfg, settings)

    monkeypatch.setattr(bench, "_true_camera_listener", watch)
    monkeypatch.setattr(bench, "realtime_run", lambda *args: flown.setdefault("rt", realtime_run(*args)))
    report = bench.run(frames=FRAMES, seeds=[0], calibration_s=5.0)
    assert set(report) >= {"summary", "per_seed", "setup", "metric", "cpu_count", "load_average"}
    (seed,) = report["per_seed"]
    assert seed["seed"] == 0
    errors = {}
    for name in ("lockstep", "realtime"):
        run = seed[name]
        assert run["outcome"] == "completed", (name, run)
        assert run["frames_captured"] == FRAMES
        assert 0 < run["frames_evaluated"] <= FRAMES
        errors[name] = run["mean_joint_error_m"]
        assert errors[name] is not None and math.isfinite(errors[name]) and errors[name] > 0, (name, errors[name])
        timing = run["timing"]
        assert timing["decision_cpu_ms"]["n"] > 0 and timing["decision_cpu_ms"]["p50"] > 0
        assert {"p50", "p99", "max"} <= set(timing["plan_lag_s"]) and timing["max_setpoint_gap_s"] > 0
        assert run["camera_pose_error"]["position_m"]["n"] > 0
    # Lockstep's motion starts where the daemon's mission enters capturing (the bridge's rule), found exactly;
    # the pose-based detection the real-time run relies on finds the same frame there.
    start = seed["lockstep"]["motion_start"]
    assert start["method"] == "exact" and start["detected_offset_frames"] == 0
    assert seed["realtime"]["motion_start"]["method"] == "pose"
    assert seed["ratio"] == pytest.approx(errors["realtime"] / errors["lockstep"])
    frames = seed["per_frame"]
    assert frames["columns"][:3] == ["frame", "lockstep_m", "realtime_m"]
    assert frames["rows"] and all(len(row) == len(frames["columns"]) for row in frames["rows"])
    assert [row[0] for row in frames["rows"]] == sorted(row[0] for row in frames["rows"])
    assert any(row[1] is not None and row[2] is not None for row in frames["rows"])  # aligned: the same frames in both
    for worse in frames["realtime_worse"]:
        assert worse["realtime_m"] > frames["worse_factor"] * worse["lockstep_m"]
        assert worse["why"] and len(worse["why"]) == len(worse["causes"])
    # Frame k is the same instant of the motion in both runs: the real-time frames jitter by milliseconds
    # (centimetres of the walk), one frame off would be about 0.26 m.
    assert seed["truth_alignment"]["frames"] > 0 and seed["truth_alignment"]["mean_joint_distance_m"]["p50"] < 0.1
    wide = seed["flight_wide"]
    assert wide["calibration"]["lockstep_bone_error_m"] is not None and isinstance(wide["why"], list)
    summary = report["summary"]
    assert summary["seeds"] == [0] and summary["both_completed"] is True
    assert summary["lockstep_mean_m"] == pytest.approx(errors["lockstep"])
    assert summary["realtime_mean_m"] == pytest.approx(errors["realtime"])
    assert summary["target_ratio"] == 1.25 and isinstance(summary["within_target"], bool)
    assert "still_phase" in report["setup"]["aligned"] and "planner" in report["setup"]["by_construction"]
    # run_demo(out=None): the flight log lived in a temporary folder that is gone on return, while ``watch``
    # and ``keep`` still worked. Before: an activemocap-demo-* folder stayed in the temporary folder.
    rt = flown["rt"]
    assert rt["out"]["flight_log"] is None and rt["out"]["out_dir"] is None
    assert watched and watched[0].startswith(str(tmp)), watched
    assert rt["daemon"].flight_log_path is not None and not rt["daemon"].flight_log_path.exists()
    assert list(tmp.iterdir()) == []  # nor anything of the lockstep flight's
