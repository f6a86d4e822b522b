"""Both evals stopped by a signal (to the process or to its whole group, as a terminal's Ctrl-C) and resumed.

Each run is a real ``activemocap eval ...`` in its own session, sent the signal once it has finished
an episode; it must exit soon (a timeout far above the 3 s it takes, which only a hang would reach;
the time taken is printed), with 130/143, one line and no traceback, and leave no process of its
session behind (pool workers, the resource tracker), its results.json marked incomplete.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
HANG_S = 15.0
"""A stopped eval that has not exited after this long hangs (it takes well under 3 s)."""


def _session_processes(sid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if os.getsid(int(entry.name)) == sid:
                    out.append(int(entry.name))
            except OSError:
                pass
    return out


def _episodes(path: Path) -> int:
    try:
        return len(json.loads(path.read_text())["episodes"])
    except (OSError, ValueError, KeyError):
        return 0


def _start(argv: list[str], out: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "activemocap", *argv, "--out", str(out), "--no-progress", "--no-plots"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _stop(proc: subprocess.Popen, out: Path, sig: int, group: bool, times: int = 1,
          episodes: int = 1) -> tuple[int, str, str, float]:
    """Once results.json holds ``episodes`` (0: once the sweep has started), send ``sig`` (``times`` times);
    (status, stdout, stderr, seconds from the signal to the exit)."""
    deadline = time.monotonic() + 120.0
    while not (out / "results.json").exists() or _episodes(out / "results.json") < episodes:
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"no episode finished: {proc.communicate()}")
        time.sleep(0.1)
    t0 = time.monotonic()
    for _ in range(times):
        (os.killpg if group else os.kill)(proc.pid, sig)
        time.sleep(0.05)
    try:
        stdout, stderr = proc.communicate(timeout=HANG_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        stdout, stderr = proc.communicate()
        pytest.fail(f"still running {HANG_S:.0f} s after the signal: {stderr[-2000:]}")
    took = time.monotonic() - t0
    print(f"exited {took:.2f} s after the signal")
    deadline = time.monotonic() + 5.0  # the session's last processes are gone by now; a leftover stays
    while _session_processes(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _session_processes(proc.pid) == [], "a process of the eval's session outlived it"
    return proc.returncode, stdout, stderr, took


FLIGHT = ["eval", "flight", "--motion", "walk", "--policies", "active,random", "--frames", "10", "--seeds", "20"]
TELEPORT = ["eval", "teleport", "--motion", "walk", "--policies", "active,random", "--frames", "60", "--seeds", "40"]
TEAM = ["eval", "flight", "--motion", "walk", "--drones", "2", "--policies", "formation-opposite", "--frames", "10",
        "--seeds", "20"]


# Each eval, each signal and each way in (the process, its group) at least once; the three evals share
# one sweep runner (activemocap/experiments/sweep.py), so the full product of them would test it again.
@pytest.mark.parametrize("argv, sig, group, times, episodes", [
    pytest.param(FLIGHT + ["--jobs", "2"], signal.SIGINT, True, 2, 1, id="flight-jobs2-ctrl-c-twice-group-after-1"),
    pytest.param(TELEPORT, signal.SIGINT, True, 1, 1, id="teleport-ctrl-c-group-after-1"),
    pytest.param(TEAM, signal.SIGTERM, False, 1, 0, id="team-sigterm-process"),
    pytest.param(FLIGHT + ["--jobs", "2"], signal.SIGINT, False, 1, 0, id="flight-jobs2-sigint-process", marks=pytest.mark.slow),
    pytest.param(TELEPORT + ["--jobs", "2"], signal.SIGTERM, True, 1, 0, id="teleport-jobs2-sigterm-group", marks=pytest.mark.slow),
])
def test_a_signal_stops_the_eval_keeps_what_finished_and_leaves_no_process(tmp_path, argv, sig, group, times, episodes):
    out = tmp_path / "out"
    code, stdout, stderr, took = _stop(_start(argv, out), out, sig, group, times, episodes)
    assert took < HANG_S
    assert code == 128 + sig, (stdout, stderr)
    assert "Traceback" not in stderr and "Traceback" not in stdout
    lines = stdout.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("stopped by the user" if sig == signal.SIGINT else "stopped by SIGTERM")
    doc = json.loads((out / "results.json").read_text())
    planned = doc["settings"]["episodes_planned"]
    assert doc["complete"] is False and episodes <= len(doc["episodes"]) == doc["settings"]["episodes_finished"] < planned
    assert doc["failed"] == []  # the workers the stop killed are not failures
    assert f"after {len(doc['episodes'])} of {planned} episodes" in lines[0]  # a second Ctrl-C too: it only hurries the stop
    assert f"**Incomplete: {len(doc['episodes'])} of {planned} episodes**" in (out / "tables.md").read_text()
    assert not list(out.glob(".*.tmp"))


def _teleport_argv(out, *extra):
    return ["eval", "teleport", "--motion", "walk", "--policies", "active,random", "--frames", "8", "--seeds", "3",
            "--out", str(out), "--no-progress", "--no-plots", *extra]


def test_a_stopped_sweep_resumed_runs_exactly_the_missing_episodes(tmp_path, monkeypatch, capsys):
    from activemocap.cli import main
    from activemocap.experiments import teleport

    full, cut = tmp_path / "full", tmp_path / "cut"
    assert main(_teleport_argv(full)) == 0
    whole = json.loads((full / "results.json").read_text())
    assert whole["complete"] is True and len(whole["episodes"]) == 6
    capsys.readouterr()
    # A sweep stopped after 4 of its 6 episodes: the results.json it kept (written after each episode).
    ran: list[tuple[str, int]] = []
    real = teleport.run_episode
    stop_at = {"episodes": 4}

    def counted(clip, policy, seed, *args, **kwargs):
        if len(ran) == stop_at["episodes"]:
            stop_at["episodes"] = None
            os.kill(os.getpid(), signal.SIGINT)
        ran.append((policy, seed))
        return real(clip, policy, seed, *args, **kwargs)

    monkeypatch.setattr(teleport, "run_episode", counted)
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        assert main(_teleport_argv(cut)) == 130
    finally:  # a stopped command leaves both ignored (it is exiting); this process goes on
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    assert capsys.readouterr().out.startswith("stopped by the user after 4 of 6 episodes")
    kept = json.loads((cut / "results.json").read_text())
    assert kept["complete"] is False and len(kept["episodes"]) == 4
    done = {(e["policy"], e["seed"]) for e in kept["episodes"]}
    ran.clear()
    assert main(_teleport_argv(cut, "--resume")) == 0
    assert set(ran) == {(e["policy"], e["seed"]) for e in whole["episodes"]} - done and len(ran) == 2
    resumed = json.loads((cut / "results.json").read_text())
    assert resumed["complete"] is True and resumed["settings"]["episodes_resumed"] == 4
    assert [(e["key"], e["mean_error_m"]) for e in resumed["episodes"]] == [(e["key"], e["mean_error_m"]) for e in whole["episodes"]]
    # Nothing left to run; a changed config (another frame count: another clip and config) reuses nothing.
    ran.clear()
    assert main(_teleport_argv(cut, "--resume")) == 0 and ran == []
    assert main(_teleport_argv(cut, "--resume", "--score", "logdet")) == 0 and len(ran) == 6
    ran.clear()
    assert main(_teleport_argv(cut, "--resume", "--frames", "9")) == 0 and len(ran) == 6


def test_resume_refuses_a_results_json_it_cannot_read(tmp_path, capsys):
    from activemocap.cli import main

    (tmp_path / "results.json").write_text("{ not json")
    assert main(_teleport_argv(tmp_path, "--resume")) == 2
    err = capsys.readouterr().err
    assert "--resume" in err and "results.json cannot be read" in err
    assert not (tmp_path / "tables.md").exists()


def test_flight_episode_keys_follow_the_clip_policy_seed_and_config(tmp_path):
    import config
    from activemocap.experiments import flight

    cfg, exp = config.load(), flight.FlightExperimentSettings(frames=10)
    plan = flight.plan_episodes(["walk", "dance"], ["active", "random"], [0, 1], exp, cfg)
    keys = [p.key for p in plan]
    assert len(set(keys)) == 8
    assert keys == [p.key for p in flight.plan_episodes(["walk", "dance"], ["active", "random"], [0, 1], exp, cfg)]
    other = cfg.with_overrides({"fusion.lift_noise_std_m": 0.06})
    assert not set(keys) & {p.key for p in flight.plan_episodes(["walk", "dance"], ["active", "random"], [0, 1], exp, other)}
    longer = flight.FlightExperimentSettings(frames=11)
    assert not set(keys) & {p.key for p in flight.plan_episodes(["walk", "dance"], ["active", "random"], [0, 1], longer, cfg)}


def _job(x: int) -> int:
    """A worker's job: x squared; 3 fails, 4 kills its worker process."""
    if x == 3:
        raise ValueError("three\nis bad")
    if x == 4:
        os._exit(7)
    return x * x


