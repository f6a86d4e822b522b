"""The ``activemocap`` command as a user runs it: ``python -m activemocap`` in a subprocess, with real files, no
display, a viewer that does not come up. Each failure is one line on stderr, no traceback, nothing left behind."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest


def _command(args, *, env=None, cwd=None, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "activemocap", *args], capture_output=True, text=True,
                          env=env, cwd=cwd, timeout=timeout_s)


def _one_error_line(proc: subprocess.CompletedProcess, command: str) -> str:
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout, proc.stderr
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"activemocap {command}: error: "), lines[0]
    return lines[0]


# ---------------------------------------------------------------- view: no display, no viewer


def _viewer_port_taken() -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", 9876)) == 0  # rerun's default port, the one `view` uses


@pytest.fixture
def recording(tmp_path) -> Path:
    from service.recording.mcap_file import McapRecorder

    return McapRecorder(tmp_path / "flight.mcap", "activemocap/drone1").close()


@pytest.fixture
def fake_viewer(tmp_path):
    """A ``rerun`` first on PATH that notes that it ran and exits at once, as a viewer without a window does;
    the environment to run the command in (no display unless the test sets one)."""
    pytest.importorskip("rerun")
    if _viewer_port_taken():
        pytest.skip("a Rerun viewer (or something else) listens on its port 9876 here")
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    ran = tmp_path / "viewer_ran"
    viewer = bin_dir / "rerun"
    viewer.write_text(f"#!/bin/sh\necho \"$@\" > {ran}\nexit 1\n")
    viewer.chmod(0o755)
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET")}
    env["PATH"] = f"{bin_dir}{os.pathsep}{env.get('PATH', '')}"
    return env, ran


@pytest.mark.optional
def test_view_without_a_display_says_so_at_once_and_starts_no_viewer(recording, fake_viewer, tmp_path):
    """Before: rerun spawned a viewer that died without a window, waited 6 s for it, then a gRPC traceback (23 s)."""
    env, ran = fake_viewer
    started = time.monotonic()
    proc = _command(["view", str(recording)], env=env, cwd=tmp_path)
    elapsed = time.monotonic() - started
    line = _one_error_line(proc, "view")
    assert proc.returncode == 2
    assert "no Rerun viewer is listening on 127.0.0.1:9876" in line and "no display" in line and "--save FILE.rrd" in line
    assert not ran.exists(), "a viewer was started on a machine without a display"
    assert elapsed < 15.0, elapsed  # the command's own start-up; no wait for a viewer
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bin", "flight.mcap"]


@pytest.mark.optional
@pytest.mark.slow
def test_view_whose_viewer_does_not_come_up_is_one_line(recording, fake_viewer, tmp_path):
    """A display is named but the viewer exits (a dead X server): rerun waits for it, then one line, no traceback."""
    env, ran = fake_viewer
    env["DISPLAY"] = ":97"
    proc = _command(["view", str(recording)], env=env, cwd=tmp_path)
    assert ran.exists()
    lines = [line for line in proc.stderr.splitlines() if line.strip() and "re_sdk::spawn" not in line]
    assert "Traceback" not in proc.stderr and len(lines) == 1, proc.stderr
    assert proc.returncode == 2
    assert "is not listening on 127.0.0.1:9876" in lines[0] and "--save FILE.rrd" in lines[0]


# ---------------------------------------------------------------- output closed early (| head)


def _no_traceback(stderr: str) -> None:
    for word in ("Traceback", "BrokenPipeError", "Exception ignored", "Logging error"):
        assert word not in stderr, stderr


def test_a_closed_output_ends_the_command_quietly(tmp_path):
    """``activemocap fuse | head -3`` where head has gone before fuse prints: exit 141 (128 + SIGPIPE), nothing
    on stderr. Before: a BrokenPipeError traceback, exit 1."""
    read_end, write_end = os.pipe()
    os.close(read_end)  # the reader is gone before the first write
    try:
        proc = subprocess.run([sys.executable, "-m", "activemocap", "fuse", "--frames", "4"], stdout=write_end,
                              stderr=subprocess.PIPE, text=True, cwd=tmp_path, timeout=120)
    finally:
        os.close(write_end)
    _no_traceback(proc.stderr)
    assert proc.returncode == 141
    assert proc.stderr.strip() == ""
    assert not list(tmp_path.iterdir())


@pytest.mark.network
def test_a_reader_that_closes_after_one_line_ends_sim_quietly(tmp_path):
    """``activemocap sim | head -1``: the next line after the reader left ends it, emulator and bridge stopped, exit 141."""
    from tests.support.env import free_tcp_port, free_udp_port

    cmd = [sys.executable, "-m", "activemocap", "sim", "--motion", "stand", "--frames", "10", "--rate-hz", "10",
           "--zenoh", f"tcp/127.0.0.1:{free_tcp_port()}", "--mavlink", f"udpout://127.0.0.1:{free_udp_port()}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        first = proc.stdout.readline()
        proc.stdout.close()
        stderr = proc.stderr.read()
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert first.startswith("activemocap sim: ")
    _no_traceback(stderr)
    assert proc.returncode == 141
    assert not list(tmp_path.iterdir())


@pytest.mark.network
def test_the_daemon_whose_log_reader_closes_drops_its_log_lines_not_a_traceback_each(tmp_path):
    """``activemocap run | head``: the daemon logs on stdout; with the reader gone it goes on (here: finds no
    vehicle, exit 1) with its log lines dropped. Before: a 'Logging error' traceback on stderr per line."""
    from tests.support.env import free_tcp_port, free_udp_port

    config = tmp_path / "run.toml"
    config.write_text(f'[vehicle]\nconnect_timeout_s = 1.0\n[daemon]\nflight_log_dir = "{tmp_path / "logs"}"\n')
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        proc = subprocess.run([sys.executable, "-m", "activemocap", "run", "--config", str(config),
                               "--vehicle", f"udpin://127.0.0.1:{free_udp_port()}", "--zenoh", f"tcp/127.0.0.1:{free_tcp_port()}"],
                              stdout=write_end, stderr=subprocess.PIPE, text=True, cwd=tmp_path, timeout=120)
    finally:
        os.close(write_end)
    _no_traceback(proc.stderr)
    assert proc.returncode == 1  # no autopilot within connect_timeout_s: the daemon's own status, unchanged
    assert proc.stderr.strip() == ""


# ---------------------------------------------------------------- demo: where its outputs go


def _demo_env(tmp_path) -> dict:
    """The environment of a demo run whose temporary files go to tmp_path/tmp, where the test can look for leftovers."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    return dict(os.environ, TMPDIR=str(tmp))