@pytest.mark.parametrize("processes", [False, True])
def test_a_failed_episode_is_counted_and_the_sweep_goes_on(processes):
    from activemocap.experiments.sweep import LocalExecutor, Planned, run_sweep

    jobs = [1, 2, 3, 5] + ([4, 6] if processes else [])
    planned = [Planned(f"k{x}", f"job {x}", x) for x in jobs]
    changes = []
    state = run_sweep(planned, _job, LocalExecutor(2, processes=processes), to_doc=lambda r, key: {"key": key, "r": r},
                      from_doc=lambda doc: doc["r"], on_change=lambda s: changes.append(s.done),
                      resume={"k5": {"key": "k5", "r": 99}})
    assert state.results == [1, 4, None, 99] + ([None, 36] if processes else [])
    assert state.failures[2] == "ValueError: three is bad" and state.resumed == [3]
    if processes:
        assert state.failures[4] == "its worker process died (exit status 7)"
    assert not state.complete and state.completeness()["episodes_failed"] == len(state.failures)
    assert changes[0] == 1 and len(changes) == len(jobs)  # at the start, then after every episode run


def test_sweep_progress_says_done_failed_and_time_left():
    import io

    from activemocap.experiments.sweep import SweepProgress

    clock = {"t": 0.0}
    progress = SweepProgress("flight", bar=False, file=io.StringIO(), now=lambda: clock["t"])
    progress.start(10, already=2)  # 2 resumed: the time left comes from this run's episodes
    clock["t"] = 60.0
    progress.finished("walk/active/seed 0")
    progress.finished("walk/random/seed 0", failed=True)
    assert progress.done == 3
    assert progress.status() == "1 failed, about 3 min left, last walk/random/seed 0 failed"  # 30 s each, 6 left
    progress.close()