def _leftovers(tmp_path) -> list[str]:
    return sorted(p.name for p in (tmp_path / "tmp").iterdir() if p.name.startswith("activemocap"))


@pytest.mark.slow
@pytest.mark.network
def test_demo_writes_its_flight_log_to_a_folder_the_summary_names_and_nothing_to_tmp(tmp_path):
    """Without --out the flight log goes to a new ./activemocap-demo/<UTC time>/ and the summary says so.
    Before: every run left an unnamed /tmp/activemocap-demo-* folder with the flight log behind."""
    work = tmp_path / "work"
    work.mkdir()
    proc = _command(["demo", "--frames", "5", "--calibration-s", "2"], env=_demo_env(tmp_path), cwd=work, timeout_s=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    (line,) = [line for line in proc.stdout.splitlines() if line.startswith("wrote flight log to ")]
    log = work / line.removeprefix("wrote flight log to ")
    assert log.is_file() and log.parent.parent == work / "activemocap-demo", line
    assert [p.name for p in (work / "activemocap-demo").iterdir()] == [log.parent.name]
    assert [p.name for p in log.parent.iterdir()] == [log.name]
    assert _leftovers(tmp_path) == []
    # stderr is not a terminal here: the progress comes as a log line every 10 s (before: nothing between the
    # mission's transitions, so `demo --drones 2` printed nothing for 96 s).
    progress = [s for s in proc.stderr.splitlines() if " level=INFO logger=activemocap.progress msg=progress: " in s]
    assert progress and all(" of 5 frames captured, " in s for s in progress), proc.stderr


# ---------------------------------------------------------------- one log format


_LOGS_AND_FAILS = """
import logging, sys
import activemocap.demo, service.daemon.runner
from activemocap.cli import main
from service.daemon.app import DaemonResult

def demo(*args, **kwargs):
    logging.getLogger("activemocap.daemon").info("flying")
    raise RuntimeError("no vehicle")

def run(*args, **kwargs):
    logging.getLogger("activemocap.daemon").info("flying")
    return DaemonResult("aborted", 0, [], {})

activemocap.demo.run_demo, service.daemon.runner.run_daemon = demo, run
sys.exit(main(sys.argv[1:]))
"""


def test_demo_and_run_log_in_one_format(tmp_path):
    """``demo`` (on stderr) and ``run`` (on stdout) write the same structured lines, ``time level=... logger=...
    msg=...`` (core/logs.py). Before: demo wrote ``time INFO name: message``, run ``time level=INFO logger=...``."""
    import re

    line = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} level=INFO logger=activemocap\.daemon msg=flying$")
    demo = subprocess.run([sys.executable, "-c", _LOGS_AND_FAILS, "demo"], capture_output=True, text=True,
                          cwd=tmp_path, timeout=120)
    run = subprocess.run([sys.executable, "-c", _LOGS_AND_FAILS, "run"], capture_output=True, text=True,
                         cwd=tmp_path, timeout=120)
    assert demo.returncode == 2 and run.returncode == 1, (demo.stderr, run.stderr)
    demo_lines = [s for s in demo.stderr.splitlines() if "flying" in s]
    run_lines = [s for s in run.stdout.splitlines() if "flying" in s]
    assert len(demo_lines) == 1 and line.match(demo_lines[0]), demo.stderr
    assert len(run_lines) == 1 and line.match(run_lines[0]), run.stdout


# ---------------------------------------------------------------- demo: Ctrl-C


def _demo_until_capturing(args, cwd, env, after_s: float):
    """Start ``demo`` in its own process group; once the capture has run ``after_s``: its children, the group's
    SIGINT (a Ctrl-C in a terminal), then (exit status, stdout, stderr)."""
    import signal
    import threading

    import psutil

    proc = subprocess.Popen([sys.executable, "-m", "activemocap", "demo", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=cwd, env=env, start_new_session=True)
    lines, capturing = [], threading.Event()

    def read() -> None:
        for line in proc.stderr:
            lines.append(line)
            if "-> capturing" in line:
                capturing.set()
        capturing.set()  # it ended before

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert capturing.wait(180) and proc.poll() is None, "".join(lines)
        time.sleep(after_s)
        children = psutil.Process(proc.pid).children(recursive=True)
        os.killpg(proc.pid, signal.SIGINT)
        out = proc.stdout.read()
        proc.wait(timeout=150)
        reader.join(10)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return proc.returncode, out, "".join(lines), children


@pytest.mark.slow
@pytest.mark.network
def test_ctrl_c_on_demo_lands_says_so_in_one_line_and_exits_130(tmp_path):
    """Ctrl-C (SIGINT to the whole process group) mid-capture: the daemon lands without chasing the subject,
    counts the frames captured before the stop, and demo ends with one "stopped by the user after N frames"
    line, exit 130, no traceback, no process or temporary folder left. Before: the loopback child died of the
    SIGINT (a traceback), the daemon flew to re-acquire the subject while landing, waited 60 s for a vehicle
    that was gone, counted the frames after the stop and ended with exit status 2."""
    import re

    import psutil

    work = tmp_path / "work"
    work.mkdir()
    code, out, err, children = _demo_until_capturing(["--frames", "500", "--calibration-s", "2", "--out", "flight"],
                                                     work, _demo_env(tmp_path), after_s=3.0)
    assert code == 130, out + err
    _no_traceback(err)
    (line,) = [s for s in out.splitlines() if s.strip()]
    m = re.fullmatch(r"stopped by the user after (\d+) frames; wrote flight log to (flight/flight_\S+\.csv)", line)
    assert m, line
    (stop,) = [s for s in err.splitlines() if "stop requested: signal SIGINT" in s]
    assert stop.endswith(f"; {m.group(1)} frames captured"), stop  # nothing counted after the stop
    assert 0 < int(m.group(1)) < 500
    after = err[err.index(stop):]
    assert "subject lost" not in after and "-> hover" not in after and "-> link_lost" not in after, after
    assert re.search(r"mission (capturing|hover) -> done: signal SIGINT: landed", after), after
    gone, alive = psutil.wait_procs(children, timeout=15)
    assert not alive, [(p.pid, p.cmdline()) for p in alive]
    assert sorted(p.name for p in work.iterdir()) == ["flight"] and (work / m.group(2)).is_file()
    assert _leftovers(tmp_path) == []