def _member_daemons(sid: int) -> int:
    count = 0
    for pid in _session_processes(sid):
        try:
            count += b"activemocap.member_process" in Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            pass
    return count


@pytest.mark.slow
def test_sigterm_stops_the_team_benchmark_and_its_member_daemons(tmp_path):
    proc = subprocess.Popen([sys.executable, str(ROOT / "benchmarks" / "team.py"), "--members", "2", "--frames", "30",
                             "--calibration-s", "3"], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    deadline = time.monotonic() + 120.0
    while _member_daemons(proc.pid) < 2:
        if proc.poll() is not None or time.monotonic() > deadline:
            os.killpg(proc.pid, signal.SIGKILL)
            pytest.fail(f"the member daemons did not start: {proc.communicate()}")
        time.sleep(0.2)
    time.sleep(2.0)  # flying
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    try:
        stdout, stderr = proc.communicate(timeout=HANG_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail(f"still running {HANG_S:.0f} s after SIGTERM: {proc.communicate()}")
    print(f"exited {time.monotonic() - t0:.2f} s after the signal")
    assert proc.returncode == 143 and stdout == ""
    assert stderr.strip().splitlines()[-1] == "benchmarks/team.py: stopped by SIGTERM; no figures"
    deadline = time.monotonic() + 5.0  # a killed daemon's planner worker ends on its closed pipe
    while _session_processes(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _session_processes(proc.pid) == []


def test_flight_resume_hands_the_executor_only_the_missing_episodes(tmp_path):
    """The flight sweep with a stand-in executor (the Executor protocol): the resumed episodes are not run again,
    and the results come back in the planned order whatever order they finish in."""
    import config
    from activemocap.experiments import flight
    from activemocap.experiments.sweep import Outcome

    class Recording:
        def __init__(self):
            self.jobs = []

        def map(self, fn, jobs):
            self.jobs = list(jobs)
            for i in reversed(range(len(jobs))):  # finish in reverse order
                m, p, s = jobs[i][:3]
                yield Outcome(i, flight.EpisodeResult(
                    motion=m, policy=p, seed=s, mean_error_m=0.1 + s, errors_m=np.array([0.1]), frames_captured=1,
                    frames_evaluated=1, outcome="completed", drone_m=np.zeros((2, 3)), pelvis_m=np.ones((2, 3)),
                    chosen=("right",), sim_time_s=1.0, wall_time_s=1.0))

        def close(self):
            pass

    cfg, exp = config.load(), flight.FlightExperimentSettings(frames=10)
    first = Recording()
    state = flight.run_experiment(["walk"], ["active", "random"], [0, 1], exp, cfg, progress=False, executor=first)
    assert len(first.jobs) == 4 and state.complete
    assert [(r.policy, r.seed) for r in state.finished()] == [("active", 0), ("random", 0), ("active", 1), ("random", 1)]
    docs = {d["key"]: d for d in state.finished_docs()[:3]}  # the run was killed before its last episode
    again = Recording()
    state = flight.run_experiment(["walk"], ["active", "random"], [0, 1], exp, cfg, progress=False, executor=again,
                                  resume=docs)
    assert [job[:3] for job in again.jobs] == [("walk", "random", 1)] and state.resumed == [0, 1, 2]
    assert state.complete and [r.seed for r in state.finished()] == [0, 0, 1, 1]
